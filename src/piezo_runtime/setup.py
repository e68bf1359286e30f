from setuptools import find_packages, setup

package_name = 'piezo_runtime'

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
    description='The fast loop of a piezo stage: driver core and control loop in one '
                'real-time loop.',
    license='Apache-2.0',
)
