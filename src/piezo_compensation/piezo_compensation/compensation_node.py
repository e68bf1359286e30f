"""compensation_node: the integrated controller as a thin ROS 2 adapter.

Everything per sample happens in :class:`~.core.control_loop.ControlLoop`; this node only
converts: ``displacement`` messages into ``loop.step()`` (lockstep: once per message; wall
clock: on a timer at ``rate_hz`` with the latest message), the returned record into
``command_voltage`` (stamped with the sample's time) and ``controller_state``; parameter
updates into a validated ``LoopSettings`` the loop takes at the next sample boundary;
``setpoint`` messages and the trajectory / reset services into the loop's calls. It also
owns what needs a clock: the stream watchdog and ``/diagnostics``.
"""

import math
import time
from collections.abc import Callable
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import State, TransitionEvent
from piezo_common.ros.diagnostics import QosWatch, RateMeter, diagnostic_array
from piezo_common.ros.params import accept_numbers_given_as_text, declare
from piezo_common.ros.qos import DATA_QOS, DIAG_QOS, FAULT_QOS, SETPOINT_QOS, STATE_QOS
from piezo_common.ros.runner import run_node
from piezo_common.timing import PeriodicSchedule, TimingRing
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import String
from std_srvs.srv import Trigger

from piezo_interfaces.msg import (
    CommandVoltage,
    ControllerState,
    Displacement,
    LearningPeriod,
    Setpoint,
)
from piezo_interfaces.srv import LearningTables, StartTrajectory, StopTrajectory

from .core.control_loop import ControlLoop, StepRecord, TrajectorySpec
from .core.learning import PeriodReport
from .core.parameters import (
    SPECS,
    identified_range_m,
    outside_identified_range,
    settings_from_values,
)
from .core.supervision import StreamWatchdog
from .ros.polled_reader import PolledReader
from .ros.state_batch import StateBatcher


def trajectory_spec(req: StartTrajectory.Request) -> TrajectorySpec:
    """The request's fields as the loop's frozen trajectory definition."""
    return TrajectorySpec(kind=req.kind, duration_s=req.duration_s, amplitude=req.amplitude,
                          offset=req.offset, frequency_hz=req.frequency_hz,
                          step_period_s=req.step_period_s,
                          levels=tuple(float(x) for x in req.levels),
                          samples=tuple(float(x) for x in req.samples), seed=req.seed,
                          open_loop_voltage=req.open_loop_voltage)


class CompensationNode(Node):
    """``stage_axis``: this node is one axis of a stage (``stage_node``), which subscribes to
    its ``displacement``, steps its loop with the other axes' and hands the record back
    (``take_setpoint``, ``after_step``); the node keeps its parameters, services, setpoint
    topic, outputs and diagnostics. ``on_reset`` and ``on_fault`` are then the stage's:
    a reset of one axis resets the stage, a fault latched here (the watchdog) is the
    stage's."""

    def __init__(self, stage_axis: str = '', **kwargs: Any) -> None:
        super().__init__('compensation', **kwargs)
        self.stage_axis = stage_axis
        self.on_reset: Callable[[], str] | None = None
        self.on_fault: Callable[[str], None] | None = None
        self._values: dict[str, Any] = {
            s.name: declare(self, s.name, s.default, s.description, s.read_only) for s in SPECS}
        # external: the driver's fast loop in this process steps self.loop (run_hardware)
        self.external = bool(self._values['fast_loop.enabled'])
        lockstep = self._values['lockstep'] and not self.external
        self.loop = ControlLoop(settings_from_values(self._values), lockstep=lockstep)
        # the displacement range the hysteresis was identified over (None: not known), and
        # how many references (setpoints, runs) have left it
        self._identified_m = identified_range_m(self._values)
        self.outside_identified_range = 0
        self.add_on_set_parameters_callback(self._on_set_parameters)
        accept_numbers_given_as_text(self)

        self.pub_cmd = self.create_publisher(CommandVoltage, 'command_voltage', DATA_QOS)
        self.pub_state = self.create_publisher(ControllerState, 'controller_state', STATE_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', DIAG_QOS)
        self.pub_learning = self.create_publisher(LearningPeriod, '~/learning', STATE_QOS)
        self.qos_watch = QosWatch(self)
        if not stage_axis:                # a stage's node subscribes for all its axes
            self.create_subscription(Displacement, 'displacement', self._on_displacement,
                                     DATA_QOS,
                                     event_callbacks=self.qos_watch.callbacks('displacement'))
        # Stepped here (lockstep, timer): the loop takes the newest setpoint once a sample,
        # so a flood of setpoints cannot queue callbacks in front of the samples
        # (ros/polled_reader.py). Stepped by the fast loop: a callback that writes the
        # setpoint to shared memory costs that loop nothing.
        self._setpoints = None
        if self.external:
            self.create_subscription(Setpoint, 'setpoint', self._on_setpoint, SETPOINT_QOS,
                                     event_callbacks=self.qos_watch.callbacks('setpoint'))
        else:
            self._setpoints = PolledReader(self, Setpoint, 'setpoint', SETPOINT_QOS,
                                           self.qos_watch.callbacks('setpoint'))
        # The driver's lifecycle transitions: a deactivate the user asked for stops the
        # sample stream on purpose, which is not a fault (the watchdog holds, the loop does
        # not step); activate resumes.
        self._driver_active = True
        self.create_subscription(TransitionEvent, 'driver/transition_event',
                                 self._on_driver_transition, 10)
        # One fault for the stage on the topic loop too (the fast loop couples them in its
        # tick): the driver's latched fault latches the controller (integrator frozen, no
        # learning against a DAC it no longer drives), its reset clears it, and this node's
        # reset resets the driver as well.
        self._driver_fault = ''
        self.create_subscription(String, 'driver/fault', self._on_driver_fault, FAULT_QOS)
        self._driver_reset = self.create_client(Trigger, 'driver/reset_fault')
        self.create_service(StartTrajectory, '~/start_trajectory', self._on_start)
        self.create_service(StopTrajectory, '~/stop_trajectory', self._on_stop)
        self.create_service(Trigger, '~/reset_fault', self._on_reset)
        self.create_service(LearningTables, '~/save_learning_tables', self._on_save_tables)
        self.create_service(LearningTables, '~/load_learning_tables', self._on_load_tables)

        self._latest: Displacement | None = None       # latest displacement (timer mode)
        self._compute = TimingRing()
        self._rate = RateMeter(time.monotonic())
        # Messages reused every sample: the hot path fills fields, it does not allocate.
        self._cmd = CommandVoltage()
        self._state = ControllerState()
        self._state_wanted = True
        # every sample in batches of ~10 ms of stage time (a stepping driver publishes its own)
        self._batcher: StateBatcher | None = None if self.external else \
            StateBatcher(self, self.loop.ts, round(self.loop.rate_hz / 100.0))
        self._batch_wanted = True

        wd = self._values['watchdog.timeout_s']
        self._wd_period = wd / 4.0
        self._stream = StreamWatchdog(wd, self._wd_period, time.monotonic())
        steady = rclpy.clock.Clock(clock_type=rclpy.clock.ClockType.STEADY_TIME)
        self.create_timer(self._wd_period, self._on_watchdog, clock=steady)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self._schedule: PeriodicSchedule | None = None
        self._wd_samples = 0
        if not lockstep and not self.external:
            self._schedule = PeriodicSchedule(self.loop.ts, time.monotonic() + self.loop.ts)
            self.create_timer(self.loop.ts, self._on_timer, clock=steady)
        mode = ("stepped by the driver's fast loop" if self.external else
                f'axis {stage_axis} of a stage, stepped with its other axes' if stage_axis
                else 'lockstep on displacement' if lockstep else 'wall-clock timer')
        self.get_logger().info(f"compensation at {self._values['rate_hz']:g} Hz, {mode}")

    # ---------------------------------------------------------------- parameters
    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        values = dict(self._values)
        for p in params:
            if p.name in values:
                values[p.name] = p.value
        try:
            settings = settings_from_values(values)
            self.loop.request(settings)             # taken at the next sample boundary
        except (ValueError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self._values = values
        self._identified_m = identified_range_m(values)
        return SetParametersResult(successful=True)

    # ---------------------------------------------------------------- inputs
    def _on_setpoint(self, msg: Setpoint) -> None:
        st = msg.header.stamp
        age = 0.0
        if st.sec or st.nanosec:   # zero stamp (ros2 topic pub default) = "now"
            age = (self.get_clock().now().nanoseconds - (st.sec * 10**9 + st.nanosec)) * 1e-9
        why = self.loop.set_setpoint(msg.position_m, age)
        if why:
            self.get_logger().warn(why, throttle_duration_sec=1.0)
            return
        rng = self._identified_m
        if rng is not None and not rng[0] <= msg.position_m <= rng[1]:
            self.outside_identified_range += 1
            self.get_logger().warn(outside_identified_range((msg.position_m, msg.position_m),
                                                            rng), throttle_duration_sec=5.0)

    def _on_start(self, req: StartTrajectory.Request,
                  resp: StartTrajectory.Response) -> StartTrajectory.Response:
        self._refresh_state_wanted()
        try:
            run = self.loop.start_trajectory(trajectory_spec(req), req.learn, req.periods)
        except ValueError as exc:
            resp.success, resp.message = False, str(exc)
            return resp
        resp.success, resp.run_id, resp.start_sample_index = True, run.run_id, run.start_k
        resp.n_samples = run.n_samples
        resp.message = f'{req.kind} run {run.run_id}: {run.n_samples} samples from ' \
                       f'k={run.start_k}'
        beyond = '' if req.open_loop_voltage else \
            outside_identified_range(run.span_m, self._identified_m)
        if beyond:
            self.outside_identified_range += 1
            resp.message += f'; warning: {beyond}'
            self.get_logger().warn(f'{req.kind} run {run.run_id}: {beyond}')
        lr = run.learner
        if lr is not None:
            resp.message += (f', learning over {run.n_samples // lr.n} periods of {lr.n} '
                             'samples' + (f' from a table learned over {lr.stored_periods} '
                                          'periods' if lr.stored_periods else ''))
        return resp

    def _on_save_tables(self, req: LearningTables.Request,
                        resp: LearningTables.Response) -> LearningTables.Response:
        return _tables_service(req, resp, 'saved to', self.loop.learning_store.save)

    def _on_load_tables(self, req: LearningTables.Request,
                        resp: LearningTables.Response) -> LearningTables.Response:
        store, rate = self.loop.learning_store, self.loop.rate_hz
        return _tables_service(req, resp, 'loaded from', lambda path: store.load(path, rate))

    def _on_stop(self, req: StopTrajectory.Request,
                 resp: StopTrajectory.Response) -> StopTrajectory.Response:
        self.loop.stop_trajectory()
        resp.success, resp.message = True, 'stopped; reference = setpoint topic'
        return resp

    def _on_reset(self, req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        reason = self.on_reset() if self.on_reset is not None else self.loop.reset_fault()
        resp.success = True
        resp.message = f'fault cleared ({reason})' if reason else 'no fault was latched'
        if self._driver_fault and not self.external and self._driver_reset.service_is_ready():
            self._driver_reset.call_async(Trigger.Request())      # one reset for the stage
            resp.message += f'; driver reset asked ({self._driver_fault})'
        return resp

    def _on_driver_fault(self, msg: String) -> None:
        if self.external:                # the fast loop couples the two faults itself
            return
        was, self._driver_fault = self._driver_fault, msg.data
        if msg.data:
            why = f'driver: {msg.data}'
            if self.loop.latch_fault(why):
                self._log_fault(why)
        elif was and self.loop.fault and self.loop.fault_reason.startswith('driver: '):
            self.loop.reset_fault()
            self.get_logger().info(f'driver reset: controller fault cleared ({was})')

    # ---------------------------------------------------------------- the loop
    def _on_displacement(self, msg: Displacement) -> None:
        if self.external:                  # decimated copies of what the fast loop stepped
            return
        if self.loop.lockstep:
            self._control(msg)
        else:
            self._latest = msg

    def _on_driver_transition(self, msg: TransitionEvent) -> None:
        active = msg.goal_state.id == State.PRIMARY_STATE_ACTIVE
        if not active:
            self._stream.hold()          # armed again by the next sample after activate
            self._latest = None          # a timer must not step on a sample from before
        if active != self._driver_active:
            self.get_logger().info(f'driver {msg.goal_state.label}: '
                                   + ('resuming' if active else 'holding (a planned stop of '
                                      'the samples, not a fault)'))
        self._driver_active = active

    def _on_timer(self) -> None:
        assert self._schedule is not None, 'the timer runs with a schedule'
        if not self._schedule.tick(time.monotonic()):
            return
        if self._latest is not None and self._driver_active:
            self._control(self._latest)

    def _control(self, msg: Displacement) -> None:
        t0 = time.perf_counter()
        self.take_setpoint()
        rec = self.loop.step(msg.sample_index, msg.position_m, msg.adc_saturated)
        self.after_step(msg, rec, t0)

    def take_setpoint(self) -> None:
        """The newest setpoint message, if one came since the last sample, into the loop."""
        setpoint = self._setpoints.take() if self._setpoints is not None else None
        if setpoint is not None:
            self._on_setpoint(setpoint)

    def after_step(self, msg: Displacement, rec: StepRecord | None, t0: float) -> None:
        """What follows a step of this node's loop (``t0``: when the step began, for the
        compute figures): the outputs, the fault's log line, the learning between samples."""
        if rec is not None:
            self._stream.sample(time.monotonic())
            self._publish(msg, rec)
            if rec.new_fault:
                self._log_fault(rec.fault_reason)
        elif self._cmd.sample_index == msg.sample_index:
            # a lockstep sample sent again (its command did not reach the sim): the same
            # command again, never a second step
            self.pub_cmd.publish(self._cmd)
        self._compute.add(time.perf_counter() - t0)
        report = self.loop.service_learning()       # between samples; cheap unless due
        if report is not None:
            self._publish_learning(msg, report)

    def use_loop(self, loop: ControlLoop) -> None:
        """The loop object this node talks to: the driver's loop process hands over a
        stand-in while it owns the control loop, and the control loop back when it stops
        (run_hardware wires the driver to this). A loop handed back means the fast loop
        stopped: the samples stop on purpose (deactivate) or its fault is latched already."""
        self.loop = loop
        self._stream.hold()
        self._wd_samples = loop.counters.samples

    def publish_learning_report(self, r: PeriodReport) -> None:
        """A period reported by the fast loop (run_hardware wires the driver to this)."""
        self._publish_learning(None, r)

    def _publish_learning(self, msg: Displacement | None, r: PeriodReport) -> None:
        m = LearningPeriod(run_id=r.run_id, period=r.period, erms_m=r.erms_m,
                           erms_pct=r.erms_pct, updated=r.updated, state=r.state)
        m.header.stamp = msg.header.stamp if msg is not None else \
            self.get_clock().now().to_msg()
        self.pub_learning.publish(m)
        self.get_logger().info(f'learning run {r.run_id} period {r.period}: e_rms '
                               f'{r.erms_m * 1e9:.1f} nm ({r.erms_pct:.4f} %), {r.state}')

    def _log_fault(self, reason: str) -> None:
        self.get_logger().error(f'fault latched: {reason}; ramping to the safe voltage, '
                                'call ~/reset_fault to resume')

    def _publish(self, msg: Displacement, rec: StepRecord) -> None:
        cmd = self._cmd
        cmd.header.stamp = msg.header.stamp
        cmd.header.frame_id = msg.header.frame_id
        cmd.sample_index = msg.sample_index
        cmd.voltage_v = rec.voltage_v
        self.pub_cmd.publish(cmd)
        if self._batch_wanted and self._batcher is not None:
            self._batcher.add(msg.sample_index, msg.header.stamp, rec)
        if not self._state_wanted:
            return
        s = self._state
        s.header.stamp = msg.header.stamp
        s.sample_index = msg.sample_index
        s.run_id = rec.run_id
        s.reference_m = rec.reference_m
        s.measured_m = rec.measured_m
        s.error_m = rec.error_m
        s.learned_m = rec.learned_m
        s.pi_output_m = rec.pi_output_m
        s.notch_output_m = rec.notch_output_m
        s.voltage_v = rec.voltage_v
        s.open_loop = rec.open_loop
        s.voltage_saturated = rec.voltage_saturated
        s.slew_limited = rec.slew_limited
        s.position_limited = rec.position_limited
        s.fault = rec.fault
        s.fault_reason = rec.fault_reason
        self.pub_state.publish(s)

    def destroy_node(self) -> None:
        if self._setpoints is not None:
            self._setpoints.destroy()
            self._setpoints = None
        super().destroy_node()

    # ---------------------------------------------------------------- supervision
    def _refresh_state_wanted(self) -> None:
        # A publish costs ~20 us here even with nobody listening: controller_state (a
        # diagnostic stream, one per sample) is only filled and published while someone
        # subscribes. Checked every watchdog period and when a trajectory starts.
        self._state_wanted = self.pub_state.get_subscription_count() > 0
        b = self._batcher
        if b is not None:
            wanted = b.wanted
            if self._batch_wanted and not wanted:
                b.flush()
            self._batch_wanted = wanted

    def _on_watchdog(self) -> None:
        self._refresh_state_wanted()
        now = time.monotonic()
        if self.external:
            # stepped in another thread or process: samples counted since the last check
            # are the sign of life
            n = self.loop.counters.samples
            if n != self._wd_samples:
                self._stream.sample(now)
                self._wd_samples = n
        if self._stream.check(now):
            why = 'displacement stream stopped (watchdog.timeout_s exceeded)'
            if self.loop.latch_fault(why):
                # the reason given, not read back: a loop in another process reports its
                # fault state a few ticks later
                self._log_fault(why)
                if self.on_fault is not None:
                    self.on_fault(why)

    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        loop = self.loop
        n = loop.counters
        c50, c99, cmax = self._compute.percentiles()
        values: dict[str, object] = {'achieved_rate_hz': self._rate.rate(now, n.samples)}
        values.update(n.as_dict())
        values.update(compute_p50_us=c50 * 1e6, compute_p99_us=c99 * 1e6,
                      compute_max_us=cmax * 1e6,
                      incompatible_qos_events=self.qos_watch.events,
                      references_outside_identified_range=self.outside_identified_range,
                      fault_latched=loop.fault, fault_reason=loop.fault_reason)
        trim = loop.gain_trim
        if not math.isnan(trim):
            values['gain_trim'] = trim
        if self._schedule is not None:
            l50, l99, lmax = self._schedule.lateness.percentiles()
            values.update(missed_samples=n.missed_samples + self._schedule.missed(now),
                          lateness_p50_us=l50 * 1e6, lateness_p99_us=l99 * 1e6,
                          lateness_max_us=lmax * 1e6)
        self.pub_diag.publish(diagnostic_array(self, 'controller', not loop.fault,
                                               loop.fault_reason or 'running', values))


def _tables_service(req: LearningTables.Request, resp: LearningTables.Response, done: str,
                    action: Callable[[str], int]) -> LearningTables.Response:
    """Save or load the learned tables at ``req.path``; the reason on failure."""
    try:
        resp.tables = action(req.path)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        resp.success, resp.message = False, f'{req.path}: {exc!r}'
        return resp
    resp.success, resp.message = True, f'{resp.tables} learned tables {done} {req.path}'
    return resp


def main(args: list[str] | None = None) -> None:
    run_node(CompensationNode, 'compensation', args)


if __name__ == '__main__':
    main()
