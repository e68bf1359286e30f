"""Where a stage's fast loop runs, and how the stage node's operations reach it there.

``StageLoopHost`` (``stage_host``) owns the loop's life with the drivers; one of these three
owns the loop itself and carries the stage node's operations (``StageRunner``:
``start_prepared``, ``set_setpoint_vector``, ``latch_fault``, ``reset_fault``,
``fault_reason``) to it:

- :class:`StageHere`: no loop runs; the operations act on the stage node's own
  ``StageLoop`` at once (what the loops do next is stepped by nobody until a loop starts).
- :class:`StageInThread` (``fast_loop.process: false``): a ``FastLoop`` in a thread of this
  process; the same operations, each carried out between two ticks (``LoopThread.call``,
  stage setpoints ``post``ed: the latest wins).
- :class:`StageInProcess` (``fast_loop.process: true``, hardware.yaml): one loop process
  carrying every axis; the operations are typed requests (``StartStageRun``,
  ``LatchStageFault``, ``ResetStageFault``), the stage setpoint a seqlock write, and the
  stage's fault reason comes back in the loop process's events.

The two loops hand the drivers and the axis nodes their stand-ins at start and the real
cores and loops back at stop (``stop``).
"""

from collections.abc import Callable
from typing import Any

from piezo_compensation.core.stage_loop import first_own_reason

from .fast_loop import FastLoop, SampleRing, keep_off_cpu
from .loop_process import LoopOptions, LoopProcess, reopen_in_node
from .loop_requests import (
    FaultLatched,
    LatchStageFault,
    LoopProcessError,
    LoopWarning,
    ResetStageFault,
    StartStageRun,
)
from .loop_standins import RemoteControlLoop, RemoteDriverCore
from .loop_thread import LoopThread, LoopThreadError


class StageHere:
    """The stage node's ``StageLoop`` itself: the operations at once, in the caller's
    thread (``call`` and ``post`` are the places' one difference)."""

    where = 'here'

    def __init__(self, host: Any) -> None:
        self.host, self.node = host, host.stage_node

    def call(self, fn: Callable[[], Any]) -> Any:
        return fn()

    def post(self, fn: Callable[[], Any]) -> None:
        fn()

    def start_prepared(self, run: Any, prepared: Any, lead: int) -> int:
        stage = self.node.stage
        return int(self.call(lambda: stage.start_prepared(run, prepared, lead)))

    def set_setpoint_vector(self, positions_m: list[float]) -> None:
        stage, node = self.node.stage, self.node
        self.post(lambda: node.note_setpoint_refusal(stage.set_setpoint_vector(positions_m)))

    def latch_fault(self, axis: str, reason: str) -> None:
        stage = self.node.stage
        self.call(lambda: stage.latch_fault(axis, reason))

    def reset_fault(self) -> str:
        reason = self.fault_reason()
        self.call(self.node.stage.reset_fault)
        return reason

    def fault_reason(self) -> str:
        return str(self.node.stage.fault_reason)     # the stage's one latch


class StageInThread(StageHere):
    """A ``FastLoop`` over every axis in a thread of this process (module docstring);
    RuntimeError with why if it does not start."""

    where = 'in a thread of this process'

    def __init__(self, host: Any, values: dict[str, Any], rate_hz: float) -> None:
        super().__init__(host)
        cores = [d.core for d in host.drivers]
        loops = self.node.stage.loops
        fast = FastLoop(cores, loops, rate_hz, ring=[SampleRing() for _ in host.axes],
                        spin_s=float(values['fast_loop.spin_us']) * 1e-6,
                        gil_switch_interval_s=float(
                            values['fast_loop.gil_switch_interval_us']) * 1e-6,
                        axes=host.axes)
        # a simulated stage advances one sample per tick (its plant is in the tick: two axes
        # near 50 us here): a rate beyond what fits delays it, never changes its samples
        fast.enforce_fit = not all(c.backend.paced_by_writes for c in cores)
        try:
            self.thread = LoopThread(fast, int(values['fast_loop.priority']),
                                     bool(values['fast_loop.lock_memory']))
        except LoopThreadError as exc:
            raise RuntimeError(f'the stage loop did not start: {exc}') from None
        self.fast = fast
        for node, loop in zip(self.node.axis_nodes, loops):
            node.use_loop(LoopInThread(loop, between_ticks=self.call))
        if not fast.enforce_fit:
            fast.realtime_report.append('a simulated stage paced by the loop: its rate is '
                                        'not refused, its missed ticks are counted')

    @property
    def running(self) -> bool:
        return self.thread.alive

    def call(self, fn: Callable[[], Any]) -> Any:
        """``fn()`` between two ticks of the loop's thread if it runs, else here."""
        if not self.thread.alive:
            return fn()
        try:
            return self.thread.call(fn)
        except LoopThreadError as exc:
            raise ValueError(f'the stage loop: {exc}') from None

    def post(self, fn: Callable[[], Any]) -> None:
        if self.thread.alive:
            self.thread.post(fn)
        else:
            fn()

    def poll(self) -> bool:
        """Nothing to read back; True: the loop goes on (a thread does not die alone)."""
        return True

    def stop(self) -> None:
        """The loop stopped after its tick; every axis node back on its own loop."""
        self.thread.stop()
        for node, loop in zip(self.node.axis_nodes, self.node.stage.loops):
            node.use_loop(loop)


class StageInProcess:
    """One loop process carrying every axis (module docstring); RuntimeError with why if
    it does not start (the devices then back in this process, unchanged)."""

    def __init__(self, host: Any, values: dict[str, Any], rate_hz: float) -> None:
        self.host, self.node = host, host.stage_node
        cores = [d.core for d in host.drivers]
        loops = list(self.node.stage.loops)
        cpu = int(values['fast_loop.cpu'])
        try:
            proc = LoopProcess(cores, loops, LoopOptions(
                rate_hz, float(values['fast_loop.spin_us']) * 1e-6,
                int(values['fast_loop.priority']), bool(values['fast_loop.lock_memory']),
                cpu=cpu), axes=host.axes)
        except RuntimeError as exc:
            for c in cores:
                c.backend.open()
            raise RuntimeError(f'the stage loop process did not start: {exc}') from None
        kept_off = keep_off_cpu(cpu)
        if kept_off:
            proc.realtime_report.append(kept_off)
        self.proc = self.fast = proc
        self.where = f'in loop process {proc.proc.pid}'
        self._local = cores                       # ours, if it dies without handing back
        self._reasons: dict[tuple[int, str], str] = {}   # (axis, source) -> why, from events
        for i, (driver, node) in enumerate(zip(host.drivers, self.node.axis_nodes)):
            driver.core = RemoteDriverCore(proc, cores[i], i)
            node.use_loop(RemoteControlLoop(proc, loops[i], i))

    @property
    def running(self) -> bool:
        return self.proc.running

    # ------------------------------------------------------------ the stage's operations
    def start_prepared(self, run: Any, prepared: Any, lead: int) -> int:
        return int(self.proc.call(StartStageRun(run, prepared, lead), timeout_s=10.0))

    def set_setpoint_vector(self, positions_m: list[float]) -> None:
        self.proc.set_stage_setpoint(positions_m)     # a refusal comes back as an event

    def latch_fault(self, axis: str, reason: str) -> None:
        try:
            self.proc.call(LatchStageFault(axis, reason))
        except LoopProcessError as exc:
            self.node.get_logger().error(f'stage fault not latched: {exc}')

    def reset_fault(self) -> str:
        try:
            reason = str(self.proc.call(ResetStageFault()))
        except LoopProcessError as exc:
            return f'(reset not answered: {exc})'
        self._reasons.clear()
        return reason

    def fault_reason(self) -> str:
        """From the status blocks (latched or not) and the events (why)."""
        n = len(self.host.axes)
        if not any(self.proc.status('driver_fault', i) > 0.0 or
                   self.proc.status('loop_fault', i) > 0.0 for i in range(n)):
            return ''
        reasons = [self._reasons.get((i, 'compensation')) or
                   self._reasons.get((i, 'driver'), '') for i in range(n)]
        return first_own_reason(self.host.axes, reasons) or '(reason not yet reported)'

    # ------------------------------------------------------------ the loop's life
    def poll(self) -> bool:
        """The loop process's events read (fault reasons kept for ``fault_reason``, which the
        stage node logs once a fault; warnings logged); False if it ended without being
        stopped."""
        log = self.node.get_logger()
        for ev in self.proc.poll_events():
            axis = self.host.axes[ev.axis]
            if isinstance(ev, FaultLatched):     # logged once, by the stage node
                self._reasons[(ev.axis, ev.source)] = ev.reason
            elif isinstance(ev, LoopWarning):
                if ev.text.startswith('stage setpoint refused'):
                    self.node.note_setpoint_refusal(ev.text)
                else:
                    log.warn(f'loop process, axis {axis}: {ev.text}',
                             throttle_duration_sec=1.0)
        return self.proc.running or self.proc.stopped

    def stop(self) -> None:
        """Stop it (it ramps every axis to its safe voltage and hands back), or take back
        after it died; every driver and axis node back on its own core and loop."""
        self.proc.stop()
        self.poll()
        self._take_back()

    def _take_back(self) -> None:
        """Every axis' core and loop back from the loop process; if it died without handing
        back, our own copies, each DAC read back, and the stage's fault latched."""
        proc, stage = self.proc, self.node.stage
        if proc.returned_axes is not None:
            pairs = proc.returned_axes
        else:
            why = f'the loop process ended without handing back (exit {proc.proc.returncode})'
            pairs = list(zip(self._local, stage.loops))
            for core, loop in pairs:
                core.latch_fault(why)
                loop.latch_fault(why)
            self.node.get_logger().error(f'stage fault latched: {why}')
        for i, (core, loop) in enumerate(pairs):
            driver = self.host.drivers[i]
            why = reopen_in_node(core, died=proc.returned_axes is None)
            if why:
                driver.get_logger().error(why)
            driver.core = core
            stage.loops[i] = loop
            self.node.axis_nodes[i].use_loop(loop)
        self._local = []


class LoopInThread:
    """An axis node's ``ControlLoop`` while the stage loop steps it in a thread: what changes
    the run or the fault (a trajectory started or stopped, new settings, a fault latched or
    reset) is carried out between two ticks (``LoopThread.call``), so a run starts on the
    sample the node answers with; everything else (reads, the setpoint: one assignment)
    goes straight to the loop. Why: a run queued from the executor while the loop steps
    could start a few samples after the index it was given (seen: 3 of 18 000 samples of an
    identification run missing from the bag)."""

    BETWEEN_TICKS = frozenset({'start_trajectory', 'start_prepared', 'stop_trajectory',
                               'request', 'latch_fault', 'reset_fault'})

    def __init__(self, loop: Any, between_ticks: Callable[[Callable[[], Any]], Any]) -> None:
        self._loop, self._between_ticks = loop, between_ticks     # StageInThread.call

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._loop, name)
        if name not in self.BETWEEN_TICKS:
            return attr
        call = self._between_ticks
        return lambda *args, **kwargs: call(lambda: attr(*args, **kwargs))
