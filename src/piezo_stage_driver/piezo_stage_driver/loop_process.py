"""The fast loop in a process of its own: its own GIL, no rclpy, the nodes at arm's length.

Why: in the driver's process the loop's thread shares the GIL with the executor; every
publish, callback and timer of the nodes then delays a tick (measured: 2-7 % of the ticks
missed at 10 kHz with a recorder running, against 0.05 % for the same loop alone in a
SCHED_FIFO process beside the same load). Here the loop owns a process: the driver node
hands it the configured :class:`DriverCore` (device closed, reopened there, by pickling)
and the compensation node's control loop as a snapshot (``ControlLoop.snapshot``: plain
data, rebuilt there), and gets both back, in the state they reached, when the loop stops.
While it runs the nodes talk to it through:

- a shared memory mapping (``memfd``): the :class:`SampleRing` every sample goes into,
  a status block the loop refreshes every ``STATUS_EVERY`` ticks (counters, voltage,
  faults), and a doorbell count the node raises for every request it sends;
- the latest setpoint in shared memory (a flood of setpoints: the latest wins);
- a socket pair carrying requests (``call``: one of the types of ``loop_requests``, each
  carried out by its handler in the loop process's dispatch table, answered at a tick
  boundary when the loop has ``REQUEST_BUDGET_S`` to spare) and events from the loop
  (faults latched, learning periods, warnings).

The loop process ignores SIGINT (Ctrl-C reaches the whole process group; the node stops it),
stops on SIGTERM and when its parent dies (``PR_SET_PDEATHSIG``), and in every case ramps
the DAC to the safe voltage before it closes the device and hands the state back.
"""

import gc
import math
import mmap
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from piezo_compensation.core.control_loop import (
    ControlLoop,
    LoopCounters,
    LoopSettings,
    TrajectoryRun,
    prepare_run,
)
from piezo_compensation.core.loop_handle import ControlLoopHandle, FaultOwner

from .driver_core import ACTIVE, DriverCore, DriverCounters
from .fast_loop import (
    LATENESS_BIN_S,
    FastLoop,
    SampleRing,
    _libc,
    pin_to_cpu,
    request_realtime,
)
from .loop_load import load_figures
from .loop_requests import (
    BackendFaultsLeft,
    FaultInjecting,
    FaultTarget,
    InjectBackendFaults,
    LatchFault,
    LearnerSummary,
    LoadLearningTables,
    LoopProcessError,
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

STATUS_EVERY = 32                 # ticks between status refreshes
REQUEST_BUDGET_S = 25e-6          # a request is answered only with this much left in a period
REQUEST_MAX_WAIT_TICKS = 64       # ... or once it has waited this long (a loop with no slack)
SOCKET_BUFFER_BYTES = 4 << 20
WARN_EVERY_TICKS = 1000           # a refused setpoint is reported at most this often
OVERLOAD_WARN_EVERY_TICKS = 50_000  # an overloaded loop is reported at most this often
LOOP_COUNTERS = LoopCounters.__slots__   # named once, in the control loop
DRIVER_COUNTERS = tuple(DriverCounters.__dataclass_fields__)
LATENESS_BINS = 10_000            # of LATENESS_BIN_S: 0..1 ms, the last bin is "beyond"
LOAD_STATUS = ('cpu_share', 'cpu_share_max', 'tick_cost_mean_s', 'tick_cost_max_s')
STATUS = ('k', 'missed', 'bursts', 'exceptions', 'voltage_v', 'driver_fault', 'loop_fault',
          'lateness_max_s', *LOAD_STATUS, 'overruns',
          *(f'driver.{f}' for f in DRIVER_COUNTERS), *(f'loop.{f}' for f in LOOP_COUNTERS))
_SLOT = {name: i for i, name in enumerate(STATUS)}
PR_SET_PDEATHSIG = 1


@dataclass(frozen=True)
class LoopOptions:
    rate_hz: float
    spin_s: float = 10e-6
    priority: int = 0
    lock_memory: bool = False
    ring_size: int = 1 << 16
    cpu: int = -1                    # the CPU the loop process runs on (-1: any)


class _Shared:
    """The mapping's layout: doorbell and latest setpoint (node -> loop), status and the
    lateness histogram (loop -> node), the ring."""

    def __init__(self, buf: Any, ring_size: int) -> None:
        view = memoryview(buf)
        self.doorbell = view[:8].cast('q')
        # the latest setpoint: (count, position_m, age_s), the count written last
        self.setpoint = view[8:32].cast('d')
        a = 32 + 8 * len(STATUS)
        self.status = view[32:a].cast('d')
        b = a + 8 * LATENESS_BINS
        self.lateness_hist = view[a:b].cast('q')
        self.ring = SampleRing(ring_size, view[b:b + SampleRing.nbytes(ring_size)])

    @staticmethod
    def nbytes(ring_size: int) -> int:
        return 32 + 8 * len(STATUS) + 8 * LATENESS_BINS + SampleRing.nbytes(ring_size)


# ================================================================== the loop process side
class _Server:
    """Runs in the loop process: the status block, requests between ticks, events out."""

    def __init__(self, conn: Connection, shared: _Shared, core: DriverCore, loop: ControlLoop,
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
                self.event('warn', why)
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
        st, core, loop, fast = self.shared.status, self.core, self.loop, self.fast
        st[0] = fast.k
        st[1] = fast.missed(fast.clock())
        st[2] = fast.schedule.bursts if fast.schedule is not None else 0
        st[3] = fast.exceptions
        st[4] = core.voltage_v
        st[5] = 1.0 if core.fault else 0.0
        st[6] = 1.0 if loop.fault else 0.0
        st[7] = fast.lateness_max_s
        load = fast.load
        st[8] = load.share if load is not None else math.nan
        st[9] = load.share_max if load is not None else math.nan
        st[10] = load.tick_cost_mean_s if load is not None else math.nan
        st[11] = load.tick_cost_max_s if load is not None else math.nan
        st[12] = fast.overruns
        i = 13
        n = core.n
        for f in DRIVER_COUNTERS:
            st[i] = getattr(n, f)
            i += 1
        c = loop.counters
        for f in LOOP_COUNTERS:
            st[i] = getattr(c, f)
            i += 1
        faults = (core.fault, loop.fault)
        if faults != self._faults:
            for source, was, now, reason in (('driver', self._faults[0], faults[0],
                                              core.fault_reason),
                                             ('compensation', self._faults[1], faults[1],
                                              loop.fault_reason)):
                if now and not was:
                    self.event('fault', source, reason)
            self._faults = faults
        while fast.learning_reports:
            self.event('learning', fast.learning_reports.popleft())
        if fast.overloaded and self.ticks - self._overload_tick > OVERLOAD_WARN_EVERY_TICKS:
            self._overload_tick = self.ticks
            self.event('warn', fast.overloaded)

    def event(self, *payload: Any) -> None:
        try:
            self.conn.send(('event', *payload))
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
    """Entry of the loop process (``python -m piezo_stage_driver.loop_process``)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C: the node stops us, in order
    libc = _libc()
    if libc is not None:
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    conn = Connection(sock_fd)
    core, snapshot, opts = conn.recv()
    loop = ControlLoop.from_snapshot(snapshot)
    size = _Shared.nbytes(opts.ring_size)
    mem = mmap.mmap(mem_fd, size)
    shared = _Shared(mem, opts.ring_size)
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
            conn.send(('stopped', core, loop.snapshot()))
        except (OSError, pickle.PicklingError):
            pass


# ================================================================== the node side
class _Lateness:
    """``schedule.lateness`` of the loop process: p50, p99 and max of every tick's delay
    past its deadline since the start, from the shared histogram (p50 and p99 to the upper
    edge of their bin, ``LATENESS_BIN_S``; the max exact)."""

    def __init__(self, shared: _Shared) -> None:
        self._shared = shared

    def percentiles(self) -> list[float]:
        counts = np.frombuffer(self._shared.lateness_hist, dtype=np.int64).copy()
        total = int(counts.sum())
        if total == 0:
            return [math.nan] * 3
        cum = np.cumsum(counts)
        edges = [(int(np.searchsorted(cum, q * total)) + 1) * LATENESS_BIN_S
                 for q in (0.5, 0.99)]
        return [*edges, self._shared.status[_SLOT['lateness_max_s']]]


class _Schedule:
    """``FastLoop.schedule``'s read side for the loop process (missed, bursts, lateness).

    It holds the shared block, not the ``LoopProcess``: a reference back would make a cycle,
    and a cycle keeps the process's mapping (ring, histogram: ~5 MB at the default ring
    size, all pages touched) alive until a full garbage collection. In the hardware soak,
    whose ``loop_kill`` starts a new loop process every minute, that was 6 MB a minute of
    RSS growth."""

    def __init__(self, shared: _Shared) -> None:
        self._shared = shared
        self.lateness = _Lateness(shared)

    def missed(self, now_s: float) -> int:
        return int(self._shared.status[_SLOT['missed']])

    @property
    def bursts(self) -> int:
        return int(self._shared.status[_SLOT['bursts']])


class LoopProcess:
    """The node's handle on the loop process; what the driver node uses of a
    :class:`FastLoop` (``ring``, ``schedule``, ``k``, ``exceptions``, ``realtime_report``,
    ``learning_reports``, ``stop``) plus ``call`` into the core and the loop and
    ``set_setpoint``."""

    def __init__(self, core: DriverCore, loop: ControlLoop, opts: LoopOptions,
                 start_timeout_s: float = 30.0) -> None:
        self.opts = opts
        self.period_s = 1.0 / opts.rate_hz
        self.learning_reports: deque[Any] = deque(maxlen=1000)
        self.events: deque[tuple] = deque(maxlen=1000)   # ('fault'|'warn', ...) for the node
        self.returned: tuple[DriverCore, ControlLoop] | None = None
        self._stopped = False
        self._lock = threading.Lock()
        self._seq = 0
        size = _Shared.nbytes(opts.ring_size)
        mem_fd = os.memfd_create('piezo-fast-loop')
        os.ftruncate(mem_fd, size)
        self._mem = mmap.mmap(mem_fd, size)
        self._shared = _Shared(self._mem, opts.ring_size)
        self.ring = self._shared.ring
        self.schedule = _Schedule(self._shared)
        ours, theirs = socket.socketpair()
        for sock in (ours, theirs):   # room for large requests and bursts of events
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER_BYTES)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER_BYTES)
        self._conn = Connection(ours.detach())
        core.backend.close()                         # handed over: the loop process opens it
        try:
            self.proc = subprocess.Popen(
                [sys.executable, '-m', 'piezo_stage_driver.loop_process', str(theirs.fileno()),
                 str(mem_fd), str(os.getpid())], pass_fds=(theirs.fileno(), mem_fd))
        except OSError as exc:
            self._conn.close()
            raise RuntimeError(f'the loop process could not be started: {exc}') from None
        finally:
            theirs.close()
            os.close(mem_fd)
        try:
            self._conn.send((core, loop.snapshot(), opts))
            reply = self._wait(lambda m: m[0] in ('ready', 'failed'), start_timeout_s)
        except (OSError, EOFError, TimeoutError, pickle.PicklingError, AttributeError,
                TypeError) as exc:           # the last three: a state that does not pickle
            self._abandon()
            raise RuntimeError(f'the loop process did not start: {exc!r}') from None
        if reply[0] == 'failed':
            self._abandon()
            raise RuntimeError(reply[1])
        self.realtime_report: list[str] = list(reply[1])

    # ------------------------------------------------------------ reading
    def status(self, name: str) -> float:
        return self._shared.status[_SLOT[name]]

    @property
    def k(self) -> int:
        return int(self.status('k'))

    @property
    def exceptions(self) -> int:
        return int(self.status('exceptions'))

    @property
    def running(self) -> bool:
        return not self._stopped and self.proc.poll() is None

    @property
    def stopped(self) -> bool:
        """``stop`` was called (the node ended it; an exit without it is unexpected)."""
        return self._stopped

    def missed(self, now_s: float) -> int:
        return self.schedule.missed(now_s)

    def load_figures(self) -> dict[str, float]:
        return dict(load_figures(*(self.status(name) for name in LOAD_STATUS)),
                    overruns=int(self.status('overruns')))

    def wait_quiet(self, budget_s: float) -> None:
        """Nothing to wait for: the loop has a GIL of its own."""

    def poll_events(self) -> list[tuple]:
        """Events the loop process sent since the last call (learning reports go to
        ``learning_reports``); never blocks."""
        with self._lock:
            try:
                while self._conn.poll(0):
                    self._dispatch(self._conn.recv())
            except (OSError, EOFError):
                pass
        out = list(self.events)
        self.events.clear()
        return out

    # ------------------------------------------------------------ requests
    def call(self, request: Request, timeout_s: float = 2.0) -> Any:
        """Carry ``request`` out in the loop process, at a tick boundary, and return its
        answer (``loop_requests`` says what each type answers); its exception is raised
        here, and a type the loop process does not handle is refused (LoopProcessError)."""
        name = type(request).__name__
        with self._lock:
            try:
                seq = self._send_request(request)
                reply = self._wait(lambda m: m[0] == 'reply' and m[1] == seq, timeout_s)
            except (OSError, EOFError, TimeoutError) as exc:
                raise LoopProcessError(f'{name}: {exc}') from None
        if not reply[2]:
            raise reply[3]
        return reply[3]

    def set_setpoint(self, position_m: float, age_s: float) -> None:
        """The latest setpoint for the loop's next tick: a write to shared memory, never a
        message, so a flood of setpoints costs the loop one check a tick (latest wins)."""
        sp = self._shared.setpoint
        sp[1], sp[2] = position_m, age_s
        sp[0] = sp[0] + 1.0               # last: the loop reads the pair once it changes

    def stop(self, timeout_s: float = 10.0) -> tuple[DriverCore, ControlLoop] | None:
        """Stop the loop (it ramps to the safe voltage), wait for the state it hands back
        (core with the device closed, control loop); None if the process died without."""
        if self._stopped:
            return self.returned
        with self._lock:
            try:
                self._send_request(Stop())
            except OSError:
                pass                  # it ended already (SIGTERM): what it sent is buffered
            try:
                if self.returned is None:      # not already read by poll_events
                    msg = self._wait(lambda m: m[0] == 'stopped', timeout_s)
                    self._take_back(msg)
            except (OSError, EOFError, TimeoutError):
                self.returned = None
            self._stopped = True
            self._abandon(timeout_s)
        return self.returned

    # ------------------------------------------------------------ plumbing
    def _send_request(self, request: Request) -> int:
        # pickled apart from its envelope: the loop process reads the sequence number even
        # when it cannot unpickle the request, and refuses it under that number
        self._seq += 1
        msg = ('call', self._seq, pickle.dumps(request))
        # the doorbell first: a message larger than the socket buffer (a trajectory of
        # samples) is only sent while the loop process reads it
        self._shared.doorbell[0] += 1
        self._conn.send(msg)
        return self._seq

    def _wait(self, match: Any, timeout_s: float) -> tuple:
        t_end = time.monotonic() + timeout_s
        while True:
            left = t_end - time.monotonic()
            if left <= 0 or not self._conn.poll(left):
                if self.proc.poll() is not None:
                    raise EOFError(f'the loop process exited ({self.proc.returncode})')
                raise TimeoutError(f'no answer from the loop process in {timeout_s:g} s')
            msg = self._conn.recv()
            if match(msg):
                return msg
            self._dispatch(msg)

    def _dispatch(self, msg: tuple) -> None:
        if msg[0] == 'event' and msg[1] == 'learning':
            self.learning_reports.append(msg[2])
        elif msg[0] == 'event':
            self.events.append(msg[1:])
        elif msg[0] == 'stopped':
            self._take_back(msg)

    def _take_back(self, msg: tuple) -> None:
        """The core as the loop process left it and the control loop rebuilt from its
        snapshot (state as a value: the next samples are those it would have stepped)."""
        self.returned = (msg[1], ControlLoop.from_snapshot(msg[2]))

    def _abandon(self, timeout_s: float = 5.0) -> None:
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._conn.close()


# ================================================================== what the nodes hold
class _Remote:
    """What both stand-ins share: the fault of their object in the loop process (flag from the
    status block, the rest as requests) and calls whose callers (node callbacks) must not
    raise: an unanswered call returns ``default`` and says why in the node's events."""

    def __init__(self, proc: LoopProcess, target: FaultTarget) -> None:
        self._proc, self._target = proc, target

    def _quiet(self, default: Any, request: Request) -> Any:
        try:
            return self._proc.call(request)
        except LoopProcessError as exc:
            self._proc.events.append(('warn', str(exc)))
            return default

    @property
    def fault(self) -> bool:
        slot = 'driver_fault' if self._target == 'driver' else 'loop_fault'
        return self._proc.status(slot) > 0.0

    @property
    def fault_reason(self) -> str:
        return self._quiet('(no answer)', ReadFaultReason(self._target)) if self.fault else ''

    def reset_fault(self) -> str:
        return str(self._quiet('', ResetFault(self._target)))

    def latch_fault(self, reason: str) -> bool:
        return bool(self._quiet(False, LatchFault(self._target, reason)))


class RemoteDriverCore(_Remote):
    """The driver node's ``core`` while the loop process owns the real one: counters and
    state from the status block, fault reset / latch as requests."""

    def __init__(self, proc: LoopProcess, local: DriverCore) -> None:
        super().__init__(proc, 'driver')
        self.cfg, self.ts = local.cfg, local.ts
        self.state = ACTIVE

    @property
    def n(self) -> DriverCounters:
        st = self._proc.status
        return DriverCounters(**{f: int(st(f'driver.{f}')) for f in DRIVER_COUNTERS})

    @property
    def voltage_v(self) -> float:
        return self._proc.status('voltage_v')


class RemoteLearningStore:
    def __init__(self, proc: LoopProcess) -> None:
        self._proc = proc

    def save(self, path: str) -> int:
        return int(self._proc.call(SaveLearningTables(path), timeout_s=10.0))

    def load(self, path: str, rate_hz: float) -> int:
        return int(self._proc.call(LoadLearningTables(path, rate_hz), timeout_s=10.0))


class RemoteControlLoop(_Remote):
    """The compensation node's ``loop`` while the loop process steps the real one: the same
    calls (``ControlLoopHandle``), each carried out there at a sample boundary (setpoints
    through shared memory)."""

    def __init__(self, proc: LoopProcess, local: ControlLoop) -> None:
        super().__init__(proc, 'controller')
        self.rate_hz, self.ts, self.lockstep = local.rate_hz, local.ts, local.lockstep
        self.learning_store = RemoteLearningStore(proc)
        # what the loop process runs with, mirrored here: runs are prepared against it
        self._settings = local.latest_settings

    @property
    def counters(self) -> LoopCounters:
        c = LoopCounters()
        for f in LOOP_COUNTERS:
            setattr(c, f, int(self._proc.status(f'loop.{f}')))
        return c

    def request(self, settings: LoopSettings) -> None:
        self._proc.call(SetSettings(settings))       # raises if refused there
        self._settings = settings

    def set_setpoint(self, position_m: float, age_s: float = 0.0) -> str:
        self._proc.set_setpoint(position_m, age_s)
        return ''                     # a refusal comes back as a 'warn' event

    def start_trajectory(self, spec: Any, learn: bool = False, periods: int = 0) -> RunSummary:
        """Prepared here (waveform, learning design: scipy), started there."""
        prepared = prepare_run(self._settings, spec, learn, periods)
        return self._proc.call(StartTrajectory(prepared), timeout_s=10.0)

    def stop_trajectory(self) -> None:
        self._quiet(None, StopTrajectory())


# What the nodes talk to, local or in the loop process: mypy checks the protocols here
CONTROL_LOOP_HANDLES: tuple[type[ControlLoopHandle], ...] = (ControlLoop, RemoteControlLoop)
FAULT_OWNERS: tuple[type[FaultOwner], ...] = (DriverCore, RemoteDriverCore, *CONTROL_LOOP_HANDLES)


if __name__ == '__main__':
    # through the package, not as __main__: what it pickles must unpickle in the node
    from piezo_stage_driver import loop_process
    loop_process._child_main(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]))
