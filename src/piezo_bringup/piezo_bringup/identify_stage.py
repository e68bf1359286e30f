"""identify_stage: identify your own stage through its running graph and write one YAML.

    ros2 run piezo_bringup identify_stage --out my_stage             # the graph at /
    ros2 run piezo_bringup identify_stage --out my_stage --namespace /x --load

Attaches to a running compensation node (beside a driver on hardware, or a sim), at the rate
it runs at, and does the paper's steps only through its services and parameters:
  1. open-loop voltage triangles from 0 V (§3.2), then minor loops at several offsets
                                                   -> identify_hysteresis -> hysteresis.*
     (the generalised P-I, docs/design.md §12; ``--hysteresis-model modified_pi``: the
     paper's eq. 2 on the triangles alone)
  2. band-limited white noise on the compensated plant, feedback off (§4.2)
                                                   -> identify_vibration -> vibration model
  3. notch and PI design for that rate (§4.1, §5.1) -> design_controller
  4. writes <out>/stage.yaml: hysteresis.*, notch.*, pi.*, two_dof.fir_taps, learning.*, a
     parameter file
     for ``ros2 param load``, ``hardware.launch.py stage_file:=`` and ``--params-file`` (any ns);
     with --load, loads it and runs a closed-loop sine to show the tracking error.
Without --load (and on any error or Ctrl-C) the parameters it changed are put back.
Bags of every run are kept under <out>/bags/, the tools' outputs under <out>/params/.

Open loop drives the stage up to --voltage-max-v (never above the node's
limits.voltage_max_v); the driver's last-stage limits apply as always.
"""

import argparse
import json
import os
import sys
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import rclpy
from piezo_common.ros.runner import init_with_stop_signals
from rclpy.utilities import remove_ros_args

from piezo_compensation.core import metrics
from piezo_compensation.tools.param_files import write_parameter_file
from piezo_interfaces.srv import StopTrajectory

from . import stage_identification as sid
from .discovery import default_discovery
from .experiments import feedback_gains_text
from .graph_client import GraphClient

# what the steps may change; the originals are read first and restored unless --load
TOUCHED = ('feedforward.enabled', 'feedback.enabled', 'notch.enabled', 'two_dof.enabled',
           'hysteresis.p1', 'hysteresis.p2', 'hysteresis.weights', 'hysteresis.thresholds',
           'hysteresis.position_scale_m', 'hysteresis.voltage_scale_v',
           'hysteresis.identified_min_m', 'hysteresis.identified_max_m',
           'notch.f0_hz', 'notch.zeta1', 'notch.zeta2', 'pi.kp', 'pi.ki', 'two_dof.fir_taps',
           'learning.cutoff_hz', 'learning.plant_taps', 'lead.enabled', 'lead.zero_hz',
           'lead.pole_hz', 'lead.lowpass_hz', 'lag.enabled', 'lag.zero_hz', 'lag.pole_hz',
           'lag.kp', 'lag.ki')


VOLTAGE_MARGIN_V = 2.0      # the largest triangle's peak under limits.voltage_max_v


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', required=True, help='folder for stage.yaml, bags/ and params/')
    ap.add_argument('--namespace', default='', help='namespace of the stage, e.g. /x')
    ap.add_argument('--voltage-max-v', type=float, default=None,
                    help='peak of the largest open-loop triangle [V] (others 77, 54, 31 %%); '
                         "default: the node's limits.voltage_max_v less 2 V, so the model "
                         'covers the whole stroke the stage will be used on')
    ap.add_argument('--triangle-hz', type=float, default=5.0,
                    help='open-loop triangle frequency [Hz]: slow, hysteresis is rate-free')
    ap.add_argument('--rest-s', type=float, default=3.0,
                    help='0 V open loop before the triangles [s]: lets creep settle')
    ap.add_argument('--noise-amplitude-m', type=float, default=1e-6,
                    help='noise amplitude around the middle of the measured stroke [m]')
    ap.add_argument('--noise-s', type=float, default=3.0, help='length of the noise run [s]')
    ap.add_argument('--order', type=int, default=None,
                    help='vibration model poles (= zeros); default 5 at >= 10 kHz, else 3')
    ap.add_argument('--hysteresis-model', choices=('modified_pi', 'generalised'),
                    default=None,
                    help='the inverse hysteresis: the generalised model (default with lsq: '
                         'minor loops after the triangles are fitted with them and choose '
                         "its input map; the run is ~5 s longer), or the paper's eq. 2 on "
                         "the triangles (default with --method pso, the paper's fit)")
    ap.add_argument('--method', choices=('lsq', 'pso'), default='lsq',
                    help='hysteresis fit to use')
    ap.add_argument('--compare-methods', action='store_true',
                    help='also fit by the other method and keep both in identification.json '
                         '(the PSO fit takes ~8 s at 10 kHz, the least-squares one 0.02 s)')
    ap.add_argument('--feedback', choices=('paper', 'best'), default='paper',
                    help="the feedback stage.yaml holds: 'paper' (PI + notch) or 'best' (of "
                         'PI, PI + notch, PI + lead, PI + lead + notch, the largest tracking '
                         'bandwidth at the same margins, with a lag below its crossover: '
                         'design_controller --feedback best)')
    ap.add_argument('--load', action='store_true',
                    help='load stage.yaml into the running node and check tracking')
    ap.add_argument('--verify-hz', type=float, default=10.0,
                    help='sine frequency of the check after --load [Hz]')
    ap.add_argument('--timeout-s', type=float, default=20.0,
                    help='how long to wait for the compensation node')
    a = ap.parse_args(argv)
    for name in ('voltage_max_v', 'triangle_hz', 'noise_amplitude_m', 'noise_s', 'verify_hz',
                 'rest_s'):
        v = getattr(a, name)
        if v is None:             # --voltage-max-v: the node's limit less the margin
            continue
        if not (np.isfinite(v) and v > 0):
            ap.error(f'--{name.replace("_", "-")} must be a positive number, not {v}')
    if a.hysteresis_model is None:
        a.hysteresis_model = 'generalised' if a.method == 'lsq' else 'modified_pi'
    if a.hysteresis_model == 'generalised' and a.method != 'lsq':
        ap.error('--hysteresis-model generalised is fitted by --method lsq only')
    return a


def _say(t0: float, text: str) -> None:
    print(f'[{time.monotonic() - t0:6.1f} s] {text}', flush=True)


def identify(c: GraphClient, a: argparse.Namespace, t0: float
             ) -> tuple[dict[str, Any], dict[str, Any], str]:
    """Steps 1-3; returns (summary dict, values for stage.yaml, comment lines)."""
    rate = c.rate_hz
    assert rate is not None, 'connect() read it'
    limit = c.get_params(['limits.voltage_max_v'])['limits.voltage_max_v']
    vmax = limit - VOLTAGE_MARGIN_V if a.voltage_max_v is None else min(a.voltage_max_v, limit)
    peaks = [vmax * f for f in (1.0, 100 / 130, 70 / 130, 40 / 130)]
    # Creep remembers where the stage was held: a rest at 0 V in the same open-loop run (the
    # node would fall back to its setpoint between two runs) lets it decay, so that the
    # triangles see the rate-independent loop the model describes. The fit leaves it out.
    rest = int(round(a.rest_s * rate))
    major = sid.voltage_triangles(rate, a.triangle_hz, peaks)
    loops = None
    if a.hysteresis_model == 'generalised':     # minor loops after the triangles
        loops = os.path.join(a.out, 'params', 'minor_loops.json')
        os.makedirs(os.path.dirname(loops), exist_ok=True)
        major = np.concatenate([major, sid.minor_loop_table(
            rate, major, vmax / sid.HYSTERESIS_PEAKS_V[0], loops)])
    volts = np.concatenate([np.zeros(rest), major])
    _say(t0, f'1/3 open-loop triangles 0-{vmax:.0f} V at {a.triangle_hz:g} Hz after '
             f'{a.rest_s:g} s at 0 V' + (', then minor loops' if loops else '') +
             f' ({len(volts) / rate:.1f} s)')
    hyst_run, hj, hparams = sid.identify_hysteresis(c, volts, a.method, skip_samples=rest,
                                                    minor_loops=loops,
                                                    compare=a.compare_methods)
    y = hyst_run['measured_m'][rest:]
    y_lo, y_hi = float(np.min(y)), float(np.max(y))
    f = hj['fits'][a.method]
    _say(t0, f'    stroke {y_lo * 1e6:.2f}-{y_hi * 1e6:.2f} um; {a.method}: sigma_h '
             f'{f["sigma_h_pct"]:.3f} %, e_maxh {f["e_maxh_pct"]:.3f} %')
    if loops:
        vp = hj['minor_loop_validation_pct']
        _say(t0, f"    generalised model, input map {hj['input_map']}: held-out minor loops "
                 f"{vp['generalised']:.2f} % of their span (eq. 2 {vp['modified_pi']:.2f} %)")
    mid = 0.5 * (y_lo + y_hi)
    _say(t0, f'2/3 white noise +-{a.noise_amplitude_m * 1e6:g} um around {mid * 1e6:.2f} um, '
             f'band {sid.noise_band_hz(rate):g} Hz, {a.noise_s:g} s, feedback off')
    _, vj, model_path = sid.identify_vibration(c, mid, a.noise_amplitude_m, a.noise_s, a.order)
    modes = ', '.join(f"{m['f_hz']:.1f} Hz zeta {m['zeta']:.3f}" for m in vj['resonances'])
    _say(t0, f'    modes: {modes}; fit error {vj["fit_error_pct"]:.2f} % '
             f'up to {vj["valid_max_hz"]:g} Hz')
    _say(t0, f'3/3 notch and PI design for {rate:g} Hz' + (
        ' (the best feedback)' if a.feedback == 'best' else ''))
    dj, design_path = sid.design(c, model_path, a.feedback)
    values, d, why = sid.controller_values(dj, design_path, rate, vj['valid_max_hz'],
                                           a.feedback)
    gm = dj['discrete']['gain_margin_db']
    with_notch = '' if gm['plant_with_notch'] is None else \
        f' (with notch {gm["plant_with_notch"]:.2f} dB)'
    _say(t0, f'    {why}; plant GM {gm["plant"]:.2f} dB{with_notch}; PI '
             f'{feedback_gains_text(d)}: GM '
             f'{d["gain_margin_db"]:.2f} dB, PM {d["phase_margin_deg"]:.1f} deg, bandwidth '
             f'{d["bandwidth_hz"]:.0f} Hz, |S| < -3 dB to {d["tracking_bandwidth_hz"]:.0f} Hz, '
             f'|S(1 Hz)| <= {d["s_at_1hz_max"]:g}')
    ln = dj['learning']
    _say(t0, f"    learning: up to {ln['cutoff_hz']:.0f} Hz ({ln['limited_by']})")
    values = dict(hparams, **values)
    summary = {'rate_hz': rate, 'namespace': c.namespace or '/',
               'stroke_m': [y_lo, y_hi], 'hysteresis': hj['fits'],
               'hysteresis_model': a.hysteresis_model,
               **({'hysteresis_minor_loops': {k: hj[k] for k in (
                   'input_map', 'minor_loop_selection_pct', 'minor_loop_validation_pct')}}
                  if loops else {}),
               'vibration': vj, 'notch': why, 'design': d,
               'plant_gain_margin_db': gm}
    comment = (f'Stage parameters identified by identify_stage at {rate:g} Hz '
               f'({time.strftime("%Y-%m-%d %H:%M")}), graph {c.namespace or "/"}.\n'
               f'hysteresis: {a.hysteresis_model}, {a.method}, sigma_h '
               f'{f["sigma_h_pct"]:.3f} %; vibration fit '
               f'{vj["fit_error_pct"]:.2f} % to {vj["valid_max_hz"]:g} Hz; {why}.\n'
               f'PI: GM {d["gain_margin_db"]:.2f} dB, PM {d["phase_margin_deg"]:.1f} deg. '
               f'Bags and tool outputs: {os.path.abspath(a.out)}')
    return summary, values, comment


def verify(c: GraphClient, a: argparse.Namespace, summary: Mapping[str, Any]) -> dict[str, Any]:
    """A closed-loop sine over 60 % of the measured stroke with the loaded parameters."""
    y_lo, y_hi = summary['stroke_m']
    amp, mid = 0.3 * (y_hi - y_lo), 0.5 * (y_lo + y_hi)
    periods = 5.0
    run = c.run('verify_sine', {}, 1.0 / a.verify_hz, kind='sine', amplitude=amp,
                offset=mid, frequency_hz=a.verify_hz, duration_s=periods / a.verify_hz)
    w = run['t'] >= 1.0 / a.verify_hz
    return {'frequency_hz': a.verify_hz, 'amplitude_m': amp,
            'erms_pct': metrics.e_rms_pct(run['measured_m'][w], run['reference_m'][w]),
            'emax_pct': metrics.e_mhe_pct(run['measured_m'][w], run['reference_m'][w])}


def main(argv: list[str] | None = None) -> int:
    full = sys.argv if argv is None else ['identify_stage', *argv]
    a = parse_args(remove_ros_args(full)[1:])
    default_discovery()
    # Our own signal handling: rclpy's would shut the context down at SIGTERM, and the
    # parameters could then no longer be put back ("rcl node's context is invalid").
    # SIGINT and SIGTERM set a flag; the client's next wait (spins of at most 50 ms) raises
    # KeyboardInterrupt from Python code, never from inside an rclpy call.
    stopped = init_with_stop_signals(full)
    t0 = time.monotonic()
    c = GraphClient(a.out, a.namespace, node_name='identify_stage',
                    service_timeout_s=a.timeout_s, stopped=stopped)
    originals = None
    loaded = False
    try:
        c.connect()
        originals = c.get_params(TOUCHED)
        _say(t0, f'attached to {c.namespace or ""}/compensation at {c.rate_hz:g} Hz')
        summary, values, comment = identify(c, a, t0)
        stage = os.path.join(a.out, 'stage.yaml')
        write_parameter_file(stage, values, comment, node_name='/**/compensation')
        _say(t0, f'wrote {stage}')
        if a.load:
            c.set_params(dict(values, **{'feedforward.enabled': True,
                                         'feedback.enabled': True, 'two_dof.enabled': False}))
            loaded = True
            summary['verify'] = v = verify(c, a, summary)
            _say(t0, f'loaded; {v["frequency_hz"]:g} Hz sine of +-{v["amplitude_m"] * 1e6:.2f} '
                     f'um: e_rms {v["erms_pct"]:.3f} %, max error {v["emax_pct"]:.3f} % of '
                     f'the range')
        with open(os.path.join(a.out, 'identification.json'), 'w') as f:
            json.dump(summary, f, indent=2)
    except (RuntimeError, TimeoutError, KeyError, ValueError) as exc:
        print(f'identify_stage: {exc}', file=sys.stderr)
        return _finish(c, originals, loaded, 1)
    except KeyboardInterrupt:
        print('identify_stage: interrupted', file=sys.stderr)
        return _finish(c, originals, loaded, 130)     # further signals only set the flag
    return _finish(c, originals, loaded, 0)


def _finish(c: GraphClient, originals: dict[str, Any] | None, loaded: bool, code: int) -> int:
    """Stop any run of ours and put back what we changed (unless the user asked to load)."""
    try:
        if code != 0 and originals is not None:
            stop = c.node.create_client(StopTrajectory, f'{c.namespace}/compensation/'
                                        'stop_trajectory')
            c.call(stop, StopTrajectory.Request(), idempotent=True)
        if originals is not None and not loaded:
            c.set_params(originals)
            print("identify_stage: the node's parameters are as they were", file=sys.stderr)
    except (RuntimeError, TimeoutError) as exc:
        print(f'identify_stage: could not restore the parameters: {exc}', file=sys.stderr)
        code = code or 1
    finally:
        c.close()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
