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
from piezo_stage_driver.driver_core import ACTIVE, DriverCore

from .fast_loop import FastLoop, _libc, pin_to_cpu, request_realtime
from .loop_requests import (
    BackendFaultsLeft,
    FaultInjecting,
    FaultLatched,
    FaultTarget,
    InjectBackendFaults,
    LatchFault,
    LearnerSummary,
    LearningPeriod,
    LoadLearningTables,
    LoopEvent,
    LoopProcessError,
    LoopWarning,
    ReadFaultReason,
    ReadLoadedModules,
    ReadSettings,
    Request,
    ResetFault,
    RunSummary,
    SaveLearningTables,
    SetSettings,
    StartTrajectory,
    Stop,
    StopTrajectory,
)
from .loop_shared import DRIVER_COUNTERS, LOOP_COUNTERS, SLOT, STATUS_EVERY, Shared

REQUEST_BUDGET_S = 25e-6          # a request is answered only with this much left in a period
REQUEST_MAX_WAIT_TICKS = 64       # ... or once it has waited this long (a loop with no slack)
WARN_EVERY_TICKS = 1000           # a refused setpoint is reported at most this often
OVERLOAD_WARN_EVERY_TICKS = 50_000  # an overloaded loop is reported at most this often
PR_SET_PDEATHSIG = 1


class _Server:
    """Runs in the loop process: the status block, requests between ticks, events out."""

    def __init__(self, conn: Connection, shared: Shared, core: DriverCore, loop: ControlLoop,
                 fast: FastLoop) -> None:
        self.conn, self.shared, self.core, self.loop, self.fast = conn, shared, core, loop, fast
        self.handled = 0
        self.ticks = 0
        self._pending_since = -1          # tick at which the oldest request was seen
        self._faults = (False, False)
        self._setpoints = 0.0             # setpoint count taken
        self._warned_tick = -(1 << 30)
        self._overload_tick = -(1 << 30)

    def idle(self, budget_s: float) -> None:
        self.ticks += 1
        sp = self.shared.setpoint
        if sp[0] != self._setpoints:      # the latest wins, as the setpoint topic's depth 1
            self._setpoints = sp[0]
            why = self.loop.set_setpoint(sp[1], sp[2])
            if why and self.ticks - self._warned_tick > WARN_EVERY_TICKS:
                self._warned_tick = self.ticks
                self.event(LoopWarning(why))
        if self.ticks % STATUS_EVERY == 0:
            self.write_status()
        if self.shared.doorbell[0] > self.handled:
            if self._pending_since < 0:
                self._pending_since = self.ticks
            if budget_s > REQUEST_BUDGET_S or \
                    self.ticks - self._pending_since > REQUEST_MAX_WAIT_TICKS:
                self.handled += 1
                self._pending_since = -1
                self.handle(self.conn.recv())

    def write_status(self) -> None:
        """Refresh every slot of the status block by its name (``loop_shared.STATUS``), and
        send what changed as events (faults latched, learning periods, overload)."""
        st, core, loop, fast = self.shared.status, self.core, self.loop, self.fast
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
        if faults != self._faults:
            for source, was, now, reason in (('driver', self._faults[0], faults[0],
                                              core.fault_reason),
                                             ('compensation', self._faults[1], faults[1],
                                              loop.fault_reason)):
                if now and not was:
                    self.event(FaultLatched(source, reason))
            self._faults = faults
        while fast.learning_reports:
            self.event(LearningPeriod(fast.learning_reports.popleft()))
        if fast.overloaded and self.ticks - self._overload_tick > OVERLOAD_WARN_EVERY_TICKS:
            self._overload_tick = self.ticks
            self.event(LoopWarning(fast.overloaded))

    def event(self, ev: LoopEvent) -> None:
        try:
            self.conn.send(('event', ev))
        except OSError:
            pass                               # the node is gone: the loop stops anyway

    def handle(self, msg: tuple) -> None:
        """``('call', seq, pickled request)``: the request's handler, its answer (or its
        exception) sent back under ``seq``. Unpickled here, so a request of a type this
        process cannot import is refused like one it does not handle."""
        seq = msg[1]
        try:
            try:
                request = pickle.loads(msg[2])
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
            self.conn.send(('reply', seq, ok, value))
        except (OSError, pickle.PicklingError):
            pass

    # ------------------------------------------------------------ one handler a request
    def _stop(self, r: Stop) -> None:
        self.fast.request_stop()

    def _fault_owner(self, target: FaultTarget) -> DriverCore | ControlLoop:
        return self.core if target == 'driver' else self.loop

    def _read_fault_reason(self, r: ReadFaultReason) -> str:
        return self._fault_owner(r.target).fault_reason

    def _reset_fault(self, r: ResetFault) -> str:
        return self._fault_owner(r.target).reset_fault()

    def _latch_fault(self, r: LatchFault) -> bool:
        return self._fault_owner(r.target).latch_fault(r.reason)

    def _set_settings(self, r: SetSettings) -> None:
        self.loop.request(r.settings)

    def _read_settings(self, r: ReadSettings) -> Any:
        return self.loop.settings

    def _start_trajectory(self, r: StartTrajectory) -> RunSummary:
        return run_summary(self.loop.start_prepared(r.prepared))

    def _stop_trajectory(self, r: StopTrajectory) -> None:
        self.loop.stop_trajectory()

    def _save_tables(self, r: SaveLearningTables) -> int:
        return self.loop.learning_store.save(r.path)

    def _load_tables(self, r: LoadLearningTables) -> int:
        return self.loop.learning_store.load(r.path, r.rate_hz)

    def _loaded_modules(self, r: ReadLoadedModules) -> tuple[str, ...]:
        return tuple(p for p in r.packages if p in sys.modules)

    def _injecting_backend(self) -> FaultInjecting:
        backend = self.core.backend
        if not isinstance(backend, FaultInjecting):
            raise LoopProcessError(f'the {type(backend).__name__} plays no injected faults '
                                   '(the sim backend does)')
        return backend

    def _inject(self, r: InjectBackendFaults) -> str:
        return self._injecting_backend().inject(r.write_failures, r.adc_mode, r.adc_samples)

    def _faults_left(self, r: BackendFaultsLeft) -> tuple[int, int]:
        return self._injecting_backend().injected_left()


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
    core_state, snapshot, opts = conn.recv()
    core = DriverCore.from_snapshot(core_state)        # the backend rebuilt, opened below
    loop = ControlLoop.from_snapshot(snapshot)
    size = Shared.nbytes(opts.ring_size)
    mem = mmap.mmap(mem_fd, size)
    shared = Shared(mem, opts.ring_size)
    fast = FastLoop(core, loop, opts.rate_hz, ring=shared.ring, spin_s=opts.spin_s)
    server = _Server(conn, shared, core, loop, fast)
    signal.signal(signal.SIGTERM, lambda *_: fast.request_stop())
    if os.getppid() != parent_pid:                 # the parent died before the prctl
        fast.request_stop()
    try:
        core.backend.open()
        fast.realtime_report = request_realtime(opts.priority, opts.lock_memory) + \
            [pin_to_cpu(opts.cpu)]
    except Exception as exc:  # noqa: BLE001 - reported to the node, which refuses to activate
        conn.send(('failed', f'the loop process could not start: {exc!r}'))
        return
    # What exists now (the loop, the plant, trajectories) never becomes garbage: out of the
    # collector's sight, so a full collection does not walk it between two ticks
    gc.collect()
    gc.freeze()

    def calibrated(refusal: str) -> None:
        # the rate is accepted only once the loop has shown it fits (loop_load)
        conn.send(('failed', refusal) if refusal else ('ready', fast.realtime_report))

    try:
        fast.run_here(on_idle=server.idle, lateness_hist=shared.lateness_hist,
                      on_calibrated=calibrated)
    finally:
        _hand_back(conn, server, core, loop)     # the mapping goes with the process
        # Stopped and handed back. A late TERM of a burst would otherwise kill us in the
        # interpreter's finalisation, which puts the default action back on handlers set
        # from Python (but leaves SIG_IGN): exit -15 after a clean stop, seen under load.
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _hand_back(conn: Connection, server: _Server, core: DriverCore, loop: Any) -> None:
    """Safe voltage first (whatever stopped us), then the device closed and the state sent
    back; if the node is gone, the safe voltage is all that matters."""
    try:
        if core.state == ACTIVE and core.limiter is not None:
            core.ramp_to_safe()
    finally:
        server.write_status()
        core.backend.close()
        try:
            conn.send(('stopped', core.snapshot(), loop.snapshot()))
        except (OSError, pickle.PicklingError):
            pass


if __name__ == '__main__':
    # through the package, not as __main__: what it pickles must unpickle in the node
    from piezo_runtime import loop_server
    loop_server._child_main(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]))
