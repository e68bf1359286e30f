"""identify_coupling: the cross-coupling of a running stage of several axes, from one white-
noise run per axis, through the stage's own services and topics.

    ros2 run piezo_bringup identify_coupling [--namespace /stage] [--out coupling.yaml] [--load]

Every axis' feedback (and notch and 2-DOF) is switched off for the runs, so each axis moves
through its inverse P-I alone (identify every axis first: ``identify_stage --namespace
/stage/x --load``); every axis is held at ``--offset-m``; then, axis after axis, that axis
plays band-limited white noise (``--amplitude-m`` rms, the band of identify_stage's noise
run) while the others hold, and ``/stage/state_batch`` gives every axis' measured motion on
the same samples. The static matrix is the least-squares share of each excited axis'
motion in every other axis' (``core.coupling``: fitted in 10-200 Hz), beside the peak of each
pair's frequency response. The parameters are put back afterwards. ``--load`` sets the stage
node's ``coupling.static``, which ``stage_scan --decoupling`` and ``StartScan.decoupling``
take off the feedforward; ``--out`` writes it as a parameter file for ``ros2 param load``.
"""

import argparse
import sys
from collections.abc import Callable
from typing import Any

import rclpy
from piezo_common.ros.qos import SETPOINT_QOS, STATE_QOS
from piezo_common.ros.runner import init_with_stop_signals, spin_until
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.utilities import remove_ros_args

from piezo_compensation.core.coupling import identify
from piezo_compensation.tools.param_files import write_parameter_file
from piezo_interfaces import msg as pm
from piezo_interfaces.srv import StartTrajectory

from . import stage_identification as sid
from .discovery import default_discovery
from .stage_scan import Samples

SERVICE_TIMEOUT_S = 10.0
OPEN_LOOP = {'feedback.enabled': False, 'notch.enabled': False, 'two_dof.enabled': False}


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--namespace', default='/stage', help='namespace of the stage')
    ap.add_argument('--out', default='', help='parameter file to write (coupling.static)')
    ap.add_argument('--load', action='store_true', help="set the stage node's coupling.static")
    ap.add_argument('--offset-m', type=float, default=30e-6, help='where every axis holds [m]')
    ap.add_argument('--amplitude-m', type=float, default=1e-6, help='noise rms [m]')
    ap.add_argument('--noise-s', type=float, default=3.0, help="each axis' run [s], >= 1")
    ap.add_argument('--hold-s', type=float, default=0.5,
                    help='simulated or stage time held before each run [s]')
    a = ap.parse_args(argv)
    if a.noise_s < 1.0:
        ap.error('--noise-s must be >= 1 (the static fit leaves 0.1 s out at each end)')
    return a


def _value(v: Any) -> ParameterValue:
    if isinstance(v, bool):
        return ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=v)
    if isinstance(v, list):
        return ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                              double_array_value=[float(x) for x in v])
    return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(v))


def _plain(v: ParameterValue) -> object:
    return {ParameterType.PARAMETER_BOOL: lambda: v.bool_value,
            ParameterType.PARAMETER_DOUBLE: lambda: v.double_value,
            ParameterType.PARAMETER_STRING_ARRAY: lambda: list(v.string_array_value),
            ParameterType.PARAMETER_DOUBLE_ARRAY: lambda: list(v.double_array_value)}[v.type]()


class Stage:
    """The client side: the stage's and its axes' services, the batch topic."""

    def __init__(self, a: argparse.Namespace, stopped: Callable[[], bool]) -> None:
        self.node = rclpy.create_node('identify_coupling')
        self.ex = SingleThreadedExecutor()
        self.ex.add_node(self.node)
        self.ns = a.namespace.rstrip('/')
        self.stopped = stopped
        self.batches: list[pm.StageStateBatch] = []
        self.node.create_subscription(pm.StageStateBatch, f'{self.ns}/state_batch',
                                      self.batches.append, STATE_QOS)
        self.pub = self.node.create_publisher(pm.StageSetpoint, f'{self.ns}/setpoint',
                                              SETPOINT_QOS)

    def call(self, srv_type: Any, name: str, req: Any) -> Any:
        cli = self.node.create_client(srv_type, name)
        if not cli.wait_for_service(timeout_sec=SERVICE_TIMEOUT_S):
            raise RuntimeError(f'{name} not available: is a stage running under '
                               f'{self.ns or "/"}?')
        fut = cli.call_async(req)
        if not spin_until(self.ex, fut.done, SERVICE_TIMEOUT_S):
            raise RuntimeError(f'no answer from {name}')
        return fut.result()

    def get(self, node: str, names: list[str]) -> dict[str, Any]:
        r = self.call(GetParameters, f'{node}/get_parameters', GetParameters.Request(names=names))
        return {n: _plain(v) for n, v in zip(names, r.values)}

    def set(self, node: str, values: dict[str, Any]) -> None:
        req = SetParameters.Request(parameters=[ParameterMsg(name=n, value=_value(v))
                                                for n, v in values.items()])
        for res in self.call(SetParameters, f'{node}/set_parameters', req).results:
            if not res.successful:
                raise RuntimeError(f'{node}: {res.reason}')

    def latest_index(self) -> int:
        spin_until(self.ex, lambda: bool(self.batches) or self.stopped(), SERVICE_TIMEOUT_S)
        if not self.batches:
            raise RuntimeError(f'no {self.ns}/state_batch: is the stage stepping?')
        b = self.batches[-1]
        return int(b.first_sample_index + b.samples_per_axis)

    def wait_samples(self, n: int) -> None:
        k0 = self.latest_index()
        spin_until(self.ex, lambda: self.latest_index() >= k0 + n or self.stopped(), 120.0)

    def record(self, first: int, n: int) -> Samples:
        s = Samples(first, n)

        def progress() -> bool:
            while self.batches:
                s.add(self.batches.pop(0))
            return s.complete or self.stopped()
        spin_until(self.ex, progress, 60.0 + 20.0 * n / 1000.0)
        if not s.complete:
            raise RuntimeError(f'{int(s.seen.sum())} of {n} samples of the run came')
        return s


def run(st: Stage, a: argparse.Namespace) -> int:
    comp = f'{st.ns}/compensation'
    axes = st.get(comp, ['axes'])['axes']
    nodes = {ax: f'{st.ns}/{ax}/compensation' for ax in axes}
    rate = float(st.get(nodes[axes[0]], ['rate_hz'])['rate_hz'])
    saved = {ax: st.get(n, list(OPEN_LOOP)) for ax, n in nodes.items()}
    print(f'stage {st.ns} of axes {", ".join(axes)} at {rate:g} Hz; every axis open loop '
          'through its inverse P-I for the runs', flush=True)
    try:
        for n in nodes.values():
            st.set(n, OPEN_LOOP)
        spin_until(st.ex, lambda: st.pub.get_subscription_count() > 0, SERVICE_TIMEOUT_S)
        st.pub.publish(pm.StageSetpoint(axes=list(axes), positions_m=[a.offset_m] * len(axes)))
        runs = {}
        for j, src in enumerate(axes):
            st.wait_samples(int(a.hold_s * rate))
            resp = st.call(StartTrajectory, f'{nodes[src]}/start_trajectory',
                           StartTrajectory.Request(kind='noise', offset=a.offset_m,
                                                   amplitude=a.amplitude_m,
                                                   frequency_hz=sid.noise_band_hz(rate),
                                                   duration_s=a.noise_s, seed=7 + j))
            if not resp.success:
                raise RuntimeError(resp.message)
            print(f'axis {src}: white noise {a.amplitude_m * 1e6:g} um rms, {a.noise_s:g} s, '
                  'the others held', flush=True)
            s = st.record(int(resp.start_sample_index), int(resp.n_samples))
            runs[src] = {ax: s.meas[ax] for ax in axes}
            if st.stopped():
                return 130
    finally:
        for ax, n in nodes.items():
            st.set(n, saved[ax])
    model = identify(list(axes), runs, rate)
    print('coupling.static (rows: the axis that sees the motion):', flush=True)
    for i, ax in enumerate(axes):
        print(f'  {ax}: ' + '  '.join(f'{x * 100:8.3f} %' for x in model.static[i]), flush=True)
    for p in model.pairs:
        f, h, c = p.peak(sid.noise_band_hz(rate))
        print(f'  {p.source} -> {p.target}: largest {h * 100:.2f} % at {f:.0f} Hz (coherence '
              f'{c:.2f}; within the noise band, where the coherence is >= 0.5)', flush=True)
    flat = [float(x) for row in model.static for x in row]
    if a.load:
        st.set(comp, {'coupling.static': flat})
        print(f'loaded into {comp} coupling.static', flush=True)
    if a.out:
        write_parameter_file(a.out, {'coupling.static': flat},
                             f'coupling of the stage {st.ns} (axes {", ".join(axes)}), '
                             f'identified by identify_coupling at {rate:g} Hz',
                             node_name=f'{st.ns}/compensation')
        print(f'wrote {a.out}', flush=True)
    return 0


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    a = parse_args(remove_ros_args(['identify_coupling', *argv])[1:])
    default_discovery()
    stopped = init_with_stop_signals(argv)
    st = Stage(a, stopped)
    try:
        code = run(st, a)
    except RuntimeError as exc:
        print(f'identify_coupling: {exc}', file=sys.stderr)
        code = 1
    finally:
        st.node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(code)


if __name__ == '__main__':
    main()
