"""stage_node: the controller of a stage of several axes, in lockstep, as ROS 2 nodes.

One ``compensation`` node per axis, in the axis' namespace (``/stage/x/compensation``): each
keeps today's parameters, services, ``setpoint`` topic, outputs and diagnostics, so every
one-axis tool works on one axis of the stage. This node (``/stage/compensation``) steps them
together (``core.stage_loop.StageLoop``): it takes every axis' ``<axis>/displacement``
and, once every axis has sample k, steps every axis' loop on k and hands each record back to
its axis' node, which publishes it. One fault for the stage: a fault of any axis latches
every axis, named by the axis it came from; one ``~/reset_fault`` (this node's or any
axis') brings the stage back.

At stage level:
- ``setpoint`` (``StageSetpoint``): every axis' position for the same sample, all or none;
- ``~/start_scan`` (``StartScan``): a raster, a Lissajous scan or a table per axis, started
  on the same sample on every axis (after the 2-DOF preview's lead-in, ``StageLoop``);
- ``state_batch`` (``StageStateBatch``): every sample of every axis, one sample index;
- parameters ``axes`` (read-only), ``rate_hz`` (read-only), ``coupling.static`` (N x N,
  row-major: the identified coupling the decoupling takes off);
- ``/diagnostics``: the stage's fault and its counts.

Two run modes. Lockstep (the simulated stage, ``stage_sim_node``): this node steps the axes
on their ``displacement`` samples. On hardware (``fast_loop.enabled``, ``run_hardware --axes``):
one fast loop steps every axis (``piezo_runtime.stage_host``, attached as this node's
``runner``); this node then subscribes to no sample, and hands its requests to that loop:
a scan is queued and a stage setpoint set on every axis between the same two ticks.
"""

import math
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from piezo_common.flags import FAULT
from piezo_common.ros.diagnostics import diagnostic_array
from piezo_common.ros.params import accept_numbers_given_as_text, declare
from piezo_common.ros.qos import BATCH_QOS, DATA_QOS, DIAG_QOS, SETPOINT_QOS
from piezo_common.ros.runner import run_nodes
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from piezo_interfaces.msg import Displacement, StageSetpoint, StageStateBatch
from piezo_interfaces.srv import StartScan

from .compensation_node import CompensationNode
from .core.control_loop import PreparedRun
from .core.coupling import CouplingModel
from .core.scans import LissajousScan, RasterScan
from .core.stage_loop import StageLoop, StageRun, check_axis_names, setpoint_vector
from .ros.polled_reader import PolledReader

BATCH_SECONDS = 0.005            # every sample of every axis, in messages of 5 ms


class StageNode(Node):
    def __init__(self, axis_args: list[str] | None = None, **kwargs: Any) -> None:
        super().__init__('compensation', **kwargs)
        self.axes = tuple(self.declare_parameter(
            'axes', ['x', 'y'], ParameterDescriptor(
                description='names of the stage axes (their nodes: <axis>/compensation)',
                type=ParameterType.PARAMETER_STRING_ARRAY, read_only=True)).value)
        check_axis_names(self.axes)
        n = len(self.axes)
        identity = [1.0 if i == j else 0.0 for i in range(n) for j in range(n)]
        self._coupling = declare(self, 'coupling.static', identity,
                                 f'identified coupling, {n} x {n} row-major, 1 on the '
                                 'diagonal (row = the axis that sees the motion) [-]')
        self.add_on_set_parameters_callback(self._on_set_parameters)
        accept_numbers_given_as_text(self)
        ns = self.get_namespace().rstrip('/')
        kw = {k: v for k, v in kwargs.items() if k == 'context'}
        # The axis nodes: in <ns>/<axis>, with the stage's arguments less its namespace and
        # node name (a global __ns remap would move them back to <ns>)
        args = axis_arguments(axis_args or [])
        self.axis_nodes = [CompensationNode(
            stage_axis=a, namespace=f'{ns}/{a}', cli_args=args, use_global_arguments=False,
            **kw) for a in self.axes]
        self.stage = StageLoop(self.axes, [node.loop for node in self.axis_nodes])
        self.rate_hz = self.stage.rate_hz
        # stepped by a fast loop (run_hardware --axes): its runner, attached by it
        self.external = self.axis_nodes[0].external
        self.runner: StageRunner | None = None
        for node in self.axis_nodes:
            node.on_reset = self._reset
            node.on_fault = lambda why, a=node.stage_axis: self._latch_fault(a, why)
        self._pending: list[Displacement | None] = [None] * n
        self._setpoints: PolledReader | None = None
        self._setpoint_refusal = ''
        if self.external:
            self.create_subscription(StageSetpoint, 'setpoint', self._on_setpoint_external,
                                     SETPOINT_QOS)
        else:
            for i, a in enumerate(self.axes):
                self.create_subscription(Displacement, f'{a}/displacement',
                                         self._displacement_callback(i), DATA_QOS)
            self._setpoints = PolledReader(self, StageSetpoint, 'setpoint', SETPOINT_QOS)
        self.create_service(StartScan, '~/start_scan', self._on_start_scan)
        self.create_service(Trigger, '~/reset_fault', self._on_reset)
        self.pub_batch = self.create_publisher(StageStateBatch, 'state_batch', BATCH_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', DIAG_QOS)
        self._batch_n = max(1, round(BATCH_SECONDS * self.rate_hz))
        self._batch = _BatchColumns(n, self._batch_n)
        self.rejected_setpoints = 0
        self._logged_fault = ''
        steady = rclpy.clock.Clock(clock_type=rclpy.clock.ClockType.STEADY_TIME)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self.get_logger().info(f'stage of axes {", ".join(self.axes)} at {self.rate_hz:g} Hz, '
                               + ('stepped by the fast loop' if self.external else 'lockstep')
                               + '; axis nodes ' +
                               ', '.join(f'{ns}/{a}/compensation' for a in self.axes))

    def attach_runner(self, runner: 'StageRunner') -> None:
        """The fast loop that steps this stage (``piezo_runtime.stage_host``)."""
        self.runner = runner

    def _latch_fault(self, axis: str, why: str) -> None:
        """A fault from outside the steps (an axis' stream watchdog): the stage's."""
        if self.runner is not None:
            self.runner.latch_fault(axis, why)
        else:
            self.stage.latch_fault(axis, why)

    def stage_fault_reason(self) -> str:
        """The stage's fault, '' if none. On the fast loop the first axis whose own reason
        (not one spread from another axis) is latched names it (``StageRunner``)."""
        if self.runner is not None:
            return self.runner.fault_reason()
        return self.stage.fault_reason

    # ---------------------------------------------------------------- parameters
    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        for p in params:
            if p.name == 'coupling.static':
                try:
                    self._coupling_model(list(p.value))
                except (ValueError, TypeError) as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _coupling_model(self, flat: list[float] | None = None) -> CouplingModel:
        flat = [float(x) for x in (self.get_parameter('coupling.static').value
                                   if flat is None else flat)]
        n = len(self.axes)
        if len(flat) != n * n or not all(math.isfinite(x) for x in flat):
            raise ValueError(f'coupling.static needs {n * n} finite values ({n} axes)')
        m = np.array(flat).reshape(n, n)
        if not np.allclose(np.diag(m), 1.0) or np.abs(m - np.eye(n)).max() > 0.2:
            raise ValueError('coupling.static: 1 on the diagonal, |off-diagonal| <= 0.2')
        return CouplingModel(self.axes, tuple(tuple(float(x) for x in r) for r in m))

    # ---------------------------------------------------------------- the loop
    def _displacement_callback(self, i: int) -> Callable[[Displacement], None]:
        return lambda msg: self._on_displacement(i, msg)

    def _on_displacement(self, i: int, msg: Displacement) -> None:
        pending = self._pending
        pending[i] = msg
        k = msg.sample_index
        for m in pending:
            if m is None or m.sample_index != k:
                return                     # the other axes' sample k is still to come
        self._step(k)

    def _step(self, k: int) -> None:
        t0 = time.perf_counter()
        assert self._setpoints is not None, 'lockstep'
        sp = self._setpoints.take()
        if sp is not None:
            self._on_setpoint(sp)
        msgs = self._pending
        for node in self.axis_nodes:
            node.take_setpoint()
        recs = self.stage.step(k, [m.position_m for m in msgs],   # type: ignore[union-attr]
                               [m.adc_saturated for m in msgs])   # type: ignore[union-attr]
        for node, msg, rec in zip(self.axis_nodes, msgs, recs):
            node.after_step(msg, rec, t0)
        if self.stage.fault_reason != self._logged_fault:
            self._logged_fault = self.stage.fault_reason
            if self._logged_fault:
                self.get_logger().error(f'stage fault: {self._logged_fault}; every axis ramps '
                                        'to its safe voltage, call ~/reset_fault to resume')
        if all(r is not None for r in recs) and self.pub_batch.get_subscription_count():
            if self._batch.add(k, msgs[0].header.stamp, recs):   # type: ignore[union-attr]
                self.pub_batch.publish(self._batch.message(self.axes, 1.0 / self.rate_hz))
        self._pending = [None] * len(self.axes)

    def _on_setpoint(self, msg: StageSetpoint) -> None:
        why = _malformed(msg) or self.stage.set_setpoints(dict(zip(msg.axes, msg.positions_m)))
        if why:
            self.rejected_setpoints += 1
            self.get_logger().warn(why, throttle_duration_sec=1.0)

    def _on_setpoint_external(self, msg: StageSetpoint) -> None:
        """On the fast loop: checked here, set between two ticks (the latest wins); a
        refusal there is logged by the next setpoint or the diagnostics."""
        self._log_setpoint_refusal()
        why = _malformed(msg)
        if why:
            self.rejected_setpoints += 1
            self.get_logger().warn(why, throttle_duration_sec=1.0)
            return
        vector, why = setpoint_vector(self.axes, dict(zip(msg.axes, msg.positions_m)))
        if why:
            self.note_setpoint_refusal(why)
        elif self.runner is None:
            self.note_setpoint_refusal(self.stage.set_setpoint_vector(vector))
        else:
            self.runner.set_setpoint_vector(vector)

    def note_setpoint_refusal(self, why: str) -> None:
        """A stage setpoint refused here or in the loop ('' : taken), logged later."""
        if why:
            self.rejected_setpoints += 1
            self._setpoint_refusal = why

    def _log_setpoint_refusal(self) -> None:
        why, self._setpoint_refusal = self._setpoint_refusal, ''
        if why:
            self.get_logger().warn(why, throttle_duration_sec=1.0)

    # ---------------------------------------------------------------- services
    def _reset(self) -> str:
        if self.runner is not None:
            reason = self.runner.reset_fault()
        else:
            reason = self.stage.reset_fault()
        self._logged_fault = ''
        if reason:
            self.get_logger().info(f'stage fault cleared ({reason})')
        return reason

    def _on_reset(self, req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        reason = self._reset()
        resp.success = True
        resp.message = f'fault cleared ({reason})' if reason else 'no fault was latched'
        return resp

    def planner(self) -> StageLoop:
        """What a stage run is prepared against: every axis' loop as its node reaches it
        (on the fast loop, a stand-in that knows the settings the loop runs with)."""
        if self.runner is None:
            return self.stage
        return StageLoop(self.axes, [node.loop for node in self.axis_nodes])

    def _on_start_scan(self, req: StartScan.Request,
                       resp: StartScan.Response) -> StartScan.Response:
        try:
            run, n = self._stage_run(req)
            prepared, lead = self.planner().prepare(run)   # slow: here, not in the loop
            first = self.runner.start_prepared(run, prepared, lead) \
                if self.runner is not None else self.stage.start_prepared(run, prepared, lead)
        except (ValueError, TypeError) as exc:
            resp.success, resp.message = False, str(exc)
            return resp
        resp.success, resp.start_sample_index, resp.n_samples = True, first, n
        resp.message = (f'{req.kind} on {", ".join(run.tables)}: {n} samples from k={first} '
                        'on every axis' + (f', learning on {", ".join(run.learn_axes)}'
                                           if run.learn_axes else '')
                        + (', decoupled' if run.decoupling is not None else ''))
        self.get_logger().info(resp.message)
        return resp

    def _stage_run(self, req: StartScan.Request) -> tuple[StageRun, int]:
        """The request as a ``StageRun`` (ValueError with the reason)."""
        rate = self.rate_hz
        dec = self._coupling_model() if req.decoupling else None
        if req.kind == 'raster':
            scan = RasterScan(req.fast_axis, req.slow_axis, req.fast_span_m, req.slow_span_m,
                              req.fast_centre_m, req.slow_centre_m, int(req.lines),
                              req.line_rate_hz, req.fast_shape or 'triangle',
                              req.slow_shape or 'staircase', req.linear_fraction or 0.8)
            tables = scan.generate(rate)
            learn: dict[str, Any] = {}
            drift: dict[str, Any] = {}
            if req.learn:          # both axes per line pair, the slow one on its ramp
                slow, d = scan.slow_period(rate)
                learn = {scan.fast_axis: scan.one_period(rate), scan.slow_axis: slow}
                drift = {scan.slow_axis: d}
            run = StageRun(tables, tuple(learn), scan.lines if req.learn else 0, dec,
                           line_rate_hz=scan.line_rate_hz, name='raster', learn_tables=learn,
                           learn_drift=drift)
        elif req.kind == 'lissajous':
            if not (len(req.axes) == len(req.spans_m) == len(req.centres_m)
                    == len(req.frequencies_hz) == 2):
                raise ValueError('lissajous needs two axes, spans_m, centres_m and '
                                 'frequencies_hz')
            phases = tuple(req.phases_rad) if len(req.phases_rad) == 2 else (0.0, math.pi / 2)
            lis = LissajousScan(tuple(req.axes), tuple(req.spans_m), tuple(req.centres_m),
                                tuple(req.frequencies_hz), phases, max(int(req.periods), 1))
            tables = lis.generate(rate)
            learn = lis.one_period(rate) if req.learn else {}
            run = StageRun(tables, tuple(learn), lis.periods if req.learn else 0, dec,
                           name='lissajous', learn_tables=learn)
        elif req.kind == 'table':
            if not req.axes or len(req.samples) % len(req.axes):
                raise ValueError(f'table: {len(req.samples)} samples do not split into '
                                 f'{len(req.axes)} tables of one length')
            m = len(req.samples) // len(req.axes)
            one = {a: np.asarray(req.samples[i * m:(i + 1) * m], float)
                   for i, a in enumerate(req.axes)}
            periods = max(int(req.periods), 1)
            tables = {a: np.tile(t, periods) for a, t in one.items()}
            run = StageRun(tables, tuple(one) if req.learn else (),
                           periods if req.learn else 0, dec, name='table',
                           learn_tables=one if req.learn else {})
        else:
            raise ValueError(f'kind {req.kind!r}: one of raster, lissajous, table')
        return run, len(next(iter(run.tables.values())))

    # ---------------------------------------------------------------- diagnostics
    def _publish_diagnostics(self) -> None:
        st = self.stage
        reason = self.stage_fault_reason()
        if self.external:
            self._log_setpoint_refusal()
            if reason != self._logged_fault:
                self._logged_fault = reason
                if reason:
                    self.get_logger().error(f'stage fault: {reason}; every axis ramps to its '
                                            'safe voltage, call ~/reset_fault to resume')
        running = ('running' if not self.external else 'stepped by the fast loop'
                   if self.runner is not None and self.runner.running
                   else "waiting for every axis' driver to be active")
        self.pub_diag.publish(diagnostic_array(
            self, 'stage', not reason, reason or running,
            {'axes': ','.join(self.axes), 'faults': st.faults,
             'rejected_stage_setpoints': self.rejected_setpoints,
             'fault_latched': bool(reason), 'fault_reason': reason}))

    def destroy_node(self) -> None:
        """This node; its axis nodes are spun and destroyed beside it by its maker
        (``make_stage_nodes``)."""
        if self._setpoints is not None:
            self._setpoints.destroy()
        super().destroy_node()


class _BatchColumns:
    """Every axis' columns of ``StageStateBatch`` for ``n`` samples, axis-major."""

    def __init__(self, axes: int, n: int) -> None:
        self.axes, self.n = axes, n
        self.i = 0
        self.first = 0
        self.stamp: object = None
        size = axes * n
        self.run_id = [0] * size
        self.reference_m = [0.0] * size
        self.measured_m = [0.0] * size
        self.error_m = [0.0] * size
        self.voltage_v = [0.0] * size
        self.flags = [0] * size

    def add(self, k: int, stamp: object, recs: list[Any]) -> bool:
        """One sample of every axis; True when the batch is full."""
        i, n = self.i, self.n
        if i and k != self.first + i:       # a gap (a sample not stepped): start anew
            i = 0
        if i == 0:
            self.first, self.stamp = k, stamp
        for a, rec in enumerate(recs):
            j = a * n + i
            self.run_id[j] = rec.run_id
            self.reference_m[j] = rec.reference_m
            self.measured_m[j] = rec.measured_m
            self.error_m[j] = rec.error_m
            self.voltage_v[j] = rec.voltage_v
            self.flags[j] = rec.flags() | (FAULT if rec.fault else 0)
        self.i = i + 1
        return self.i == n

    def message(self, axes: tuple[str, ...], period_s: float) -> StageStateBatch:
        m = StageStateBatch()
        m.header.stamp = self.stamp
        m.first_sample_index = self.first
        m.period_s = period_s
        m.axes = list(axes)
        m.samples_per_axis = self.n
        m.run_id, m.reference_m, m.measured_m = self.run_id, self.reference_m, self.measured_m
        m.error_m, m.voltage_v, m.flags = self.error_m, self.voltage_v, self.flags
        self.i = 0
        return m


def _malformed(msg: StageSetpoint) -> str:
    """Why a stage setpoint cannot be read as one position per axis ('' if it can)."""
    if len(msg.axes) != len(msg.positions_m):
        return (f'stage setpoint refused: {len(msg.axes)} axes and '
                f'{len(msg.positions_m)} positions')
    if len(set(msg.axes)) != len(msg.axes):
        return f'stage setpoint refused: an axis named twice in {list(msg.axes)}'
    return ''


class StageRunner(Protocol):
    """The fast loop that steps a stage, as the stage node reaches it
    (``piezo_runtime.stage_host.StageLoopHost``): each operation carried out between two
    of its ticks (in a thread of this process or in the loop process), or here when it is
    not running."""

    @property
    def running(self) -> bool: ...

    def start_prepared(self, run: StageRun, prepared: dict[str, PreparedRun], lead: int
                       ) -> int:
        """``StageLoop.start_prepared`` there: the scan's first sample index."""

    def set_setpoint_vector(self, positions_m: list[float]) -> None:
        """Every axis' position at one tick, never torn; the latest wins (a refusal there
        reaches ``note_setpoint_refusal`` or the log)."""

    def latch_fault(self, axis: str, reason: str) -> None: ...

    def reset_fault(self) -> str:
        """One reset for the stage: the reason it had ('' if none)."""

    def fault_reason(self) -> str:
        """The stage's fault named by its axis, '' if none."""


def axis_arguments(args: list[str]) -> list[str]:
    """``--ros-args ...`` of the stage for its axis nodes: every argument but the remaps of
    the namespace and the node's name."""
    out: list[str] = []
    skip = False
    for i, a in enumerate(args):
        if skip:
            skip = False
            continue
        if a in ('-r', '--remap') and i + 1 < len(args) and (
                '__ns:=' in args[i + 1] or '__node:=' in args[i + 1]):
            skip = True
            continue
        out.append(a)
    if out and out[0] != '--ros-args':
        out.insert(0, '--ros-args')
    return out


def make_stage_nodes(args: list[str], context: object = None) -> list[Node]:
    """The stage node and its axis nodes, with ``args`` (``--ros-args ...``)."""
    kw = {} if context is None else {'context': context}
    stage = StageNode(axis_args=args, cli_args=args, **kw)
    return [stage, *stage.axis_nodes]


def main(args: list[str] | None = None) -> None:
    import sys
    argv = sys.argv if args is None else args
    ros = argv[argv.index('--ros-args'):] if '--ros-args' in argv else []
    run_nodes(lambda: make_stage_nodes(ros), 'stage_node', argv)


if __name__ == '__main__':
    main()
