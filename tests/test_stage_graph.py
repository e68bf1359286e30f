"""A stage of two axes as a running graph (``stage_sim_node`` + ``stage_node`` and its axis
nodes, lockstep, one process): a scan started on the same sample on both axes and equal to
the offline run to 1e-9, stage setpoints taken whole or refused (M3, M4), one fault for the
stage from one axis' controller and one reset from another axis' service (M7, M2)."""

import os

import numpy as np
import rclpy
from piezo_common.ros.qos import BATCH_QOS
from rclpy.experimental import EventsExecutor
from rclpy.parameter import Parameter

from conftest import ROOT, spin_until
from piezo_compensation.core.control_loop import ControlLoop
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_compensation.core.scans import RasterScan
from piezo_compensation.core.stage_loop import StageLoop, StageRun
from piezo_compensation.tools.param_files import read_parameter_file
from piezo_interfaces.msg import StageSetpoint, StageStateBatch
from piezo_interfaces.srv import StartScan
from piezo_sim.offline import OfflineStageOfAxes
from piezo_sim.stage_plant import StagePlant, stage_params_from_values

CONFIG = os.path.join(ROOT, 'src', 'piezo_bringup', 'config')
RATE = 20000.0


class StageGraph:
    def __init__(self, context, extra=()):
        from piezo_compensation.stage_node import make_stage_nodes
        from piezo_sim.stage_sim_node import StageSimNode
        self.args = ['--ros-args', '-r', '__ns:=/stage', '-r', '/clock:=/stage/clock',
                     '--params-file', os.path.join(CONFIG, 'xy_stage_sim.yaml'),
                     '--params-file', os.path.join(CONFIG, 'xy_stage.yaml'),
                     '-p', 'use_sim_time:=true', *extra]
        self.sim = StageSimNode(context=context, cli_args=self.args)
        self.nodes = make_stage_nodes(self.args, context)
        self.stage = self.nodes[0]
        self.probe = rclpy.create_node('probe', context=context)
        self.batches = []
        self.probe.create_subscription(StageStateBatch, '/stage/state_batch',
                                       self.batches.append, BATCH_QOS)
        self.pub = self.probe.create_publisher(StageSetpoint, '/stage/setpoint', 10)
        self.ex = EventsExecutor(context=context)
        for n in (self.sim, *self.nodes, self.probe):
            self.ex.add_node(n)

    def spin_until(self, predicate, timeout_s=60.0):
        return spin_until(self.ex, predicate, timeout_s)

    def call(self, srv_type, name, request):
        cli = self.probe.create_client(srv_type, name)
        assert cli.wait_for_service(timeout_sec=10.0), name
        fut = cli.call_async(request)
        assert self.spin_until(fut.done, 20.0), f'{name} did not answer'
        return fut.result()

    def columns(self):
        """{axis: {field: array}} and the sample indices of every batch so far."""
        axes = list(self.batches[0].axes)
        out = {a: {f: [] for f in ('reference_m', 'measured_m', 'voltage_v', 'flags')}
               for a in axes}
        ks = []
        for b in self.batches:
            n = b.samples_per_axis
            ks.extend(range(b.first_sample_index, b.first_sample_index + n))
            for j, a in enumerate(axes):
                for f in out[a]:
                    out[a][f].extend(list(getattr(b, f))[j * n:(j + 1) * n])
        return {a: {f: np.asarray(v) for f, v in c.items()} for a, c in out.items()}, \
            np.asarray(ks)

    def close(self):
        for n in (self.sim, *self.nodes, self.probe):
            self.ex.remove_node(n)
            n.destroy_node()
        self.ex.shutdown()


def test_a_raster_starts_on_one_sample_on_both_axes_and_equals_the_offline_run(rclpy_context):
    g = StageGraph(rclpy_context)
    try:
        assert g.spin_until(lambda: len(g.batches) > 2)
        req = StartScan.Request(kind='raster', fast_axis='x', slow_axis='y', fast_span_m=10e-6,
                                slow_span_m=10e-6, fast_centre_m=30e-6, slow_centre_m=30e-6,
                                lines=4, line_rate_hz=100.0)
        resp = g.call(StartScan, '/stage/compensation/start_scan', req)
        assert resp.success, resp.message
        first, n = resp.start_sample_index, resp.n_samples
        assert n == 4 * 200
        assert g.spin_until(lambda: g.batches[-1].first_sample_index > first + n + 10)
        cols, ks = g.columns()
        assert np.array_equal(ks, np.arange(ks[0], ks[0] + len(ks))), 'a sample lost'
        assert g.sim.late_commands == 0 and g.sim.stale_commands == 0
    finally:
        g.close()
    scan = RasterScan('x', 'y', 10e-6, 10e-6, 30e-6, 30e-6, 4, 100.0)
    tables = scan.generate(RATE)
    i0 = int(first - ks[0])
    for a in ('x', 'y'):                 # both axes' scans begin on sample `first`
        np.testing.assert_array_equal(cols[a]['reference_m'][i0:i0 + n], tables[a])
        assert cols[a]['reference_m'][i0 - 1] == 0.0          # the setpoint before
    # the same stage offline: queued after `first` samples (no 2-DOF, no lead-in)
    values = {**default_values(), **read_parameter_file(os.path.join(CONFIG, 'xy_stage.yaml'))}
    values = {k: v for k, v in values.items() if k in default_values()}
    params = stage_params_from_values(read_parameter_file(
        os.path.join(CONFIG, 'xy_stage_sim.yaml')))
    loops = [ControlLoop(settings_from_values(values)) for _ in params.axes]
    off = OfflineStageOfAxes(StagePlant(params), StageLoop(params.axes, loops))
    off.run(int(first))
    rec = off.run_stage(StageRun(tables, line_rate_hz=100.0))
    j0 = int(first - ks[0])
    for a in ('x', 'y'):
        graph_meas = cols[a]['measured_m'][j0:j0 + n]
        graph_volt = cols[a]['voltage_v'][j0:j0 + n]
        assert np.max(np.abs(graph_meas - rec[a].measured_m)) <= 1e-15, a
        assert np.max(np.abs(graph_volt - rec[a].voltage_v)) <= 1e-9, a


def test_m3_m4_a_stage_setpoint_reaches_both_axes_in_one_sample_or_none(rclpy_context):
    g = StageGraph(rclpy_context)
    try:
        assert g.spin_until(lambda: len(g.batches) > 2)
        g.pub.publish(StageSetpoint(axes=['x', 'z'], positions_m=[20e-6, 20e-6]))
        assert g.spin_until(lambda: g.stage.rejected_setpoints == 1)
        g.pub.publish(StageSetpoint(axes=['x', 'y'], positions_m=[20e-6]))
        assert g.spin_until(lambda: g.stage.rejected_setpoints == 2)
        assert [n.loop.setpoint_m for n in g.nodes[1:]] == [0.0, 0.0]
        g.pub.publish(StageSetpoint(axes=['y', 'x'], positions_m=[25e-6, 20e-6]))
        assert g.spin_until(lambda: [n.loop.setpoint_m for n in g.nodes[1:]] == [20e-6, 25e-6])
        k = g.sim.k
        assert g.spin_until(lambda: g.batches[-1].first_sample_index > k)
        cols, ks = g.columns()
        ix = np.flatnonzero(cols['x']['reference_m'] == 20e-6)[0]
        iy = np.flatnonzero(cols['y']['reference_m'] == 25e-6)[0]
        assert ix == iy, 'the axes took the stage setpoint on different samples'
    finally:
        g.close()


def test_m7_m2_one_axis_unstable_takes_the_stage_safe_and_one_reset_brings_it_back(
        rclpy_context):
    g = StageGraph(rclpy_context)
    try:
        g.pub.publish(StageSetpoint(axes=['x', 'y'], positions_m=[30e-6, 30e-6]))
        assert g.spin_until(lambda: g.sim.k > 4000)
        x, y = g.nodes[1], g.nodes[2]
        res = x.set_parameters([Parameter('pi.kp', value=8.0), Parameter('pi.ki', value=1e5)])
        assert all(r.successful for r in res)
        assert g.spin_until(lambda: g.stage.stage.fault, 30.0), 'instability not detected'
        assert g.stage.stage.fault_reason.startswith('axis x: ')
        assert x.loop.fault and y.loop.fault
        assert y.loop.fault_reason.startswith('axis x: ')
        x.set_parameters([Parameter('pi.kp', value=0.1), Parameter('pi.ki', value=100.0)])
        from std_srvs.srv import Trigger
        resp = g.call(Trigger, '/stage/y/compensation/reset_fault', Trigger.Request())
        assert 'axis x' in resp.message
        assert not g.stage.stage.fault and not x.loop.fault and not y.loop.fault
        k = g.sim.k
        assert g.spin_until(lambda: g.sim.k > k + 4000)
        assert not g.stage.stage.fault
    finally:
        g.close()


def test_a_command_subscription_that_stops_delivering_does_not_stop_the_stage_clock(
        rclpy_context):
    """As for one axis (``test_graph_lockstep``): y's command subscription on the stage sim
    stops delivering; after ``lockstep.resend_after_s`` the sim sends the sample again on
    both axes, the second time through a new subscription for y, the stage node answers
    with the commands it computed (no second step), and the clock goes on: every sample
    stepped once on both axes, none skipped."""
    g = StageGraph(rclpy_context, extra=['-p', 'lockstep.command_timeout_s:=0.1',
                                         '-p', 'lockstep.resend_after_s:=0.2'])
    try:
        assert g.spin_until(lambda: len(g.batches) > 2)
        sim, loops = g.sim, g.stage.stage.loops
        sim._subs[1].callback = lambda msg: None           # y: delivers nothing from now on
        k0 = sim.k
        assert g.spin_until(lambda: sim.resend.resubscriptions == 1 and sim.k > k0 + 2000), (
            sim.resend.resent_samples, sim.resend.resubscriptions, sim.k - k0)
        assert sim.resend.resent_samples == 2 and not sim.peer_lost
        for loop in loops:                                 # answered, not stepped again
            assert loop.counters.duplicate_samples == 2
            assert sim.k - 1 <= loop.counters.samples <= sim.k
        assert g.spin_until(lambda: g.batches[-1].first_sample_index > k0 + 2000)
        _, ks = g.columns()
        assert np.array_equal(ks, np.arange(ks[0], ks[0] + len(ks))), 'a sample was lost'
    finally:
        g.close()
