"""Small rclpy helpers shared by the nodes (QoS, diagnostics, parameter descriptors).

QoS of every topic (README "Topics and QoS"): reliable, volatile, keep-last. Reliable so
that lockstep never loses a sample; volatile and keep-last so that `ros2 topic echo` and
`ros2 bag record` with default settings match, and a slow subscriber cannot stall the loop.
"""

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, ParameterType
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

DATA_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
# controller_state may be recorded at the full loop rate: a deeper queue absorbs bursts.
STATE_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
# setpoint: the latest value wins, so the reader keeps one. A flood of setpoints then
# overwrites in the middleware instead of queueing callbacks in front of the loop (A5).
SETPOINT_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
CLOCK_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
DIAG_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)

_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


def descriptor(description, default, read_only=False, min_value=None, max_value=None):
    if isinstance(default, (list, tuple)):
        ptype = ParameterType.PARAMETER_DOUBLE_ARRAY
    else:
        ptype = _TYPES[type(default)]
    d = ParameterDescriptor(description=description, read_only=read_only, type=ptype)
    if min_value is not None and ptype == ParameterType.PARAMETER_DOUBLE:
        d.floating_point_range = [FloatingPointRange(from_value=min_value, to_value=max_value)]
    return d


def declare(node, name, default, description, read_only=False):
    """Declare a parameter with a typed descriptor and return its value."""
    return node.declare_parameter(name, default,
                                  descriptor(description, default, read_only)).value


def diagnostic_array(node, status_name, level_ok, message, values, hardware_id=''):
    """DiagnosticArray with one status; ``level_ok`` False -> ERROR."""
    arr = DiagnosticArray()
    arr.header.stamp = node.get_clock().now().to_msg()
    st = DiagnosticStatus()
    st.level = DiagnosticStatus.OK if level_ok else DiagnosticStatus.ERROR
    st.name = f'{node.get_fully_qualified_name()}: {status_name}'
    st.message = message
    st.hardware_id = hardware_id
    st.values = [KeyValue(key=k, value=f'{v:.6g}' if isinstance(v, float) else str(v))
                 for k, v in values.items()]
    arr.status = [st]
    return arr


def spin_events(nodes, until=None):
    """Spin nodes on rclpy.experimental.EventsExecutor with a spin_once loop.

    ROS_SETUP.md pitfall 4: EventsExecutor.spin() starves timers in rclpy 7.1.6; a
    spin_once loop works and surfaces SIGINT as ExternalShutdownException.
    """
    import rclpy
    from rclpy.experimental import EventsExecutor
    ex = EventsExecutor()
    for n in nodes:
        ex.add_node(n)
    try:
        while rclpy.ok() and (until is None or not until()):
            ex.spin_once(timeout_sec=0.1)
    finally:
        for n in nodes:
            ex.remove_node(n)
        ex.shutdown()


class QosWatch:
    """Incompatible-QoS events on a node's subscriptions: logged as errors and counted.

    rclpy's default handler only warns; a setpoint publisher that can never connect
    (best-effort against our reliable subscription) is an error a user must see (F1).
    """

    def __init__(self, node):
        self._node = node
        self.events = 0

    def callbacks(self, topic):
        from rclpy.event_handler import SubscriptionEventCallbacks

        def on_incompatible(status):
            self.events += 1
            self._node.get_logger().error(
                f"'{topic}': a publisher with incompatible QoS was refused (policy id "
                f'{status.last_policy_kind}); ours is reliable, volatile, keep-last '
                '(README "Topics and QoS")')
        return SubscriptionEventCallbacks(incompatible_qos=on_incompatible)


def run_node(node_class, name, args=None):
    """``main()`` of a plain node: init, build (an invalid start-up parameter set ends in one
    FATAL line and exit code 2, not a traceback), spin until SIGINT, clean up."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    rclpy.init(args=args)
    try:
        node = node_class()
    except ValueError as exc:
        rclpy.logging.get_logger(name).fatal(f'invalid parameters: {exc}')
        rclpy.try_shutdown()
        raise SystemExit(2) from None
    try:
        spin_events([node])
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
