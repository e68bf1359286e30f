from setuptools import find_packages, setup

package_name = 'piezo_compensation'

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
    description='Inverse Prandtl-Ishlinskii, notch and PI compensation: core, tools and node.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'compensation_node = piezo_compensation.compensation_node:main',
            'stage_node = piezo_compensation.stage_node:main',
            'design_controller = piezo_compensation.tools.design_controller:main',
            'identify_hysteresis = piezo_compensation.tools.identify_hysteresis:main',
            'identify_vibration = piezo_compensation.tools.identify_vibration:main',
        ],
    },
)
