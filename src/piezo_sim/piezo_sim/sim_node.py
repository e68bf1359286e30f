"""sim_node: the simulated stage in place of the hardware (docs/design.md §4 timing, §6 plant).

Lockstep (default): this node owns /clock. It publishes displacement(t_k), waits for the
command stamped with sample k, steps the plant (the command acts from t_{k+1}) and only
then advances time. A command that does not arrive within ``lockstep.command_timeout_s``
(wall clock) is waited for as long as a compensation node publishes ``command_voltage`` (a
loaded machine makes it slow, and a held command would make the run differ from the offline
one), counted as late and warned about; with no publisher left, time stops and the sim
reports why in the log and /diagnostics (the DAC holds its value) until a command comes
again. A sample a fault hook kept from being sent is advanced past with the command held.
The simulation never hangs silently.

Free-running (``lockstep: false``): a wall-clock timer at rate_hz with the latest command
held, a stand-in for the hardware driver.
"""

import math
import time
from collections.abc import Mapping
from typing import Any

import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from piezo_common.ros.diagnostics import QosWatch, RateMeter, diagnostic_array
from piezo_common.ros.params import accept_numbers_given_as_text, declare
from piezo_common.ros.qos import CLOCK_QOS, DATA_QOS, DIAG_QOS
from piezo_common.ros.runner import run_node
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from piezo_interfaces.msg import CommandVoltage, Displacement

from .command_resend import CommandResend
from .plant import PiezoStagePlant, PlantOutput, PlantParams

_P = PlantParams()
PARAMS = (
    ('rate_hz', _P.rate_hz, 'simulation sample rate [Hz]'),
    ('lockstep', True, 'own /clock and advance only when the command for a sample arrives'),
    ('lockstep.command_timeout_s', 1.0, 'wall-clock wait for a command before it is '
     'reported late (and time stops if no compensation node is left) [s]'),
    ('lockstep.resend_after_s', 2.0, 'wall-clock wait for the command of a sample, with '
     'the compensation node alive, before the sample is sent again; from the second time '
     'on through a new command subscription, so a lost message or match cannot stop the '
     'clock for good [s]'),
    ('lockstep.wait_for_peers', True, 'start the clock only once displacement has a '
     'subscriber and command_voltage a publisher'),
    ('clock.publish_every_samples', 10, '/clock is published on every n-th sample (sample '
     'stamps stay exact; 10 = 0.5 ms of sim time at 20 kHz, a publish saved 9 times in 10)'),
    ('seed', _P.seed, 'seed of the sensor noise'),
    ('dac.bits', _P.dac_bits, 'DAC resolution [bit]'),
    ('dac.full_scale_v', _P.dac_full_scale_v, 'DAC full scale [V]'),
    ('amplifier.gain', _P.amplifier_gain, 'piezo amplifier gain [V/V]'),
    ('amplifier.max_v', _P.amplifier_max_v, 'amplifier output clamp [V]'),
    ('stroke_m', _P.stroke_m, 'displacement at full voltage on the major loop [m]'),
    ('hysteresis.width', _P.hysteresis_width, 'share of the play operators [-]'),
    ('hysteresis.quadratic', _P.hysteresis_quadratic, 'asymmetry of the output map [-]'),
    ('creep.gains', list(_P.creep_gains), 'creep lag gains [-]'),
    ('creep.time_constants_s', list(_P.creep_time_constants_s), 'creep lags [s]'),
    ('vibration.enabled', _P.vibration_enabled, 'eq. 8 dynamics on'),
    ('vibration.gain_scale', _P.vibration_gain_scale, 'vibration DC gain factor [-]'),
    ('vibration.frequency_scale', _P.vibration_frequency_scale, 'factor on all eq. 8 '
     'zeros and poles [-]'),
    ('sensor.gain_m_per_v', _P.sensor_gain_m_per_v, 'strain gauge gain [m/V]'),
    ('sensor.noise_m', _P.sensor_noise_m, 'sensor white noise sigma [m]'),
    ('sensor.sign', _P.sensor_sign, 'sensor polarity (+1; -1 to test inverted wiring)'),
    ('adc.bits', _P.adc_bits, 'ADC resolution [bit]'),
    ('adc.full_scale_v', _P.adc_full_scale_v, 'ADC full scale [V]'),
)


class SimFaultHooks:
    """Faults a real stage can have, switched on from a test or the soak (never by a user
    parameter): ``drop_displacement`` (the sensor link is down: the plant keeps stepping but
    no ``displacement`` is sent) and ``pin_adc_samples`` (the next n samples report the ADC
    at a rail)."""

    __slots__ = ('drop_displacement', 'pin_adc_samples')

    def __init__(self) -> None:
        self.drop_displacement = False
        self.pin_adc_samples = 0


def plant_params_from(values: Mapping[str, Any]) -> PlantParams:
    return PlantParams(
        rate_hz=float(values['rate_hz']), dac_bits=int(values['dac.bits']),
        dac_full_scale_v=values['dac.full_scale_v'], amplifier_gain=values['amplifier.gain'],
        amplifier_max_v=values['amplifier.max_v'], stroke_m=values['stroke_m'],
        hysteresis_width=values['hysteresis.width'],
        hysteresis_quadratic=values['hysteresis.quadratic'],
        creep_gains=tuple(values['creep.gains']),
        creep_time_constants_s=tuple(values['creep.time_constants_s']),
        vibration_enabled=values['vibration.enabled'],
        vibration_gain_scale=values['vibration.gain_scale'],
        vibration_frequency_scale=values['vibration.frequency_scale'],
        sensor_gain_m_per_v=values['sensor.gain_m_per_v'],
        sensor_noise_m=values['sensor.noise_m'], sensor_sign=values['sensor.sign'],
        adc_bits=int(values['adc.bits']), adc_full_scale_v=values['adc.full_scale_v'],
        seed=int(values['seed']))


class SimNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__('sim', **kwargs)
        # parameter values by name (their types are the declarations' in PARAMS)
        self.values: dict[str, Any] = {n: declare(self, n, d, desc, read_only=True)
                                       for n, d, desc in PARAMS}
        self.plant = PiezoStagePlant(plant_params_from(self.values))
        accept_numbers_given_as_text(self)
        self.rate_hz = float(self.values['rate_hz'])
        self._clock_every = max(1, int(self.values['clock.publish_every_samples']))
        if self.get_parameter('use_sim_time').value:
            # The sim owns /clock: following its own clock would only add a callback per
            # publish. Its own time stays the wall clock.
            self.set_parameters([rclpy.parameter.Parameter('use_sim_time', value=False)])
        self.lockstep = self.values['lockstep']
        self.pub_disp = self.create_publisher(Displacement, 'displacement', DATA_QOS)
        self.pub_clock = self.create_publisher(Clock, '/clock', CLOCK_QOS) \
            if self.lockstep else None
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', DIAG_QOS)
        self.qos_watch = QosWatch(self)
        self._sub_cmd = self._subscribe_commands()
        self.k = 0
        self.command_v = 0.0            # the DAC holds 0 V until the first command
        self.rejected_commands = 0
        self.clamped_commands = 0
        self.missed_commands = 0         # samples advanced without a command (not sent)
        self.late_commands = 0           # samples whose command came after the timeout
        self.stale_commands = 0
        self.resend = CommandResend(self.values['lockstep.resend_after_s'])
        self.peer_lost = ''              # why time stopped: the compensation node is gone
        self._dropped = False
        self._late_sample = -1
        self._started = False
        self._waiting_since = time.monotonic()   # since the last sample went out
        self._msg = Displacement()
        self.faults = SimFaultHooks()
        self._clock_msg = Clock()
        self._rate = RateMeter(time.monotonic())
        steady = rclpy.clock.Clock(clock_type=rclpy.clock.ClockType.STEADY_TIME)
        if self.lockstep:
            self.create_timer(0.05, self._on_lockstep_supervisor, clock=steady)
        else:
            self._started = True
            self.create_timer(1.0 / self.rate_hz, self._on_free_run, clock=steady)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)

    def _subscribe_commands(self) -> Any:
        return self.create_subscription(
            CommandVoltage, 'command_voltage', self._on_command, DATA_QOS,
            event_callbacks=self.qos_watch.callbacks('command_voltage'))

    @property
    def clock_started(self) -> bool:
        """Stepping: free-running, or in lockstep once its peers were discovered."""
        return self._started

    def _stamp(self, k: int) -> Time:
        ns = int(round(k * 1e9 / self.rate_hz))
        t = Time(sec=ns // 10**9, nanosec=ns % 10**9)
        return t

    def _publish_sample(self, out: PlantOutput) -> None:
        stamp = self._stamp(self.k - 1)
        if self.pub_clock is not None and (self.k - 1) % self._clock_every == 0:
            self._clock_msg.clock = stamp
            self.pub_clock.publish(self._clock_msg)
        m = self._msg
        m.header.stamp = stamp
        m.header.frame_id = 'stage'
        m.sample_index = self.k - 1
        m.position_m = out.position_m
        m.sensor_voltage_v = out.sensor_voltage_v
        m.adc_saturated = out.adc_saturated
        hooks = self.faults
        if hooks.pin_adc_samples > 0:
            hooks.pin_adc_samples -= 1
            m.adc_saturated = True
        self._dropped = hooks.drop_displacement
        if not self._dropped:
            self.pub_disp.publish(m)
        self._waiting_since = time.monotonic()

    def _accept(self, v: float) -> float:
        if not math.isfinite(v):
            self.rejected_commands += 1
            return self.command_v
        if v < 0.0 or v > self.plant.p.amplifier_max_v:
            self.clamped_commands += 1          # the amplifier clamps it, as a real one does
        return v

    def _advance(self) -> None:
        # plant.step(command in force from t_k) -> sample at t_k; self.k counts samples out
        out = self.plant.step(self.command_v)
        self.k += 1
        self._publish_sample(out)

    def _on_command(self, msg: CommandVoltage) -> None:
        v = self._accept(msg.voltage_v)
        if not self.lockstep:
            self.command_v = v
            return
        if not self._started or msg.sample_index != self.k - 1:
            self.stale_commands += 1            # late duplicate, or for another sample
            return
        self.command_v = v
        if self.peer_lost:
            self.get_logger().info(f'a command again: resuming at sample {self.k}')
            self.peer_lost = ''
        self._advance()

    def _on_lockstep_supervisor(self) -> None:
        now = time.monotonic()
        if not self._started:
            if self.values['lockstep.wait_for_peers'] and (
                    self.count_subscribers('displacement') == 0
                    or self.count_publishers('command_voltage') == 0):
                return
            self._started = True
            self.get_logger().info('peers present: starting the lockstep clock')
            self._advance()
            return
        if now - self._waiting_since <= self.values['lockstep.command_timeout_s']:
            return
        if self._dropped:
            # the sample was never sent (a fault hook): no command can come for it
            self.missed_commands += 1
            self.get_logger().warn(
                f'sample {self.k - 1} was not sent; holding {self.command_v:.3f} V and '
                'advancing', throttle_duration_sec=5.0)
            self._advance()
        elif self.count_publishers('command_voltage') == 0:
            # the compensation node is gone: a fault with its reason, not a held command
            if not self.peer_lost:
                self.peer_lost = ('no command_voltage publisher: the compensation node is '
                                  f'gone; time stopped at sample {self.k - 1}, the DAC holds '
                                  f'{self.command_v:.3f} V')
                self.get_logger().error(self.peer_lost)
        else:
            # A slow peer (a loaded machine) is waited for: a held command would replace a
            # computed one and the run would no longer be the offline one.
            if self._late_sample != self.k - 1:
                self._late_sample = self.k - 1
                self.late_commands += 1
            self.get_logger().warn(
                f'no command for sample {self.k - 1} after '
                f'{now - self._waiting_since:.1f} s; waiting for the compensation node '
                '(it is alive)', throttle_duration_sec=5.0)
            attempt = self.resend.due(self.k - 1, now - self._waiting_since)
            if attempt:
                self._resend(attempt)

    def _resend(self, attempt: int) -> None:
        """The sample out once more, from the second attempt through a new command
        subscription (``command_resend``)."""
        if attempt > 1:
            self.destroy_subscription(self._sub_cmd)
            self._sub_cmd = self._subscribe_commands()
            self.resend.resubscriptions += 1
        self.get_logger().warn(f'sample {self.k - 1} sent again'
                               + (' through a new command subscription' if attempt > 1 else ''))
        self.pub_disp.publish(self._msg)

    def _on_free_run(self) -> None:
        self._advance()

    def _publish_diagnostics(self) -> None:
        rate = self._rate.rate(time.monotonic(), self.k)
        ok = self.missed_commands == 0 and not self.peer_lost
        self.pub_diag.publish(diagnostic_array(
            self, 'simulated stage', ok, self.peer_lost or
            ('lockstep' if self.lockstep else 'free-running'),
            {'samples': self.k, 'steps_per_s_wall': rate, 'sim_time_s': self.k / self.rate_hz,
             'missed_commands': self.missed_commands, 'late_commands': self.late_commands,
             'stale_commands': self.stale_commands,
             'resent_samples': self.resend.resent_samples,
             'resubscriptions': self.resend.resubscriptions,
             'rejected_commands': self.rejected_commands,
             'clamped_commands': self.clamped_commands, 'command_v': self.command_v,
             'incompatible_qos_events': self.qos_watch.events}))


def main(args: list[str] | None = None) -> None:
    run_node(SimNode, 'sim', args)


if __name__ == '__main__':
    main()
