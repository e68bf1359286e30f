from setuptools import find_packages, setup

package_name = 'piezo_sim'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='Piezo stage maintainers',
    maintainer_email='maintainers@piezo-stage.org',
    description='Simulated piezo nanopositioning stage node.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'sim_node = piezo_sim.sim_node:main',
            'stage_sim_node = piezo_sim.stage_sim_node:main',
        ],
        # the simulated plant as the driver's `backend: sim` (piezo_stage_driver.backends)
        'piezo_stage_driver.backends': [
            'sim = piezo_sim.driver_backend:create_backend',
        ],
    },
)
