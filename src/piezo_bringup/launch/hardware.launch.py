"""Real stage: lifecycle driver_node + compensation_node, driver brought to active.

    ros2 launch piezo_bringup hardware.launch.py [params_file:=my_stage.yaml] [namespace:=/x]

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
    RegisterEventHandler,
    SetEnvironmentVariable,
)
from launch.events import matches_action
from launch.substitutions import EnvironmentVariable, LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from lifecycle_msgs.msg import Transition


def generate_launch_description():
    share = get_package_share_directory('piezo_bringup')
    params = LaunchConfiguration('params_file')
    ns = LaunchConfiguration('namespace')
    driver = LifecycleNode(package='piezo_stage_driver', executable='driver_node',
                           name='driver', namespace=ns, parameters=[params], output='screen')
    configure = EmitEvent(event=ChangeState(
        lifecycle_node_matcher=matches_action(driver),
        transition_id=Transition.TRANSITION_CONFIGURE))
    activate_when_inactive = RegisterEventHandler(OnStateTransition(
        target_lifecycle_node=driver, start_state='configuring', goal_state='inactive',
        entities=[EmitEvent(event=ChangeState(
            lifecycle_node_matcher=matches_action(driver),
            transition_id=Transition.TRANSITION_ACTIVATE))]))
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=os.path.join(share, 'config',
                                                                        'hardware.yaml')),
        DeclareLaunchArgument('namespace', default_value=''),
        SetEnvironmentVariable('ROS_AUTOMATIC_DISCOVERY_RANGE', EnvironmentVariable(
            'ROS_AUTOMATIC_DISCOVERY_RANGE', default_value='LOCALHOST')),
        activate_when_inactive,
        driver,
        Node(package='piezo_compensation', executable='compensation_node',
             name='compensation', namespace=ns, parameters=[params], output='screen'),
        configure,
    ])
