"""Where the stage's graph can be seen: this host only (a security default), over UDP on the
loopback interface rather than Fast DDS's shared memory.

One function decides it for every entry point (the runners, the tools, the soaks, the launch
files, the tests); ``tools/ros_env.bash`` does the same for a shell. What the user set is
kept: any of ``ROS_AUTOMATIC_DISCOVERY_RANGE`` or a Fast DDS profile file leaves the
environment as it is. With another RMW than Fast DDS the profile means nothing, and
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` keeps the graph on this host.

Why not ``LOCALHOST`` with Fast DDS: rmw_fastrtps then enables shared memory, which Fast
DDS 2.14 does not recover when a peer is SIGKILLed (a publisher frozen for good, a new
recorder losing whole batches: ``config/fastdds_loopback.xml``).
"""

import os
from collections.abc import Mapping, MutableMapping
from typing import Any

from ament_index_python.packages import get_package_share_directory

PROFILE_NAME = 'fastdds_loopback.xml'
_USER_CHOICES = ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'FASTRTPS_DEFAULT_PROFILES_FILE',
                 'FASTDDS_DEFAULT_PROFILES_FILE')


def loopback_profile() -> str:
    """The installed Fast DDS profile: UDP on 127.0.0.1, no shared memory."""
    return os.path.join(get_package_share_directory('piezo_bringup'), 'config', PROFILE_NAME)


def discovery_environment(environ: Mapping[str, str]) -> dict[str, str]:
    """The variables to set on top of ``environ`` (none where the user chose)."""
    if any(environ.get(name) for name in _USER_CHOICES):
        return {}
    if environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp') != 'rmw_fastrtps_cpp':
        return {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    # SUBNET: rmw_fastrtps leaves the transports to the profile, which binds loopback only
    return {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
            'FASTRTPS_DEFAULT_PROFILES_FILE': loopback_profile()}


def default_discovery(environ: MutableMapping[str, str] = os.environ) -> None:
    """Before ``rclpy.init``: this host only, over loopback UDP, unless the user chose."""
    environ.update(discovery_environment(environ))


def discovery_launch_actions(context: Any = None) -> list[Any]:
    """For a launch file: ``OpaqueFunction(function=discovery_launch_actions)`` before its
    nodes, which inherit what it sets."""
    from launch.actions import SetEnvironmentVariable
    return [SetEnvironmentVariable(name, value)
            for name, value in discovery_environment(os.environ).items()]
