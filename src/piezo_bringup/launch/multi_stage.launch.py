"""Two simulated stages /x and /y side by side, each in a process of its own.

    ros2 launch piezo_bringup multi_stage.launch.py [stages:=/x,/y,/z] [params_file:=...]

Each stage is ``run_graph --namespace <ns>``: its sim and compensation node in one process
(lockstep at sim.yaml's 20 kHz of simulated time), with its own parameters
(`ros2 param set /y/compensation pi.kp 0.12`), its own `<ns>/clock`, topics and diagnostics;
a fault on one leaves the others running. One process per stage rather than two: a Python
node takes seconds to start on a loaded machine, and two lockstep processes per stage spend
their time in the middleware (six processes for three stages kept this 2-core machine busy
for ~35 s before `ros2 param set` was answered). Ctrl-C stops every stage: each runner ends
its spin at the signal and exits.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from piezo_bringup.discovery import discovery_launch_actions


def _stages(context):
    params = LaunchConfiguration('params_file').perform(context)
    names = [s.strip() for s in LaunchConfiguration('stages').perform(context).split(',')]
    # neither a name nor a namespace on the Node: launch_ros would pass them as process-wide
    # remappings (__node, __ns) and rename both nodes of the process alike
    return [Node(package='piezo_bringup', executable='run_graph',
                 arguments=['--params-file', params, '--namespace', ns], output='screen')
            for ns in names if ns]


def generate_launch_description():
    share = get_package_share_directory('piezo_bringup')
    return LaunchDescription([
        DeclareLaunchArgument('stages', default_value='/x,/y',
                              description='comma-separated namespaces, one stage each'),
        DeclareLaunchArgument('params_file',
                              default_value=os.path.join(share, 'config', 'sim.yaml')),
        OpaqueFunction(function=discovery_launch_actions),
        OpaqueFunction(function=_stages),
    ])
