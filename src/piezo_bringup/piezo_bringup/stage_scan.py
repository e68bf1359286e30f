"""stage_scan: run a raster or a Lissajous scan on a running stage of several axes, record
every axis' samples and print what each axis tracked.

    ros2 run piezo_bringup stage_scan raster --fast x --slow y --span-um 20 20 \\
        --centre-um 37.5 37.5 --lines 20 --line-rate-hz 50 --out scan1
    ros2 run piezo_bringup stage_scan lissajous --axes x y --span-um 20 20 \\
        --frequency-hz 50 45 --periods 4 --learn

Asks the stage node (``<namespace>/compensation``, default ``/stage``) to start the scan on
every axis on one sample (``~/start_scan``), after moving the stage to the scan's first
point (a stage setpoint, held ``SETTLE_S`` of the stage's time); records ``state_batch``
(every axis, one sample index) into the bag ``--out`` (MCAP) until the scan's last sample;
and prints per axis the e_rms over the scan in % of that axis' span (and, for a raster,
over each trace's linear part) and per line pair. A refused scan (an unknown axis, a line
rate beyond the slew limit, ...) prints the node's reason and exits 1; nothing moves.
"""

import argparse
import math
import sys
from collections.abc import Callable

import numpy as np
import rclpy
from piezo_common.flags import FAULT
from piezo_common.ros.qos import SETPOINT_QOS, STATE_QOS
from piezo_common.ros.runner import init_with_stop_signals, spin_until
from rclpy.executors import SingleThreadedExecutor
from rclpy.utilities import remove_ros_args

from piezo_compensation.core.scans import LissajousScan, RasterScan
from piezo_interfaces import msg as pm
from piezo_interfaces.srv import StartScan

from .discovery import default_discovery
from .recorder import BagRecorder

SERVICE_TIMEOUT_S = 10.0
SETTLE_S = 0.2                  # held at the scan's first point before it starts [s]


def parse_args(argv: list[str]) -> argparse.Namespace:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument('--namespace', default='/stage', help='namespace of the stage')
    common.add_argument('--out', default='', help='bag directory to write (none if empty)')
    common.add_argument('--learn', action='store_true',
                        help='learn the periodic part (raster: both axes per line pair)')
    common.add_argument('--decoupling', action='store_true',
                        help="take the stage node's coupling.static off the feedforward")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest='kind', required=True)
    r = sub.add_parser('raster', parents=[common])
    r.add_argument('--fast', required=True)
    r.add_argument('--slow', required=True)
    r.add_argument('--span-um', type=float, nargs=2, required=True, metavar=('FAST', 'SLOW'))
    r.add_argument('--centre-um', type=float, nargs=2, default=(37.5, 37.5),
                   metavar=('FAST', 'SLOW'))
    r.add_argument('--lines', type=int, default=20)
    r.add_argument('--line-rate-hz', type=float, default=50.0)
    r.add_argument('--fast-shape', choices=('triangle', 'sine'), default='triangle')
    r.add_argument('--slow-shape', choices=('staircase', 'ramp'), default='staircase')
    r.add_argument('--linear-fraction', type=float, default=0.8)
    lj = sub.add_parser('lissajous', parents=[common])
    lj.add_argument('--axes', nargs=2, required=True)
    lj.add_argument('--span-um', type=float, nargs=2, required=True)
    lj.add_argument('--centre-um', type=float, nargs=2, default=(37.5, 37.5))
    lj.add_argument('--frequency-hz', type=float, nargs=2, required=True)
    lj.add_argument('--phase-deg', type=float, nargs=2, default=(0.0, 90.0))
    lj.add_argument('--periods', type=int, default=4)
    return ap.parse_args(argv)


def request(a: argparse.Namespace) -> StartScan.Request:
    req = StartScan.Request(kind=a.kind, learn=a.learn, decoupling=a.decoupling)
    if a.kind == 'raster':
        req.fast_axis, req.slow_axis = a.fast, a.slow
        req.fast_span_m, req.slow_span_m = (x * 1e-6 for x in a.span_um)
        req.fast_centre_m, req.slow_centre_m = (x * 1e-6 for x in a.centre_um)
        req.lines, req.line_rate_hz = a.lines, a.line_rate_hz
        req.fast_shape, req.slow_shape = a.fast_shape, a.slow_shape
        req.linear_fraction = a.linear_fraction
    else:
        req.axes = list(a.axes)
        req.spans_m = [x * 1e-6 for x in a.span_um]
        req.centres_m = [x * 1e-6 for x in a.centre_um]
        req.frequencies_hz = list(a.frequency_hz)
        req.phases_rad = [math.radians(x) for x in a.phase_deg]
        req.periods = a.periods
    return req


def _raster(a: argparse.Namespace) -> RasterScan:
    """The raster the command line asks for (spans and centres given in um)."""
    (fast_span, slow_span), (fast_centre, slow_centre) = a.span_um, a.centre_um
    return RasterScan(a.fast, a.slow, fast_span * 1e-6, slow_span * 1e-6, fast_centre * 1e-6,
                      slow_centre * 1e-6, a.lines, a.line_rate_hz, a.fast_shape, a.slow_shape,
                      a.linear_fraction)


def first_point(a: argparse.Namespace, rate_hz: float) -> dict[str, float]:
    """Every scanned axis' first position [m] (ValueError for a scan the node refuses)."""
    if a.kind == 'raster':
        scan = _raster(a)
        return {k: float(v[0]) for k, v in scan.generate(rate_hz).items()}
    lis = LissajousScan(tuple(a.axes), tuple(x * 1e-6 for x in a.span_um),
                        tuple(x * 1e-6 for x in a.centre_um), tuple(a.frequency_hz),
                        (math.radians(a.phase_deg[0]), math.radians(a.phase_deg[1])), 1)
    return {k: float(v[0]) for k, v in lis.one_period(rate_hz).items()}


class Samples:
    """Every axis' reference and measurement of the scan, from ``state_batch``."""

    def __init__(self, first: int, n: int) -> None:
        self.first, self.n = first, n
        self.axes: list[str] = []
        self.ref: dict[str, np.ndarray] = {}
        self.meas: dict[str, np.ndarray] = {}
        self.seen = np.zeros(n, bool)
        self.faults = 0

    def add(self, m: pm.StageStateBatch) -> None:
        if not self.axes:
            self.axes = list(m.axes)
            self.ref = {a: np.full(self.n, np.nan) for a in self.axes}
            self.meas = {a: np.full(self.n, np.nan) for a in self.axes}
        k = m.samples_per_axis
        lo = int(m.first_sample_index) - self.first
        i0, i1 = max(lo, 0), min(lo + k, self.n)
        if i1 <= i0:
            return
        flags = np.asarray(m.flags).reshape(len(self.axes), k)
        self.faults += int(np.count_nonzero(flags[:, i0 - lo:i1 - lo] & FAULT))
        ref = np.asarray(m.reference_m).reshape(len(self.axes), k)
        meas = np.asarray(m.measured_m).reshape(len(self.axes), k)
        for j, a in enumerate(self.axes):
            self.ref[a][i0:i1] = ref[j, i0 - lo:i1 - lo]
            self.meas[a][i0:i1] = meas[j, i0 - lo:i1 - lo]
        self.seen[i0:i1] = True

    @property
    def complete(self) -> bool:
        return bool(self.seen.all())


def summary(s: Samples, a: argparse.Namespace, rate_hz: float) -> list[str]:
    lines = []
    for ax in s.axes:
        ref, e = s.ref[ax], s.meas[ax] - s.ref[ax]
        span = float(np.nanmax(ref) - np.nanmin(ref))
        if not span > 0:
            continue
        text = f'axis {ax}: e_rms {100 * np.sqrt(np.nanmean(e ** 2)) / span:.4f} % of its ' \
               f'{span * 1e6:.2f} um span'
        if a.kind == 'raster':
            scan = _raster(a)
            m = scan.linear_mask(rate_hz)
            n = scan.period_samples(rate_hz)
            if len(m) == len(e):
                lin = 100 * np.sqrt(np.nanmean(e[m] ** 2)) / span
                text += f', over the linear part {lin:.4f} %'
                per = [100 * np.sqrt(np.nanmean(e[i * n:(i + 1) * n] ** 2)) / span
                       for i in range(len(e) // n)]
                text += '; per line pair ' + ' '.join(f'{x:.4f}' for x in per[:10]) + \
                    (' ...' if len(per) > 10 else '')
        lines.append(text)
    return lines


class Client:
    """The node, its executor, the stage's service, the batches and the recorder."""

    def __init__(self, a: argparse.Namespace) -> None:
        self.node = rclpy.create_node('stage_scan')
        self.ex = SingleThreadedExecutor()
        self.ex.add_node(self.node)
        self.ns = a.namespace.rstrip('/')
        self.cli = self.node.create_client(StartScan, f'{self.ns}/compensation/start_scan')
        self.batches: list[pm.StageStateBatch] = []
        self.node.create_subscription(pm.StageStateBatch, f'{self.ns}/state_batch',
                                      self.batches.append, STATE_QOS)
        self.pub = self.node.create_publisher(pm.StageSetpoint, f'{self.ns}/setpoint',
                                              SETPOINT_QOS)
        self.recorder = None if not a.out else BagRecorder(
            self.node, [(f'{self.ns}/state_batch', pm.StageStateBatch,
                         'piezo_interfaces/msg/StageStateBatch')], STATE_QOS)

    def start(self, a: argparse.Namespace) -> StartScan.Response | None:
        """The scan started (the response), or None with the reason printed."""
        if not self.cli.wait_for_service(timeout_sec=SERVICE_TIMEOUT_S):
            print(f'stage_scan: {self.cli.srv_name} not available: is a stage running (and '
                  'under this --namespace)?', file=sys.stderr)
            return None
        # the batches reach us before the scan starts: no sample of it is missed
        spin_until(self.ex, lambda: bool(self.batches), SERVICE_TIMEOUT_S)
        self.go_to_first_point(a)
        if self.recorder is not None:
            self.recorder.start(a.out)
        fut = self.cli.call_async(request(a))
        if not spin_until(self.ex, fut.done, SERVICE_TIMEOUT_S):
            print(f'stage_scan: no answer from {self.cli.srv_name}', file=sys.stderr)
            return None
        resp = fut.result()
        print(resp.message, flush=True)
        return resp if resp.success else None

    def go_to_first_point(self, a: argparse.Namespace) -> None:
        """The stage to the scan's first point, held there for ``SETTLE_S`` of its time: the
        scan starts from where the stage is, and its first line would hold the move."""
        b = self.batches[-1]
        rate = 1.0 / b.period_s
        try:
            first = first_point(a, rate)
        except ValueError:
            return                          # the node will refuse the scan and say why
        axes = list(b.axes)
        pos = [first.get(ax, float(b.reference_m[i * b.samples_per_axis]))
               for i, ax in enumerate(axes)]
        spin_until(self.ex, lambda: self.pub.get_subscription_count() > 0, SERVICE_TIMEOUT_S)
        self.pub.publish(pm.StageSetpoint(axes=axes, positions_m=pos))
        k0 = int(b.first_sample_index)

        def settled() -> bool:
            last = self.batches[-1]
            return bool(int(last.first_sample_index) > k0 + SETTLE_S * rate)
        spin_until(self.ex, settled, SERVICE_TIMEOUT_S + 60.0 * SETTLE_S)
        self.batches.clear()
        spin_until(self.ex, lambda: bool(self.batches), SERVICE_TIMEOUT_S)

    def collect(self, s: Samples, rate_hz: float, stopped: Callable[[], bool]) -> bool:
        """Spin until every sample of the scan came (True), or a stop or the budget."""
        budget = 30.0 + 20.0 * s.n / rate_hz

        def progress() -> bool:
            while self.batches:
                s.add(self.batches.pop(0))
            return s.complete or stopped()
        spin_until(self.ex, progress, budget)
        if not s.complete:
            print(f'stage_scan: {int(s.seen.sum())} of {s.n} samples seen '
                  f'{"(stopped)" if stopped() else f"in {budget:.0f} s"}', file=sys.stderr)
        return s.complete

    def close(self, out: str) -> None:
        if self.recorder is not None:
            counts = self.recorder.stop()
            print(f'wrote {out}: ' + ', '.join(f'{t} {n}' for t, n in counts.items()),
                  flush=True)
        self.node.destroy_node()


def run(a: argparse.Namespace, stopped: Callable[[], bool]) -> int:
    c = Client(a)
    try:
        resp = c.start(a)
        if resp is None:
            return 1
        s = Samples(int(resp.start_sample_index), int(resp.n_samples))
        rate = 1.0 / c.batches[-1].period_s if c.batches else 0.0
        complete = rate > 0 and c.collect(s, rate, stopped)
        for line in summary(s, a, rate):
            print(line, flush=True)
        if s.faults:
            print(f'stage_scan: {s.faults} samples flagged FAULT (the stage node logs why; '
                  f'{c.ns}/compensation/reset_fault resumes)', file=sys.stderr)
        return 0 if complete and not s.faults else 1
    finally:
        c.close(a.out)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    a = parse_args(remove_ros_args(['stage_scan', *argv])[1:])
    default_discovery()
    stopped = init_with_stop_signals(argv)
    try:
        code = run(a, stopped)
    finally:
        rclpy.try_shutdown()
    sys.exit(code)


if __name__ == '__main__':
    main()
