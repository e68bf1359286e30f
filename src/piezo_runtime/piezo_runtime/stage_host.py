"""The fast loop of a stage of several axes on hardware: one loop, every axis' driver.

What ``run_hardware --axes x,y`` composes: one lifecycle driver node per axis
(``/stage/<axis>/driver``: its device channel, limits, safe state), the stage node with its
axis compensation nodes (``piezo_compensation.stage_node``), and this host, which runs one
:class:`FastLoop` over every axis' driver core and controller: each tick reads every ADC,
steps every axis' ``ControlLoop`` on one sample index and writes every DAC. Each driver is
given an :class:`AxisLoopHost` (what a driver node asks of its fast loop,
``piezo_stage_driver.loop_host``); the loop starts once every axis' driver is active and
stops when any is deactivated (every axis then ramps to its safe voltage: the stage runs
with all its axes or not at all).

Where the loop runs (``fast_loop.process``, as for one axis):

- ``true`` (hardware.yaml): in one loop process of its own (``loop_process``, its own GIL,
  SCHED_FIFO where granted) carrying every axis. The drivers and the axis nodes hold
  stand-ins meanwhile (``RemoteDriverCore`` / ``RemoteControlLoop`` of their axis); the stage's
  requests are typed (``StartStageRun``, ``LatchStageFault``, ``ResetStageFault``), and a stage
  setpoint crosses in a seqlock slot (``SeqlockVector``): the loop takes a whole vector or
  none. The loop process hands every core and loop back, in the state they reached, when it
  stops; if it dies, the drivers take their devices back and ramp to the safe voltage.
- ``false``: in a thread of this process, sharing the GIL with the executor
  (``loop_thread``); the stage's operations run there between two ticks.

Topics: every axis' driver publishes its ``displacement`` batches and every axis' node its
``command_voltage`` / ``controller_state`` batches (``batch_publisher``), all on the loop's
one sample index; the stage node's ``state_batch`` carries every axis' samples together.
"""

import time
from array import array
from collections.abc import Callable, Sequence
from typing import Any

from piezo_compensation.core.stage_loop import first_own_reason
from piezo_interfaces.msg import StageStateBatch
from piezo_stage_driver import backends
from piezo_stage_driver.driver_core import ACTIVE
from piezo_stage_driver.loop_host import LoopHost

from .batch_publisher import BatchPublisher, BatchTopics
from .fast_loop import FastLoop, SampleRing, keep_off_cpu
from .loop_process import LoopOptions, LoopProcess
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

STAGE_BATCH_S = 0.005             # state_batch: every axis' samples, in messages of 5 ms


class StageLoopHost:
    """One fast loop for ``drivers`` (one per axis, in ``stage_node.axes`` order) and the
    stage node's loops; attaches itself to both (module docstring). The stage node's
    ``StageRunner``."""

    def __init__(self, stage_node: Any, drivers: Sequence[Any]) -> None:
        self.stage_node = stage_node
        self.drivers = list(drivers)
        self.axes = tuple(stage_node.axes)
        if len(self.drivers) != len(self.axes):
            raise ValueError(f'{len(self.drivers)} drivers for axes {list(self.axes)}')
        self.hosts = [AxisLoopHost(self, i) for i in range(len(self.axes))]
        self.fast: FastLoop | LoopProcess | None = None
        self.thread: LoopThread | None = None
        self.proc: LoopProcess | None = None
        self._local: list[Any] = []                # the cores handed to the loop process
        self._reasons: dict[tuple[int, str], str] = {}   # loop process: (axis, source) -> why
        self._active: list[dict[str, Any] | None] = [None] * len(self.axes)
        self._topics: list[BatchTopics | None] = [None] * len(self.axes)
        self._batches: list[BatchPublisher] = []
        self._stage_batch: StageBatch | None = None
        self._timer: Any = None
        self._pub_stage = stage_node.pub_batch        # the stage's state_batch
        for driver, host in zip(self.drivers, self.hosts):
            driver.attach_runtime(host)
        stage_node.attach_runner(self)

    # ------------------------------------------------------------ what the stage node asks
    @property
    def running(self) -> bool:
        if self.proc is not None:
            return self.proc.running
        return self.thread is not None and self.thread.alive

    def _call(self, fn: Callable[[], Any]) -> Any:
        """``fn()`` between two ticks of the loop's thread if it runs, else here."""
        thread = self.thread
        if thread is None or not thread.alive:
            return fn()
        try:
            return thread.call(fn)
        except LoopThreadError as exc:
            raise ValueError(f'the stage loop: {exc}') from None

    def start_prepared(self, run: Any, prepared: Any, lead: int) -> int:
        if self.proc is not None and self.proc.running:
            return int(self.proc.call(StartStageRun(run, prepared, lead), timeout_s=10.0))
        stage = self.stage_node.stage
        return int(self._call(lambda: stage.start_prepared(run, prepared, lead)))

    def set_setpoint_vector(self, positions_m: list[float]) -> None:
        if self.proc is not None and self.proc.running:
            self.proc.set_stage_setpoint(positions_m)   # a refusal: a LoopWarning event
            return
        stage, node = self.stage_node.stage, self.stage_node
        thread = self.thread
        if thread is None or not thread.alive:
            node.note_setpoint_refusal(stage.set_setpoint_vector(positions_m))
        else:
            thread.post(lambda: node.note_setpoint_refusal(
                stage.set_setpoint_vector(positions_m)))

    def latch_fault(self, axis: str, reason: str) -> None:
        if self.proc is not None and self.proc.running:
            try:
                self.proc.call(LatchStageFault(axis, reason))
            except LoopProcessError as exc:
                self.stage_node.get_logger().error(f'stage fault not latched: {exc}')
            return
        stage = self.stage_node.stage
        self._call(lambda: stage.latch_fault(axis, reason))

    def reset_fault(self) -> str:
        if self.proc is not None and self.proc.running:
            try:
                reason = str(self.proc.call(ResetStageFault()))
            except LoopProcessError as exc:
                return f'(reset not answered: {exc})'
            self._reasons.clear()
            return reason
        reason = self.fault_reason()
        self._call(self.stage_node.stage.reset_fault)
        return reason

    def fault_reason(self) -> str:
        """The stage's fault named by the first axis whose own reason is latched."""
        if self.proc is not None and self.proc.running:
            latched = [self.proc.status('driver_fault', i) > 0.0 or
                       self.proc.status('loop_fault', i) > 0.0 for i in range(len(self.axes))]
            if not any(latched):
                return ''
            reasons = [self._reasons.get((i, 'compensation')) or
                       self._reasons.get((i, 'driver'), '') for i in range(len(self.axes))]
            return first_own_reason(self.axes, reasons) or '(reason not yet reported)'
        return first_own_reason(self.axes, [loop.fault_reason
                                            for loop in self.stage_node.stage.loops])

    # ------------------------------------------------------------ what the drivers ask
    def axis_start(self, i: int, values: dict[str, Any]) -> str:
        """Driver ``i`` is active: the loop starts once every driver is; '' or why not."""
        self._active[i] = values
        log = self.drivers[i].get_logger()
        waiting = [a for a, v in zip(self.axes, self._active) if v is None]
        if waiting:
            log.info(f'axis {self.axes[i]} active: the stage loop starts once the drivers of '
                     f'{", ".join(waiting)} are active too')
            return ''
        why = self._start(values)
        if why:
            self._active[i] = None
        return why

    def _start(self, values: dict[str, Any]) -> str:
        cores = [d.core for d in self.drivers]
        rates = {c.cfg.rate_hz for c in cores}
        if len(rates) != 1:
            return f'every axis of a stage runs at one rate: the drivers have {sorted(rates)} Hz'
        rate = rates.pop()
        why, where = (self._start_process(values, rate) if values['fast_loop.process']
                      else self._start_thread(values, rate))
        if why:
            return why
        self._start_batches(values, rate, where)
        return ''

    def _start_thread(self, values: dict[str, Any], rate: float) -> tuple[str, str]:
        cores = [d.core for d in self.drivers]
        stage = self.stage_node.stage
        fast = FastLoop(cores, stage.loops, rate, ring=[SampleRing() for _ in self.axes],
                        spin_s=float(values['fast_loop.spin_us']) * 1e-6,
                        gil_switch_interval_s=float(
                            values['fast_loop.gil_switch_interval_us']) * 1e-6,
                        axes=self.axes)
        # a simulated stage advances one sample per tick (its plant is in the tick: two axes
        # near 50 us here): a rate beyond what fits delays it, never changes its samples
        fast.enforce_fit = not all(c.backend.paced_by_writes for c in cores)
        try:
            self.thread = LoopThread(fast, int(values['fast_loop.priority']),
                                     bool(values['fast_loop.lock_memory']))
        except LoopThreadError as exc:
            return f'the stage loop did not start: {exc}', ''
        self.fast = fast
        for node, loop in zip(self.stage_node.axis_nodes, stage.loops):
            node.use_loop(LoopInThread(loop, between_ticks=self._call))
        if not fast.enforce_fit:
            fast.realtime_report.append('a simulated stage paced by the loop: its rate is '
                                        'not refused, its missed ticks are counted')
        return '', 'in a thread of this process'

    def _start_process(self, values: dict[str, Any], rate: float) -> tuple[str, str]:
        cores = [d.core for d in self.drivers]
        loops = list(self.stage_node.stage.loops)
        cpu = int(values['fast_loop.cpu'])
        try:
            proc = LoopProcess(cores, loops, LoopOptions(
                rate, float(values['fast_loop.spin_us']) * 1e-6,
                int(values['fast_loop.priority']), bool(values['fast_loop.lock_memory']),
                cpu=cpu), axes=self.axes)
        except RuntimeError as exc:
            for c in cores:
                c.backend.open()                 # back to this process, unchanged
            return f'the stage loop process did not start: {exc}', ''
        kept_off = keep_off_cpu(cpu)
        if kept_off:
            proc.realtime_report.append(kept_off)
        self.proc = self.fast = proc
        self._local = cores
        self._reasons.clear()
        for i, (driver, node) in enumerate(zip(self.drivers, self.stage_node.axis_nodes)):
            driver.core = RemoteDriverCore(proc, cores[i], i)
            node.use_loop(RemoteControlLoop(proc, loops[i], i))
        return '', f'in loop process {proc.proc.pid}'

    def _start_batches(self, values: dict[str, Any], rate: float, where: str) -> None:
        fast = self.fast
        assert fast is not None
        ts = 1.0 / rate
        every = max(1, round(rate / float(values['batch.per_sample_rate_hz'])))
        per_batch = max(1, round(rate / float(values['batch.rate_hz'])))
        quiet_s = min(40e-6, 0.4 * ts)       # a publish holds the GIL: between two ticks
        self._batches = []
        for i, (driver, node) in enumerate(zip(self.drivers, self.stage_node.axis_nodes)):
            if self._topics[i] is None:      # made once: a restarted loop keeps its writers
                self._topics[i] = BatchTopics(driver, driver.displacement_publisher, node)
            topics = self._topics[i]
            assert topics is not None
            self._batches.append(BatchPublisher(
                driver, topics, fast.rings[i], ts, every,
                before_publish=lambda: fast.wait_quiet(quiet_s),
                fault_reason=self.stage_node.stage_fault_reason, samples_per_batch=per_batch))
        self._stage_batch = StageBatch(fast.rings, self.axes, ts,
                                       max(1, round(STAGE_BATCH_S * rate)))
        node = self.drivers[0]
        self._timer = node.create_timer(1.0 / float(values['batch.rate_hz']), self.publish,
                                        clock=node.steady_clock)
        self.stage_node.get_logger().info(
            f'stage loop at {rate:g} Hz for axes {", ".join(self.axes)} {where} (every '
            f'ADC -> every controller -> every DAC on one tick); '
            + '; '.join(fast.realtime_report))

    def axis_stop(self, i: int) -> None:
        """Driver ``i`` stops (deactivate, cleanup, exit): the loop stops before its ramp;
        every other active axis ramps to its safe voltage now."""
        self._active[i] = None
        fast = self.fast
        if fast is None:
            return
        if self.proc is not None:
            self.proc.stop()                     # it ramps every axis, then hands back
            self._log_events()
            self._take_back(self.proc)
        elif self.thread is not None:
            self.thread.stop()
            self.thread = None
            for node, loop in zip(self.stage_node.axis_nodes, self.stage_node.stage.loops):
                node.use_loop(loop)
        self.publish(final=True)
        self._stop_timer()
        for j, driver in enumerate(self.drivers):
            core = driver.core
            if j != i and core is not None and core.state == ACTIVE:
                core.ramp_to_safe()
        k, missed = fast.k, fast.missed(time.monotonic())
        lost = sum(b.lost for b in self._batches)
        self.fast = None
        self.stage_node.get_logger().warn(
            f'stage loop stopped (axis {self.axes[i]} stopped) after {k} samples, '
            f'{missed} grid points missed ({100.0 * missed / max(1, k + missed):.2f} %), '
            f'{lost} samples lost from the batches; the other axes ramped to their safe '
            'voltage and resume when every axis is active again')

    def _stop_timer(self) -> None:
        if self._timer is not None:
            self.drivers[0].destroy_timer(self._timer)
            self._timer = None

    def _take_back(self, proc: LoopProcess) -> None:
        """Every axis' core and loop back from the loop process (which ramped them to the
        safe voltage); if it died without handing back, our own copies, each DAC read back,
        and the stage's fault latched."""
        stage = self.stage_node.stage
        if proc.returned_axes is not None:
            pairs = proc.returned_axes
        else:
            why = f'the loop process ended without handing back (exit {proc.proc.returncode})'
            pairs = list(zip(self._local, stage.loops))
            for core, loop in pairs:
                core.latch_fault(why)
                loop.latch_fault(why)
            self.stage_node.get_logger().error(f'stage fault latched: {why}')
        for i, (core, loop) in enumerate(pairs):
            driver = self.drivers[i]
            try:
                core.backend.open()
                if proc.returned_axes is None:
                    held = core.backend.read_back_voltage()
                    if held is not None and held == held and core.limiter is not None:
                        core.limiter.last_v = held * core.cfg.amplifier_gain
            except (backends.BackendError, OSError) as exc:
                core.latch_fault(f'device not reopened after the loop process: {exc}')
                driver.get_logger().error(core.fault_reason)
            driver.core = core
            stage.loops[i] = loop
            self.stage_node.axis_nodes[i].use_loop(loop)
        self.proc, self._local = None, []

    # ------------------------------------------------------------ on the executor
    def _log_events(self) -> None:
        proc = self.proc
        if proc is None:
            return
        log = self.stage_node.get_logger()
        for ev in proc.poll_events():
            axis = self.axes[ev.axis]
            if isinstance(ev, FaultLatched):
                self._reasons[(ev.axis, ev.source)] = ev.reason
                if not ev.reason.startswith('axis '):    # the cause; the others spread it
                    log.error(f'stage fault: axis {axis}: {ev.source}: {ev.reason} (in the '
                              'loop process); every axis ramps to its safe voltage, call '
                              '~/reset_fault to resume')
            elif isinstance(ev, LoopWarning):
                if ev.text.startswith('stage setpoint refused'):
                    self.stage_node.note_setpoint_refusal(ev.text)
                else:
                    log.warn(f'loop process, axis {axis}: {ev.text}',
                             throttle_duration_sec=1.0)

    def _loop_process_died(self) -> None:
        """The loop process ended by itself (killed, crashed): every driver takes its device
        back and ramps from what its DAC holds to the safe voltage now; the drivers stay
        active without a loop (deactivate -> activate starts a new one)."""
        proc = self.proc
        assert proc is not None
        log = self.stage_node.get_logger()
        log.error(f'the stage loop process {proc.proc.pid} ended unexpectedly (exit '
                  f'{proc.proc.returncode}): taking the devices back')
        proc.stop()
        self._take_back(proc)
        self.publish(final=True)
        self._stop_timer()
        self.fast = None
        for driver in self.drivers:
            core = driver.core
            if core is not None and core.limiter is not None and core.state == ACTIVE:
                core.ramp_to_safe()
        log.error('every axis ramped to its safe voltage; deactivate and activate a driver '
                  'to start a new loop, then ~/reset_fault')

    def publish(self, final: bool = False) -> None:
        proc = self.proc
        if proc is not None:
            self._log_events()
            if not proc.running and not proc.stopped:
                self._loop_process_died()
                return
        for b in self._batches:
            b.publish(final)
        fast = self.fast
        if self._stage_batch is not None and self._pub_stage.get_subscription_count():
            stamp = self.stage_node.get_clock().now().to_msg()
            for m in self._stage_batch.messages(final):
                m.header.stamp = stamp
                if fast is not None:
                    fast.wait_quiet(40e-6)
                self._pub_stage.publish(m)
        if fast is None:
            return
        for node, reports in zip(self.stage_node.axis_nodes, fast.axis_learning_reports):
            while reports:
                node.publish_learning_report(reports.popleft())

    def diagnostics(self) -> dict[str, Any]:
        fast = self.fast
        if fast is None or not self.running:
            return {}
        values: dict[str, Any] = dict(fast.load_figures())
        values.update(fast_loop=True, fast_loop_exceptions=fast.exceptions,
                      stage_axes=','.join(self.axes), realtime='; '.join(fast.realtime_report),
                      fast_loop_process=self.proc is not None)
        if self._batches:
            values.update(batch_samples_published=sum(b.published for b in self._batches),
                          batch_samples_lost=sum(b.lost for b in self._batches))
        return values


class LoopInThread:
    """An axis node's ``ControlLoop`` while the stage loop steps it: what changes the run or
    the fault (a trajectory started or stopped, new settings, a fault latched or reset) is
    carried out between two ticks (``LoopThread.call``), so a run starts on the sample the
    node answers with; everything else (reads, the setpoint: one assignment) goes straight
    to the loop. Why: a run queued from the executor while the loop steps could start a few
    samples after the index it was given (seen: 3 of 18 000 samples of an identification
    run missing from the bag)."""

    BETWEEN_TICKS = frozenset({'start_trajectory', 'start_prepared', 'stop_trajectory',
                               'request', 'latch_fault', 'reset_fault'})

    def __init__(self, loop: Any, between_ticks: Callable[[Callable[[], Any]], Any]) -> None:
        self._loop, self._between_ticks = loop, between_ticks     # StageLoopHost.call

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._loop, name)
        if name not in self.BETWEEN_TICKS:
            return attr
        call = self._between_ticks
        return lambda *args, **kwargs: call(lambda: attr(*args, **kwargs))


class AxisLoopHost:
    """What axis ``i``'s driver node asks of its fast loop (``LoopHost``): the stage's."""

    def __init__(self, stage: StageLoopHost, i: int) -> None:
        self.stage, self.i = stage, i

    @property
    def running(self) -> bool:
        return self.stage.running

    @property
    def schedule(self) -> Any:
        fast = self.stage.fast
        return fast.schedule if fast is not None and self.stage.running else None

    def start(self, values: dict[str, Any]) -> str:
        return self.stage.axis_start(self.i, values)

    def stop(self) -> None:
        self.stage.axis_stop(self.i)

    def diagnostics(self) -> dict[str, Any]:
        return self.stage.diagnostics()


class StageBatch:
    """``state_batch`` messages from every axis' ring, ``n`` samples per axis each, all
    axes on the same sample indices (the loop writes every ring on every tick)."""

    def __init__(self, rings: Sequence[SampleRing], axes: Sequence[str], period_s: float,
                 n: int) -> None:
        self.rings, self.axes, self.period_s, self.n = list(rings), list(axes), period_s, n
        self.next = 0
        self.lost = 0

    def messages(self, final: bool = False) -> list[StageStateBatch]:
        out = []
        end = min(r.written for r in self.rings)
        while end - self.next >= self.n or (final and end > self.next):
            count = min(self.n, end - self.next)
            cols = []
            for r in self.rings:
                first, lost, c = r.read(self.next, count)
                if lost:                       # overwritten before it was read: skip ahead
                    self.lost += lost
                    self.next = first
                    break
                cols.append(c)
            else:
                out.append(self._message(cols, count))
                self.next += count
        return out

    def _message(self, cols: list[dict[str, array]], n: int) -> StageStateBatch:
        m = StageStateBatch()
        m.header.frame_id = 'stage'
        m.first_sample_index = self.next
        m.period_s = self.period_s
        m.axes = self.axes
        m.samples_per_axis = n
        run_id, ref, meas, err, volt, flags = (array('I'), array('d'), array('d'), array('d'),
                                               array('d'), array('B'))
        for c in cols:
            run_id.extend(c['run_id'])
            ref.extend(c['reference_m'])
            meas.extend(c['position_m'])
            err.extend(c['error_m'])
            volt.extend(c['voltage_v'])
            flags.extend(c['flags'])
        m.run_id, m.reference_m, m.measured_m = run_id, ref, meas
        m.error_m, m.voltage_v, m.flags = err, volt, flags
        return m


# What a driver node asks of its host, checked by mypy (as host.LOOP_HOSTS)
AXIS_HOSTS: tuple[type[LoopHost], ...] = (AxisLoopHost,)
