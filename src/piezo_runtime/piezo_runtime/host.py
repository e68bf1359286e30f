"""The fast loop as the driver node runs it: start at activation, batches on the executor,
faults and the loop process's end, the hand-back at stop.

Why a place of its own (and a package above the driver and the compensation): composing a
hardware interface and a controller into one real-time loop is neither the driver's concern
nor the controller's, as controller_manager is neither a hardware interface nor a
controller in ros2_control. The driver node knows only the small :class:`LoopHost
<piezo_stage_driver.loop_host.LoopHost>` it is given; the composition (which controller,
which node publishes what) is made by whoever starts both nodes in one process
(``piezo_bringup.run_hardware``), so the driver package imports neither this package nor
``piezo_compensation``.

Why the driver node hosts it, not the compensation node: the loop replaces the driver's
sample timer. It starts when the driver is activated and stops before any ramp the driver
does (one writer to the DAC at a time); the device, the limits and the safe state are the
driver's, and so is the lifecycle a launch file drives. The compensation node meanwhile
talks to its controller through a stand-in (``RemoteControlLoop``) and publishes the
controller's topics, as it does on the topic loop (``batch_publisher`` says which node
publishes what).
"""

from collections.abc import Callable
from typing import Any

from piezo_stage_driver.driver_core import ACTIVE, DriverCore
from piezo_stage_driver.loop_host import LoopHost

from .batch_publisher import BatchPublisher, BatchTopics
from .fast_loop import FastLoop, keep_off_cpu
from .loop_process import LoopOptions, LoopProcess, reopen_in_node
from .loop_requests import FaultLatched, LoopWarning
from .loop_standins import RemoteControlLoop, RemoteDriverCore


class FastLoopHost:
    """The driver node's fast loop, in a thread of its process or in a loop process of its
    own (``fast_loop.process``), stepping ``controller`` (the compensation node's
    ``ControlLoop``). ``on_learning_report(report)`` is called on the executor for every
    finished learning period. With a loop process the process owns the controller while it
    runs: ``on_handover(obj)`` gives its owner the stand-in at start and the controller
    back, in the state it reached, at stop. ``controller_node`` publishes what the loop
    records of the controller (``command_voltage``, ``controller_state``, their batches);
    the driver keeps the displacement topics."""

    def __init__(self, driver: Any, controller: Any,
                 on_learning_report: Callable[[Any], None] | None = None,
                 on_handover: Callable[[Any], None] | None = None,
                 controller_node: Any = None) -> None:
        self.driver = driver
        self.controller = controller
        self._on_learning_report = on_learning_report
        self._on_handover = on_handover or (lambda obj: None)
        self._controller_node = controller_node
        self.fast: FastLoop | LoopProcess | None = None
        self._batch: BatchPublisher | None = None
        # samples the ring overwrote before they were published, over every loop this host
        # ran (a loop killed and restarted starts a new publisher: its count starts at 0)
        self._lost_before = 0
        self._batch_topics: BatchTopics | None = None    # made at the first start, kept
        self._batch_timer: Any = None
        self._local_core: DriverCore | None = None     # the core handed to the loop process
        self._fault_reasons: dict[str, str] = {}         # loop process: source -> reason

    # ------------------------------------------------------------ what the driver asks
    @property
    def running(self) -> bool:
        """A loop was started and not stopped (it commands the DAC: topics do not)."""
        return self.fast is not None

    @property
    def schedule(self) -> Any:
        return self.fast.schedule if self.fast is not None else None

    def start(self, values: dict[str, Any]) -> str:
        """Start the loop on the driver's active core; '' or why it did not start."""
        node = self.driver
        rate = node.core.cfg.rate_hz
        spin_s = float(values['fast_loop.spin_us']) * 1e-6
        if values['fast_loop.process']:
            local = node.core
            try:
                cpu = int(values['fast_loop.cpu'])
                self.fast = LoopProcess(local, self.controller, LoopOptions(
                    rate, spin_s, int(values['fast_loop.priority']),
                    bool(values['fast_loop.lock_memory']), cpu=cpu))
                kept_off = keep_off_cpu(cpu)
                if kept_off:
                    self.fast.realtime_report.append(kept_off)
            except RuntimeError as exc:
                self.fast = None
                local.backend.open()                  # back to this process, unchanged
                return str(exc)
            self._local_core = local
            node.core = RemoteDriverCore(self.fast, local)
            self._on_handover(RemoteControlLoop(self.fast, self.controller))
            where = f'in process {self.fast.proc.pid}'
        else:
            self.fast = FastLoop(node.core, self.controller, rate, spin_s=spin_s,
                                 priority=int(values['fast_loop.priority']),
                                 lock_memory=bool(values['fast_loop.lock_memory']),
                                 gil_switch_interval_s=float(
                                     values['fast_loop.gil_switch_interval_us']) * 1e-6)
            try:
                self.fast.start()
            except RuntimeError as exc:            # the rate does not fit (loop_load)
                self.fast = None
                return str(exc)
            where = 'in a thread of this process'
        self._start_batches(values, rate, where)
        return ''

    def _start_batches(self, values: dict[str, Any], rate: float, where: str) -> None:
        node, fast = self.driver, self.fast
        assert fast is not None
        every = max(1, round(rate / float(values['batch.per_sample_rate_hz'])))
        # a publish holds the GIL ~20 us: only where a thread loop has that much before its
        # tick (a loop process has a GIL of its own: no wait)
        quiet_s = min(40e-6, 0.4 * node.core.ts)
        if self._batch_topics is None:
            self._batch_topics = BatchTopics(node, node.displacement_publisher,
                                             self._controller_node)
        per_batch = max(1, round(rate / float(values['batch.rate_hz'])))
        self._batch = BatchPublisher(node, self._batch_topics, fast.ring, node.core.ts, every,
                                     before_publish=lambda: fast.wait_quiet(quiet_s),
                                     fault_reason=self.stage_fault_reason,
                                     samples_per_batch=per_batch)
        self._batch_timer = node.create_timer(1.0 / float(values['batch.rate_hz']),
                                              self.publish_batches, clock=node.steady_clock)
        log = node.get_logger()
        log.info(f'active: fast loop at {rate:g} Hz {where} (read -> control -> write), '
                 f"batches at {values['batch.rate_hz']:g} Hz; " + '; '.join(fast.realtime_report))
        if any('refused' in x for x in fast.realtime_report):
            log.warn('the fast loop runs without real-time scheduling or locked memory: '
                     'expect more lateness under load (see the line above)')

    def stop(self, exiting: bool = False) -> None:
        """Stop the loop (before any ramp: one writer at a time), take the core and the
        controller back from a loop process, then publish what it recorded last (the log
        line is the same whether or not the process is ``exiting``)."""
        node = self.driver
        if self.fast is not None:
            self.fast.stop()
            if isinstance(self.fast, LoopProcess):
                self._log_events(self.fast.poll_events())
                self._take_back(self.fast)
            self.publish_batches(final=True)
            assert self._batch is not None
            node.get_logger().info(
                f'fast loop stopped: {self.fast.k} samples, {self._batch.published} '
                f'published in batches, {self._batch.lost} lost')
            self._lost_before += self._batch.lost
            self.fast = self._batch = None
        if self._batch_timer is not None:
            node.destroy_timer(self._batch_timer)
            self._batch_timer = None

    @property
    def batch_samples_lost_total(self) -> int:
        """Samples recorded by every loop so far that the ring overwrote before they were
        published (so no subscriber, no bag ever saw them)."""
        return self._lost_before + (self._batch.lost if self._batch is not None else 0)

    def diagnostics(self) -> dict[str, Any]:
        """What ``/diagnostics`` adds while a loop runs."""
        if self.fast is None:
            return {}
        fast = self.fast
        values: dict[str, Any] = dict(fast.load_figures())
        values.update(fast_loop=True, fast_loop_exceptions=fast.exceptions,
                      realtime='; '.join(fast.realtime_report),
                      fast_loop_process=isinstance(fast, LoopProcess))
        if self._batch is not None:
            values.update(batch_samples_published=self._batch.published,
                          batch_samples_lost=self._batch.lost)
        return values

    def stage_fault_reason(self) -> str:
        """Why the stage is faulted, for controller_state: the controller's reason (a
        driver fault reaches it as 'driver: ...'), else the driver's."""
        if isinstance(self.fast, LoopProcess):
            r = self._fault_reasons
            return r.get('compensation') or r.get('driver') or '(reason not yet reported)'
        ctl, core = self.controller, self.driver.core
        return (ctl.fault_reason if ctl is not None and ctl.fault else '') or \
            (core.fault_reason if core is not None else '')

    # ------------------------------------------------------------ on the executor
    def publish_batches(self, final: bool = False) -> None:
        fast = self.fast
        if isinstance(fast, LoopProcess):
            self._log_events(fast.poll_events())
            if not fast.running and not fast.stopped:
                self._loop_process_died()
                return
        if self._batch is not None:
            self._batch.publish(final)
        while fast is not None and fast.learning_reports:
            report = fast.learning_reports.popleft()
            if self._on_learning_report is not None:
                self._on_learning_report(report)

    def _log_events(self, events: list[Any]) -> None:
        log = self.driver.get_logger()
        fast = self.fast
        if isinstance(fast, LoopProcess) and fast.running and \
                not fast.status('driver_fault') and not fast.status('loop_fault'):
            self._fault_reasons.clear()                  # reset since the last call
        for ev in events:
            if isinstance(ev, FaultLatched):
                self._fault_reasons[ev.source] = ev.reason
                log.error(f'fault latched ({ev.source}, in the loop process): {ev.reason}; '
                          'ramping to the safe voltage, call ~/reset_fault to resume')
            elif isinstance(ev, LoopWarning):
                log.warn(f'loop process: {ev.text}', throttle_duration_sec=1.0)

    def _loop_process_died(self) -> None:
        """The loop process ended by itself (killed, crashed): take the device back, latch
        the fault on both nodes, ramp from what the DAC holds to the safe voltage now. The
        driver stays active without a loop; deactivate -> activate starts a new one."""
        node = self.driver
        assert isinstance(self.fast, LoopProcess)
        node.get_logger().error(f'the loop process {self.fast.proc.pid} ended unexpectedly '
                                f'(exit {self.fast.proc.returncode}): taking the device back')
        self.stop()
        core = node.core
        if core is not None and core.limiter is not None and core.state == ACTIVE:
            core.ramp_to_safe()
            node.get_logger().error(f'ramped to {core.voltage_v:.3f} V; deactivate and '
                                    'activate to start a new loop, then ~/reset_fault')

    def _take_back(self, proc: LoopProcess) -> None:
        """The core and the controller, back from the loop process (which ramped to the
        safe voltage); if it died without handing them back, our own copies, the DAC read
        back, and a fault latched."""
        node = self.driver
        if proc.returned is not None:
            core, loop = proc.returned
        else:
            assert self._local_core is not None, 'set when the process was started'
            core, loop = self._local_core, self.controller
            why = f'the loop process ended without handing back (exit {proc.proc.returncode})'
            core.latch_fault(why)
            loop.latch_fault(why)
            node.get_logger().error(f'fault latched: {why}')
        why = reopen_in_node(core, died=proc.returned is None)
        if why:
            node.get_logger().error(why)
        node.core, self.controller, self._local_core = core, loop, None
        self._on_handover(loop)


# What the driver node asks of its host, checked by mypy (a method renamed on one side and
# not the other fails the lint, not a user's activation).
LOOP_HOSTS: tuple[type[LoopHost], ...] = (FastLoopHost,)
