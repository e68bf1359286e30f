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
    """Declare a parameter with a typed descriptor and return its value.

    A start-up override of the wrong type raises ValueError with the parameter's name, except
    whole numbers for a double (``-p rate_hz:=20000``, ``-p weights:=[1, 0]``), which are
    taken as the doubles they mean: rclpy itself would refuse them with a traceback.
    """
    from rclpy.exceptions import InvalidParameterTypeException
    from rclpy.parameter import Parameter
    desc = descriptor(description, default, read_only)
    try:
        return node.declare_parameter(name, default, desc).value
    except InvalidParameterTypeException:
        pass
    # rclpy keeps the start-up overrides in Node._parameter_overrides (no public accessor)
    given = node._parameter_overrides[name].value
    if isinstance(default, float) and isinstance(given, int) and not isinstance(given, bool):
        node._parameter_overrides[name] = Parameter(name, Parameter.Type.DOUBLE, float(given))
    elif isinstance(default, (list, tuple)) and isinstance(given, (list, tuple)) and all(
            isinstance(x, int) and not isinstance(x, bool) for x in given):
        node._parameter_overrides[name] = Parameter(name, Parameter.Type.DOUBLE_ARRAY,
                                                    [float(x) for x in given])
    else:
        kind = 'double' if isinstance(default, float) else type(default).__name__
        raise ValueError(f'{name}:={given!r} is not a {kind}')
    return node.declare_parameter(name, default, desc).value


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


def exit_on_invalid_parameters(logger_name, exc):
    """One FATAL line and exit code 2 for a start-up parameter set a node refused."""
    import rclpy
    rclpy.logging.get_logger(logger_name).fatal(f'invalid parameters: {exc}')
    rclpy.try_shutdown()
    raise SystemExit(2) from None


def init_with_stop_signals(args=None):
    """rclpy.init with our own SIGINT/SIGTERM handlers; returns ``stopped()``.

    With rclpy's handlers a Ctrl-C shuts the context down under a running callback, whose
    next publish then fails with a traceback ("publisher's context is invalid"). Here the
    signal only sets a flag; the spin loop ends between callbacks and the nodes shut down
    in order.
    """
    import signal

    import rclpy
    from rclpy.signals import SignalHandlerOptions
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    got = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: got.append(signum))
    return lambda: bool(got)


def run_node(node_class, name, args=None):
    """``main()`` of a plain node: init, build (an invalid start-up parameter set ends in one
    FATAL line and exit code 2, not a traceback), spin until SIGINT/SIGTERM, clean up."""
    import rclpy
    stopped = init_with_stop_signals(args)
    try:
        node = node_class()
    except ValueError as exc:
        exit_on_invalid_parameters(name, exc)
    try:
        spin_events([node], until=stopped)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
