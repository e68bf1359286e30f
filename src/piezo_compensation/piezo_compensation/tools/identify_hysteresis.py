"""identify_hysteresis: fit the direct-inverse modified P-I model from a recorded bag.

    ros2 run piezo_compensation identify_hysteresis --bag DIR --out FILE.yaml
    ros2 run piezo_compensation identify_hysteresis --bag DIR --out FILE.yaml --minor-loops L.json

The bag holds ``controller_state`` of an open-loop voltage run (e.g. triangles, §3.2).
Voltage v_k acts from t_{k+1} (one-sample computation delay), so v_k is paired with the
displacement measured at k+1. Writes a ROS parameter file with ``hysteresis.*``.

``--minor-loops``: the run went on after the triangles with minor loops, and the generalised
model is fitted (``identification.fit_generalised``: the input map chosen by how each fit
predicts the selection loops, validated on the others). The JSON gives, in samples of the
record after ``--skip-samples``: ``major_samples``, ``validate_from``, and ``select`` /
``validate`` as lists of [start, samples, span_v] (``identify_stage --hysteresis-model
generalised`` writes it beside the bag).
"""

import argparse
import json
import sys
from typing import Any

import numpy as np

from ..core.hysteresis import monotonic_input_limit_m
from ..core.identification import (
    GENERALISED_OPERATORS,
    GeneralisedFit,
    MinorLoop,
    fit_generalised,
    fit_inverse,
)
from ..core.parameters import hysteresis_values
from .bag_io import read_controller_state
from .param_files import write_parameter_file

REST_MIN_SAMPLES = 100


def _rest_samples(volts: np.ndarray) -> int:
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


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--bag', required=True, help='rosbag2 directory with controller_state')
    ap.add_argument('--out', required=True, help='parameter YAML to write')
    ap.add_argument('--method', choices=('lsq', 'pso'), default='lsq',
                    help='which fit goes into the YAML (both are computed and printed)')
    ap.add_argument('--operators', type=int, default=None,
                    help='play operators: default 10 for eq. 2 (its thresholds i/10), '
                         f'{GENERALISED_OPERATORS} for the generalised model (thresholds '
                         'dense at small widths)')
    ap.add_argument('--no-comparison', action='store_true',
                    help='fit only --method (by default the other method is fitted too, '
                         'for comparison)')
    ap.add_argument('--voltage-scale-v', type=float, default=150.0)
    ap.add_argument('--seed', type=int, default=0, help='PSO seed')
    ap.add_argument('--skip-samples', type=int, default=None,
                    help='samples at the start of the run to leave out; default: the rest '
                         'at one voltage the run starts with (identify_stage begins with '
                         '3 s at 0 V so that creep decays)')
    ap.add_argument('--minor-loops', default=None,
                    help='JSON of the minor loops after the triangles: fit the generalised '
                         'model (module docstring)')
    ap.add_argument('--json', action='store_true', help='print one JSON document on stdout')
    a = ap.parse_args(argv)
    if a.operators is None:
        a.operators = 10 if a.minor_loops is None else GENERALISED_OPERATORS
    if a.operators < 2:
        sys.exit(f'identify_hysteresis: --operators {a.operators}: at least 2')
    y, v, missing = _record(a)
    generalised = None
    if a.minor_loops is not None:
        if a.method != 'lsq':
            sys.exit('identify_hysteresis: --minor-loops fits by lsq only')
        if missing:
            sys.exit(f'identify_hysteresis: {missing} samples of the run missing from the '
                     'bag: the minor loops cannot be found in it')
        generalised = _fit_generalised(y, v, a.minor_loops, a.operators)
        fits = {'lsq': generalised.fit, 'lsq_eq2': generalised.paper}
    else:
        methods = (a.method,) if a.no_comparison else ('lsq', 'pso')
        fits = {m: fit_inverse(y, v, m, a.operators, voltage_scale_v=a.voltage_scale_v,
                               seed=a.seed) for m in methods}
    _write(a, y, v, fits, generalised)


def _record(a: argparse.Namespace) -> tuple[np.ndarray, np.ndarray, int]:
    """(y, v, samples missing): the open-loop run with the most samples; v_k acts from
    t_{k+1}, so it is paired with y_{k+1}, and only where k+1 is the next sample of the
    same run (nothing lost between)."""
    try:
        s = read_controller_state(a.bag)
    except (ValueError, RuntimeError, FileNotFoundError) as exc:
        sys.exit(f'identify_hysteresis: {exc}')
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
    return s['measured_m'][idx + 1], s['voltage_v'][idx], int(k[in_run][-1] - first - len(idx))


def _write(a: argparse.Namespace, y: np.ndarray, v: np.ndarray, fits: dict[str, Any],
           generalised: GeneralisedFit | None) -> None:
    """The chosen fit into ``a.out``; the figures printed (or as one JSON document)."""
    chosen = fits[a.method]
    summary = {m: {'sigma_h_pct': f.sigma_h_pct, 'e_maxh_pct': f.e_maxh_pct,
                   'fit_s': f.fit_s} for m, f in fits.items()}
    model = 'modified P-I (eq. 2)' if generalised is None else \
        f'generalised P-I, input map {list(chosen.params.input_map)}'
    comment = (f'Direct-inverse {model}, {a.operators} operators, fitted by '
               f'{a.method} on {len(v)} open-loop samples of {a.bag}.\n'
               f'sigma_h {chosen.sigma_h_pct:.3f} %, e_maxh {chosen.e_maxh_pct:.3f} % '
               f'(eq. 4-5); written by identify_hysteresis.')
    if generalised is not None:
        vp = generalised.validation_pct
        comment += (f'\nHeld-out minor loops: {vp["generalised"]:.2f} % of their span '
                    f'(eq. 2: {vp["modified_pi"]:.2f} %).')
    # the stroke the fit saw: a reference beyond it is flagged by the compensation node
    identified = {'hysteresis.identified_min_m': float(y.min()),
                  'hysteresis.identified_max_m': float(y.max())}
    comment += f'\nIdentified over {y.min() * 1e6:.2f}-{y.max() * 1e6:.2f} um of displacement.'
    write_parameter_file(a.out, {**hysteresis_values(chosen.params), **identified}, comment)
    if a.json:
        extra = {} if generalised is None else {
            'input_map': list(chosen.params.input_map),
            'minor_loop_selection_pct': generalised.selection_pct,
            'minor_loop_validation_pct': generalised.validation_pct}
        print(json.dumps({'method': a.method, 'n_samples': int(len(v)), 'fits': summary,
                          **extra,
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
        if generalised is not None:
            vp = generalised.validation_pct
            print(f'input map {list(chosen.params.input_map)}: held-out minor loops '
                  f'{vp["generalised"]:.3f} % of their span (eq. 2 {vp["modified_pi"]:.3f} %)')
        print(f'wrote {a.out}')


def _fit_generalised(y: np.ndarray, v: np.ndarray, path: str, operators: int
                     ) -> GeneralisedFit:
    """``fit_generalised`` on the record with the loops of the JSON file ``path``."""
    try:
        with open(path) as f:
            spec = json.load(f)
        select = [MinorLoop(int(s0), int(n), float(span)) for s0, n, span in spec['select']]
        validate = [MinorLoop(int(s0), int(n), float(span))
                    for s0, n, span in spec['validate']]
        return fit_generalised(y, v, int(spec['major_samples']), select,
                               int(spec['validate_from']), validate, operators)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        sys.exit(f'identify_hysteresis: --minor-loops {path}: {exc}')


def _finite_or_none(x: float) -> float | None:
    return x if np.isfinite(x) else None


if __name__ == '__main__':
    main()
