"""identify_hysteresis: fit the direct-inverse modified P-I model from a recorded bag.

    ros2 run piezo_compensation identify_hysteresis --bag DIR --out FILE.yaml

The bag holds ``controller_state`` of an open-loop voltage run (e.g. triangles, §3.2).
Voltage v_k acts from t_{k+1} (one-sample computation delay), so v_k is paired with the
displacement measured at k+1. Writes a ROS parameter file with ``hysteresis.*``.
"""

import argparse
import json
import sys

import numpy as np

from ..core.hysteresis import monotonic_input_limit_m
from ..core.identification import fit_inverse
from ..core.parameters import hysteresis_values
from .bag_io import read_controller_state
from .param_files import write_parameter_file

REST_MIN_SAMPLES = 100


def _rest_samples(volts):
    """Samples up to the end of a rest at the start of the run (a run of at least 100
    equal voltages that begins in its first fifth, after the slew-limited move there),
    less its last sample, where the run leaves the rest: the fit should not see it."""
    change = np.flatnonzero(np.diff(volts) != 0) + 1        # where a new value starts
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(volts)]])
    for a, b in zip(starts, ends):
        if a > len(volts) // 5:
            break
        if b - a >= REST_MIN_SAMPLES:
            return int(b) - 1
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--bag', required=True, help='rosbag2 directory with controller_state')
    ap.add_argument('--out', required=True, help='parameter YAML to write')
    ap.add_argument('--method', choices=('lsq', 'pso'), default='lsq',
                    help='which fit goes into the YAML (both are computed and printed)')
    ap.add_argument('--operators', type=int, default=10)
    ap.add_argument('--no-comparison', action='store_true',
                    help='fit only --method (by default the other method is fitted too, '
                         'for comparison)')
    ap.add_argument('--voltage-scale-v', type=float, default=150.0)
    ap.add_argument('--seed', type=int, default=0, help='PSO seed')
    ap.add_argument('--skip-samples', type=int, default=None,
                    help='samples at the start of the run to leave out; default: the rest '
                         'at one voltage the run starts with (identify_stage begins with '
                         '3 s at 0 V so that creep decays)')
    ap.add_argument('--json', action='store_true', help='print one JSON document on stdout')
    a = ap.parse_args(argv)
    try:
        s = read_controller_state(a.bag)
    except (ValueError, RuntimeError, FileNotFoundError) as exc:
        sys.exit(f'identify_hysteresis: {exc}')
    # The open-loop run with the most samples; v_k acts from t_{k+1}, so it is paired with
    # y_{k+1}, and only where k+1 is the next sample of the same run (nothing lost between).
    ol = s['open_loop'].astype(bool)
    runs = s['run_id'][ol]
    if len(runs) == 0:
        sys.exit('identify_hysteresis: no open-loop samples in the bag')
    in_run = ol & (s['run_id'] == np.bincount(runs).argmax())
    k = s['sample_index'].astype(np.int64)
    skip = a.skip_samples if a.skip_samples is not None else _rest_samples(s['voltage_v'][in_run])
    first = k[in_run][0] + max(skip, 0)
    idx = np.flatnonzero(in_run[:-1] & in_run[1:] & (k[1:] == k[:-1] + 1) & (k[:-1] >= first))
    if len(idx) < 100:
        sys.exit(f'identify_hysteresis: {len(idx)} usable open-loop samples in the bag, '
                 'need at least 100')
    v = s['voltage_v'][idx]
    y = s['measured_m'][idx + 1]
    methods = (a.method,) if a.no_comparison else ('lsq', 'pso')
    fits = {m: fit_inverse(y, v, m, a.operators, voltage_scale_v=a.voltage_scale_v,
                           seed=a.seed) for m in methods}
    chosen = fits[a.method]
    summary = {m: {'sigma_h_pct': f.sigma_h_pct, 'e_maxh_pct': f.e_maxh_pct,
                   'fit_s': f.fit_s} for m, f in fits.items()}
    comment = (f'Direct-inverse modified P-I (eq. 2), {a.operators} operators, fitted by '
               f'{a.method} on {len(v)} open-loop samples of {a.bag}.\n'
               f'sigma_h {chosen.sigma_h_pct:.3f} %, e_maxh {chosen.e_maxh_pct:.3f} % '
               f'(eq. 4-5); written by identify_hysteresis.')
    # the stroke the fit saw: a reference beyond it is flagged by the compensation node
    identified = {'hysteresis.identified_min_m': float(y.min()),
                  'hysteresis.identified_max_m': float(y.max())}
    comment += f'\nIdentified over {y.min() * 1e6:.2f}-{y.max() * 1e6:.2f} um of displacement.'
    write_parameter_file(a.out, {**hysteresis_values(chosen.params), **identified}, comment)
    if a.json:
        print(json.dumps({'method': a.method, 'n_samples': int(len(v)), 'fits': summary,
                          # null: increasing everywhere
                          'monotonic_limit_m': _finite_or_none(
                              monotonic_input_limit_m(chosen.params)),
                          'identified_range_m': [identified['hysteresis.identified_min_m'],
                                                 identified['hysteresis.identified_max_m']],
                          'params': hysteresis_values(chosen.params)}))
    else:
        for m, f in summary.items():
            print(f"{m}: sigma_h {f['sigma_h_pct']:.3f} %  e_maxh {f['e_maxh_pct']:.3f} %  "
                  f"fit {f['fit_s']:.3f} s")
        print(f'wrote {a.out}')


def _finite_or_none(x):
    return x if np.isfinite(x) else None


if __name__ == '__main__':
    main()
