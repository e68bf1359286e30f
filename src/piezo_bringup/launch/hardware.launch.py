"""Real stage: lifecycle driver_node + compensation_node, driver brought to active.

    ros2 launch piezo_bringup hardware.launch.py [stage_file:=my_stage/stage.yaml] \
        [params_file:=my_hardware.yaml] [namespace:=/x]

``params_file`` is the hardware file (device, channels, scales, rate, limits; default
``config/hardware.yaml``); ``stage_file`` adds the identified coefficients of your stage
(``identify_stage``'s ``stage.yaml``) on top of it, so the driver keeps its hardware
settings. The driver refuses to activate when its ``rate_hz`` and the compensation node's
differ.

The driver is configured as soon as it starts and activated once configure succeeded
(lifecycle events, as in ros2/demos' lifecycle launch example); a failed configure leaves it
unconfigured at whatever the DAC held before (nothing was written) and logs why. Ctrl-C
writes the safe voltage through the backend before the driver exits.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import (
    DeclareLaunchArgument,
    EmitEvent,
    OpaqueFunction,
    RegisterEventHandler,
    SetEnvironmentVariable,
)
from launch.events import matches_action
from launch.substitutions import EnvironmentVariable, LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from lifecycle_msgs.msg import Transition


def _stage(context):
    """The driver and compensation nodes on the hardware file plus the optional stage file."""
    files = [LaunchConfiguration('params_file').perform(context)]
    stage = LaunchConfiguration('stage_file').perform(context)
    if stage:
        files.append(stage)          # later files override: the stage's coefficients win
    ns = LaunchConfiguration('namespace')
    driver = LifecycleNode(package='piezo_stage_driver', executable='driver_node',
                           name='driver', namespace=ns, parameters=files, output='screen')
    configure = EmitEvent(event=ChangeState(
        lifecycle_node_matcher=matches_action(driver),
        transition_id=Transition.TRANSITION_CONFIGURE))
    activate_when_inactive = RegisterEventHandler(OnStateTransition(
        target_lifecycle_node=driver, start_state='configuring', goal_state='inactive',
        entities=[EmitEvent(event=ChangeState(
            lifecycle_node_matcher=matches_action(driver),
            transition_id=Transition.TRANSITION_ACTIVATE))]))
    compensation = Node(package='piezo_compensation', executable='compensation_node',
                        name='compensation', namespace=ns, parameters=files, output='screen')
    return [activate_when_inactive, compensation, driver, configure]


def generate_launch_description():
    share = get_package_share_directory('piezo_bringup')
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=os.path.join(share, 'config',
                                                                        'hardware.yaml'),
                              description='hardware parameter file'),
        DeclareLaunchArgument('stage_file', default_value='',
                              description="identified coefficients on top (identify_stage's "
                                          'stage.yaml); empty: none'),
        DeclareLaunchArgument('namespace', default_value=''),
        SetEnvironmentVariable('ROS_AUTOMATIC_DISCOVERY_RANGE', EnvironmentVariable(
            'ROS_AUTOMATIC_DISCOVERY_RANGE', default_value='LOCALHOST')),
        OpaqueFunction(function=_stage),
    ])
