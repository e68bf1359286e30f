"""Soak run: the graph for a long time with a fault injected every few seconds.

One process: a simulated stage (sim + compensation, lockstep) and a hardware-like stage
under ``/hw`` (driver on the fake backend + compensation stepping per sample, wall clock).
Faults cycle through: displacement stream stopped, NaN setpoint burst, parameter storm,
ADC pinned, sim node killed and restarted, compensation of /hw stopped (driver watchdog).
Each must be detected (fault latched or input refused) and recovered from (reset, tracking
within 1 % again). Faults go in through the nodes' and backends' explicit test hooks
(``SimNode.faults``, ``FakeBackend.adc_mode``) or the executor (a node removed, restarted).
Invariants (finite, 0-150 V, slew per sample, legal codes): on every voltage the simulated
stage's compensation node emits, and on the fake backend's DAC write log of the hardware-like
stage (what reached the "hardware"). ``sample_index`` of the simulated stage must be
contiguous (it restarts at 0 only when the sim node is restarted).

    make soak SOAK_S=600           # default 3600 s
    ros2 run piezo_bringup soak --duration-s 600 --fault-every-s 5
"""

import argparse
import math
import os
import time
import tracemalloc
from collections.abc import Callable, Sequence
from typing import Any

import rclpy
from piezo_common.ros.qos import DATA_QOS, STATE_QOS
from piezo_common.ros.runner import init_with_stop_signals
from rcl_interfaces.srv import SetParametersAtomically
from rclpy.executors import Executor
from rclpy.experimental import EventsExecutor
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from piezo_compensation.compensation_node import CompensationNode
from piezo_interfaces.msg import ControllerState, Setpoint
from piezo_sim.sim_node import SimNode
from piezo_stage_driver.backends.fake import FakeBackend

from .discovery import default_discovery
from .run_graph import ros_args
from .run_hardware import activate, make_hardware_nodes

SIM_RATE = 20000.0
SLEW_V_PER_S = 2e5
TARGET = {'': 30e-6, '/hw': 10e-6}


def rss_mb() -> float:
    with open(f'/proc/{os.getpid()}/status') as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    return math.nan


class RssGrowth:
    """This process's RSS growth after the first report (the first minute: imports, DDS
    discovery and message pools filling), in MB per minute, for the summary line; and over
    the run's second half, which tells a leak (the same slope in both) from a bounded fill
    (a slope that falls): the middleware's histories grow to their depth (QoS ``depth`` x
    message size) only as far as the readers have once fallen behind, so under load they
    keep filling for a long time, and stop at that bound.

    With ``python_heap`` (``--python-heap``), tracemalloc follows the Python heap too, so a
    growth can be told apart: Python objects kept (``top()`` says where they were allocated)
    or native memory (the middleware, the allocator). It slows every allocation down."""

    def __init__(self, python_heap: bool = False) -> None:
        # every report's (elapsed s, RSS MB), ~60 an hour. The growth runs from the first to
        # the last: the summary comes after the nodes were closed, which frees (or
        # allocates) memory of its own, so the growth is the run's, up to its last report
        self.reports: list[tuple[float, float]] = []
        self._heap_last_bytes = 0
        self._heap0: tracemalloc.Snapshot | None = None   # the snapshot at the first report
        self._heap0_bytes = 0
        self.python_heap = python_heap
        if python_heap:
            tracemalloc.start(4)

    def sample(self, elapsed_s: float, rss_now_mb: float | None = None) -> None:
        self.reports.append((elapsed_s, rss_mb() if rss_now_mb is None else rss_now_mb))
        if self.python_heap:
            self._heap_last_bytes = tracemalloc.get_traced_memory()[0]
            if len(self.reports) == 1:
                self._heap0 = tracemalloc.take_snapshot()
                self._heap0_bytes = self._heap_last_bytes

    def text(self) -> str:
        """', +x MB/min after t s': from the first report to the last (the run's last
        moment before its nodes were closed), or '' under a minute apart."""
        if not self.reports or self.reports[-1][0] - self.reports[0][0] < 60.0:
            return ''
        (t1, r1), (t2, r2) = self.reports[0], self.reports[-1]
        per_min = (t2 - t1) / 60.0
        out = f', {(r2 - r1) / per_min:+.3f} MB/min from {t1:.0f} to {t2:.0f} s'
        half = next((r for r in self.reports if r[0] >= (t1 + t2) / 2.0), None)
        if half is not None and t2 - half[0] >= 60.0:
            th, rh = half
            out += f' ({(r2 - rh) / ((t2 - th) / 60.0):+.3f} MB/min from {th:.0f} s)'
        if self._heap0 is not None:
            grown_mb = (self._heap_last_bytes - self._heap0_bytes) / 2**20
            out += f' (Python heap {grown_mb / per_min:+.3f} MB/min)'
        return out

    def top(self, n: int = 8) -> list[str]:
        """Where the Python heap grew most since the first report."""
        if self._heap0 is None:
            return []
        diff = tracemalloc.take_snapshot().compare_to(self._heap0, 'traceback')
        out = []
        for d in diff[:n]:
            where = ' <- '.join(f'{os.path.basename(f.filename)}:{f.lineno}'
                                for f in d.traceback)
            out.append(f'{d.size_diff / 1024:+.1f} KiB in {d.count_diff:+d} blocks at {where}')
        return out


class InvariantMonitor:
    """Checks each emitted voltage and sample index as it arrives; keeps counts only."""

    def __init__(self, rate_hz: float) -> None:
        self.max_step = SLEW_V_PER_S / rate_hz + 1e-9
        self.prev = None
        self.prev_k = None
        self.samples = 0
        self.breaks = 0
        self.index_gaps = 0
        self.last = None

    def __call__(self, s: Any) -> None:
        v = s.voltage_v
        ok = math.isfinite(v) and 0.0 <= v <= 150.0
        if ok and self.prev is not None and abs(v - self.prev) > self.max_step:
            ok = False
        if not ok:
            self.breaks += 1
        k = s.sample_index
        if self.prev_k is not None and k != self.prev_k + 1 and k != 0:
            self.index_gaps += 1
        self.prev_k = k
        self.prev = v if math.isfinite(v) else self.prev
        self.samples += 1
        self.last = s

    def resync(self) -> None:
        """After a fault that stops the stream on purpose, the next index starts afresh."""
        self.prev_k = None


class WriteLogMonitor:
    """The invariants on the fake backend's DAC write log (what reached the device)."""

    def __init__(self, fake: Any, driver: Any, rate_hz: float, gain: float = 15.0) -> None:
        self.fake, self.driver = fake, driver
        lsb = 10.0 / 65536           # the fake DAC: 16 bit over 10 V
        self.max_step_dac_v = SLEW_V_PER_S / rate_hz / gain + lsb + 1e-12
        self.max_code = 2 ** 16 - 1
        self.checked = self.breaks = self.unchecked = 0
        self._writes_seen = 0
        self._prev = None

    def check(self) -> None:
        writes = self.driver.core.n.writes if self.driver.core is not None else 0
        new = writes - self._writes_seen
        self._writes_seen = writes
        if new <= 0:
            return
        log = list(self.fake.log)[-new:]
        self.unchecked += new - len(log)
        for _, dac_v, code in log:
            v = dac_v * 15.0
            ok = (math.isfinite(dac_v) and 0.0 <= v <= 150.0 and isinstance(code, int)
                  and 0 <= code <= self.max_code)
            if ok and self._prev is not None and abs(dac_v - self._prev) > self.max_step_dac_v:
                ok = False
            self.breaks += not ok
            self._prev = dac_v
            self.checked += 1


class HoldingSpin:
    """What both graph soaks do between their checks: spin their executor (``ex``) while
    the held setpoints are published again every 0.1 s (``hold``), until a condition or a
    deadline, and call a service (``clients``) through that same spin."""

    HOLD_PERIOD_S = 0.1
    ex: Executor                     # an EventsExecutor (rclpy.experimental)
    clients: dict[str, Any]
    _last_pub = 0.0

    def hold(self) -> None:
        """Publish the setpoints the stage holds between faults."""
        raise NotImplementedError

    def between(self) -> None:
        """Checked at every pass of ``spin`` (nothing by default)."""

    def spin(self, seconds: float = 0.0, until: Callable[[], bool] | None = None) -> bool:
        """Spin ``seconds``, or until ``until()`` is true (then True; False at the deadline)."""
        t_end = time.monotonic() + seconds
        while True:
            now = time.monotonic()
            if now - self._last_pub > self.HOLD_PERIOD_S:
                self._last_pub = now
                self.hold()
            self.between()
            if until is not None and until():
                return True
            if now >= t_end:
                return until is None
            self.ex.spin_once(timeout_sec=0.01)

    def call(self, name: str, req: Any, timeout_s: float = 5.0) -> Any:
        """The response of service ``name`` to ``req``, or None (no service, no answer)."""
        cli = self.clients[name]
        if not cli.wait_for_service(timeout_sec=timeout_s):
            return None
        fut = cli.call_async(req)
        self.spin(timeout_s, fut.done)
        return fut.result()


class Soak(HoldingSpin):
    def __init__(self) -> None:
        self.ex = EventsExecutor()
        self.sim_args = ros_args(use_sim_time=True)
        self.sim = SimNode(cli_args=self.sim_args)
        self.comp = CompensationNode(cli_args=self.sim_args)
        self.fake = FakeBackend(log_limit=10000)
        # the topic loop as config/hardware_topic_loop.yaml runs it (1 kHz, 0.5 s watchdogs)
        hw_args = ros_args(namespace='/hw', use_sim_time=False, extra=[
            '-p', 'rate_hz:=1000.0', '-p', 'notch.enabled:=false', '-p', 'notch.f0_hz:=400.0',
            '-p', 'backend:=fake', '-p', 'watchdog.timeout_s:=0.5'])
        self.driver, self.hw_comp = make_hardware_nodes(hw_args, lambda v: self.fake)
        self.probe = rclpy.create_node('soak_probe')
        self.mon = {'': InvariantMonitor(SIM_RATE), '/hw': InvariantMonitor(1000.0)}
        self.dac_log = WriteLogMonitor(self.fake, self.driver, 1000.0)
        self.pubs = {}
        for ns in TARGET:
            self.probe.create_subscription(ControllerState, f'{ns}/controller_state',
                                           self.mon[ns], STATE_QOS)
            self.pubs[ns] = self.probe.create_publisher(Setpoint, f'{ns}/setpoint', DATA_QOS)
        for n in (self.sim, self.comp, self.driver, self.hw_comp, self.probe):
            self.ex.add_node(n)
        self.clients = {
            'reset': self.probe.create_client(Trigger, '/compensation/reset_fault'),
            'reset_hw': self.probe.create_client(Trigger, '/hw/compensation/reset_fault'),
            'reset_driver': self.probe.create_client(Trigger, '/hw/driver/reset_fault'),
            'params': self.probe.create_client(SetParametersAtomically,
                                               '/compensation/set_parameters_atomically')}
        activate(self.driver)
        self.injected = self.detected = self.recovered = 0
        self.failures: list[str] = []
        self.note = ''                 # why the fault being injected went undetected
        self.sim_start_s = 0.0         # longest wait for a restarted sim to find its peers
        self.resent_before = (0, 0)    # samples resent, subscriptions anew: sims before this
        self._last_pub = 0.0

    # ------------------------------------------------------------ helpers
    def hold(self) -> None:
        for ns, y in TARGET.items():
            self.pubs[ns].publish(Setpoint(position_m=y))

    def between(self) -> None:
        self.dac_log.check()

    def tracking(self, ns: str) -> bool:
        s = self.mon[ns].last
        return (s is not None and not s.fault
                and abs(s.measured_m - TARGET[ns]) < 0.01 * TARGET[ns])

    def reset_all(self) -> None:
        for name in ('reset', 'reset_hw', 'reset_driver'):
            self.call(name, Trigger.Request())

    # ------------------------------------------------------------ faults
    def f_stream_stop(self) -> bool:
        # The sim keeps stepping but its displacement messages are not sent, as when a
        # sensor link drops. (Removing the node from the executor instead would lose the
        # events of messages that arrive meanwhile: EventsExecutor would then take every
        # later command one message late.)
        self.sim.faults.drop_displacement = True
        ok = self.spin(2.0, lambda: self.comp.loop.fault)
        self.sim.faults.drop_displacement = False
        self.mon[''].resync()
        return ok

    def f_nan_burst(self) -> bool:
        n0 = self.comp.loop.counters.rejected_setpoints
        for _ in range(20):
            self.pubs[''].publish(Setpoint(position_m=math.nan))
            self.spin(0.005)
        return self.spin(2.0, lambda: self.comp.loop.counters.rejected_setpoints > n0)

    def f_param_storm(self) -> bool:
        return param_storm(lambda req: self.call('params', req), 0.1)

    def f_adc_pinned(self) -> bool:
        hooks = self.sim.faults
        hooks.pin_adc_samples = 400
        ok = self.spin(2.0, lambda: 'ADC pinned' in self.comp.loop.fault_reason)
        self.spin(2.0, lambda: hooks.pin_adc_samples == 0)     # the pinned spell is over
        return ok

    def f_restart_sim(self) -> bool:
        self.resent_before = self._resent()
        self.ex.remove_node(self.sim)
        self.spin(0.3)                 # events already queued for it drain first
        self.sim.destroy_node()
        self.sim = SimNode(cli_args=self.sim_args)
        self.ex.add_node(self.sim)
        # Judged by what the new sim saw, not by a wall-clock budget: it starts its clock
        # once it has discovered the compensation node (~0.1 s when quiet, more than 15 s
        # once beside two busy processes and a CI run); from then on the compensation node
        # must latch the restart (sample index back to 0) within its first samples. (A
        # reset before the new sim starts would be followed by a stream-stopped fault.)
        t0 = time.monotonic()
        if not self.spin(120.0, lambda: self.sim.clock_started):
            self.note = 'the new sim did not discover its peers within 120 s '
            return False
        self.sim_start_s = max(self.sim_start_s, time.monotonic() - t0)
        k0 = self.sim.k
        ok = self.spin(120.0, lambda: self.comp.loop.fault and self.sim.k > 100
                       or self.sim.k - k0 > SIM_RATE)
        ok = ok and self.comp.loop.fault
        if not ok:
            self.note = f'no fault within {self.sim.k - k0} samples of the new sim '
        self.mon[''].resync()
        return ok

    def f_driver_watchdog(self) -> bool:
        self.ex.remove_node(self.hw_comp)
        ok = self.spin(2.0, lambda: self.driver.core.fault)
        self.ex.add_node(self.hw_comp)
        self.mon['/hw'].resync()
        return ok and 'watchdog' in self.driver.core.fault_reason

    FAULTS = ('stream_stop', 'nan_burst', 'param_storm', 'adc_pinned', 'restart_sim',
              'driver_watchdog')

    def inject(self, i: int, faults: Sequence[str] = FAULTS) -> None:
        name = faults[i % len(faults)]
        self.injected += 1
        self.note = ''
        if getattr(self, f'f_{name}')():
            self.detected += 1
        else:
            self.failures.append(f'{name}: not detected {self.note}(faults latched: '
                                 f'{self.comp.loop.fault_reason!r}, '
                                 f'{self.driver.core.fault_reason!r}; sim missed commands '
                                 f'{self.sim.missed_commands}, stale {self.sim.stale_commands})')
        self.reset_all()
        # Recovered: both stages track again within 1 s of the simulation's time and 5 s of
        # the wall clock. The lockstep simulation runs at whatever speed the machine gives it
        # (~1400 samples/s here when quiet, ~450 beside two busy loops): wall seconds alone
        # would judge the machine, not the stage.
        k0, t0 = self.sim.k, time.monotonic()

        def settled_or_out_of_time() -> bool:
            return self.tracking('') and self.tracking('/hw') or (
                self.sim.k - k0 > SIM_RATE and time.monotonic() - t0 > 5.0)
        self.spin(120.0, settled_or_out_of_time)
        if self.tracking('') and self.tracking('/hw'):
            self.recovered += 1
        else:
            self.failures.append(f'{name}: not recovered within 1 s of simulated time and 5 s '
                                 f'of wall clock after the resets ({self.state_line()})')

    # ------------------------------------------------------------ report
    def state_line(self) -> str:
        """What each stage shows now: fault reasons and the last sample seen."""
        parts = [f'/compensation fault {self.comp.loop.fault_reason!r}',
                 f'/hw/compensation fault {self.hw_comp.loop.fault_reason!r}',
                 f'/hw/driver fault {self.driver.core.fault_reason!r}']
        for ns, mon in self.mon.items():
            s = mon.last
            parts.append(f'{ns or "/"} last measured {s.measured_m * 1e6:.3f} um of '
                         f'{TARGET[ns] * 1e6:g} um' if s is not None else f'{ns}: no sample')
        return '; '.join(parts)

    def _resent(self) -> tuple[int, int]:
        """Samples sent again and command subscriptions made anew, every sim so far."""
        r = self.sim.resend
        return (self.resent_before[0] + r.resent_samples,
                self.resent_before[1] + r.resubscriptions)

    def breaks(self) -> int:
        return self.mon[''].breaks + self.dac_log.breaks

    def index_gaps(self) -> int:
        return sum(m.index_gaps for m in self.mon.values())

    def line(self, elapsed: float, rss0: float) -> str:
        samples = sum(m.samples for m in self.mon.values())
        l99 = self.driver.lateness_percentiles_us()[1]
        resent, renewed = self._resent()
        return (f'{elapsed:7.0f} s  samples {samples}  rate {samples / elapsed:.0f}/s  '
                f'lateness p99 (driver) {l99:.0f} us  faults injected {self.injected} '
                f'detected {self.detected} recovered {self.recovered}  invariant breaks '
                f'{self.breaks()}  DAC writes checked {self.dac_log.checked} '
                f'(unchecked {self.dac_log.unchecked})  index gaps {self.index_gaps()}  '
                f'restarted sim found its peers within {self.sim_start_s:.1f} s  '
                f'samples sent again {resent} (command subscriptions anew {renewed})  '
                f'RSS {rss0:.1f} -> {rss_mb():.1f} MB')


def param_storm(call: Callable[[Any], Any], kp: float) -> bool:
    """60 atomic sets of ``pi.kp`` through ``call(request)``: around ``kp``, every third one
    negative. True if the node refused all 20 bad ones; ``pi.kp`` is ``kp`` again after."""
    refused = 0
    for i in range(60):
        bad = i % 3 == 2
        value = -1.0 if bad else (kp if i % 2 else 1.1 * kp)
        res = call(SetParametersAtomically.Request(parameters=[
            Parameter('pi.kp', value=value).to_parameter_msg()]))
        if res is not None and bad and not res.result.successful:
            refused += 1
    call(SetParametersAtomically.Request(parameters=[
        Parameter('pi.kp', value=kp).to_parameter_msg()]))
    return refused == 20


def schedule_arguments(description: str, faults: Sequence[str]) -> argparse.ArgumentParser:
    """The command line every soak shares: how long, how often a fault (of ``faults``),
    how often a summary line, and the heap's follow-up."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument('--duration-s', type=float, default=3600.0)
    parser.add_argument('--fault-every-s', type=float, default=5.0)
    parser.add_argument('--report-every-s', type=float, default=60.0)
    parser.add_argument('--faults', nargs='+', choices=tuple(faults), default=tuple(faults))
    parser.add_argument('--python-heap', action='store_true',
                        help='follow the Python heap too (tracemalloc; slower)')
    parser.add_argument('--max-faults', type=int, default=1 << 30,
                        help='stop after this many injected faults (or --duration-s)')
    return parser


class SoakReports:
    """Every soak's report lines: at each report the soak's own ``line(elapsed_s, rss0_mb)``
    (RSS at the start beside RSS now), with the growth followed (:class:`RssGrowth`); at the
    end the summary, growth included."""

    def __init__(self, line: Callable[[float, float], str], python_heap: bool) -> None:
        self._line = line
        self.rss0_mb = rss_mb()
        self.growth = RssGrowth(python_heap)

    def __call__(self, elapsed_s: float) -> None:
        self.growth.sample(elapsed_s)
        print(self._line(elapsed_s, self.rss0_mb), flush=True)

    def summary(self, elapsed_s: float) -> str:
        return f'{self._line(elapsed_s, self.rss0_mb).strip()}{self.growth.text()}'


def run_schedule(a: argparse.Namespace, inject: Callable[[int], None],
                 tracking: Callable[[], bool], spin: Callable[..., bool],
                 report: Callable[[float], None], close: Callable[[], None],
                 stopped: Callable[[], bool]) -> float:
    """A soak's schedule: until ``tracking()`` (10 s at most), then ``inject(i)`` every
    ``a.fault_every_s`` and ``report(elapsed_s)`` every ``a.report_every_s`` until
    ``a.duration_s``, ``a.max_faults`` injections or ``stopped()`` (SIGINT/SIGTERM: the
    summary is still printed);
    ``close()`` in any case. Returns the start time."""
    t0 = time.monotonic()
    next_fault, next_report, i = t0 + a.fault_every_s, t0 + a.report_every_s, 0
    try:
        spin(10.0, tracking)
        while (now := time.monotonic()) - t0 < a.duration_s and not stopped() \
                and i < a.max_faults:
            if now >= next_fault:
                inject(i)
                i += 1
                next_fault = time.monotonic() + a.fault_every_s
            if now >= next_report:
                report(now - t0)
                next_report += a.report_every_s
            spin(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        try:
            report(time.monotonic() - t0)        # the run's last figures, before closing
        finally:
            close()
    return t0


def main(argv: list[str] | None = None) -> int:
    a = schedule_arguments(__doc__.splitlines()[0], Soak.FAULTS).parse_args(argv)
    default_discovery()
    os.environ.setdefault('ROS_DOMAIN_ID', '78')   # never meet a stage graph of this machine
    stopped = init_with_stop_signals([])
    soak = Soak()
    reports = SoakReports(soak.line, a.python_heap)
    print(f'soak: {a.duration_s:g} s, a fault every {a.fault_every_s:g} s '
          f'({", ".join(a.faults)})', flush=True)
    t0 = run_schedule(a, lambda i: soak.inject(i, a.faults),
                      lambda: soak.tracking('') and soak.tracking('/hw'), soak.spin,
                      reports, soak.driver.core.safe_exit, stopped)
    for f in soak.failures + reports.growth.top():
        print('  ' + f)
    print(f'SOAK SUMMARY {reports.summary(time.monotonic() - t0)}', flush=True)
    rclpy.try_shutdown()
    ok = (soak.breaks() == 0 and soak.index_gaps() == 0 and not soak.failures
          and soak.dac_log.checked > 0)
    return 0 if ok else 1


if __name__ == '__main__':
    raise SystemExit(main())
