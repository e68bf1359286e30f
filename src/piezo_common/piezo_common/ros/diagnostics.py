"""``/diagnostics`` for every node: one status per array, rate meters, QoS events."""

from collections.abc import Mapping
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node


def diagnostic_array(node: Node, status_name: str, level_ok: bool, message: str,
                     values: Mapping[str, object], hardware_id: str = '') -> DiagnosticArray:
    """DiagnosticArray with one status named after the node; ``level_ok`` False -> ERROR."""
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

class RateMeter:
    """Achieved rate of a counter between two diagnostics publications."""

    __slots__ = ('_t0', '_n0')

    def __init__(self, now_s: float, count: int = 0) -> None:
        self._t0, self._n0 = now_s, count

    def rate(self, now_s: float, count: int) -> float:
        """Counts per second since the previous call (or construction)."""
        r = (count - self._n0) / max(now_s - self._t0, 1e-9)
        self._t0, self._n0 = now_s, count
        return r

class QosWatch:
    """Incompatible-QoS events on a node's subscriptions: logged as errors and counted.

    rclpy's default handler only warns; a setpoint publisher that can never connect
    (best-effort against our reliable subscription) is an error a user must see.
    """

    def __init__(self, node: Node) -> None:
        self._node = node
        self.events = 0

    def callbacks(self, topic: str) -> SubscriptionEventCallbacks:
        def on_incompatible(status: Any) -> None:      # QoSRequestedIncompatibleQoSInfo
            self.events += 1
            self._node.get_logger().error(
                f"'{topic}': a publisher with incompatible QoS was refused (policy id "
                f'{status.last_policy_kind}); ours is reliable, volatile, keep-last '
                '(docs/guide.md "Topics and QoS")')
        return SubscriptionEventCallbacks(incompatible_qos=on_incompatible)
