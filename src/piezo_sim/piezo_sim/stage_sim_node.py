"""stage_sim_node: a simulated stage of 1 to 3 axes with their cross-coupling
(``stage_plant``), in lockstep with one controller of every axis.

Per axis, the topics of a one-axis sim under the axis' name: ``<axis>/displacement`` out,
``<axis>/command_voltage`` in (so ``/stage/x/displacement`` in the namespace ``/stage``).
Lockstep: for sample k the node publishes every axis' displacement(t_k) and advances only
once every axis' command for k has come, all applied from t_{k+1} together; ``/clock`` is
its own. A late command is waited for while every axis' ``command_voltage`` has a publisher
(reported late in the log and ``/diagnostics``); with one gone, time stops and the node says
which (as ``sim_node``).

Parameters: ``axes`` (read-only, e.g. ``[x, y]``), every plant parameter of ``sim_node`` for
all axes and, under an axis' name, for that axis (``y.vibration.frequency_scale``),
``coupling.static`` and ``coupling.dynamic`` (N x N, row-major, row = the axis that sees the
motion). ``config/xy_stage_sim.yaml`` is a two-axis stage.
"""

import time
from collections.abc import Callable
from typing import Any

import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from piezo_common.ros.diagnostics import RateMeter, diagnostic_array
from piezo_common.ros.params import accept_numbers_given_as_text, declare
from piezo_common.ros.qos import CLOCK_QOS, DATA_QOS, DIAG_QOS
from piezo_common.ros.runner import run_node
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from piezo_interfaces.msg import CommandVoltage, Displacement

from .command_resend import CommandResend
from .sim_node import PARAMS
from .stage_plant import PLANT_VALUE_FIELDS, StagePlant, stage_params_from_values

RUN_PARAMS = ('rate_hz', 'lockstep.command_timeout_s', 'lockstep.resend_after_s',
              'lockstep.wait_for_peers', 'clock.publish_every_samples')


class StageSimNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__('sim', **kwargs)
        axes = self.declare_parameter(
            'axes', ['x', 'y'], ParameterDescriptor(
                description='names of the stage axes, 1 to 3 (topics <axis>/...)',
                type=ParameterType.PARAMETER_STRING_ARRAY, read_only=True)).value
        by_name = {n: (d, desc) for n, d, desc in PARAMS}
        values: dict[str, Any] = {n: declare(self, n, by_name[n][0], by_name[n][1], True)
                  for n in RUN_PARAMS}
        plant_values: dict[str, Any] = {}
        for name in PLANT_VALUE_FIELDS:
            default, desc = by_name[name]
            shared = declare(self, name, default, desc, True)
            plant_values[name] = shared
            for a in axes:
                v = declare(self, f'{a}.{name}', shared, f'axis {a}: {desc}', True)
                if v != shared:
                    plant_values[f'{a}.{name}'] = v
        n = len(axes)
        for name in ('coupling.static', 'coupling.dynamic'):
            plant_values[name] = declare(self, name, [0.0] * (n * n),
                                         f'{name[9:]} coupling, {n} x {n} row-major, row = '
                                         'the axis that sees the motion [-]', True)
        plant_values.update(axes=list(axes), rate_hz=values['rate_hz'])
        self.stage_params = stage_params_from_values(plant_values)   # ValueError: refused
        self.plant = StagePlant(self.stage_params)
        accept_numbers_given_as_text(self)
        if self.get_parameter('use_sim_time').value:
            self.set_parameters([rclpy.parameter.Parameter('use_sim_time', value=False)])
        self.axes = tuple(axes)
        self.rate_hz = float(values['rate_hz'])
        self.values = values
        self._clock_every = max(1, int(values['clock.publish_every_samples']))
        self.pub_disp = [self.create_publisher(Displacement, f'{a}/displacement', DATA_QOS)
                         for a in self.axes]
        self._subs = [self._subscribe_commands(i) for i in range(n)]
        self.pub_clock = self.create_publisher(Clock, '/clock', CLOCK_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', DIAG_QOS)
        self.k = 0
        self.commands_v = [0.0] * n           # every DAC holds 0 V until its first command
        self._got = [False] * n
        self.rejected_commands = self.stale_commands = self.late_commands = 0
        self.resend = CommandResend(values['lockstep.resend_after_s'])
        self.peer_lost = ''
        self._late_sample = -1
        self._started = False
        self._waiting_since = time.monotonic()
        self._msgs = [Displacement() for _ in self.axes]
        self._clock_msg = Clock()
        self._rate = RateMeter(time.monotonic())
        steady = rclpy.clock.Clock(clock_type=rclpy.clock.ClockType.STEADY_TIME)
        self.create_timer(0.05, self._on_supervisor, clock=steady)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self.get_logger().info(f'simulated stage of axes {", ".join(self.axes)} at '
                               f'{self.rate_hz:g} Hz, lockstep')

    def _command_callback(self, i: int) -> Callable[[CommandVoltage], None]:
        return lambda msg: self._on_command(i, msg)

    def _subscribe_commands(self, i: int) -> Any:
        return self.create_subscription(CommandVoltage, f'{self.axes[i]}/command_voltage',
                                        self._command_callback(i), DATA_QOS)

    @property
    def clock_started(self) -> bool:
        return self._started

    def _stamp(self, k: int) -> Time:
        ns = int(round(k * 1e9 / self.rate_hz))
        return Time(sec=ns // 10**9, nanosec=ns % 10**9)

    def _advance(self) -> None:
        outs = self.plant.step(self.commands_v)
        stamp = self._stamp(self.k)
        if self.k % self._clock_every == 0:
            self._clock_msg.clock = stamp
            self.pub_clock.publish(self._clock_msg)
        for i, out in enumerate(outs):
            m = self._msgs[i]
            m.header.stamp = stamp
            m.header.frame_id = f'stage_{self.axes[i]}'
            m.sample_index = self.k
            m.position_m = out.position_m
            m.sensor_voltage_v = out.sensor_voltage_v
            m.adc_saturated = out.adc_saturated
            self._got[i] = False
            self.pub_disp[i].publish(m)
        self.k += 1
        self._waiting_since = time.monotonic()

    def _on_command(self, i: int, msg: CommandVoltage) -> None:
        v = msg.voltage_v
        if not (v - v == 0.0):                  # NaN or inf: the DAC keeps its value
            self.rejected_commands += 1
            return
        if not self._started or msg.sample_index != self.k - 1 or self._got[i]:
            self.stale_commands += 1
            return
        self.commands_v[i] = v
        self._got[i] = True
        if all(self._got):
            if self.peer_lost:
                self.get_logger().info(f'every axis commands again: resuming at {self.k}')
                self.peer_lost = ''
            self._advance()

    def _on_supervisor(self) -> None:
        if not self._started:
            if self.values['lockstep.wait_for_peers'] and any(
                    self.count_subscribers(f'{a}/displacement') == 0
                    or self.count_publishers(f'{a}/command_voltage') == 0 for a in self.axes):
                return
            self._started = True
            self.get_logger().info('peers present: starting the lockstep clock')
            self._advance()
            return
        now = time.monotonic()
        if now - self._waiting_since <= self.values['lockstep.command_timeout_s']:
            return
        gone = [a for a in self.axes if self.count_publishers(f'{a}/command_voltage') == 0]
        waiting = [a for a, got in zip(self.axes, self._got) if not got]
        if gone:
            if not self.peer_lost:
                self.peer_lost = (f'no command_voltage publisher for axis {", ".join(gone)}: '
                                  f'time stopped at sample {self.k - 1}, the DACs hold '
                                  + ', '.join(f'{v:.3f}' for v in self.commands_v) + ' V')
                self.get_logger().error(self.peer_lost)
            return
        if self._late_sample != self.k - 1:
            self._late_sample = self.k - 1
            self.late_commands += 1
        self.get_logger().warn(f'no command of axis {", ".join(waiting)} for sample '
                               f'{self.k - 1} after {now - self._waiting_since:.1f} s; '
                               'waiting (its publisher is alive)', throttle_duration_sec=5.0)
        attempt = self.resend.due(self.k - 1, now - self._waiting_since)
        if attempt:
            self._resend(attempt)

    def _resend(self, attempt: int) -> None:
        """Every axis' sample out once more (the stage node steps once all are in), from
        the second attempt through new command subscriptions of the axes still without a
        command (``command_resend``)."""
        if attempt > 1:
            for i in [i for i, got in enumerate(self._got) if not got]:
                self.destroy_subscription(self._subs[i])
                self._subs[i] = self._subscribe_commands(i)
                self.resend.resubscriptions += 1
        self.get_logger().warn(f'sample {self.k - 1} sent again'
                               + (' through new command subscriptions' if attempt > 1 else ''))
        for pub, msg in zip(self.pub_disp, self._msgs):
            pub.publish(msg)

    def _publish_diagnostics(self) -> None:
        rate = self._rate.rate(time.monotonic(), self.k)
        self.pub_diag.publish(diagnostic_array(
            self, 'simulated stage', not self.peer_lost, self.peer_lost or 'lockstep',
            {'axes': ','.join(self.axes), 'samples': self.k, 'steps_per_s_wall': rate,
             'sim_time_s': self.k / self.rate_hz, 'late_commands': self.late_commands,
             'resent_samples': self.resend.resent_samples,
             'resubscriptions': self.resend.resubscriptions,
             'stale_commands': self.stale_commands,
             'rejected_commands': self.rejected_commands,
             **{f'{a}.command_v': v for a, v in zip(self.axes, self.commands_v)}}))


def main(args: list[str] | None = None) -> None:
    run_node(StageSimNode, 'sim', args)


if __name__ == '__main__':
    main()
