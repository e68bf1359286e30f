"""Publishes what the fast loop recorded: batch topics with every sample, per-sample topics
decimated. Runs on the node's executor (a timer), never in the loop's thread.

At 10-20 kHz a message per sample per topic is more than rclpy can publish; a batch of the
samples since the last call (a few hundred messages a second) is not. The per-sample topics
(``displacement``, ``command_voltage``, ``controller_state``) keep their types and names so
``ros2 topic echo`` and the tools work as with the topic loop, at every
``per_sample_every``-th sample. Samples the ring overwrote before they were published are
counted (``lost``), never hidden.

Which node publishes what: the displacement topics are the driver's; the command and the
controller's state are the controller's, in every run mode. So with ``controller_node``
(the compensation node in the same process, ``run_hardware``) ``command_voltage``,
``controller_state`` and their batches go out through that node's publishers, as they do on
the topic loop; without it (a driver alone, the tests) through ``node``'s.
"""

import time
from collections.abc import Callable
from typing import Any

from piezo_common.flags import (
    FAULT,
    OPEN_LOOP,
    POSITION_LIMITED,
    SLEW_LIMITED,
    VOLTAGE_SATURATED,
)
from piezo_common.ros.qos import BATCH_QOS, DATA_QOS, STATE_QOS
from rclpy.node import Node

from piezo_interfaces.msg import (
    CommandVoltage,
    CommandVoltageBatch,
    ControllerState,
    ControllerStateBatch,
    Displacement,
    DisplacementBatch,
)

from .fast_loop import SampleRing

MAX_BATCH = 4096          # samples per message at most (a late timer catches up in several)
MAX_CALL = 4 * MAX_BATCH  # samples per call at most


class BatchTopics:
    """The publishers of what the fast loop records, made once for the node's life.

    A loop (re)started by deactivate -> activate, or after its process was killed, keeps
    publishing through the same writers: a recorder already matched to them loses nothing.
    New writers on every activation would have to be discovered again, and the batches
    published before a subscriber matched them were lost from its bag (seen in the soak: the
    first 1623 samples of a restarted loop missing)."""

    def __init__(self, node: Node, pub_displacement: Any = None,
                 controller_node: Any = None) -> None:
        self.disp_b = node.create_publisher(DisplacementBatch, 'displacement_batch', BATCH_QOS)
        # the controller's topics: its node's own per-sample publishers where it has them
        ctl = controller_node or node
        self.cmd_b = ctl.create_publisher(CommandVoltageBatch, 'command_voltage_batch',
                                          BATCH_QOS)
        self.state_b = ctl.create_publisher(ControllerStateBatch, 'controller_state_batch',
                                            BATCH_QOS)
        # the driver's own (lifecycle) displacement publisher, where it has one
        self.disp = pub_displacement or node.create_publisher(Displacement, 'displacement',
                                                              DATA_QOS)
        if controller_node is None:
            self.cmd = node.create_publisher(CommandVoltage, 'command_voltage', DATA_QOS)
            self.state = node.create_publisher(ControllerState, 'controller_state', STATE_QOS)
        else:
            self.cmd, self.state = controller_node.pub_cmd, controller_node.pub_state


class BatchPublisher:
    """One loop's samples out through ``topics``: what was published, what was lost."""

    def __init__(self, node: Node, topics: BatchTopics, ring: SampleRing, period_s: float,
                 per_sample_every: int, frame_id: str = 'stage',
                 before_publish: Callable[[], None] | None = None,
                 fault_reason: Callable[[], str] | None = None,
                 samples_per_batch: int = MAX_BATCH) -> None:
        self.node, self.ring = node, ring
        # Every batch message holds this many samples (the loop rate over the batch rate),
        # whatever the timer's lateness: a late call publishes several, and a remainder
        # waits for the next call (``final`` publishes it). The middleware keeps each slot
        # of a writer's (and a reader's) history at the largest message it ever held, so
        # batches of varying size (a late timer's 2000 samples now and then) made the
        # processes grow under load for as long as they ran (+32 MB in 15 stalls of a
        # reader, against +2 MB once with one size: docs/measurements.md).
        self.samples_per_batch = max(1, min(int(samples_per_batch), MAX_BATCH))
        self.period_s = period_s
        self.every = max(1, per_sample_every)
        self.frame_id = frame_id
        # called before every publish (FastLoop.wait_quiet: publish between two ticks)
        self.before_publish = before_publish or (lambda: None)
        # the latched fault's reason for controller_state (asked only for a faulted sample)
        self.fault_reason = fault_reason or (lambda: '')
        self.next = 0              # first sample index not yet published
        self.lost = 0
        self.published = 0
        self.topics = topics
        self._disp, self._cmd, self._state = Displacement(), CommandVoltage(), ControllerState()
        self._disp.header.frame_id = frame_id
        # (message, writer) pairs, made once: the messages are reused for every sample
        self._sample_pairs = ((self._disp, topics.disp), (self._cmd, topics.cmd),
                              (self._state, topics.state))

    def publish(self, final: bool = False) -> int:
        """What was recorded since the last call in whole batches of ``samples_per_batch``
        (with ``final``, the loop has stopped: the remainder too), up to ``MAX_CALL``
        samples (a callback that cannot keep up returns anyway; the ring then overwrites,
        and ``lost`` says how many); returns the samples published."""
        total = 0
        size = self.samples_per_batch
        # up to what was written when the call began: chasing the writer would publish a
        # stream of batches of a few samples each (the loop writes while we publish)
        end = self.ring.written
        while total < MAX_CALL and self.next < end:
            if end - self.next < size and not final:
                return total
            first, lost, c = self.ring.read(self.next, min(size, end - self.next))
            self.lost += lost
            n = len(c['t_s'])
            if n == 0:
                self.next = max(self.next, first)
                return total
            # ring times are monotonic: stamp them on the node's clock
            offset_ns = self.node.get_clock().now().nanoseconds - time.monotonic_ns()
            self._batches(first, c, offset_ns)
            self._per_sample(first, c, offset_ns)
            self.next = first + n
            self.published += n
            total += n
        return total

    def _header(self, msg: Any, t_s: float, offset_ns: int) -> None:
        ns = int(t_s * 1e9) + offset_ns
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)

    def _batches(self, first: int, c: dict[str, Any], offset_ns: int) -> None:
        # typed arrays straight into the array fields (no per-element check)
        d = DisplacementBatch()
        d.position_m, d.sensor_voltage_v = c['position_m'], c['adc_v']
        d.adc_saturated = c['adc_saturated']
        v = CommandVoltageBatch()
        v.voltage_v = c['voltage_v']
        s = ControllerStateBatch()
        s.run_id, s.reference_m, s.measured_m = c['run_id'], c['reference_m'], c['position_m']
        s.error_m, s.learned_m, s.pi_output_m = c['error_m'], c['learned_m'], c['pi_output_m']
        s.notch_output_m, s.voltage_v, s.flags = c['notch_output_m'], c['voltage_v'], c['flags']
        t = self.topics
        for m, pub in ((d, t.disp_b), (v, t.cmd_b), (s, t.state_b)):
            m.first_sample_index = first
            m.period_s = self.period_s
            m.header.frame_id = self.frame_id
            self._header(m, c['t_s'][0], offset_ns)
            self.before_publish()
            pub.publish(m)

    def _per_sample(self, first: int, c: dict[str, Any], offset_ns: int) -> None:
        every = self.every
        d, v, s = self._disp, self._cmd, self._state      # reused: fields set, no allocation
        pairs = self._sample_pairs
        for j in range(-first % every, len(c['t_s']), every):
            k = first + j
            f = c['flags'][j]
            d.sample_index = v.sample_index = s.sample_index = k
            d.position_m = s.measured_m = c['position_m'][j]
            d.sensor_voltage_v = c['adc_v'][j]
            d.adc_saturated = bool(c['adc_saturated'][j])
            v.voltage_v = s.voltage_v = c['voltage_v'][j]
            s.run_id = c['run_id'][j]
            s.reference_m, s.error_m = c['reference_m'][j], c['error_m'][j]
            s.learned_m, s.pi_output_m = c['learned_m'][j], c['pi_output_m'][j]
            s.notch_output_m = c['notch_output_m'][j]
            s.open_loop, s.fault = bool(f & OPEN_LOOP), bool(f & FAULT)
            s.fault_reason = self.fault_reason() if s.fault else ''
            s.voltage_saturated = bool(f & VOLTAGE_SATURATED)
            s.slew_limited, s.position_limited = bool(f & SLEW_LIMITED), bool(f & POSITION_LIMITED)
            for m, pub in pairs:
                self._header(m, c['t_s'][j], offset_ns)
                self.before_publish()
                pub.publish(m)
