"""Real stage: the lifecycle driver and the compensation node, driver brought to active.

    ros2 launch piezo_bringup hardware.launch.py [stage_file:=my_stage/stage.yaml] \
        [params_file:=my_hardware.yaml] [backend:=iio|fake|sim] [rate_hz:=5000] \
        [namespace:=/x] [topic_loop:=true]

Default: both nodes in one process (``run_hardware``), the fast loop (read ADC -> control ->
write DAC) in a process of its own, at ``config/hardware.yaml``'s 10 kHz with the notch on;
run_hardware brings the driver through configure -> activate. ``topic_loop:=true``: the slow
path, two processes meeting on topics (``config/hardware_topic_loop.yaml``, 1 kHz, notch
off), the driver configured and activated by lifecycle events as in ros2/demos' lifecycle
launch example.

``params_file`` is the hardware file (device, channels, scales, rate, limits; default by
mode, above); ``stage_file`` adds the identified coefficients of your stage
(``identify_stage``'s ``stage.yaml``) on top of it, so the driver keeps its hardware
settings. ``backend`` and ``rate_hz`` override the files (``rate_hz`` for both nodes: the
driver refuses to activate when its ``rate_hz`` and the compensation node's differ);
``backend:=sim`` runs the whole hardware path on the simulated plant, ``fake`` on an
in-memory DAC/ADC. A failed configure leaves the driver unconfigured at whatever the DAC
held before (nothing was written) and logs why. Ctrl-C writes the safe voltage through the
backend before the driver exits.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import (
    DeclareLaunchArgument,
    EmitEvent,
    OpaqueFunction,
    RegisterEventHandler,
)
from launch.events import matches_action
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from lifecycle_msgs.msg import Transition

from piezo_bringup.discovery import discovery_launch_actions


def _files(context, default_name):
    """The hardware file (given, or the mode's default) plus the optional stage file."""
    given = LaunchConfiguration('params_file').perform(context)
    files = [given or os.path.join(get_package_share_directory('piezo_bringup'), 'config',
                                   default_name)]
    stage = LaunchConfiguration('stage_file').perform(context)
    if stage:
        files.append(stage)          # later files override: the stage's coefficients win
    return files


def _overrides(context):
    """``backend:=`` and ``rate_hz:=`` as parameters per node (empty: the files' values)."""
    backend = LaunchConfiguration('backend').perform(context)
    rate = LaunchConfiguration('rate_hz').perform(context)
    driver, both = {}, {}
    if backend:
        driver['backend'] = backend
    if rate:
        both['rate_hz'] = float(rate)
    return dict(driver, **both), both


def _stage(context):
    if LaunchConfiguration('topic_loop').perform(context).lower() in ('true', '1'):
        return _two_processes(context)
    files = _files(context, 'hardware.yaml')
    args = [a for f in files for a in ('--params-file', f)]
    driver, _ = _overrides(context)
    args += [a for k, v in driver.items() for a in ('-p', f'{k}:={v}')]
    ns = LaunchConfiguration('namespace').perform(context)
    if ns:
        args += ['--namespace', ns]
    return [Node(package='piezo_bringup', executable='run_hardware', arguments=args,
                 output='screen')]


def _two_processes(context):
    files = _files(context, 'hardware_topic_loop.yaml')
    ns = LaunchConfiguration('namespace')
    on_driver, on_both = _overrides(context)
    driver = LifecycleNode(package='piezo_stage_driver', executable='driver_node',
                           name='driver', namespace=ns, parameters=[*files, on_driver],
                           output='screen')
    configure = EmitEvent(event=ChangeState(
        lifecycle_node_matcher=matches_action(driver),
        transition_id=Transition.TRANSITION_CONFIGURE))
    activate_when_inactive = RegisterEventHandler(OnStateTransition(
        target_lifecycle_node=driver, start_state='configuring', goal_state='inactive',
        entities=[EmitEvent(event=ChangeState(
            lifecycle_node_matcher=matches_action(driver),
            transition_id=Transition.TRANSITION_ACTIVATE))]))
    compensation = Node(package='piezo_compensation', executable='compensation_node',
                        name='compensation', namespace=ns, parameters=[*files, on_both],
                        output='screen')
    return [activate_when_inactive, compensation, driver, configure]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value='',
                              description='hardware parameter file; empty: '
                                          'config/hardware.yaml (fast loop) or '
                                          'config/hardware_topic_loop.yaml (topic_loop:=true)'),
        DeclareLaunchArgument('stage_file', default_value='',
                              description="identified coefficients on top (identify_stage's "
                                          'stage.yaml); empty: none'),
        DeclareLaunchArgument('backend', default_value='', choices=['', 'iio', 'fake', 'sim'],
                              description="the driver's backend: iio (a Linux IIO DAC/ADC), "
                                          'fake (in memory), sim (the simulated plant); '
                                          "empty: the parameter file's"),
        DeclareLaunchArgument('rate_hz', default_value='',
                              description="loop rate of both nodes [Hz]; empty: the file's"),
        DeclareLaunchArgument('namespace', default_value=''),
        DeclareLaunchArgument('topic_loop', default_value='false',
                              description='true: driver and compensation as two processes '
                                          'on topics (the slow path, 1 kHz)'),
        OpaqueFunction(function=discovery_launch_actions),
        OpaqueFunction(function=_stage),
    ])
