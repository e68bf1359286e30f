"""One fault for the stage on the topic loop (driver and compensation talking over topics):
a driver fault latches the controller (integrator frozen), and one reset, of either node,
clears both (the fast loop's coupling: test_fast_loop.py)."""

import os

import pytest
from std_srvs.srv import Trigger

from conftest import spin_until
from driver_util import active_hardware_nodes, close_hardware_nodes

CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'src',
                      'piezo_bringup', 'config', 'hardware_topic_loop.yaml')


def _call(ex, node, name):
    cli = node.create_client(Trigger, name)
    assert cli.wait_for_service(timeout_sec=10.0), name
    fut = cli.call_async(Trigger.Request())
    assert spin_until(ex, fut.done, 10), f'{name} did not answer'
    return fut.result()


@pytest.mark.parametrize('reset_by', ['/driver/reset_fault', '/compensation/reset_fault'])
def test_a_driver_fault_latches_the_controller_and_one_reset_clears_both(rclpy_context,
                                                                         reset_by):
    ex, driver, comp = active_hardware_nodes(rclpy_context, CONFIG, 'backend:=fake')
    try:
        comp.loop.set_setpoint(30e-6)
        n0 = comp.loop.counters.samples
        assert spin_until(ex, lambda: comp.loop.counters.samples > n0 + 300, 30), 'it steps'
        driver.core.latch_fault('DAC write failed on 3 samples in a row')
        assert spin_until(ex, lambda: comp.loop.fault, 5), \
            'the controller did not latch on the driver fault'
        assert comp.loop.fault_reason == 'driver: DAC write failed on 3 samples in a row'
        integral = comp.loop.chain.pi.integral
        n1 = comp.loop.counters.samples
        spin_until(ex, lambda: comp.loop.counters.samples > n1 + 200, 5)
        assert comp.loop.chain.pi.integral == integral, 'the integrator ran on a faulted stage'
        res = _call(ex, comp, reset_by)
        assert res.success, res.message
        assert spin_until(ex, lambda: not driver.core.fault and not comp.loop.fault, 5), \
            (driver.core.fault_reason, comp.loop.fault_reason)
        n2 = comp.loop.counters.samples
        assert spin_until(ex, lambda: comp.loop.counters.samples > n2 + 300, 10)
        assert not driver.core.fault and not comp.loop.fault, 'it tracks again, no fault'
    finally:
        close_hardware_nodes(ex, driver, comp)
