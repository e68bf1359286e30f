"""The fast sample loop: read the ADC, run the controller, write the DAC, in one thread
(of the driver's process, or of the loop process: ``loop_process``).

Why: through topics every sample crosses the middleware twice (driver -> ``displacement`` ->
compensation -> ``command_voltage`` -> driver); on the 2-core development machine that
round trip caps the wall-clock rate near 1 kHz, below the 4.2 kHz the notch needs. Real
controllers close the loop in one place and keep the middleware at the edges; so does this.

:class:`FastLoop` owns a thread that waits to each deadline of a fixed grid (sleep, then a
short spin on the monotonic clock), then does read -> ``controller.step`` -> write and puts
the sample into a :class:`SampleRing`. Nothing in the tick allocates or logs: messages are
built from the ring by the node, outside the loop, in batches. A tick that comes late is
counted (``PeriodicSchedule``: lateness, missed grid points) and the loop goes on from the
next grid point: never a burst of catch-up samples. Exceptions in a tick latch the driver's
fault (ramp to the safe voltage on the next ticks) and the loop keeps running.

Real time, where the system allows: SCHED_FIFO for the thread, locked memory, 1 ns timer
slack (precise sleeps), and a short GIL switch interval so the executor thread gives the
GIL back within tens of microseconds. What was and was not granted is reported
(``realtime_report``), never silently assumed. A SCHED_FIFO thread that never sleeps is
throttled by the kernel (stalls of ~50 ms a second), which is why the loop sleeps most of
each period and spins only the last ``spin_s``.

No rclpy here: the driver node starts and stops it, and publishes what the ring holds.
"""

import ctypes
import ctypes.util
import math
import os
import sys
import threading
import time
from array import array
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from piezo_common.fault_latch import share_one_latch
from piezo_common.flags import FAULT
from piezo_common.timing import PeriodicSchedule

from piezo_compensation.core.loop_handle import FaultOwner
from piezo_stage_driver.driver_core import DriverCore

from .loop_load import CALIBRATION_S, LoopLoad, load_figures

# Column -> array typecode. Typed arrays: a slice goes into a message's array field without
# rclpy checking it element by element (what a list costs, GIL held, per batch).
RING_FIELDS = {'t_s': 'd', 'position_m': 'd', 'adc_v': 'd', 'adc_saturated': 'B',
               'voltage_v': 'd', 'reference_m': 'd', 'error_m': 'd', 'learned_m': 'd',
               'pi_output_m': 'd', 'notch_output_m': 'd', 'run_id': 'I', 'flags': 'B'}
LATENESS_BIN_S = 0.1e-6           # the lateness histogram's resolution (``lateness_hist``)
MIN_IDLE_SHARE = 0.1              # of each period the loop sleeps at least (RT budget: 95 %)


class Controller(FaultOwner, Protocol):
    """What the fast loop needs of a controller (``ControlLoop`` is one)."""

    def restart_stream(self) -> None: ...

    def step(self, k: int, measured_m: float, adc_saturated: bool = False) -> Any: ...

    def service_learning(self) -> Any: ...


class SampleRing:
    """Fixed-size ring of per-sample columns: one writer (the loop), one reader (the node).

    The columns and the ``written`` count live in one flat buffer (``nbytes(size)`` bytes),
    so the same ring works in one process (a private buffer) and across two (a shared
    mapping: ``loop_process``). Lock-free with one writer: the writer stores every column of
    sample n, then publishes ``written = n + 1``; the reader takes ``written`` first and
    reads only below it (x86-64 keeps stores in program order, which this relies on across
    processes). A reader that falls more than ``size`` behind loses the oldest samples, and
    is told how many.
    """

    def __init__(self, size: int = 1 << 16, buffer: Any = None) -> None:
        self.size = size
        buf = memoryview(bytearray(self.nbytes(size)) if buffer is None else buffer)
        self.count = buf[:8].cast('q')     # ``written`` as a one-element view (the loop's)
        self.cols: dict[str, Any] = {}      # typed memoryviews, one per column
        offset = 8
        for f, t in RING_FIELDS.items():
            width = size * array(t).itemsize
            self.cols[f] = buf[offset:offset + width].cast(t)  # type: ignore[call-overload]
            offset += width

    @staticmethod
    def nbytes(size: int) -> int:
        return 8 + sum(size * array(t).itemsize for t in RING_FIELDS.values())

    @property
    def written(self) -> int:
        return self.count[0]

    @written.setter
    def written(self, n: int) -> None:
        self.count[0] = n

    def read(self, start: int, max_count: int) -> 'tuple[int, int, dict[str, array[Any]]]':
        """Columns of samples [first, first + n) with first >= start, as typed arrays (a
        copy); returns (first, lost, columns): ``lost`` samples between ``start`` and
        ``first`` were overwritten."""
        written = self.written
        end = min(written, start + max_count)
        first = max(start, written - self.size + 1)
        if end <= first:
            return first, first - start, {f: array(t) for f, t in RING_FIELDS.items()}
        out = {}
        size = self.size
        a, b = first % size, end % size
        for f, col in self.cols.items():
            arr = array(RING_FIELDS[f])
            if a < b:
                arr.frombytes(col[a:b].cast('B'))
            else:
                arr.frombytes(col[a:].cast('B'))
                arr.frombytes(col[:b].cast('B'))
            out[f] = arr
        # the writer may have lapped us while we copied: drop what it overwrote
        overrun = self.written - size + 1 - first
        if overrun > 0:
            out = {f: v[overrun:] for f, v in out.items()}
            first += overrun
        return first, first - start, out


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library('c')
    try:
        return ctypes.CDLL(name, use_errno=True) if name else None
    except OSError:
        return None


def request_realtime(priority: int, lock_memory: bool) -> list[str]:
    """Ask for SCHED_FIFO (this thread), 1 ns timer slack and locked memory; return one
    line per item saying what the system granted."""
    report = []
    libc = _libc()
    if libc is not None and libc.prctl(29, 1, 0, 0, 0) == 0:     # PR_SET_TIMERSLACK, 1 ns
        report.append('timer slack 1 ns')
    else:
        report.append('timer slack: default (prctl failed)')
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            report.append(f'SCHED_FIFO priority {priority}')
        except (PermissionError, OSError) as exc:
            report.append(f'SCHED_FIFO refused ({exc.strerror or exc}): running as '
                          'SCHED_OTHER; give the process CAP_SYS_NICE or an rtprio limit')
    else:
        report.append('SCHED_OTHER (fast_loop.priority 0)')
    if lock_memory:
        ok = libc is not None and libc.mlockall(3) == 0                 # MCL_CURRENT|FUTURE
        report.append('memory locked' if ok else
                      f'mlockall refused (errno {ctypes.get_errno()}): memory may page out')
    return report


def pin_to_cpu(cpu: int) -> str:
    """Run the calling thread on ``cpu`` only (-1: leave it); one line saying what was
    granted."""
    if cpu < 0:
        return 'CPU: any (fast_loop.cpu -1)'
    try:
        os.sched_setaffinity(0, {cpu})
    except (OSError, ValueError) as exc:
        return f'CPU {cpu} refused ({exc}): running on any CPU'
    return f'pinned to CPU {cpu}'


def keep_off_cpu(cpu: int) -> str:
    """Keep every thread of this process (the node's executor, rclpy's and the
    middleware's threads) off ``cpu``, where the machine has another; what was done."""
    if cpu < 0:
        return ''
    others = set(os.sched_getaffinity(0)) - {cpu}
    if not others:
        return f'the node shares CPU {cpu} with the loop (no other CPU allowed)'
    moved = 0
    for tid in os.listdir('/proc/self/task'):
        try:
            os.sched_setaffinity(int(tid), others)
            moved += 1
        except OSError:
            pass
    return f'{moved} node threads kept off CPU {cpu}'


class FastLoop:
    """read -> control -> write at ``rate_hz`` in a thread of its own (module docstring)."""

    def __init__(self, core: DriverCore | Sequence[DriverCore],
                 controller: Controller | Sequence[Controller], rate_hz: float,
                 ring: SampleRing | Sequence[SampleRing] | None = None, spin_s: float = 10e-6,
                 priority: int = 0, lock_memory: bool = False,
                 gil_switch_interval_s: float = 20e-6,
                 clock: Callable[[], float] = time.monotonic,
                 axes: Sequence[str] = ()) -> None:
        """One axis: a core, a controller and a ring. A stage: a sequence of each, one per
        axis in the order of ``axes`` (their names, for the fault reasons)."""
        self.cores = list(core) if isinstance(core, Sequence) else [core]
        self.controllers = list(controller) if isinstance(controller, Sequence) \
            else [controller]
        n = len(self.cores)
        if isinstance(ring, SampleRing):
            ring = [ring]
        self.rings = list(ring) if ring is not None else [SampleRing() for _ in range(n)]
        self.axes = tuple(axes) or tuple(f'axis{i}' for i in range(n))
        if not len(self.controllers) == len(self.rings) == len(self.axes) == n >= 1:
            raise ValueError(f'{n} cores, {len(self.controllers)} controllers, '
                             f'{len(self.rings)} rings for axes {list(self.axes)}')
        self.core, self.controller, self.ring = self.cores[0], self.controllers[0], self.rings[0]
        self.period_s = 1.0 / rate_hz
        self.spin_s = spin_s
        self.priority, self.lock_memory = priority, lock_memory
        self.gil_switch_interval_s = gil_switch_interval_s
        self.clock = clock
        self.schedule: PeriodicSchedule | None = None
        # the learning periods each axis finished (``learning_reports``: the first axis')
        self.axis_learning_reports: list[deque[Any]] = [deque(maxlen=1000) for _ in range(n)]
        self.learning_reports = self.axis_learning_reports[0]
        self.realtime_report: list[str] = []
        self.exceptions = 0
        self.lateness_max_s = 0.0        # with a lateness histogram only (run_here)
        self.k = 0
        self.deadline = math.inf         # monotonic time of the next tick
        self.load: LoopLoad | None = None    # the loop's CPU share (run_here)
        self.refusal = ''                    # why the rate did not fit ('' : it fits)
        # refuse a rate that does not fit (stop at the first load window); False: report it
        # in ``overloaded`` and go on (a SCHED_OTHER loop the kernel never throttles, whose
        # samples do not depend on its timing: the simulated stage of stage_wall_clock)
        self.enforce_fit = True
        # the first load window, the one that accepts or refuses the rate (a loop that
        # only reports its fit may take a shorter one: a stage started for every scan)
        self.calibration_s = CALIBRATION_S
        self.overloaded = ''                 # the last window's overload, or ''
        self.overruns = 0                    # ticks after which min_idle was slept anyway
        # one fault for the stage: every axis' driver core and controller hold one latch
        # (a fault anywhere is every axis' at once; one reset clears it for all)
        self.latch = share_one_latch(self._latch_parts())
        # per axis: core, controller, ring, this tick's reading and record
        self._io = [_AxisIO(c, ctl, r, q) for c, ctl, r, q in zip(
            self.cores, self.controllers, self.rings, self.axis_learning_reports)]
        self.calibrated = threading.Event()  # the first CPU-share window has closed
        # A plain flag, not a threading.Event: the loop process sets it from its SIGTERM
        # handler, and Event.set takes a lock that a second signal arriving inside the
        # first handler's set() then waits for forever (seen: a loop process hung with the
        # DAC at its last value after its parent died, instead of ramping to safe).
        self._stop_requested = False
        self._thread: threading.Thread | None = None
        self._old_switch = sys.getswitchinterval()

    # ------------------------------------------------------------ control from the node
    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError('the fast loop is already running')
        self._stop_requested = False
        sys.setswitchinterval(self.gil_switch_interval_s)
        ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(ready,),
                                        name='piezo-fast-loop', daemon=True)
        self._thread.start()
        ready.wait(2.0)
        self.calibrated.wait(2.0)
        if self.refusal:
            self.stop()
            raise RuntimeError(self.refusal)

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop after the tick in progress; the caller ramps the DAC afterwards."""
        self._stop_requested = True
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        sys.setswitchinterval(self._old_switch)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def missed(self, now_s: float) -> int:
        return self.schedule.missed(now_s) if self.schedule is not None else 0

    def load_figures(self) -> dict[str, float]:
        """The loop's CPU share and tick cost over its last window (``/diagnostics``)."""
        if self.load is None:
            return {}
        return dict(load_figures(self.load.share, self.load.share_max,
                                 self.load.tick_cost_mean_s, self.load.tick_cost_max_s),
                    overruns=self.overruns)

    def wait_quiet(self, budget_s: float) -> None:
        """Return when the loop has at least ``budget_s`` before its next tick (at once if
        it is not running). Why: rclpy's publish is C code that holds the GIL for 15-20 us;
        called right after a tick it cannot delay the next one."""
        if not self.running:
            return
        clock = self.clock
        t_end = clock() + 4 * self.period_s       # never wait for long
        while self.deadline - clock() < budget_s and clock() < t_end:
            time.sleep(0)                         # give the GIL to the loop's thread

    # ------------------------------------------------------------ the thread
    def _run(self, ready: threading.Event) -> None:
        self.realtime_report = request_realtime(self.priority, self.lock_memory)
        self.run_here(ready.set)

    def request_stop(self) -> None:
        """End ``run_here`` after the tick in progress (safe from a signal handler: one
        assignment, no lock)."""
        self._stop_requested = True

    def run_here(self, on_ready: Callable[[], None] = lambda: None,
                 on_idle: Callable[[float], None] | None = None,
                 lateness_hist: Any = None,
                 on_calibrated: Callable[[str], None] | None = None) -> None:
        """The loop, in the calling thread, until ``request_stop``. ``on_idle(budget_s)`` is
        called after every tick with the time left before the next deadline (the loop
        process answers its node there; it must return well within ``budget_s``).
        ``lateness_hist``: integer bins of ``LATENESS_BIN_S`` (the last one: beyond), one
        count per tick: percentiles over the whole run at O(1) per tick.
        ``on_calibrated(refusal)``: once, after the first ``loop_load.CALIBRATION_S``, with
        '' if the rate fits (the loop goes on) or why not (the loop stops)."""
        period = self.period_s
        clock, sleep = self.clock, time.sleep
        spin = self.spin_s
        first = clock() + period
        self.schedule = sched = PeriodicSchedule(period, first)
        period = sched.period_s
        deadline = self.deadline = first
        hist = lateness_hist
        last_bin = len(hist) - 1 if hist is not None else 0
        load = self.load = LoopLoad(period, spin, clock, calibration_s=self.calibration_s)
        min_idle = MIN_IDLE_SHARE * period
        self._restart_streams()
        ticks = 0
        cost_sum = cost_max = 0.0
        on_ready()
        while not self._stop_requested:
            wait = deadline - clock() - spin
            if wait > 0.0:
                sleep(wait)
            while clock() < deadline:
                pass
            now = clock()
            if sched.tick(now):           # False: less than half a period after the last
                if hist is not None:
                    late = now - deadline
                    b = int(late / LATENESS_BIN_S)
                    hist[b if b < last_bin else last_bin] += 1
                    self.lateness_max_s = max(self.lateness_max_s, late)
                try:
                    self._tick(now)
                except Exception as exc:  # noqa: BLE001 - the loop's boundary: never die
                    self._after_exception(exc, now)
            # the next grid point at least half a period after this tick: a late tick
            # skips grid points (counted as missed), it never bursts
            deadline = first + (math.floor((now - first) / period + 0.5) + 1) * period
            self.deadline = deadline
            done = clock()
            cost = done - now
            cost_sum += cost
            cost_max = max(cost_max, cost)
            ticks += 1
            if ticks & 31 == 0 and load.update(done, ticks, cost_sum, cost_max):
                cost_max = 0.0
                self._judge_load(load, on_calibrated)
            if on_idle is not None:
                on_idle(deadline - clock())
            # Never busy through a whole period: a real-time thread that keeps its CPU past
            # the kernel's budget is stopped for ~50 ms. A tick that overran (a loaded
            # machine: the tick costs 2-3 times more here with a busy neighbour) sleeps
            # min_idle all the same and gives up the grid points it overran (counted as
            # missed), so the loop's CPU share stays below 1 - min_idle / period.
            if deadline - clock() < min_idle:
                deadline = self._overrun(min_idle, first)

    def _restart_streams(self) -> None:
        """Every axis' controller: this loop counts its samples from 0 (a restart on
        purpose, not a source that restarted behind the controller's back)."""
        for ctl in self.controllers:
            ctl.restart_stream()

    def _overrun(self, min_idle_s: float, first_s: float) -> float:
        """Sleep ``min_idle_s`` after a tick that overran; the next deadline (grid points
        passed meanwhile are given up: missed, never a burst)."""
        time.sleep(min_idle_s)
        self.overruns += 1
        after = self.clock()
        period = self.schedule.period_s if self.schedule is not None else self.period_s
        if after > self.deadline - self.spin_s:
            self.deadline = first_s + (math.floor((after - first_s) / period) + 1) * period
        return self.deadline

    def _judge_load(self, load: LoopLoad, on_calibrated: Callable[[str], None] | None) -> None:
        """A window of the loop's CPU share closed: the first one accepts or refuses the
        rate; later ones say whether the loop is overloaded (``overloaded``: reported, the
        loop itself keeps its idle share and skips ticks rather than being throttled)."""
        if load.windows == 1:
            self.refusal = load.start_refusal()
            if self.refusal and not self.enforce_fit:
                self.overloaded, self.refusal = self.refusal, ''
            if self.refusal:
                self._stop_requested = True
            if on_calibrated is not None:
                on_calibrated(self.refusal)
            self.calibrated.set()
            return
        self.overloaded = load.overload()

    def _after_exception(self, exc: Exception, now: float) -> None:
        """Fault latched (every axis ramps to its safe voltage), this tick's DAC writes
        still done: the ramp must not wait for a tick that works. The sample is recorded
        (NaN, fault flag) so every ring's index stays the controller's sample index."""
        self.exceptions += 1
        core = self.core
        if not core.fault:
            core.latch_fault(f'exception in the fast loop: {exc!r}')
        for i, c in enumerate(self.cores):
            try:
                c.write_command(now)
            except Exception:  # noqa: BLE001 - the DAC itself failed: its own counters say so
                pass
            a = self._io[i]
            if a.ring.written < self.k:
                a.sample = a.rec = None
                _record(a, now)

    def _tick(self, now: float) -> None:
        """Every axis' ADC read, then every axis' controller stepped on the same sample
        index, then every DAC written: the axes are sampled and driven together."""
        k = self.k
        self.k = k + 1                            # a failing step does not stall the index
        io = self._io
        for a in io:
            a.sample = a.core.read_sample()
        for a in io:
            s = a.sample
            rec = a.rec = a.ctl.step(k, s.position_m, s.saturated) if s is not None else \
                a.ctl.step(k, math.nan, False)    # rejected reading: the loop holds y
            if rec is not None:
                a.core.on_command(rec.voltage_v, now)
        for a in io:
            a.core.write_command(now)
        for a in io:
            _record(a, now)
            report = a.ctl.service_learning()
            if report is not None:
                a.learning_reports.append(report)

    def _latch_parts(self) -> list[tuple[Any, str]]:
        """Each axis' core and controller with the names a stage reason gives them
        ("driver: ..." on one axis, "axis x: driver: ..." on several)."""
        parts: list[tuple[Any, str]] = []
        for axis, core, ctl in zip(self.axes, self.cores, self.controllers):
            prefix = f'axis {axis}: ' if len(self.cores) > 1 else ''
            parts += [(core, f'{prefix}driver'), (ctl, f'{prefix}compensation')]
        return parts


class _AxisIO:
    """One axis of the loop: its core, controller and ring, and this tick's reading and
    step record (slots: the tick reads and writes them per axis without a dict)."""

    __slots__ = ('core', 'ctl', 'ring', 'sample', 'rec', 'learning_reports', 'cols', 'count',
                 'size')

    def __init__(self, core: Any, ctl: Any, ring: SampleRing, reports: deque[Any]) -> None:
        self.core, self.ctl, self.ring = core, ctl, ring
        # the ring's columns in RING_FIELDS order and its count, for ``_record``
        self.cols = tuple(ring.cols[f] for f in RING_FIELDS)
        self.count, self.size = ring.count, ring.size
        self.sample: Any = None
        self.rec: Any = None
        self.learning_reports = reports


def _record(a: _AxisIO, now: float) -> None:
    """Axis ``a``'s sample into its ring: this tick's reading (None: rejected, NaN
    recorded) and step record (None: no step). The columns come unpacked from a tuple
    made once (``_AxisIO.cols``): twelve dict lookups a tick per axis were a third of it."""
    core, s, rec, count = a.core, a.sample, a.rec, a.count
    n = count[0]
    i = n % a.size
    t, pos, adc, sat, volt, ref, err, learned, pi_out, notch_out, run_id, flags = a.cols
    t[i] = now
    if s is not None:
        pos[i] = s.position_m
        adc[i] = s.adc_v
        sat[i] = 1 if s.saturated else 0
    else:
        pos[i] = adc[i] = math.nan
        sat[i] = 0
    lim = core.limiter
    volt[i] = lim.last_v if lim is not None else math.nan
    fault = FAULT if core.latch.reason else 0
    if rec is not None:
        ref[i] = rec.reference_m
        err[i] = rec.error_m
        learned[i] = rec.learned_m
        pi_out[i] = rec.pi_output_m
        notch_out[i] = rec.notch_output_m
        run_id[i] = rec.run_id
        flags[i] = rec.flags() | fault
    else:
        ref[i] = err[i] = learned[i] = pi_out[i] = notch_out[i] = math.nan
        flags[i] = fault
    count[0] = n + 1                     # published last: the reader reads below it
