# The project's ROS 2 Jazzy environment without a ROS install, for an interactive shell:
#
#     source tools/ros_env.bash        (after `make build`)
#
# The Jazzy wheels in .venv are the underlay: their share/ (std_msgs, rcl_interfaces, ...)
# must be on AMENT_PREFIX_PATH beside install/, or tools that look interfaces up by package
# (`ros2 interface show`, rosbag readers, ament_index) report "Unknown package 'std_msgs'".
_piezo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ ! -f "$_piezo_root/install/setup.bash" ]; then
    echo "ros_env.bash: run 'make build' first ($_piezo_root/install/setup.bash missing)" >&2
    return 1 2>/dev/null || exit 1
fi
export VIRTUAL_ENV="$_piezo_root/.venv"
export PATH="$VIRTUAL_ENV/bin:$PATH"
case ":${AMENT_PREFIX_PATH:-}:" in
    *":$VIRTUAL_ENV:"*) ;;
    *) export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
esac
# shellcheck disable=SC1091
source "$_piezo_root/install/setup.bash"
# The graph on this host only, over UDP on loopback (Fast DDS's shared memory does not
# recover a SIGKILLed peer): what piezo_bringup.discovery does for the runners and launch
# files, unless the discovery range or a Fast DDS profile was chosen already.
if [ -z "${ROS_AUTOMATIC_DISCOVERY_RANGE:-}${FASTRTPS_DEFAULT_PROFILES_FILE:-}${FASTDDS_DEFAULT_PROFILES_FILE:-}" ]; then
    if [ "${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}" = rmw_fastrtps_cpp ]; then
        export ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
        export FASTRTPS_DEFAULT_PROFILES_FILE="$_piezo_root/install/piezo_bringup/share/piezo_bringup/config/fastdds_loopback.xml"
    else
        export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
    fi
fi
unset _piezo_root
