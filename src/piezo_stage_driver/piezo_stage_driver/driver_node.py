"""driver_node: lifecycle driver of the amplifier DAC and the strain-gauge ADC.

Transitions (ros2/demos lifecycle talker pattern) map onto :class:`DriverCore`:

- configure: create the backend, open it, ramp what the DAC holds to ``safe_voltage_v``,
  read back; the node is then *inactive*: no DAC writes, commands ignored.
- activate: start the sample timer at ``rate_hz`` (steady clock): read ADC -> publish
  ``displacement``, write the latest command (clamped, slew-limited). The output holds until
  the first command after activation arrives, so a re-activation is bumpless. With
  ``fast_loop.enabled`` it starts instead the fast loop it was given (``attach_runtime``:
  ``piezo_runtime``, composed with the controller by ``run_hardware``; ``loop_host`` says
  why the driver does not import it).
- deactivate: stop the timer, ramp to the safe voltage. cleanup / shutdown: ramp, close.
- command watchdog: armed by the first command; no command for ``watchdog.timeout_s`` ->
  fault latched, ramp to safe, until ``~/reset_fault`` (std_srvs/Trigger).
- SIGINT / SIGTERM: the main loop leaves spinning and the safe voltage is written by direct
  backend calls (``DriverCore.safe_exit``), not by a publish (``ros.runner`` says why).

Parameters are read at configure; change them while unconfigured (cleanup, set, configure).
"""

import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from piezo_common.limits import VoltageLimits
from piezo_common.ros.diagnostics import QosWatch, RateMeter, diagnostic_array
from piezo_common.ros.params import accept_numbers_given_as_text, declare
from piezo_common.ros.qos import DATA_QOS, DIAG_QOS, FAULT_QOS
from piezo_common.ros.runner import run_nodes
from piezo_common.timing import PeriodicSchedule
from rcl_interfaces.msg import ParameterType, SetParametersResult
from rclpy.lifecycle import LifecycleNode, State, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.task import Future
from rclpy.timer import Timer
from std_msgs.msg import String
from std_srvs.srv import Trigger

from piezo_interfaces.msg import CommandVoltage, Displacement

from . import backends
from .backends import Backend
from .driver_core import ACTIVE, DriverConfig, DriverCore
from .loop_host import LoopHost

_D = DriverConfig()
_L = VoltageLimits()
PARAMS = (
    ('backend', 'iio', f'DAC/ADC backend: {", ".join(backends.names())}'),
    ('iio.device_path', '/sys/bus/iio/devices/iio:device0', 'IIO device folder in sysfs'),
    ('iio.dac_channel', 0, 'N of out_voltageN_raw'),
    ('iio.adc_channel', 0, 'M of in_voltageM_raw'),
    ('iio.adc_device_path', '', 'IIO device folder of the ADC when it is another chip than '
     "the DAC's ('': iio.device_path)"),
    ('rate_hz', _D.rate_hz, 'sample rate of the ADC/DAC loop on the steady clock [Hz]'),
    ('dac.bits', 16, 'DAC resolution [bit]'),
    ('dac.full_scale_v', 10.0, 'DAC full scale, used when sysfs gives no scale [V]'),
    ('amplifier.gain', _D.amplifier_gain, 'piezo volts per DAC volt [V/V]'),
    ('adc.bits', 16, 'ADC resolution [bit]'),
    ('adc.full_scale_v', 10.0, 'ADC full scale, used when sysfs gives no scale [V]'),
    ('sensor.gain_m_per_v', _D.sensor_gain_m_per_v, 'strain gauge gain [m/V]'),
    ('safe_voltage_v', _D.safe_voltage_v, 'piezo voltage of the safe state [V]'),
    ('watchdog.timeout_s', _D.watchdog_timeout_s, 'longest gap between commands while '
     'active before the fault ramp [s]'),
    ('limits.voltage_min_v', _L.voltage_min_v, 'lowest piezo voltage ever written [V]'),
    ('limits.voltage_max_v', _L.voltage_max_v, 'highest piezo voltage ever written [V]'),
    ('limits.slew_rate_v_per_s', _L.slew_rate_v_per_s, 'largest piezo voltage rate [V/s]'),
    ('write_retries', _D.write_retries, 'immediate retries of a failed DAC write'),
    ('max_failed_writes', _D.max_failed_writes, 'failed samples in a row before a fault'),
    ('max_bad_reads', _D.max_bad_reads, 'rejected ADC samples in a row before a fault'),
    ('fake.loopback_m_per_v', 0.5e-6, 'fake backend only: metres per piezo volt'),
    ('controller_node', 'compensation', 'the compensation node whose rate_hz must equal ours '
     '(name relative to our namespace; empty: no check)'),
    ('fast_loop.enabled', False, 'read -> control -> write in one loop, no message inside, '
     "the compensation node's loop attached (run_hardware); false: commands by topic"),
    ('fast_loop.process', True, 'run the fast loop in a process of its own (its own GIL, no '
     'rclpy: the executor cannot delay a tick); false: a thread of this process'),
    ('fast_loop.priority', 80, 'SCHED_FIFO priority of the fast loop thread (0: SCHED_OTHER); '
     'refused without CAP_SYS_NICE / an rtprio limit, which the log says'),
    ('fast_loop.cpu', -1, 'the CPU the loop process runs on; the node process keeps off it '
     '(-1: no pinning; docs/design.md says when to pin)'),
    ('fast_loop.lock_memory', True, 'mlockall for the fast loop (refused without a memlock '
     'limit, which the log says)'),
    ('fast_loop.spin_us', 10.0, 'the loop sleeps to this much before each deadline, then '
     'spins [us] (more spin: less lateness, but a SCHED_FIFO loop busy > 95 % of the time is '
     'throttled by the kernel: 30 us missed 3 % of the ticks at 20 kHz, 10 us 0.08 %)'),
    ('fast_loop.gil_switch_interval_us', 20.0, 'Python GIL switch interval while the fast '
     'loop runs as a thread: how long another thread may keep the GIL from it [us]'),
    ('batch.rate_hz', 100.0, 'batch topics published this often (fast loop) [Hz]'),
    ('batch.per_sample_rate_hz', 100.0, 'per-sample topics decimated to about this rate '
     '(fast loop; each message costs the loop GIL time) [Hz]'),
)


class ControllerRateCheck:
    """Asks the compensation node for its ``rate_hz`` (without blocking a callback).

    A driver sampling at another rate than the controller designs for would run the notch
    and PI at the wrong frequencies: activation is refused when the rates are known to
    differ, and a mismatch learnt after activation latches a fault.
    """

    def __init__(self, node: 'DriverNode', controller: str) -> None:
        self.node = node
        self.controller = controller
        self.rate_hz: float | None = None
        self._client = AsyncParameterClient(node, controller) if controller else None
        self._pending = False

    def ask(self) -> None:
        if self._client is None or self._pending or not self._client.services_are_ready():
            return
        self._pending = True
        self._client.get_parameters(['rate_hz']).add_done_callback(self._answer)

    def _answer(self, fut: Future) -> None:
        self._pending = False
        values = fut.result().values if fut.result() is not None else []
        if values and values[0].type == ParameterType.PARAMETER_DOUBLE:
            self.rate_hz = values[0].double_value
            self.node.on_controller_rate(self.rate_hz)

    def mismatch(self, own_rate_hz: float) -> str:
        """Why the rates differ, or '' (also while the controller's rate is unknown)."""
        if self.rate_hz is None or abs(self.rate_hz - own_rate_hz) <= 1e-9 * own_rate_hz:
            return ''
        return (f'rate mismatch: driver rate_hz {own_rate_hz:g} Hz, {self.controller} '
                f'rate_hz {self.rate_hz:g} Hz (set both to the same value)')


def config_from(values: Mapping[str, Any]) -> DriverConfig:
    return DriverConfig(
        rate_hz=float(values['rate_hz']), amplifier_gain=float(values['amplifier.gain']),
        sensor_gain_m_per_v=float(values['sensor.gain_m_per_v']),
        safe_voltage_v=float(values['safe_voltage_v']),
        watchdog_timeout_s=float(values['watchdog.timeout_s']),
        limits=VoltageLimits(float(values['limits.voltage_min_v']),
                             float(values['limits.voltage_max_v']),
                             float(values['limits.slew_rate_v_per_s'])),
        write_retries=int(values['write_retries']),
        max_failed_writes=int(values['max_failed_writes']),
        max_bad_reads=int(values['max_bad_reads']))


class DriverNode(LifecycleNode):
    def __init__(self, backend_factory: Callable[[dict[str, Any]], Backend] | None = None,
                 **kwargs: Any) -> None:
        super().__init__('driver', **kwargs)
        self._refuse_unavailable_transitions()
        for name, default, desc in PARAMS:
            declare(self, name, default, desc)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        accept_numbers_given_as_text(self)
        # tests inject a backend instance; otherwise the `backend` parameter picks one
        self._backend_factory = backend_factory
        # a DriverCore once configured; while a loop process owns the core, its stand-in
        # (piezo_runtime.loop_standins.RemoteDriverCore), which answers the same calls
        self.core: Any = None
        self._timer: Timer | None = None
        self._schedule: PeriodicSchedule | None = None
        self.runtime: LoopHost | None = None   # the fast loop (attach_runtime)
        self.activation_error = ''       # why the last activation failed ('' : it did not)
        self._k = 0
        self._msg = Displacement()
        self._msg.header.frame_id = 'stage'
        self.steady_clock = rclpy.clock.Clock(clock_type=rclpy.clock.ClockType.STEADY_TIME)
        # the fast loop publishes its decimated samples through it too (runtime)
        self.displacement_publisher = self.create_lifecycle_publisher(
            Displacement, 'displacement', DATA_QOS)
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', DIAG_QOS)
        self.qos_watch = QosWatch(self)
        self.create_subscription(CommandVoltage, 'command_voltage', self._on_command, DATA_QOS,
                                 event_callbacks=self.qos_watch.callbacks('command_voltage'))
        self.create_service(Trigger, '~/reset_fault', self._on_reset)
        # the latched fault as a state: on the topic loop the compensation node latches its
        # controller on it, and clears it when this is cleared (one fault for the stage)
        self._pub_fault = self.create_publisher(String, '~/fault', FAULT_QOS)
        self._fault_said: str | None = None
        self._rate = RateMeter(time.monotonic())
        self.rate_check = ControllerRateCheck(self, self.get_parameter('controller_node').value)
        self.create_timer(1.0, self._publish_diagnostics, clock=self.steady_clock)
        self.create_timer(1.0, self.rate_check.ask, clock=self.steady_clock)
        self.get_logger().info('driver unconfigured; configure to open the device')

    def _refuse_unavailable_transitions(self) -> None:
        """``~/change_state`` with a transition id the present state does not offer: refused
        (success false, the reason logged), as rclpy already refuses an unknown label.
        Why: rclpy's lifecycle service raises ``RCLError: Transition is not registered``
        out of the executor for such an id, which ends the node and the process that spins
        it; a client retrying a deactivate whose answer it lost (the hardware soak, under
        load) did exactly that."""
        service = self._service_change_state
        carry_out = service.callback

        def change_state(req: Any, resp: Any) -> Any:
            offered = {t[0] for t in self._state_machine.available_transitions}
            if not req.transition.label and req.transition.id not in offered:
                state = self._state_machine.current_state[1]
                self.get_logger().warn(f'change_state refused: transition {req.transition.id} '
                                       f'is not available in state {state!r}')
                resp.success = False
                return resp
            return carry_out(req, resp)
        service.callback = change_state

    def attach_runtime(self, runtime: LoopHost) -> None:
        """The fast loop this node starts at activation when ``fast_loop.enabled``
        (``piezo_runtime.FastLoopHost``, composed with the controller by whoever starts
        both in one process: ``run_hardware``)."""
        self.runtime = runtime

    @property
    def fast_mode(self) -> bool:
        return bool(self.get_parameter('fast_loop.enabled').value)

    def _values(self) -> dict[str, Any]:
        return {name: self.get_parameter(name).value for name, _, _ in PARAMS}

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        if self.core is not None and self.core.state != 'unconfigured':
            return SetParametersResult(successful=False, reason='driver parameters are read '
                                       'at configure: cleanup first, then set and configure')
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------ transitions
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        values = self._values()
        if values['fast_loop.enabled'] and self.runtime is None:
            self.get_logger().error('configure failed: fast_loop.enabled needs the fast loop '
                                    "and the compensation node's controller in this process "
                                    '(run_hardware, or attach_runtime); alone the driver runs '
                                    'the topic loop: fast_loop.enabled false')
            return TransitionCallbackReturn.FAILURE
        self.rate_check.ask()
        try:
            backend = (self._backend_factory(values) if self._backend_factory
                       else backends.create(values['backend'], values))
            self.core = DriverCore(config_from(values), backend)
            self.core.configure()
        except (ValueError, backends.BackendError, OSError) as exc:
            self.get_logger().error(f'configure failed: {exc}')
            if self.core is not None:
                self.core.safe_exit()
            self.core = None
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info(
            f"configured backend {values['backend']!r}: DAC at {self.core.voltage_v:.3f} V "
            f'(safe), {self.core.cfg.rate_hz:g} Hz')
        return super().on_configure(state)

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        self.activation_error = ''
        self.rate_check.ask()
        why = self.rate_check.mismatch(self.core.cfg.rate_hz)
        if why:
            self.activation_error = why
            self.get_logger().error(f'activate refused: {why}')
            return TransitionCallbackReturn.FAILURE
        self.core.activate()
        if self.fast_mode:
            if not self._start_fast():
                self.core.deactivate()
                return TransitionCallbackReturn.FAILURE
        else:
            self._schedule = PeriodicSchedule(self.core.ts, time.monotonic() + self.core.ts)
            self._timer = self.create_timer(self.core.ts, self._on_tick, clock=self.steady_clock)
            self.get_logger().info('active: sampling and accepting command_voltage')
        return super().on_activate(state)

    def _start_fast(self) -> bool:
        assert self.runtime is not None, 'configure refuses fast_loop.enabled without one'
        why = self.runtime.start(self._values())
        if why:
            self.activation_error = why
            self.get_logger().error(f'activate failed: {why}')
        return not why

    def stop_fast_loop(self, exiting: bool = False) -> None:
        """Stop the fast loop, if one runs (before any ramp: one writer at a time);
        ``exiting``: the node shuts down or the process ends."""
        if self.runtime is not None:
            self.runtime.stop(exiting)

    def on_controller_rate(self, rate_hz: float) -> None:
        """The controller's rate arrived: a mismatch while active is a fault."""
        if self.core is not None and self.core.state == ACTIVE:
            why = self.rate_check.mismatch(self.core.cfg.rate_hz)
            if why and not self.core.fault:
                self.core.latch_fault(why)
                self.get_logger().error(f'fault latched: {why}; ramping to the safe voltage')

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        self._stop_timer()
        self.core.deactivate()
        self.get_logger().info(f'inactive: ramped to {self.core.voltage_v:.3f} V')
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        self._stop_timer()
        self.core.cleanup()
        self.core = None
        return super().on_cleanup(state)

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        self._stop_timer(exiting=True)
        if self.core is not None:
            self.core.safe_exit()
        return super().on_shutdown(state)

    def on_error(self, state: State) -> TransitionCallbackReturn:
        self._stop_timer(exiting=True)
        if self.core is not None:
            self.core.safe_exit()
            self.core = None
        self.get_logger().error('error: safe voltage written, device closed')
        return TransitionCallbackReturn.SUCCESS

    def _stop_timer(self, exiting: bool = False) -> None:
        self.stop_fast_loop(exiting)
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None

    # ------------------------------------------------------------ per sample
    def _on_command(self, msg: CommandVoltage) -> None:
        core = self.core
        if core is None or (self.runtime is not None and self.runtime.running):
            return                                   # the fast loop commands in-process
        if not core.on_command(msg.voltage_v, time.monotonic()) and core.state == ACTIVE \
                and core.fault:
            self.get_logger().warn(f'command ignored, fault latched: {core.fault_reason}',
                                   throttle_duration_sec=5.0)

    def _on_tick(self) -> None:
        core = self.core
        now = time.monotonic()
        assert self._schedule is not None, 'the sample timer runs with its schedule'
        if not self._schedule.tick(now):
            return
        try:
            was_fault = core.fault
            s = core.tick(now)
            if s is not None:
                m = self._msg
                m.header.stamp = self.get_clock().now().to_msg()
                m.sample_index = self._k
                m.position_m = s.position_m
                m.sensor_voltage_v = s.adc_v
                m.adc_saturated = s.saturated
                self.displacement_publisher.publish(m)
                self._k += 1
            if core.fault and not was_fault:
                self.get_logger().error(f'fault latched: {core.fault_reason}; ramping to '
                                        f'{core.cfg.safe_voltage_v:g} V, call ~/reset_fault')
            if core.fault_reason != self._fault_said:   # latched or cleared, here or not
                self._say_fault()
        except Exception as exc:  # noqa: BLE001 - the callback boundary: never die (E2)
            core.latch_fault(f'exception in the sample loop: {exc!r}')

    @property
    def schedule(self) -> PeriodicSchedule | None:
        """The tick grid in use: the fast loop's, or the sample timer's."""
        if self.runtime is not None and self.runtime.running:
            running: PeriodicSchedule | None = self.runtime.schedule
            return running
        return self._schedule

    def missed_ticks(self, now_s: float) -> int:
        """Sample grid points without a tick since activation (0 before)."""
        sched = self.schedule
        return sched.missed(now_s) if sched is not None else 0

    def lateness_percentiles_us(self) -> tuple[float, float, float]:
        """p50, p99, max lateness of the sample ticks [us] (NaN before activation)."""
        sched = self.schedule
        if sched is None:
            return (math.nan, math.nan, math.nan)
        p50, p99, pmax = sched.lateness.percentiles()
        return (p50 * 1e6, p99 * 1e6, pmax * 1e6)

    def _on_reset(self, req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        if self.core is None:
            resp.success, resp.message = False, 'driver is not configured'
            return resp
        reason = self.core.reset_fault()
        resp.success = True
        resp.message = f'fault cleared ({reason})' if reason else 'no fault was latched'
        self.get_logger().info(resp.message)
        self._say_fault()
        return resp

    def _say_fault(self) -> None:
        """``~/fault`` when the latched fault changed ('' once cleared)."""
        core = self.core
        reason = core.fault_reason if core is not None else ''
        if reason != self._fault_said:
            self._fault_said = reason
            self._pub_fault.publish(String(data=reason))

    def _publish_diagnostics(self) -> None:
        core = self.core
        now = time.monotonic()
        values: dict[str, Any] = {'state': core.state if core else 'unconfigured',
                  'incompatible_qos_events': self.qos_watch.events}
        self._say_fault()                     # a fault latched outside the tick (rare)
        if core is not None:
            n = core.n
            values.update(vars(n))
            values.update(achieved_rate_hz=self._rate.rate(now, n.samples),
                          voltage_v=core.voltage_v,
                          fault_latched=core.fault, fault_reason=core.fault_reason)
            sched = self.schedule
            if sched is not None:
                l50, l99, lmax = sched.lateness.percentiles()
                values.update(missed_ticks=sched.missed(now),
                              burst_ticks_skipped=sched.bursts,
                              lateness_p50_us=l50 * 1e6,
                              lateness_p99_us=l99 * 1e6, lateness_max_us=lmax * 1e6)
            if self.runtime is not None:
                values.update(self.runtime.diagnostics())
        ok = core is None or not core.fault
        msg = (core.fault_reason if core is not None and core.fault else values['state'])
        self._pub_diag.publish(diagnostic_array(self, 'driver', ok, msg, values))


def write_safe_voltage_at_exit(driver: DriverNode, signals: list[int]) -> None:
    """At exit (signal, error, end of run): ramp to the safe voltage by direct backend
    calls, not by a publish (the middleware may already be gone), and say so."""
    driver.stop_fast_loop(exiting=True)
    if driver.core is not None:
        driver.core.safe_exit()
        why = f'signal {signals[0]}' if signals else 'end of run'
        driver.get_logger().info(
            f'exit ({why}): safe voltage {driver.core.voltage_v:.3f} V written directly to '
            f'the device, {driver.core.n.samples} samples, {driver.core.n.faults} faults')


def main(args: list[str] | None = None) -> None:
    driver: list[DriverNode] = []

    def make() -> list[Node]:
        driver.append(DriverNode())
        return list(driver)
    run_nodes(make, 'driver', args,
              on_exit=lambda _nodes, stopped: write_safe_voltage_at_exit(driver[0],
                                                                        stopped.signals))


if __name__ == '__main__':
    main()
