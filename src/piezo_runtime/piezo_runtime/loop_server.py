"""The loop process itself (``python -m piezo_runtime.loop_server``, started by
``loop_process.LoopProcess``): the fast loop, the status block, one request between two
ticks, events out, and the safe voltage whatever ends it.

Requests (``loop_requests``) are carried out by the one handler of their type
(``_HANDLERS``), answered at a tick boundary when the loop has ``REQUEST_BUDGET_S`` to spare
(or once one has waited ``REQUEST_MAX_WAIT_TICKS``). It imports numpy and the per-sample code
only: no scipy, no python-control, no rclpy (the runs it receives are prepared by the node).

It ignores SIGINT (Ctrl-C reaches the whole process group; the node stops it), stops on
SIGTERM and when its parent dies (``PR_SET_PDEATHSIG``), and in every case ramps the DAC to
the safe voltage before it closes the device and hands the state back.
"""

import gc
import math
import mmap
import os
import pickle
import signal
import sys
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from piezo_compensation.core.control_loop import ControlLoop, TrajectoryRun
from piezo_compensation.core.stage_loop import StageLoop
from piezo_stage_driver.driver_core import ACTIVE, DriverCore

from .fast_loop import FastLoop, _libc, pin_to_cpu, request_realtime
from .loop_requests import (
    BackendFaultsLeft,
    Call,
    Failed,
    FaultInjecting,
    FaultLatched,
    Handover,
    InjectBackendFaults,
    LatchFault,
    LatchStageFault,
    LearnerSummary,
    LearningPeriod,
    LoadLearningTables,
    LoopEvent,
    LoopProcessError,
    LoopWarning,
    ReadFaultReason,
    ReadLoadedModules,
    ReadSettings,
    Ready,
    Reply,
    Request,
    ResetFault,
    ResetStageFault,
    RunSummary,
    SaveLearningTables,
    SetSettings,
    StartStageRun,
    StartTrajectory,
    Stop,
    Stopped,
    StopTrajectory,
)
from .loop_shared import DRIVER_COUNTERS, LOOP_COUNTERS, SLOT, STATUS_EVERY, Shared

REQUEST_BUDGET_S = 25e-6          # a request is answered only with this much left in a period
REQUEST_MAX_WAIT_TICKS = 64       # ... or once it has waited this long (a loop with no slack)
WARN_EVERY_TICKS = 1000           # a refused setpoint is reported at most this often
OVERLOAD_WARN_EVERY_TICKS = 50_000  # an overloaded loop is reported at most this often
PR_SET_PDEATHSIG = 1


class _Server:
    """Runs in the loop process: the status blocks, requests between ticks, events out. One
    axis or a stage of several (``cores``, ``loops`` in axis order; a stage also gets its
    :class:`StageLoop`, for the stage's requests and setpoint)."""

    def __init__(self, conn: Connection, shared: Shared, cores: list[DriverCore],
                 loops: list[ControlLoop], fast: FastLoop, axes: tuple[str, ...]) -> None:
        self.conn, self.shared, self.fast = conn, shared, fast
        self.cores, self.loops, self.axes = cores, loops, axes
        self.stage = StageLoop(axes, loops) if len(loops) > 1 else None
        self.handled = 0
        self.ticks = 0
        self._pending_since = -1          # tick at which the oldest request was seen
        self._faults = [(False, False)] * len(loops)
        self._setpoints = [0.0] * len(loops)   # per axis: the setpoint count taken
        self._warned_tick = -(1 << 30)
        self._overload_tick = -(1 << 30)

    def idle(self, budget_s: float) -> None:
        self.ticks += 1
        i = 0
        for sp in self.shared.setpoints:  # the latest wins, as the setpoint topic's depth 1
            if sp[0] != self._setpoints[i]:
                self._setpoints[i] = sp[0]
                self._warn(self.loops[i].set_setpoint(sp[1], sp[2]), i)
            i += 1
        stage = self.stage
        if stage is not None and self.shared.stage_setpoint.take():
            self._warn(stage.set_setpoint_vector(self.shared.stage_setpoint.out), 0)
        j = self.ticks % STATUS_EVERY     # one axis' block a tick: the cost spread
        if j < len(self.loops):
            self.write_status(j)
        if self.shared.doorbell[0] > self.handled:
            if self._pending_since < 0:
                self._pending_since = self.ticks
            if budget_s > REQUEST_BUDGET_S or \
                    self.ticks - self._pending_since > REQUEST_MAX_WAIT_TICKS:
                self.handled += 1
                self._pending_since = -1
                self.handle(self.conn.recv())

    def _warn(self, why: str, axis: int) -> None:
        if why and self.ticks - self._warned_tick > WARN_EVERY_TICKS:
            self._warned_tick = self.ticks
            self.event(LoopWarning(why, axis=axis))

    def write_status(self, i: int = 0) -> None:
        """Refresh every slot of axis ``i``'s status block by its name
        (``loop_shared.STATUS``), and send what changed as events (faults latched, learning
        periods, overload)."""
        st, core, loop, fast = self.shared.statuses[i], self.cores[i], self.loops[i], self.fast
        load = fast.load
        own = (('k', fast.k), ('missed', fast.missed(fast.clock())),
               ('bursts', fast.schedule.bursts if fast.schedule is not None else 0),
               ('exceptions', fast.exceptions), ('voltage_v', core.voltage_v),
               ('driver_fault', 1.0 if core.fault else 0.0),
               ('loop_fault', 1.0 if loop.fault else 0.0),
               ('lateness_max_s', fast.lateness_max_s),
               ('cpu_share', load.share if load is not None else math.nan),
               ('cpu_share_max', load.share_max if load is not None else math.nan),
               ('tick_cost_mean_s', load.tick_cost_mean_s if load is not None else math.nan),
               ('tick_cost_max_s', load.tick_cost_max_s if load is not None else math.nan),
               ('overruns', fast.overruns), ('gain_trim', loop.gain_trim))
        for name, value in own:
            st[SLOT[name]] = value
        for f in DRIVER_COUNTERS:
            st[SLOT[f'driver.{f}']] = getattr(core.n, f)
        for f in LOOP_COUNTERS:
            st[SLOT[f'loop.{f}']] = getattr(loop.counters, f)
        faults = (core.fault, loop.fault)
        was = self._faults[i]
        if faults != was:
            for source, before, now, reason in (('driver', was[0], faults[0],
                                                 core.fault_reason),
                                                ('compensation', was[1], faults[1],
                                                 loop.fault_reason)):
                if now and not before:
                    self.event(FaultLatched(source, reason, axis=i))
            self._faults[i] = faults
        reports = fast.axis_learning_reports[i]
        while reports:
            self.event(LearningPeriod(reports.popleft(), axis=i))
        if i == 0 and fast.overloaded and \
                self.ticks - self._overload_tick > OVERLOAD_WARN_EVERY_TICKS:
            self._overload_tick = self.ticks
            self.event(LoopWarning(fast.overloaded))

    def event(self, ev: LoopEvent) -> None:
        try:
            self.conn.send(ev)
        except OSError:
            pass                               # the node is gone: the loop stops anyway

    def handle(self, msg: Call) -> None:
        """A ``Call``: the request's handler, its answer (or its
        exception) sent back under ``seq``. Unpickled here, so a request of a type this
        process cannot import is refused like one it does not handle."""
        seq = msg.seq
        try:
            try:
                request = pickle.loads(msg.request)
            except Exception as exc:  # noqa: BLE001 - a type this process cannot import
                raise LoopProcessError(f'the loop process could not read the request: '
                                       f'{exc!r}') from None
            handler = _HANDLERS.get(type(request))
            if handler is None:
                raise LoopProcessError(
                    f'the loop process does not handle {type(request).__name__!r}; it '
                    f'handles {", ".join(sorted(t.__name__ for t in _HANDLERS))}')
            value, ok = handler(self, request), True
        except Exception as exc:  # noqa: BLE001 - the caller gets it, re-raised
            value, ok = exc, False
        try:
            self.conn.send(Reply(seq, ok, value))
        except (OSError, pickle.PicklingError):
            pass

    # ------------------------------------------------------------ one handler a request
    def _stop(self, r: Stop) -> None:
        self.fast.request_stop()

    def _loop(self, r: Request) -> ControlLoop:
        return self.loops[self._axis(r)]

    def _axis(self, r: Request) -> int:
        if not 0 <= r.axis < len(self.loops):
            raise LoopProcessError(f'axis {r.axis}: the loop process carries axes '
                                   f'0..{len(self.loops) - 1} ({", ".join(self.axes)})')
        return r.axis

    def _fault_owner(self, r: ReadFaultReason | ResetFault | LatchFault
                     ) -> DriverCore | ControlLoop:
        i = self._axis(r)
        return self.cores[i] if r.target == 'driver' else self.loops[i]

    def _read_fault_reason(self, r: ReadFaultReason) -> str:
        return self._fault_owner(r).fault_reason

    def _reset_fault(self, r: ResetFault) -> str:
        return self._fault_owner(r).reset_fault()

    def _latch_fault(self, r: LatchFault) -> bool:
        return self._fault_owner(r).latch_fault(r.reason)

    def _set_settings(self, r: SetSettings) -> None:
        self._loop(r).request(r.settings)

    def _read_settings(self, r: ReadSettings) -> Any:
        return self._loop(r).settings

    def _start_trajectory(self, r: StartTrajectory) -> RunSummary:
        return run_summary(self._loop(r).start_prepared(r.prepared))

    def _stop_trajectory(self, r: StopTrajectory) -> None:
        self._loop(r).stop_trajectory()

    def _save_tables(self, r: SaveLearningTables) -> int:
        return self._loop(r).learning_store.save(r.path)

    def _load_tables(self, r: LoadLearningTables) -> int:
        return self._loop(r).learning_store.load(r.path, r.rate_hz)

    def _the_stage(self) -> StageLoop:
        if self.stage is None:
            raise LoopProcessError('this loop process carries one axis, not a stage')
        return self.stage

    def _start_stage_run(self, r: StartStageRun) -> int:
        return int(self._the_stage().start_prepared(r.run, r.prepared, r.lead))

    def _latch_stage_fault(self, r: LatchStageFault) -> None:
        self._the_stage().latch_fault(r.axis_name, r.reason)

    def _reset_stage_fault(self, r: ResetStageFault) -> str:
        """The stage's one latch (every axis' driver and controller): the reason it had,
        naming the axis and the part that latched it."""
        return self._the_stage().reset_fault()

    def _loaded_modules(self, r: ReadLoadedModules) -> tuple[str, ...]:
        return tuple(p for p in r.packages if p in sys.modules)

    def _injecting_backend(self, r: Request) -> FaultInjecting:
        backend = self.cores[self._axis(r)].backend
        if not isinstance(backend, FaultInjecting):
            raise LoopProcessError(f'the {type(backend).__name__} plays no injected faults '
                                   '(the sim backend does)')
        return backend

    def _inject(self, r: InjectBackendFaults) -> str:
        return self._injecting_backend(r).inject(r.write_failures, r.adc_mode, r.adc_samples)

    def _faults_left(self, r: BackendFaultsLeft) -> tuple[int, int]:
        return self._injecting_backend(r).injected_left()


_HANDLERS: dict[type[Request], Callable[[_Server, Any], Any]] = {
    Stop: _Server._stop,
    ReadFaultReason: _Server._read_fault_reason,
    ResetFault: _Server._reset_fault,
    LatchFault: _Server._latch_fault,
    SetSettings: _Server._set_settings,
    ReadSettings: _Server._read_settings,
    StartTrajectory: _Server._start_trajectory,
    StopTrajectory: _Server._stop_trajectory,
    SaveLearningTables: _Server._save_tables,
    LoadLearningTables: _Server._load_tables,
    InjectBackendFaults: _Server._inject,
    BackendFaultsLeft: _Server._faults_left,
    ReadLoadedModules: _Server._loaded_modules,
    StartStageRun: _Server._start_stage_run,
    LatchStageFault: _Server._latch_stage_fault,
    ResetStageFault: _Server._reset_stage_fault,
}



def run_summary(run: TrajectoryRun) -> RunSummary:
    """The plain answer to ``StartTrajectory`` (the run itself stays in the loop)."""
    lr = run.learner
    return RunSummary(run.run_id, run.start_k, run.n_samples,
                      None if lr is None else LearnerSummary(lr.n, lr.stored_periods),
                      run.span_m)


def _child_main(sock_fd: int, mem_fd: int, parent_pid: int) -> None:
    """Entry of the loop process (``python -m piezo_runtime.loop_server``)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C: the node stops us, in order
    libc = _libc()
    if libc is not None:
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    conn = Connection(sock_fd)
    start: Handover = conn.recv()
    opts, axes = start.options, start.axes
    cores = [DriverCore.from_snapshot(s) for s in start.cores]   # backends opened below
    loops = [ControlLoop.from_snapshot(s) for s in start.loops]
    n = len(cores)
    size = Shared.nbytes(opts.ring_size, n)
    mem = mmap.mmap(mem_fd, size)
    shared = Shared(mem, opts.ring_size, n)
    fast = FastLoop(cores, loops, opts.rate_hz, ring=shared.rings, spin_s=opts.spin_s,
                    axes=axes)
    # a simulated stage moves one sample per tick: a rate beyond what fits delays it, never
    # changes its samples (as in a thread: ``stage_host``)
    fast.enforce_fit = n == 1 or not all(
        getattr(c.backend, 'paced_by_writes', False) for c in cores)
    server = _Server(conn, shared, cores, loops, fast, tuple(axes))
    signal.signal(signal.SIGTERM, lambda *_: fast.request_stop())
    if os.getppid() != parent_pid:                 # the parent died before the prctl
        fast.request_stop()
    try:
        for core in cores:
            core.backend.open()
        fast.realtime_report = request_realtime(opts.priority, opts.lock_memory) + \
            [pin_to_cpu(opts.cpu)]
    except Exception as exc:  # noqa: BLE001 - reported to the node, which refuses to activate
        conn.send(Failed(f'the loop process could not start: {exc!r}'))
        return
    # What exists now (the loop, the plant, trajectories) never becomes garbage: out of the
    # collector's sight, so a full collection does not walk it between two ticks
    gc.collect()
    gc.freeze()

    def calibrated(refusal: str) -> None:
        # the rate is accepted only once the loop has shown it fits (loop_load)
        conn.send(Failed(refusal) if refusal else Ready(tuple(fast.realtime_report)))

    try:
        fast.run_here(on_idle=server.idle, lateness_hist=shared.lateness_hist,
                      on_calibrated=calibrated)
    finally:
        _hand_back(conn, server, cores, loops)     # the mapping goes with the process
        # Stopped and handed back. A late TERM of a burst would otherwise kill us in the
        # interpreter's finalisation, which puts the default action back on handlers set
        # from Python (but leaves SIG_IGN): exit -15 after a clean stop, seen under load.
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _hand_back(conn: Connection, server: _Server, cores: list[DriverCore],
               loops: list[ControlLoop]) -> None:
    """Safe voltage first on every axis (whatever stopped us), then the devices closed and
    the state sent back; if the node is gone, the safe voltages are all that matter."""
    try:
        for core in cores:
            try:
                if core.state == ACTIVE and core.limiter is not None:
                    core.ramp_to_safe()
            except Exception:  # noqa: BLE001 - the next axis' ramp must still run
                pass
    finally:
        for i in range(len(cores)):
            server.write_status(i)
        for core in cores:
            core.backend.close()
        whole = len(cores) > 1          # a stage's channels may share one model
        try:
            conn.send(Stopped(tuple(c.snapshot(whole) for c in cores),
                              tuple(lp.snapshot() for lp in loops)))
        except (OSError, pickle.PicklingError, ValueError):
            pass


if __name__ == '__main__':
    # through the package, not as __main__: what it pickles must unpickle in the node
    from piezo_runtime import loop_server
    loop_server._child_main(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]))
