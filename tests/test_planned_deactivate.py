"""A deactivate the user asks for is a planned stop, not a fault (on the fast loop and on the
topic loop): the compensation node holds (no step, no stream watchdog) and resumes on
activate; a stream lost while the driver is active still faults."""

import os

import pytest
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
