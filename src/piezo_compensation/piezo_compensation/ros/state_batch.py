"""``controller_state_batch`` from the compensation node's own steps (the topic loop).

Why: a recorder of the per-sample ``controller_state`` loses samples when it is descheduled
for longer than the topic's history (1000 samples: 50 ms at 20 kHz), which happened to
``identify_stage`` beside a CPU hog. Batches of ``n`` consecutive samples (about 100 a second
of stage time) carry the same data in 1/n of the messages, so the same history depth holds
10 s. The fast loop's driver publishes the same topic from its ring; a node stepped by the
fast loop publishes none.

The hot path only fills preallocated arrays (``add``); a message is built and published once
per ``n`` samples, or earlier when the sample index jumps (a batch holds consecutive samples).
"""

from array import array
from typing import Any

from piezo_common.ros.qos import BATCH_QOS
from rclpy.node import Node

from piezo_interfaces.msg import ControllerStateBatch

from ..core.control_loop import StepRecord

_FLOAT_FIELDS = ('reference_m', 'measured_m', 'error_m', 'learned_m', 'pi_output_m',
                 'notch_output_m', 'voltage_v')


class StateBatcher:
    def __init__(self, node: Node, period_s: float, n: int, frame_id: str = 'stage') -> None:
        self.pub = node.create_publisher(ControllerStateBatch, 'controller_state_batch',
                                         BATCH_QOS)
        self.period_s, self.n, self.frame_id = period_s, max(1, n), frame_id
        self.cols = {f: array('d', [0.0]) * self.n for f in _FLOAT_FIELDS}
        self.run_id = array('I', [0]) * self.n
        self.flags = array('B', [0]) * self.n
        self.count = 0
        self.first_k = 0
        self.first_stamp = None
        self.published = 0

    @property
    def wanted(self) -> bool:
        return self.pub.get_subscription_count() > 0

    def add(self, k: int, stamp: Any, rec: StepRecord) -> None:
        """One stepped sample (``stamp``: its header stamp, kept for the first)."""
        i = self.count
        if i and k != self.first_k + i:
            self.flush()
            i = 0
        if i == 0:
            self.first_k, self.first_stamp = k, stamp
        c = self.cols
        c['reference_m'][i] = rec.reference_m
        c['measured_m'][i] = rec.measured_m
        c['error_m'][i] = rec.error_m
        c['learned_m'][i] = rec.learned_m
        c['pi_output_m'][i] = rec.pi_output_m
        c['notch_output_m'][i] = rec.notch_output_m
        c['voltage_v'][i] = rec.voltage_v
        self.run_id[i] = rec.run_id
        self.flags[i] = rec.flags()
        self.count = i + 1
        if self.count == self.n:
            self.flush()

    def flush(self) -> None:
        n = self.count
        if n == 0:
            return
        m = ControllerStateBatch()
        m.header.stamp = self.first_stamp
        m.header.frame_id = self.frame_id
        m.first_sample_index = self.first_k
        m.period_s = self.period_s
        for f, col in self.cols.items():
            setattr(m, f, col[:n])
        m.run_id, m.flags = self.run_id[:n], self.flags[:n]
        self.pub.publish(m)
        self.published += 1
        self.count = 0
