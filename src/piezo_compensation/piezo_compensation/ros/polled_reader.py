"""A subscription the control loop reads once a sample, which no executor dispatches.

Why not an ordinary subscription: the executor runs a callback for every message it can
take, and the setpoint topic is open to anyone. Another process publishing setpoints as fast
as it can (~20 000-36 000/s here) kept the EventsExecutor dispatching ~5 000 setpoint
callbacks a second, in front of the displacement samples the loop steps on: the lockstep
loop fell from ~2 400 to ~380 samples/s on 2 cores (33 on a loaded CI machine). With the
reader depth 1 and one take per sample, a flood costs the loop one take (~2.4 us measured,
empty or not) and the middleware's receive thread; the loop kept ~2 100 samples/s.

rclpy has no public API for a subscription without a callback, so this builds the rcl
subscription the way ``Node.create_subscription`` does (same C extension, same arguments,
same name resolution and remapping in rcl), on the node's handle: ``ros2 node info`` and
``ros2 topic info`` list it under the node. Its QoS events (an incompatible publisher) go
through rclpy's ordinary event handlers, added to the node as waitables.
"""

from typing import Any

from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.type_support import check_is_valid_msg_type


class PolledReader:
    """``take()`` returns the newest message not yet taken, or None; never blocks."""

    def __init__(self, node: Node, msg_type: Any, topic: str, qos: QoSProfile,
                 event_callbacks: SubscriptionEventCallbacks | None = None) -> None:
        check_is_valid_msg_type(msg_type)         # loads the type support, as rclpy does
        self._msg_type = msg_type
        with node.handle:
            self._handle = _rclpy.Subscription(node.handle, msg_type, topic,
                                               qos.get_c_qos_profile())
        self._take = self._handle.take_message
        self._node = node
        self._event_handlers = []
        if event_callbacks is not None:
            self._event_handlers = event_callbacks.create_event_handlers(
                node.default_callback_group, self._handle, topic)
            for handler in self._event_handlers:
                node.add_waitable(handler)

    @property
    def topic_name(self) -> str:
        """The resolved name (after the node's namespace and remapping)."""
        with self._handle:
            name: str = self._handle.get_topic_name()
            return name

    def take(self) -> Any:
        taken = self._take(self._msg_type, False)
        return None if taken is None else taken[0]

    def destroy(self) -> None:
        """Before the node is destroyed: the rcl subscription holds the node's handle."""
        for handler in self._event_handlers:
            self._node.remove_waitable(handler)
            handler.destroy()
        self._event_handlers = []
        self._handle.destroy_when_not_in_use()
