"""A stage of two (or three) axes in one loop, under /stage: simulated in lockstep, or on
the hardware path.

    ros2 launch piezo_bringup xy_stage.launch.py [axes:=x,y] [namespace:=/stage]
        [params_file:=my_stage.yaml]
    ros2 launch piezo_bringup xy_stage.launch.py hardware:=true [backend:=sim]

``hardware:=true``: ``run_hardware --axes`` on the installed ``config/hardware.yaml`` (or
``params_file``): one lifecycle driver per axis (``/stage/x/driver``, ...), the stage node and
its axis nodes, one fast loop stepping every axis on one tick; ``backend`` overrides the
file's (``sim``: the simulated coupled stage, ``fake``: a dry run).

One process, ``run_graph --axes``: the stage sim (``stage_sim_node``, the axes' plants and
their coupling), the stage node (``/stage/compensation``: one loop steps every axis) and one
compensation node per axis (``/stage/x/compensation``, ...: today's parameters, services
and topics for each axis). One process for the reason multi_stage.launch.py gives (lockstep
between processes spends this 2-core machine's time in the middleware), and because the
stage node makes its axis nodes itself. ``params_file`` replaces the installed
``config/xy_stage_sim.yaml`` and ``config/xy_stage.yaml`` (give both kinds of node in it).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from piezo_bringup.discovery import discovery_launch_actions


def _stage(context):
    axes = LaunchConfiguration('axes').perform(context)
    ns = LaunchConfiguration('namespace').perform(context)
    params = LaunchConfiguration('params_file').perform(context)
    hardware = LaunchConfiguration('hardware').perform(context).lower() in ('true', '1')
    backend = LaunchConfiguration('backend').perform(context)
    args = ['--axes', axes, '--namespace', ns] + (['--params-file', params] if params else [])
    if hardware and backend:
        args += ['-p', f'backend:={backend}']
    # no name or namespace on the Node: launch_ros would pass them as process-wide remaps
    # (__node, __ns) and rename every node of the process alike
    return [Node(package='piezo_bringup', executable='run_hardware' if hardware else 'run_graph',
                 arguments=args, output='screen')]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument('axes', default_value='x,y',
                              description='comma-separated axis names, 1 to 3'),
        DeclareLaunchArgument('namespace', default_value='/stage'),
        DeclareLaunchArgument('params_file', default_value='',
                              description='the stage (sim and compensation nodes); empty: '
                                          'the installed xy_stage files'),
        DeclareLaunchArgument('hardware', default_value='false',
                              description='true: the hardware path (run_hardware --axes)'),
        DeclareLaunchArgument('backend', default_value='',
                              description="hardware:=true: the drivers' backend (iio, sim, "
                                          "fake); empty: the parameter file's"),
        OpaqueFunction(function=discovery_launch_actions),
        OpaqueFunction(function=_stage),
    ])
