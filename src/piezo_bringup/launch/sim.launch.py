"""Simulated stage: sim_node + compensation_node in lockstep (docs/design.md §4).

    ros2 launch piezo_bringup sim.launch.py [namespace:=/x] [params_file:=...]

The graph stays on this host, over loopback UDP, unless the user chose the discovery range
or a Fast DDS profile (piezo_bringup.discovery).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from piezo_bringup.discovery import discovery_launch_actions


def generate_launch_description():
    share = get_package_share_directory('piezo_bringup')
    params = LaunchConfiguration('params_file')
    ns = LaunchConfiguration('namespace')
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=os.path.join(share, 'config',
                                                                        'sim.yaml')),
        DeclareLaunchArgument('namespace', default_value=''),
        OpaqueFunction(function=discovery_launch_actions),
        # /clock is absolute: each stage keeps its own under its namespace
        Node(package='piezo_sim', executable='sim_node', name='sim', namespace=ns,
             parameters=[params], remappings=[('/clock', [ns, '/clock'])], output='screen'),
        Node(package='piezo_compensation', executable='compensation_node',
             name='compensation', namespace=ns, parameters=[params],
             remappings=[('/clock', [ns, '/clock'])], output='screen'),
    ])
