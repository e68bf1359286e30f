"""Three simulated stages /x, /y, /z side by side, each a sim.launch.py under its namespace.

    ros2 launch piezo_bringup multi_stage.launch.py

Each stage has its own parameters (`ros2 param set /y/compensation pi.kp 0.12`), its own
`<ns>/clock`, topics and diagnostics; a fault on one leaves the others running.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource


def generate_launch_description():
    sim_launch = os.path.join(get_package_share_directory('piezo_bringup'), 'launch',
                              'sim.launch.py')
    return LaunchDescription([
        IncludeLaunchDescription(PythonLaunchDescriptionSource(sim_launch),
                                 launch_arguments={'namespace': ns}.items())
        for ns in ('/x', '/y', '/z')])
