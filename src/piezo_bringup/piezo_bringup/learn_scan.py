"""learn_scan: run a periodic scan with iterative learning on a running stage, period by period.

    ros2 run piezo_bringup learn_scan --frequency-hz 50 --amplitude-m 30e-6 --offset-m 37.5e-6
    ros2 run piezo_bringup learn_scan --kind triangle --frequency-hz 20 --periods 40 \\
        --tables my_stage/learned.json          # start from the file, save back to it
    ros2 run piezo_bringup learn_scan --waveform line.csv --periods 20   # your own period

Asks the compensation node (``<namespace>/compensation``) for a learning run of
``--periods`` periods and prints every period's e_rms as the node reports it on
``~/learning``. With ``--tables``, the node loads that file first (if it exists) and saves
its tables to it at the end, so the next scan of the same trajectory starts learned. The
learning parameters (``learning.*``) are the node's; set them as any parameter.
A run starts from the best first-sight loop: an identified 2-DOF inverse left off
(``two_dof.enabled`` false) is switched on for the run and off again after it. The summary
says when the learned correction sat at its bound (``learning.max_correction_m``) or the
run stopped improving.
``--waveform`` takes one period of your own trajectory: positions in metres, one sample per
loop period at the node's ``rate_hz`` (a ``.npy`` array, or text with one number per line or
comma-separated); the scan repeats it.
"""

import argparse
import os
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
import rclpy
from piezo_common.ros.qos import STATE_QOS
from piezo_common.ros.runner import init_with_stop_signals, spin_until
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.utilities import remove_ros_args

from piezo_interfaces.msg import LearningPeriod
from piezo_interfaces.srv import LearningTables, StartTrajectory, StopTrajectory

from .discovery import default_discovery
from .stage_health import FaultWatch

SERVICE_TIMEOUT_S = 10.0


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--namespace', default='', help='namespace of the stage (e.g. /x)')
    ap.add_argument('--kind', choices=('sine', 'triangle'), default='sine')
    ap.add_argument('--frequency-hz', type=float, default=0.0,
                    help='scan frequency [Hz] (sine, triangle)')
    ap.add_argument('--waveform', default='',
                    help="one period of your trajectory [m] at the node's rate_hz: .npy, "
                         'or text (one number per line, or comma-separated)')
    ap.add_argument('--amplitude-m', type=float, default=20e-6, help='half peak-to-peak [m]')
    ap.add_argument('--offset-m', type=float, default=37.5e-6, help='centre [m]')
    ap.add_argument('--periods', type=int, default=0,
                    help='periods to run (0: the node parameter learning.max_periods)')
    ap.add_argument('--tables', default='', help='learned-table file to load and save')
    a = ap.parse_args(argv)
    if a.waveform:
        try:
            a.samples = load_waveform(a.waveform)
        except (OSError, ValueError) as exc:
            ap.error(f'--waveform {a.waveform}: {exc}')
    elif not (a.frequency_hz > 0 and a.amplitude_m > 0):
        ap.error('give --frequency-hz (> 0, with --amplitude-m > 0) or --waveform')
    if a.periods < 0:
        ap.error('--periods must be >= 0')
    return a


def load_waveform(path: str) -> list[float]:
    """One period of positions [m] from a .npy file or a text file of numbers."""
    if path.endswith('.npy'):
        values = np.load(path, allow_pickle=False)
    else:
        with open(path) as f:
            text = f.read().replace(',', ' ')
        values = np.array(text.split(), dtype=float)
    values = np.asarray(values, dtype=float).reshape(-1)
    if len(values) < 8:
        raise ValueError(f'{len(values)} samples: a period needs at least 8')
    if not np.all(np.isfinite(values)):
        raise ValueError('holds a NaN or an infinity')
    return [float(v) for v in values]


class Scan:
    """The client side of one learning run."""

    def __init__(self, node: Node, namespace: str, stopped: Callable[[], bool]) -> None:
        self.node = node
        self.stopped = stopped
        self.ex = SingleThreadedExecutor()
        self.ex.add_node(node)
        comp = f"{namespace.rstrip('/')}/compensation"
        self.start_cli = node.create_client(StartTrajectory, f'{comp}/start_trajectory')
        self.stop_cli = node.create_client(StopTrajectory, f'{comp}/stop_trajectory')
        self.save_cli = node.create_client(LearningTables, f'{comp}/save_learning_tables')
        self.load_cli = node.create_client(LearningTables, f'{comp}/load_learning_tables')
        self.param_cli = node.create_client(GetParameters, f'{comp}/get_parameters')
        self.set_param_cli = node.create_client(SetParameters, f'{comp}/set_parameters')
        self.reports: list[LearningPeriod] = []
        self.faults = FaultWatch(node, namespace)
        node.create_subscription(LearningPeriod, f'{comp}/learning', self._on_period,
                                 STATE_QOS)
        self.run_id = -1

    def _on_period(self, m: LearningPeriod) -> None:
        if m.run_id != self.run_id:
            return
        self.reports.append(m)
        print(f'period {m.period:4d}  e_rms {m.erms_m * 1e9:9.2f} nm  {m.erms_pct:9.5f} %  '
              f'{m.state}', flush=True)

    def faulted(self) -> bool:
        """The stage reports a fault, or the last period was discarded for one."""
        last = self.reports[-1].state if self.reports else ''
        return self.faults.faulted or last.startswith('discarded: fault')

    def call(self, cli: Any, req: Any) -> Any:
        if not cli.wait_for_service(timeout_sec=SERVICE_TIMEOUT_S):
            raise RuntimeError(f'{cli.srv_name} not available: is the compensation node '
                               'running (and under this --namespace)?')
        fut = cli.call_async(req)
        if not spin_until(self.ex, fut.done, SERVICE_TIMEOUT_S):
            raise RuntimeError(f'no answer from {cli.srv_name}')
        return fut.result()

    def rate_hz(self) -> float:
        res = self.call(self.param_cli, GetParameters.Request(names=['rate_hz']))
        return float(res.values[0].double_value)

    def set_bool(self, name: str, value: bool) -> bool:
        p = Parameter(name, value=value).to_parameter_msg()
        res = self.call(self.set_param_cli, SetParameters.Request(parameters=[p]))
        return bool(res.results and res.results[0].successful)

    def two_dof_for_learning(self) -> bool:
        """Learning starts from the best first-sight loop: with an identified 2-DOF
        inverse (``two_dof.fir_taps`` not the default [1.0]) left off, it is switched on for
        the run (True: to be switched off again after it); without one, a word of what the
        run will miss."""
        res = self.call(self.param_cli, GetParameters.Request(
            names=['two_dof.enabled', 'two_dof.fir_taps']))
        enabled, taps = res.values[0].bool_value, list(res.values[1].double_array_value)
        if enabled:
            return False
        if taps in ([], [1.0]):
            print('learn_scan: no 2-DOF inverse identified (two_dof.fir_taps [1.0]): the run '
                  'learns on feedback alone, slower and from a worse start; `identify_stage '
                  '--feedback best --load` identifies one', flush=True)
            return False
        if not self.set_bool('two_dof.enabled', True):
            print('learn_scan: two_dof.enabled could not be switched on', file=sys.stderr)
            return False
        print(f'two_dof.enabled: true for this run (the identified inverse, {len(taps)} taps: '
              'the best first-sight loop learns fastest)', flush=True)
        return True

    def tables(self, cli: Any, path: str) -> bool:
        r = self.call(cli, LearningTables.Request(path=os.path.abspath(path)))
        print(r.message, flush=True)
        return bool(r.success)


PLATEAU_PERIODS = 5              # no better period in this many: "stopped improving"


def print_summary(reports: list[LearningPeriod]) -> None:
    """First, last and best e_rms; and why a run stalled, where it did: its table at its
    bound (the periods' states say so), or no better period over the last ones."""
    if not reports:
        return
    best = min(reports, key=lambda m: m.erms_m)
    # period 0 starts the run (faded in from where the stage was, or its transient), so it is
    # no first-sight figure; period 1 is the first full period
    second = f', period 1 {reports[1].erms_pct:.5f} %' if len(reports) > 1 else ''
    print(f'e_rms first {reports[0].erms_pct:.5f} % (period 0, the start){second}, last '
          f'{reports[-1].erms_pct:.5f} %, best {best.erms_pct:.5f} % (period {best.period})',
          flush=True)
    bound = [m for m in reports if 'at its bound' in m.state]
    if bound:
        why = bound[-1].state.split('; ', 1)[-1]
        print(f'the learned correction reached its bound in {len(bound)} of {len(reports)} '
              f'periods ({why}): raise learning.max_correction_m, or the model is far from '
              'the stage (identify_stage --load)', flush=True)
    if reports[-1].period - best.period >= PLATEAU_PERIODS:
        print(f'stopped improving: no period better than period {best.period} in the last '
              f'{reports[-1].period - best.period}', flush=True)


def healthy(scan: Scan) -> bool:
    """False (and why) if the stage reports a latched fault before the run."""
    spin_until(scan.ex, lambda: scan.faults.reports > 0, 1.5)
    if scan.faults.faulted:
        print(f'learn_scan: {scan.faults.error()}', file=sys.stderr)
    return not scan.faults.faulted


def stop_at_fault(scan: Scan) -> int:
    """The stage faulted during the run: stop it, say why and how to reset; exit code 1."""
    scan.call(scan.stop_cli, StopTrajectory.Request())
    spin_until(scan.ex, lambda: scan.faults.faulted, 3.0)     # its reason (1 Hz)
    print(f'learn_scan: {scan.faults.error()}', file=sys.stderr)
    return 1


def _request(a: argparse.Namespace, rate: float) -> StartTrajectory.Request:
    if a.waveform:          # the node repeats the table; its period is len(samples) samples
        a.frequency_hz = rate / len(a.samples)
        return StartTrajectory.Request(kind='table', samples=a.samples, learn=True,
                                       periods=a.periods, frequency_hz=a.frequency_hz)
    return StartTrajectory.Request(kind=a.kind, amplitude=a.amplitude_m, offset=a.offset_m,
                                   frequency_hz=a.frequency_hz, learn=True, periods=a.periods)


def run(scan: Scan, a: argparse.Namespace) -> int:
    """Load, learn (printing each period), save; Ctrl-C stops the run and still saves. The
    2-DOF inverse switched on for the run is switched off again, whatever ends it."""
    if a.tables and os.path.exists(a.tables) and not scan.tables(scan.load_cli, a.tables):
        return 1
    rate = scan.rate_hz()
    if not healthy(scan):
        return 1
    restore = scan.two_dof_for_learning()
    try:
        return _learn(scan, a, rate)
    finally:
        if restore:
            scan.set_bool('two_dof.enabled', False)
            print('two_dof.enabled: back to false', flush=True)


def _learn(scan: Scan, a: argparse.Namespace, rate: float) -> int:
    resp = scan.call(scan.start_cli, _request(a, rate))
    print(resp.message, flush=True)
    if not resp.success:
        return 1
    scan.run_id = resp.run_id
    n_periods = int(resp.n_samples) // int(round(rate / a.frequency_hz))
    budget_s = 30.0 + 3.0 * n_periods / a.frequency_hz
    done = spin_until(scan.ex, lambda: len(scan.reports) >= n_periods or scan.stopped()
                      or scan.faulted(), budget_s)
    code = 0
    if scan.stopped():
        scan.call(scan.stop_cli, StopTrajectory.Request())
        print('stopped: the node keeps the best table so far', flush=True)
    elif scan.faulted():
        code = stop_at_fault(scan)
    elif not done:
        print(f'learn_scan: {len(scan.reports)} of {n_periods} periods reported in '
              f'{budget_s:.0f} s', file=sys.stderr)
        code = 1
    print_summary(scan.reports)
    if a.tables:
        spin_until(scan.ex, lambda: False, 0.2)     # the node stores the run's table
        if not scan.tables(scan.save_cli, a.tables):
            code = 1
    return code


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    a = parse_args(remove_ros_args(['learn_scan', *argv])[1:])
    default_discovery()
    stopped = init_with_stop_signals(argv)
    node = rclpy.create_node('learn_scan')
    try:
        code = run(Scan(node, a.namespace, stopped), a)
    except RuntimeError as exc:
        print(f'learn_scan: {exc}', file=sys.stderr)
        code = 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(code)


if __name__ == '__main__':
    main()
