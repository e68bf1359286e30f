"""Three stages /x, /y, /z in one process (docs/design.md §2, several stages): each tracks its own
setpoint with its own parameters; a fault on /y leaves /x and /z tracking."""

import os
import time

import rclpy
from piezo_common.ros.qos import DATA_QOS, STATE_QOS
from rclpy.experimental import EventsExecutor

from conftest import ROOT, spin_until
from piezo_bringup.run_graph import make_stages
from piezo_interfaces.msg import ControllerState, Setpoint

SIM_YAML = os.path.join(ROOT, 'src', 'piezo_bringup', 'config', 'sim.yaml')
TARGETS = {'/x': 10e-6, '/y': 20e-6, '/z': 30e-6}


def test_three_stages_track_independently_and_a_fault_stays_local(rclpy_context):
    nodes = make_stages(list(TARGETS), [SIM_YAML], context=rclpy_context)
    probe = rclpy.create_node('probe', context=rclpy_context)
    states = {ns: [] for ns in TARGETS}
    pubs = {}
    for ns in TARGETS:
        probe.create_subscription(ControllerState, f'{ns}/controller_state',
                                  states[ns].append, STATE_QOS)
        pubs[ns] = probe.create_publisher(Setpoint, f'{ns}/setpoint', DATA_QOS)
    ex = EventsExecutor(context=rclpy_context)
    for n in nodes + [probe]:
        ex.add_node(n)
    comps = {n.get_namespace(): n for n in nodes if n.get_name() == 'compensation'}
    sims = {n.get_namespace(): n for n in nodes if n.get_name() == 'sim'}
    try:
        assert {n.get_fully_qualified_name() for n in nodes} == {
            f'{ns}/{name}' for ns in TARGETS for name in ('sim', 'compensation')}
        # own parameters: /y gets a different kp
        comps['/y'].set_parameters([rclpy.parameter.Parameter('pi.kp', value=0.12)])

        last_pub = [0.0]

        def tracking(names):
            if time.monotonic() - last_pub[0] > 0.1:     # not every spin: no self-flood
                last_pub[0] = time.monotonic()
                for ns in TARGETS:
                    pubs[ns].publish(Setpoint(position_m=TARGETS[ns]))
            return all(states[ns] and abs(states[ns][-1].measured_m - TARGETS[ns])
                       < 0.01 * TARGETS[ns] for ns in names)
        assert spin_until(ex, lambda: tracking(TARGETS), 30)
        assert comps['/y'].loop.chain.config.kp == 0.12 and comps['/x'].loop.chain.config.kp == 0.1
        # own clocks: each compensation node follows its own sim's time
        for ns in TARGETS:
            assert comps[ns].get_clock().now().nanoseconds > 0
        # fault on /y: its sim stops
        ex.remove_node(sims['/y'])
        nodes.remove(sims['/y'])
        # destroyed only after the events already queued for it have drained
        assert spin_until(ex, lambda: comps['/y'].loop.chain.fault, 5)
        sims['/y'].destroy_node()
        n = {ns: len(states[ns]) for ns in ('/x', '/z')}
        assert spin_until(ex, lambda: all(len(states[ns]) > n[ns] + 4000
                                          for ns in ('/x', '/z')), 30)
        for ns in ('/x', '/z'):
            assert not comps[ns].loop.chain.fault
            tail = [s.measured_m for s in states[ns][-1000:]]
            assert max(abs(y - TARGETS[ns]) for y in tail) < 0.01 * TARGETS[ns]
    finally:
        for n in nodes + [probe]:
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()
