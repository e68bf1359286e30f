"""A deactivate the user asks for is a planned stop, not a fault (on the fast loop and on the
topic loop): the compensation node holds (no step, no stream watchdog) and resumes on
activate; a stream lost while the driver is active still faults."""

import os

import pytest
import rclpy
from rclpy.lifecycle import TransitionCallbackReturn

from conftest import spin_until
from driver_util import active_hardware_nodes, close_hardware_nodes

CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'src',
                      'piezo_bringup', 'config')


@pytest.mark.parametrize('config', ['hardware.yaml', 'hardware_topic_loop.yaml'])
def test_deactivate_then_activate_leaves_no_fault(rclpy_context, config):
    ex, driver, comp = active_hardware_nodes(rclpy_context, os.path.join(CONFIG, config),
                                             'backend:=fake', 'watchdog.timeout_s:=0.2')
    try:
        samples = lambda: comp.loop.counters.samples  # noqa: E731
        n0 = samples()
        assert spin_until(ex, lambda: samples() > n0 + 500, 30), 'the loop steps'
        assert not comp.loop.fault and not driver.core.fault
        assert driver.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
        n1 = samples()
        # five watchdog timeouts of the compensation node with no sample: no fault
        assert not spin_until(ex, lambda: comp.loop.fault, 1.0), comp.loop.fault_reason
        assert samples() <= n1 + 1, 'the controller holds while the driver is inactive'
        assert driver.trigger_activate() == TransitionCallbackReturn.SUCCESS
        n2 = samples()
        assert spin_until(ex, lambda: samples() > n2 + 500, 30), 'it steps again'
        assert not comp.loop.fault and not driver.core.fault, \
            (comp.loop.fault_reason, driver.core.fault_reason)
    finally:
        close_hardware_nodes(ex, driver, comp)


def test_a_restarted_loop_publishes_its_batches_through_the_writers_a_recorder_matched(
        rclpy_context):
    """deactivate -> activate starts a new loop (a new process with ``hardware.yaml``); its
    batches go out through the same writers, so a recorder matched before the restart has
    its first sample (index 0). New writers had to be discovered again, and what was
    published before the recorder matched them was missing from its bag (the soak)."""
    from piezo_common.ros.qos import BATCH_QOS

    from piezo_interfaces.msg import DisplacementBatch
    ex, driver, comp = active_hardware_nodes(rclpy_context, os.path.join(CONFIG, 'hardware.yaml'),
                                             'backend:=fake')
    recorder = rclpy.create_node('recorder', context=rclpy_context)
    batches: list[tuple[int, int]] = []     # (first sample index, samples)
    recorder.create_subscription(
        DisplacementBatch, '/displacement_batch',
        lambda m: batches.append((m.first_sample_index, len(m.position_m))), BATCH_QOS)
    ex.add_node(recorder)

    def writers() -> list[bytes]:
        return sorted(bytes(i.endpoint_gid) for i in
                      recorder.get_publishers_info_by_topic('/displacement_batch'))
    try:
        assert spin_until(ex, lambda: len(batches) > 3, 30), 'batches of the first loop'
        before = writers()
        assert len(before) == 1, before
        assert driver.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
        assert driver.trigger_activate() == TransitionCallbackReturn.SUCCESS
        restarted = lambda: [i for i, (first, _) in enumerate(batches) if first == 0]  # noqa
        assert spin_until(ex, lambda: len(restarted()) == 2 and
                          len(batches) > restarted()[1] + 3, 30), \
            f'batches of the restarted loop from sample 0; got (first, n) {batches}'
        # every batch follows the one before, or begins the new loop at 0
        for (f0, n0), (f1, _) in zip(batches, batches[1:]):
            assert f1 in (f0 + n0, 0), f'sample {f0 + n0 - 1} followed by {f1}'
        assert writers() == before, 'the same writer after the restart'
    finally:
        ex.remove_node(recorder)
        recorder.destroy_node()
        close_hardware_nodes(ex, driver, comp)
