"""Bag recording of raw middleware messages into rosbag2/MCAP with ``rosbags``.

Subscriptions are raw (serialised CDR as received), so recording costs no
deserialisation and the bag holds exactly what crossed the graph. The MCAP summary
carries the message definitions and statistics that `ros2 bag info` reads.
"""

import time
from collections.abc import Callable, Sequence
from typing import Any

from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosbags.rosbag2 import StoragePlugin, Writer

from piezo_compensation.tools.bag_io import typestore


class BagRecorder:
    """Records chosen topics of a node's graph into one bag directory at a time."""

    def __init__(self, node: Node, topics: Sequence[tuple[str, Any, str]], qos: QoSProfile,
                 peek: Callable[[str, bytes], None] | None = None) -> None:
        """topics: [(topic name, msg class, 'pkg/msg/Type')]; ``peek(topic, raw)`` is called
        with every message received, recording or not."""
        self.node = node
        self.peek = peek
        self.store = typestore()
        self.writer: Writer | None = None
        self.counts: dict[str, int] = {}
        self._conns: dict[str, Any] = {}
        self._types: dict[str, str] = {}
        for name, cls, type_name in topics:
            node.create_subscription(cls, name, self._callback(name, type_name), qos, raw=True)

    def _callback(self, topic: str, type_name: str) -> Callable[[bytes], None]:
        def cb(raw: bytes) -> None:
            if self.peek is not None:
                self.peek(topic, raw)
            if self.writer is not None:
                self.writer.write(self._conns[topic], time.time_ns(), raw)
                self.counts[topic] += 1
        self._types[topic] = type_name
        return cb

    def start(self, path: str) -> None:
        self.stop()
        writer = self.writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        resolved = {}
        for topic, type_name in self._types.items():
            full = self.node.resolve_topic_name(topic)
            resolved[topic] = writer.add_connection(full, type_name, typestore=self.store)
        self._conns = resolved
        self.counts = {t: 0 for t in self._types}

    def stop(self) -> dict[str, int]:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        return dict(self.counts)

