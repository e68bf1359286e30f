"""Soak of the hardware default: the fast loop in its process, faults injected while it runs.

The driver and compensation nodes of ``config/hardware.yaml`` with ``backend: sim`` (the
simulated plant inside the loop process), created here as ``run_hardware`` creates them, and
a ``record_bag`` process recording ``controller_state_batch``. Faults cycle through:

- ``loop_kill``: the loop process SIGKILLed; the driver takes the device back and ramps;
  recovery goes through the driver's own lifecycle (deactivate -> activate starts a new
  loop process) and one reset;
- ``dac_errors`` (5 failed writes), ``dac_dead`` (the DAC does not answer for 0.3 s),
  ``adc_nan``, ``adc_pinned``, ``adc_frozen``: through the sim backend's ``inject`` hook,
  called in the loop process between two ticks;
- ``setpoint_flood`` (20 000 setpoints as fast as they go), ``param_storm`` (60 atomic
  sets, every third invalid), ``viewers`` (three processes subscribing to the per-sample
  and batch topics, then stopped by SIGINT, as Ctrl-C does), ``recorder_kill``
  (record_bag SIGKILLed mid-bag and started again), ``learning_interrupt`` (a learning
  scan stopped after 0.3 s).

Each must be detected (the fault latched, the invalid sets refused, or for the load cases
the loop going on without a fault) and recovered (one reset, tracking within 1 % within
5 s). Checked on every sample of the batches this process receives: the voltage written is
finite, within 0-150 V and within the slew limit of the previous sample; after a fault the
voltage reaches the safe 0 V within the ramp time once the DAC answers; the sample indices
are contiguous (a new loop process starts again at 0). The recorder's last bag is read
back and its indices checked too.

    make soak SOAK_S=900                      # both soaks
    ros2 run piezo_bringup soak_hardware --duration-s 900 --fault-every-s 5
"""

import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from typing import Any, cast

import numpy as np
import rclpy
from ament_index_python.packages import get_package_share_directory
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState
from piezo_common.flags import FAULT
from piezo_common.ros.qos import BATCH_QOS, SETPOINT_QOS
from piezo_common.ros.runner import init_with_stop_signals
from rcl_interfaces.srv import SetParametersAtomically
from rclpy.experimental import EventsExecutor
from std_srvs.srv import Trigger

from piezo_compensation.tools.bag_io import read_batches
from piezo_interfaces.msg import ControllerStateBatch, Setpoint
from piezo_interfaces.srv import StartTrajectory, StopTrajectory
from piezo_runtime.loop_requests import BackendFaultsLeft, InjectBackendFaults

from .discovery import default_discovery
from .run_graph import ros_args
from .run_hardware import activate, make_hardware_nodes
from .soak import (
    HoldingSpin,
    SoakReports,
    param_storm,
    rss_mb,
    run_schedule,
    schedule_arguments,
)

TARGET_M = 30e-6
SLEW_V_PER_S = 2e5
VIEWER = '''
import sys, rclpy
from piezo_common.ros.qos import BATCH_QOS, STATE_QOS
from piezo_interfaces.msg import ControllerState, ControllerStateBatch, DisplacementBatch
rclpy.init()
n = rclpy.create_node('soak_viewer')
n.create_subscription(ControllerState, 'controller_state', lambda m: None, STATE_QOS)
n.create_subscription(ControllerStateBatch, 'controller_state_batch', lambda m: None, BATCH_QOS)
n.create_subscription(DisplacementBatch, 'displacement_batch', lambda m: None, BATCH_QOS)
rclpy.spin(n)
'''


def pid_rss_mb(pid: int) -> float:
    try:
        with open(f'/proc/{pid}/status') as f:
            for line in f:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


class BatchMonitor:
    """The invariants on every sample of ``controller_state_batch`` as it arrives."""

    def __init__(self, rate_hz: float) -> None:
        self.ts = 1.0 / rate_hz
        self.max_step = SLEW_V_PER_S * self.ts + 1e-9
        self.ramp_samples = int(math.ceil(150.0 / (SLEW_V_PER_S * self.ts))) + 20
        self.next_k: int | None = None
        self.prev_v: float | None = None
        self.samples = self.breaks = self.index_gaps = 0
        self.samples_missing = 0         # samples between two received batches (the gaps)
        self.fault_since: int | None = None   # samples faulted in a row, above 0 V
        self.slow_ramps = 0
        self.dac_failing = False         # the soak says when writes fail on purpose
        self.last_measured = math.nan
        self.last_fault = False
        self.notes: list[str] = []

    def _follow_index(self, k0: int) -> None:
        """A batch that does not start where the last one ended: a new loop process (it
        counts from 0 again) or a gap of samples this probe never saw."""
        if self.next_k is None or k0 == self.next_k:
            return
        # the voltage's slew cannot be judged across unseen samples: a new run of checks
        self.prev_v = None
        if k0 == 0:
            return
        self.index_gaps += 1
        self.samples_missing += k0 - self.next_k
        if len(self.notes) < 40:
            self.notes.append(f'index gap: expected {self.next_k}, got {k0}')

    def __call__(self, b: Any) -> None:
        k0 = b.first_sample_index
        self._follow_index(k0)
        self.next_k = k0 + len(b.voltage_v)
        prev, step = self.prev_v, self.max_step
        first_count = self.samples
        for v, f in zip(b.voltage_v, b.flags):
            ok = v - v == 0.0 and 0.0 <= v <= 150.0
            if ok and prev is not None and abs(v - prev) > step:
                ok = False
            if not ok:
                self.breaks += 1
                if len(self.notes) < 40:
                    self.notes.append(f'invariant: {prev} -> {v} V (sample '
                                      f'{k0 + self.samples - first_count})')
            if f & FAULT and v > 0.0 and not self.dac_failing:
                self.fault_since = (self.fault_since or 0) + 1
                if self.fault_since == self.ramp_samples:
                    self.slow_ramps += 1
            else:
                self.fault_since = None
            prev = v if v - v == 0.0 else prev
            self.samples += 1
        self.prev_v = prev
        if len(b.measured_m):
            self.last_measured = b.measured_m[-1]
            self.last_fault = bool(b.flags[-1] & FAULT)


class HardwareSoak(HoldingSpin):
    FAULTS = ('loop_kill', 'dac_errors', 'adc_nan', 'setpoint_flood', 'adc_pinned',
              'param_storm', 'dac_dead', 'viewers', 'adc_frozen', 'recorder_kill',
              'learning_interrupt')

    def __init__(self, out_dir: str, rate_hz: float | None = None) -> None:
        hw = os.path.join(get_package_share_directory('piezo_bringup'), 'config',
                          'hardware.yaml')
        extra = ['-p', 'backend:=sim']
        if rate_hz:
            extra += ['-p', f'rate_hz:={float(rate_hz)!r}']
        self.driver, self.comp = make_hardware_nodes(ros_args([hw], use_sim_time=False,
                                                              extra=extra))
        self.rate = float(self.driver.get_parameter('rate_hz').value)
        self.probe = rclpy.create_node('soak_probe')
        self.mon = BatchMonitor(self.rate)
        self.probe.create_subscription(ControllerStateBatch, 'controller_state_batch',
                                       self.mon, BATCH_QOS)
        self.pub = self.probe.create_publisher(Setpoint, 'setpoint', SETPOINT_QOS)
        self.clients = {
            'reset': self.probe.create_client(Trigger, '/compensation/reset_fault'),
            'reset_driver': self.probe.create_client(Trigger, '/driver/reset_fault'),
            'lifecycle': self.probe.create_client(ChangeState, '/driver/change_state'),
            'params': self.probe.create_client(SetParametersAtomically,
                                               '/compensation/set_parameters_atomically'),
            'start': self.probe.create_client(StartTrajectory,
                                              '/compensation/start_trajectory'),
            'stop': self.probe.create_client(StopTrajectory, '/compensation/stop_trajectory')}
        self.out = out_dir
        self.bags = 0
        self.recorder = self._start_recorder()
        activate(self.driver, self.comp)
        # the fast loop (run_hardware attached it)
        self.runtime: Any = cast(Any, self.driver.runtime)
        self.ex = EventsExecutor()
        for n in (self.driver, self.comp, self.probe):
            self.ex.add_node(n)
        self.injected = self.detected = self.recovered = 0
        self._loop_rss_mb = math.nan          # the loop process's last RSS seen
        self.failures: list[str] = []
        self._kp = 0.0                   # pi.kp as configured (main sets it)
        self._last_pub = 0.0

    # ------------------------------------------------------------ helpers
    def _start_recorder(self) -> subprocess.Popen[bytes]:
        self.bags += 1
        self.bag = os.path.join(self.out, f'bag_{self.bags}')
        return subprocess.Popen([sys.executable, '-m', 'piezo_bringup.record_bag', '--out',
                                 self.bag, 'controller_state_batch'],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def hold(self) -> None:
        self.pub.publish(Setpoint(position_m=TARGET_M))

    def inject(self, **hook: Any) -> bool:
        """Faults into the running loop's backend; False when no loop runs (a loop that did
        not restart: the fault then counts as not detected, and the state says why)."""
        fast = self.runtime.fast
        return fast is not None and fast.call(InjectBackendFaults(**hook))

    def faulted(self) -> bool:
        core = self.driver.core
        return core is not None and core.fault

    def tracking(self) -> bool:
        m = self.mon
        return (not m.last_fault and abs(m.last_measured - TARGET_M) < 0.01 * TARGET_M
                and self.runtime.fast is not None)

    def loop_ticks(self) -> int:
        return self.runtime.fast.k if self.runtime.fast is not None else -1

    def spells_over(self) -> bool:
        """The injected backend faults have run out (the reset would re-latch before)."""
        fast = self.runtime.fast
        return fast is None or fast.call(BackendFaultsLeft()) == (0, 0)

    def reset_all(self) -> None:
        self.call('reset', Trigger.Request())
        self.call('reset_driver', Trigger.Request())

    # ------------------------------------------------------------ faults
    def f_loop_kill(self) -> bool:
        os.kill(self.runtime.fast.proc.pid, signal.SIGKILL)
        ok = self.spin(3.0, lambda: self.runtime.fast is None and self.faulted())
        for t in (Transition.TRANSITION_DEACTIVATE, Transition.TRANSITION_ACTIVATE):
            res = self.call('lifecycle', ChangeState.Request(transition=Transition(id=t)), 30.0)
            ok = ok and res is not None and res.success
        return ok

    def _backend_fault(self, until: Callable[[], bool], **hook: Any) -> bool:
        return bool(self.inject(**hook)) and self.spin(3.0, until)

    def f_dac_errors(self) -> bool:
        # 3 samples in a row with every retry failing (write_retries 2): 9 failures
        return self._backend_fault(self.faulted, write_failures=12, adc_mode='normal',
                                   adc_samples=0)

    def f_dac_dead(self) -> bool:
        n = int(0.3 * self.rate)
        self.mon.dac_failing = True
        ok = self._backend_fault(self.faulted, write_failures=n, adc_mode='normal',
                                 adc_samples=0)
        self.spin(1.0)                                   # the DAC answers again
        self.mon.dac_failing = False
        return ok

    def f_adc_nan(self) -> bool:
        return self._backend_fault(self.faulted, write_failures=0, adc_mode='nan',
                                   adc_samples=50)

    def f_adc_pinned(self) -> bool:
        return self._backend_fault(lambda: self.faulted() and 'pinned' in
                                   self.runtime.stage_fault_reason(), write_failures=0,
                                   adc_mode='pinned_high', adc_samples=int(0.2 * self.rate))

    def f_adc_frozen(self) -> bool:
        # a reading stuck at its last value for 0.2 s: no detector of its own (the loop
        # holds the stage where the reading says); detected = no invariant break and the
        # stage tracks again afterwards
        k0 = self.loop_ticks()
        breaks = self.mon.breaks
        if not self.inject(write_failures=0, adc_mode='frozen', adc_samples=int(0.2 * self.rate)):
            return False
        return self.spin(2.0, lambda: self.loop_ticks() > k0 + 0.5 * self.rate) and \
            self.mon.breaks == breaks

    def f_setpoint_flood(self) -> bool:
        k0 = self.loop_ticks()
        msg = Setpoint()
        for i in range(20000):
            msg.position_m = TARGET_M + (1e-6 if i % 2 else -1e-6)
            self.pub.publish(msg)
        self.pub.publish(Setpoint(position_m=TARGET_M))
        return self.spin(2.0, lambda: self.loop_ticks() > k0 + 0.5 * self.rate) and \
            not self.faulted()

    def f_param_storm(self) -> bool:
        return param_storm(lambda req: self.call('params', req), self._kp) and \
            not self.faulted()

    def f_viewers(self) -> bool:
        viewers = [subprocess.Popen([sys.executable, '-c', VIEWER],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                   for _ in range(3)]
        # recorder, this probe, 3 viewers (a Python process with rclpy takes seconds to
        # start on a loaded machine)
        ok = self.spin(30.0, lambda: self.probe.count_subscribers('controller_state_batch')
                       >= 5)
        self.spin(1.0)
        # they go as a user's viewer goes, by Ctrl-C (a crashed peer is recorder_kill's
        # case): a SIGKILLed participant leaves the middleware holding memory for it here
        # (Fast DDS 2.14, measured: docs/measurements.md), a clean exit does not
        for v in viewers:
            v.send_signal(signal.SIGINT)
        for v in viewers:
            try:
                v.wait(10.0)
            except subprocess.TimeoutExpired:
                v.kill()
                v.wait()
        return ok and not self.faulted()

    def f_recorder_kill(self) -> bool:
        self.recorder.kill()
        self.recorder.wait()
        self.recorder = self._start_recorder()
        return self.spin(30.0, lambda: self.probe.count_subscribers('controller_state_batch')
                         >= 2) and not self.faulted()

    def f_learning_interrupt(self) -> bool:
        res = self.call('start', StartTrajectory.Request(
            kind='sine', amplitude=5e-6, offset=TARGET_M, frequency_hz=50.0, learn=True,
            periods=20))
        if res is None or not res.success:
            return False
        self.spin(0.3)
        self.call('stop', StopTrajectory.Request())
        return not self.faulted()

    def inject_fault(self, i: int, faults: Sequence[str]) -> None:
        name = faults[i % len(faults)]
        self.injected += 1
        if getattr(self, f'f_{name}')():
            self.detected += 1
        else:
            self.failures.append(f'{name}: not detected ({self.state()})')
        self.spin(5.0, self.spells_over)
        self.reset_all()
        if self.spin(5.0, self.tracking):
            self.recovered += 1
        else:
            self.failures.append(f'{name}: not recovered within 5 s of the reset '
                                 f'({self.state()})')

    def state(self) -> str:
        core = self.driver.core
        return (f'driver fault {core.fault_reason if core else "-"!r}, stage '
                f'{self.runtime.stage_fault_reason() if self.faulted() else "ok"}, last '
                f'measured {self.mon.last_measured * 1e6:.3f} um, loop '
                f'{"running" if self.runtime.fast is not None else "stopped"}')

    # ------------------------------------------------------------ report
    def line(self, elapsed: float, rss0: float) -> str:
        m = self.mon
        loop_rss = self._sample_loop_rss()
        return (f'{elapsed:7.0f} s  samples checked {m.samples}  faults injected '
                f'{self.injected} detected {self.detected} recovered {self.recovered}  '
                f'invariant breaks {m.breaks}  slow ramps {m.slow_ramps}  index gaps '
                f'{m.index_gaps} ({m.samples_missing} samples; the publisher lost '
                f'{self.runtime.batch_samples_lost_total})  RSS {rss0:.1f} -> '
                f'{rss_mb():.1f} MB (loop process {loop_rss:.1f} MB)')

    def _sample_loop_rss(self) -> float:
        """The loop process's RSS now, or the last one seen once it has stopped."""
        if self.runtime.fast is not None:
            self._loop_rss_mb = pid_rss_mb(self.runtime.fast.proc.pid)
        return self._loop_rss_mb

    def close(self) -> None:
        self._sample_loop_rss()                   # for the summary, printed after
        self.recorder.send_signal(signal.SIGINT)
        try:
            self.recorder.wait(30)
        except subprocess.TimeoutExpired:
            self.recorder.kill()
        self.driver.stop_fast_loop()
        if self.driver.core is not None:
            self.driver.core.safe_exit()

    def last_bag_gaps(self) -> tuple[int, int]:
        """Index gaps in the last recorder's bag (read back from disk)."""
        cols = read_batches(self.bag, 'controller_state_batch', ('sample_index', 'voltage_v'))
        k = np.asarray(cols['sample_index'])
        if not len(k):
            return -1, 0
        # a new loop process (loop_kill) counts from 0 again: not a gap
        at = np.flatnonzero((np.diff(k) != 1) & (k[1:] != 0))
        for i in at[:5]:
            self.failures.append(f'last bag: sample {int(k[i])} followed by {int(k[i + 1])} '
                                 f'(record {i + 1} of {len(k)})')
        return len(at), len(k)


def main(argv: list[str] | None = None) -> int:
    parser = schedule_arguments(__doc__.splitlines()[0], HardwareSoak.FAULTS)
    parser.add_argument('--rate-hz', type=float, default=0.0, help="0: hardware.yaml's")
    a = parser.parse_args(argv)
    default_discovery()
    # a DDS domain of its own (the recorder and viewers inherit it): the soak's /driver and
    # /compensation must not meet a stage graph running on this machine
    os.environ.setdefault('ROS_DOMAIN_ID', '77')
    stopped = init_with_stop_signals([])
    with tempfile.TemporaryDirectory() as tmp:
        soak = HardwareSoak(tmp, a.rate_hz or None)
        soak._kp = float(soak.comp.get_parameter('pi.kp').value)
        reports = SoakReports(soak.line, a.python_heap)
        print(f'soak_hardware: {a.duration_s:g} s at {soak.rate:g} Hz (hardware.yaml, backend '
              f'sim, ROS_DOMAIN_ID {os.environ["ROS_DOMAIN_ID"]}), a fault every '
              f'{a.fault_every_s:g} s ({", ".join(a.faults)})', flush=True)
        t0 = run_schedule(a, lambda i: soak.inject_fault(i, a.faults), soak.tracking,
                          soak.spin, reports, soak.close, stopped)
        # before the bag is read back into this process (its arrays would count)
        elapsed = time.monotonic() - t0
        summary = reports.summary(elapsed)
        gaps, recorded = soak.last_bag_gaps()
        for f in soak.failures + soak.mon.notes[:40] + reports.growth.top():
            print('  ' + f)
        print(f'SOAK SUMMARY (hardware) {summary}  last bag: {recorded} samples, {gaps} index '
              'gaps', flush=True)
    rclpy.try_shutdown()
    m = soak.mon
    ok = (m.breaks == 0 and m.index_gaps == 0 and m.slow_ramps == 0 and not soak.failures
          and m.samples > 0 and gaps == 0)
    return 0 if ok else 1


if __name__ == '__main__':
    raise SystemExit(main())
