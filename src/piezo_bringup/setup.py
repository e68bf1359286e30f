from glob import glob

from setuptools import find_packages, setup

package_name = 'piezo_bringup'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.xml')),
        ('share/' + package_name + '/security', glob('security/*.xml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='Piezo stage maintainers',
    maintainer_email='maintainers@piezo-stage.org',
    description='Launch files, parameter YAML, runners, paper experiments, bag recorder.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'run_graph = piezo_bringup.run_graph:main',
            'run_hardware = piezo_bringup.run_hardware:main',
            'soak = piezo_bringup.soak:main',
            'soak_hardware = piezo_bringup.soak_hardware:main',
            'record_bag = piezo_bringup.record_bag:main',
            'paper_demo = piezo_bringup.paper_demo:main',
            'identify_stage = piezo_bringup.identify_stage:main',
            'learn_scan = piezo_bringup.learn_scan:main',
            'stage_scan = piezo_bringup.stage_scan:main',
            'identify_coupling = piezo_bringup.identify_coupling:main',
        ],
    },
)
