"""compensation_node: the integrated controller as a thin ROS 2 adapter around the core.

Per displacement sample k (lockstep) or per timer tick (wall clock): take the reference
(setpoint topic, or a built-in trajectory run), run ``CompensationChain.step`` once,
publish ``command_voltage`` (stamped with sample k's time) and ``controller_state``.
Parameter updates are validated as a set by the same code the offline tools use and are
swapped in at the next sample boundary. Faults (stale, NaN or pinned sensor, divergence,
exceptions) latch the chain's safe state until ``~/reset_fault``.
"""

import math
import time

import rclpy
from rclpy.node import Node
from rcl_interfaces.msg import SetParametersResult
from std_srvs.srv import Trigger

from piezo_interfaces.msg import CommandVoltage, ControllerState, Displacement, Setpoint
from piezo_interfaces.srv import StartTrajectory, StopTrajectory
from diagnostic_msgs.msg import DiagnosticArray

from . import feedforward, trajectories
from .chain import CompensationChain
from .parameters import SPECS, config_from_values, supervisor_limits_from_values
from .supervision import LoopSupervisor
from .ros_common import DATA_QOS, DIAG_QOS, SETPOINT_QOS, STATE_QOS, QosWatch, declare, \
    diagnostic_array, run_node
from .timing_stats import PeriodicSchedule, TimingRing


class TrajectoryRun:
    __slots__ = ('run_id', 'values', 'start_k', 'open_loop', 'kind', 'ff')

    def __init__(self, run_id, values, start_k, open_loop, kind, ff=None):
        self.run_id, self.values, self.start_k = run_id, values, start_k
        self.ff = ff                  # 2-DOF feedforward per sample [m], or None
        self.open_loop, self.kind = open_loop, kind


class CompensationNode(Node):
    def __init__(self, **kwargs):
        super().__init__('compensation', **kwargs)
        self._values = {s.name: declare(self, s.name, s.default, s.description, s.read_only)
                        for s in SPECS}
        self.chain = CompensationChain(config_from_values(self._values))
        self._pending = None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._ts = 1.0 / self._values['rate_hz']

        self.pub_cmd = self.create_publisher(CommandVoltage, 'command_voltage', DATA_QOS)
        self.pub_state = self.create_publisher(ControllerState, 'controller_state', STATE_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', DIAG_QOS)
        self.qos_watch = QosWatch(self)
        self.create_subscription(Displacement, 'displacement', self._on_displacement, DATA_QOS,
                                 event_callbacks=self.qos_watch.callbacks('displacement'))
        self.create_subscription(Setpoint, 'setpoint', self._on_setpoint, SETPOINT_QOS,
                                 event_callbacks=self.qos_watch.callbacks('setpoint'))
        self.create_service(StartTrajectory, '~/start_trajectory', self._on_start)
        self.create_service(StopTrajectory, '~/stop_trajectory', self._on_stop)
        self.create_service(Trigger, '~/reset_fault', self._on_reset)

        self._setpoint_m = 0.0
        self._run = None
        self._pending_run = None
        self._next_run_id = 1
        self._last_k = -1
        self._last_y = float('nan')
        self._latest = None          # latest displacement (timer mode)
        # counters for /diagnostics
        self.samples = 0
        self.missed_samples = 0
        self.duplicate_samples = 0
        self.rejected_setpoints = 0
        self.rejected_samples = 0
        self.saturated_samples = 0
        self.slew_limited_samples = 0
        self.position_limited_samples = 0
        self.faults = 0
        self.supervisor = LoopSupervisor(supervisor_limits_from_values(self._values), self._ts)
        self._setpoint_m = 0.0
        self._preview = self._make_preview()
        self._compute = TimingRing()
        self._last_sample_wall = None
        self._diag_t0 = time.monotonic()
        self._diag_samples0 = 0

        # Messages reused every sample: the hot path fills fields, it does not allocate.
        self._cmd = CommandVoltage()
        self._state = ControllerState()
        self._state_wanted = True

        wd = self._values['watchdog.timeout_s']
        self._wd_period = wd / 4.0
        self._wd_last_tick = time.monotonic()
        steady = rclpy.clock.Clock(clock_type=rclpy.clock.ClockType.STEADY_TIME)
        self.create_timer(self._wd_period, self._on_watchdog, clock=steady)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        if not self._values['lockstep']:
            self._schedule = PeriodicSchedule(self._ts, time.monotonic() + self._ts)
            self.create_timer(self._ts, self._on_timer, clock=steady)
        self.get_logger().info(
            f"compensation at {self._values['rate_hz']:g} Hz, "
            f"{'lockstep on displacement' if self._values['lockstep'] else 'wall-clock timer'}")

    def _make_preview(self):
        v = self._values
        taps = v['two_dof.fir_taps']
        if v['two_dof.enabled'] and v['two_dof.stream_preview'] and len(taps) > 1:
            return feedforward.PreviewFir(taps, self._setpoint_m)
        return None

    # ---------------------------------------------------------------- parameters
    def _on_set_parameters(self, params):
        values = dict(self._values)
        for p in params:
            if p.name in values:
                values[p.name] = p.value
        try:
            config = config_from_values(values)
        except (ValueError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self._values = values
        self._pending_supervision = supervisor_limits_from_values(values)
        self._pending = config          # taken at the next sample boundary
        return SetParametersResult(successful=True)

    # ---------------------------------------------------------------- inputs
    def _on_setpoint(self, msg):
        y = msg.position_m
        if not math.isfinite(y) or abs(y) > 1.0:
            self.rejected_setpoints += 1
            self.get_logger().warn(f'setpoint {y!r} rejected (not a finite position in m); '
                                   f'last valid {self._setpoint_m:g} m kept',
                                   throttle_duration_sec=1.0)
            return
        st = msg.header.stamp
        if st.sec or st.nanosec:   # zero stamp (ros2 topic pub default) = "now"
            age = (self.get_clock().now().nanoseconds - (st.sec * 10**9 + st.nanosec)) * 1e-9
            max_age = self._values['setpoint.max_age_s']
            if age > max_age or age < -max_age:
                self.rejected_setpoints += 1
                self.get_logger().warn(f'setpoint rejected: stamp {age:+.3f} s from now '
                                       f'(limit {max_age:g} s)', throttle_duration_sec=1.0)
                return
        self._setpoint_m = y

    def _on_start(self, req, resp):
        self._refresh_state_wanted()
        try:
            values = trajectories.generate(
                req.kind, self._values['rate_hz'], req.duration_s, req.amplitude, req.offset,
                req.frequency_hz, req.step_period_s, list(req.levels), list(req.samples),
                req.seed)
        except ValueError as exc:
            resp.success, resp.message = False, str(exc)
            return resp
        run_id = self._next_run_id
        self._next_run_id += 1
        start_k = self._last_k + 1
        ff = None
        if self._values['two_dof.enabled'] and not req.open_loop_voltage:
            c = self.chain.config
            clamped = values.clip(c.position_min_m, c.position_max_m)
            ff = feedforward.apply(self._values['two_dof.fir_taps'], clamped,
                                   before_m=self.chain.reference_m).tolist()
        self._pending_run = TrajectoryRun(run_id, values.tolist(), start_k,
                                          req.open_loop_voltage, req.kind, ff)
        resp.success, resp.run_id, resp.start_sample_index = True, run_id, start_k
        resp.message = f'{req.kind} run {run_id}: {len(values)} samples from k={start_k}'
        return resp

    def _on_stop(self, req, resp):
        self._run = self._pending_run = None
        resp.success, resp.message = True, 'stopped; reference = setpoint topic'
        return resp

    def _on_reset(self, req, resp):
        reason = self.chain.fault_reason
        self.chain.reset_fault()
        self.supervisor.reset()
        resp.success = True
        resp.message = f'fault cleared ({reason})' if reason else 'no fault was latched'
        return resp

    # ---------------------------------------------------------------- the loop
    def _on_displacement(self, msg):
        if self._values['lockstep']:
            self._control(msg)
        else:
            self._latest = msg

    def _on_timer(self):
        if not self._schedule.tick(time.monotonic()):
            return
        if self._latest is not None:
            self._control(self._latest)

    def _fault(self, reason):
        if not self.chain.fault:
            self.faults += 1
            self.get_logger().error(f'fault latched: {reason}; ramping to the safe voltage, '
                                    'call ~/reset_fault to resume')
        self.chain.latch_fault(reason)

    def _control(self, msg):
        t0 = time.perf_counter()
        try:
            self._step(msg)
        except Exception as exc:  # noqa: BLE001 - the boundary: never let the loop die (E2)
            self._fault(f'exception in the control step: {exc!r}')
            try:
                self._publish(msg, self.chain.step(0.0, 0.0), None)
            except Exception:  # noqa: BLE001
                pass
        self._compute.add(time.perf_counter() - t0)

    def _step(self, msg):
        k = msg.sample_index
        if k == self._last_k and self._values['lockstep']:
            self.duplicate_samples += 1
            return
        if self._last_k >= 0 and k > self._last_k + 1:
            self.missed_samples += k - self._last_k - 1
        self._last_k = k
        self._last_sample_wall = time.monotonic()
        self.samples += 1
        if self._pending is not None:
            self.chain.apply(self._pending)
            self.supervisor.set_limits(self._pending_supervision)
            self._pending = None
            self._preview = self._make_preview()
        if self._pending_run is not None and k >= self._pending_run.start_k:
            self._run, self._pending_run = self._pending_run, None
        chain = self.chain
        y = msg.position_m
        finite = math.isfinite(y)
        if not finite:
            self.rejected_samples += 1
            y = self._last_y if math.isfinite(self._last_y) else 0.0
        else:
            self._last_y = y
        reason = self.supervisor.measurement(finite, msg.adc_saturated)
        if reason:
            self._fault(reason)
        run = self._run
        if run is not None:
            i = k - run.start_k
            if i >= len(run.values):
                self._setpoint_m = run.values[-1] if not run.open_loop else self._setpoint_m
                self._run = run = None
                if self._preview is not None:
                    self._preview.reset(self._setpoint_m)
        if run is not None and run.open_loop:
            v = chain.step_voltage(run.values[i], y)
        elif run is not None:
            v = chain.step(run.values[i], y, run.ff[i] if run.ff is not None else None)
        elif self._preview is not None:
            ref, ff = self._preview.step(self._setpoint_m)
            v = chain.step(ref, y, ff)
        else:
            v = chain.step(self._setpoint_m, y)
        if run is None or not run.open_loop:
            if chain.config.feedback_enabled and not chain.fault:
                reason = self.supervisor.loop(chain.error_m, chain.limiter.slew_limited)
                if reason:
                    self._fault(reason)
        lim = chain.limiter
        if lim.saturated_high or lim.saturated_low:
            self.saturated_samples += 1
        if lim.slew_limited:
            self.slew_limited_samples += 1
        if chain.position_limited:
            self.position_limited_samples += 1
        self._publish(msg, v, run)

    def _publish(self, msg, v, run):
        chain = self.chain
        cmd = self._cmd
        cmd.header.stamp = msg.header.stamp
        cmd.header.frame_id = msg.header.frame_id
        cmd.sample_index = msg.sample_index
        cmd.voltage_v = v
        self.pub_cmd.publish(cmd)
        if not self._state_wanted:
            return
        s = self._state
        s.header.stamp = msg.header.stamp
        s.sample_index = msg.sample_index
        s.run_id = run.run_id if run is not None else 0
        s.reference_m = chain.reference_m
        s.measured_m = msg.position_m
        s.error_m = chain.error_m
        s.pi_output_m = chain.pi_output_m
        s.notch_output_m = chain.notch_output_m
        s.voltage_v = v
        s.open_loop = run is not None and run.open_loop
        lim = chain.limiter
        s.voltage_saturated = lim.saturated_high or lim.saturated_low
        s.slew_limited = lim.slew_limited
        s.position_limited = chain.position_limited
        s.fault = chain.fault
        s.fault_reason = chain.fault_reason
        self.pub_state.publish(s)

    # ---------------------------------------------------------------- supervision
    def _refresh_state_wanted(self):
        # A publish costs ~20 us here even with nobody listening: controller_state (a
        # diagnostic stream, one per sample) is only filled and published while someone
        # subscribes. Checked every watchdog period and when a trajectory starts.
        self._state_wanted = self.pub_state.get_subscription_count() > 0

    def _on_watchdog(self):
        self._refresh_state_wanted()
        now = time.monotonic()
        if now - self._wd_last_tick > 2 * self._wd_period + self._values['watchdog.timeout_s']:
            # This process itself was not running (paused, swapped, blocked by a caller):
            # that is no evidence against the sensor stream, so restart the measurement.
            self._last_sample_wall = now if self._last_sample_wall is not None else None
        elif (self._last_sample_wall is not None and
              now - self._last_sample_wall > self._values['watchdog.timeout_s']):
            self._fault('displacement stream stopped (watchdog.timeout_s exceeded)')
            self._last_sample_wall = None
        self._wd_last_tick = now

    def _publish_diagnostics(self):
        now = time.monotonic()
        rate = (self.samples - self._diag_samples0) / max(now - self._diag_t0, 1e-9)
        self._diag_t0, self._diag_samples0 = now, self.samples
        c50, c99, cmax = self._compute.percentiles()
        values = {'achieved_rate_hz': rate, 'samples': self.samples,
                  'missed_samples': self.missed_samples + (
                      0 if self._values['lockstep'] else self._schedule.missed(now)),
                  'duplicate_samples': self.duplicate_samples,
                  'compute_p50_us': c50 * 1e6, 'compute_p99_us': c99 * 1e6,
                  'compute_max_us': cmax * 1e6,
                  'saturated_samples': self.saturated_samples,
                  'slew_limited_samples': self.slew_limited_samples,
                  'position_limited_samples': self.position_limited_samples,
                  'rejected_setpoints': self.rejected_setpoints,
                  'rejected_samples': self.rejected_samples, 'faults': self.faults,
                  'incompatible_qos_events': self.qos_watch.events,
                  'fault_latched': self.chain.fault, 'fault_reason': self.chain.fault_reason}
        if not self._values['lockstep']:
            l50, l99, lmax = self._schedule.lateness.percentiles()
            values.update(lateness_p50_us=l50 * 1e6, lateness_p99_us=l99 * 1e6,
                          lateness_max_us=lmax * 1e6)
        msg = self.chain.fault_reason or 'running'
        self.pub_diag.publish(diagnostic_array(self, 'controller', not self.chain.fault, msg,
                                               values))


def main(args=None):
    run_node(CompensationNode, 'compensation', args)


if __name__ == '__main__':
    main()
