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

Where the loop runs follows ``fast_loop.process``, as for one axis: in one loop process
carrying every axis (hardware.yaml) or in a thread of this process; ``stage_places`` holds
the two, and what the stage node's operations become in each. If the loop process dies, the
drivers take their devices back and ramp to the safe voltage (``_loop_died``).

Topics: every axis' driver publishes its ``displacement`` batches and every axis' node its
``command_voltage`` / ``controller_state`` batches (``batch_publisher``), all on the loop's
one sample index; the stage node's ``state_batch`` carries every axis' samples together.
"""

import time
from array import array
from collections.abc import Sequence
from typing import Any

from piezo_interfaces.msg import StageStateBatch
from piezo_stage_driver.driver_core import ACTIVE
from piezo_stage_driver.loop_host import LoopHost

from .batch_publisher import BatchPublisher, BatchTopics
from .fast_loop import SampleRing
from .stage_places import StageHere, StageInProcess, StageInThread

STAGE_BATCH_S = 0.005             # state_batch: every axis' samples, in messages of 5 ms


class StageLoopHost:
    """One fast loop for ``drivers`` (one per axis, in ``stage_node.axes`` order) and the
    stage node's loops; attaches itself to both (module docstring). The stage node's
    ``StageRunner``: each operation goes to where the loop runs (``stage_places``), or to
    the stage node's own loops while none runs."""

    def __init__(self, stage_node: Any, drivers: Sequence[Any]) -> None:
        self.stage_node = stage_node
        self.drivers = list(drivers)
        self.axes = tuple(stage_node.axes)
        if len(self.drivers) != len(self.axes):
            raise ValueError(f'{len(self.drivers)} drivers for axes {list(self.axes)}')
        self.hosts = [AxisLoopHost(self, i) for i in range(len(self.axes))]
        self.here = StageHere(self)
        self.place: StageInThread | StageInProcess | None = None   # where the loop runs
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
        return self.place is not None and self.place.running

    @property
    def fast(self) -> Any:
        """The running loop's ``FastLoop`` or ``LoopProcess`` (rings, figures), or None."""
        return self.place.fast if self.place is not None else None

    @property
    def proc(self) -> Any:
        """The loop process, if the loop runs in one."""
        return self.place.proc if isinstance(self.place, StageInProcess) else None

    def _ops(self) -> StageHere | StageInProcess:
        return self.place if self.running and self.place is not None else self.here

    def start_prepared(self, run: Any, prepared: Any, lead: int) -> int:
        return self._ops().start_prepared(run, prepared, lead)

    def set_setpoint_vector(self, positions_m: list[float]) -> None:
        self._ops().set_setpoint_vector(positions_m)

    def latch_fault(self, axis: str, reason: str) -> None:
        self._ops().latch_fault(axis, reason)

    def reset_fault(self) -> str:
        return self._ops().reset_fault()

    def fault_reason(self) -> str:
        """The stage's fault named by the first axis whose own reason is latched."""
        return self._ops().fault_reason()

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
        rates = {d.core.cfg.rate_hz for d in self.drivers}
        if len(rates) != 1:
            return f'every axis of a stage runs at one rate: the drivers have {sorted(rates)} Hz'
        rate = rates.pop()
        try:
            self.place = (StageInProcess if values['fast_loop.process'] else StageInThread)(
                self, values, rate)
        except RuntimeError as exc:
            return str(exc)
        self._start_batches(values, rate, self.place.where)
        return ''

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

    def axis_stop(self, i: int, exiting: bool = False) -> None:
        """Driver ``i`` stops (deactivate, cleanup; ``exiting``: shutdown, error, the
        process ends): the loop stops before its ramp; every other active axis ramps to its
        safe voltage now."""
        self._active[i] = None
        place, fast = self.place, self.fast
        if place is None:
            return
        place.stop()                   # the drivers and nodes back on their own objects
        self.publish(final=True)
        self._stop_timer()
        for j, driver in enumerate(self.drivers):
            core = driver.core
            if j != i and core is not None and core.state == ACTIVE:
                core.ramp_to_safe()
        k, missed = fast.k, fast.missed(time.monotonic())
        lost = sum(b.lost for b in self._batches)
        self.place = None
        figures = (f'after {k} samples, {missed} grid points missed '
                   f'({100.0 * missed / max(1, k + missed):.2f} %), {lost} samples lost from '
                   'the batches')
        log = self.stage_node.get_logger()
        if exiting:
            log.info(f'stage loop stopped (axis {self.axes[i]} exits) {figures}; every axis '
                     'ramps to its safe voltage')
        else:
            log.warn(f'stage loop stopped (axis {self.axes[i]} stopped) {figures}; the other '
                     'axes ramped to their safe voltage and resume when every axis is active '
                     'again')

    def _stop_timer(self) -> None:
        if self._timer is not None:
            self.drivers[0].destroy_timer(self._timer)
            self._timer = None

    # ------------------------------------------------------------ on the executor
    def _loop_died(self) -> None:
        """The loop process ended by itself (killed, crashed): every driver takes its device
        back and ramps from what its DAC holds to the safe voltage now; the drivers stay
        active without a loop (deactivate -> activate starts a new one)."""
        place = self.place
        assert isinstance(place, StageInProcess)
        log = self.stage_node.get_logger()
        log.error(f'the stage loop process {place.proc.proc.pid} ended unexpectedly (exit '
                  f'{place.proc.proc.returncode}): taking the devices back')
        place.stop()
        self.publish(final=True, polled=True)
        self._stop_timer()
        self.place = None
        for driver in self.drivers:
            core = driver.core
            if core is not None and core.limiter is not None and core.state == ACTIVE:
                core.ramp_to_safe()
        log.error('every axis ramped to its safe voltage; deactivate and activate a driver '
                  'to start a new loop, then ~/reset_fault')

    def publish(self, final: bool = False, polled: bool = False) -> None:
        place = self.place
        if place is not None and not polled and not place.poll():
            self._loop_died()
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

    def stop(self, exiting: bool = False) -> None:
        self.stage.axis_stop(self.i, exiting)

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

    def _message(self, cols: 'list[dict[str, array[Any]]]', n: int) -> StageStateBatch:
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
