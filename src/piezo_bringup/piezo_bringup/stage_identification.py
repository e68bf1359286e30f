"""The paper's identification and design steps (§3.2, §4.2, §4.1, §5.1) on a running graph.

Each step drives the compensation node through a ``GraphClient``, records the run and hands
the bag to the same tool a user would run on it. Shared by the main job (simulated stage at
20 kHz) and ``identify_stage`` (any stage, any rate). Excitation bands and the design's
2-DOF band scale with the loop rate: at 20 kHz they are the main job's 5 kHz noise band,
3.5 kHz fit band and 1.0/1.5 kHz feedforward edges.
"""

import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from piezo_compensation.core import metrics
from piezo_compensation.core.identification import MinorLoop
from piezo_compensation.tools.param_files import read_parameter_file

# Bands of the excitation and the fit: 5 kHz and 3.5 kHz (the main job's, where the paper's
# modes lie), but never beyond 0.45 and 0.4 of the loop rate: a slow loop needs its model up
# to where its own phase crosses -180 deg, so the design can see its margins.
NOISE_BAND_HZ, NOISE_BAND_PER_RATE = 5000.0, 0.45
FIT_BAND_HZ, FIT_BAND_PER_RATE = 3500.0, 0.4
# 2-DOF inverse: full gain to 1 kHz, zero from 1.5 kHz (under the 1.88 kHz mode, which
# does not move with the rate), and no higher than 0.2 / 0.3 of a slow loop's rate. It was
# 0.05 / 0.075 of the rate (250 / 375 Hz at 5 kHz) while the learning took its loop model
# from this inverse; with the plant taps it no longer does, and at 5 kHz the wider band
# gave 0.373 / 0.863 % at 50 / 100 Hz first sight instead of 0.429 / 0.976 % (offline).
FF_CUTOFF_HZ, FF_CUTOFF_PER_RATE = 1000.0, 0.2
FF_STOP_PER_CUTOFF = 1.5
NOTCH_MAX_PER_RATE = 0.45       # the compensation node's own limit on notch.f0_hz
# The main job's open-loop triangles up to 148 V (2 V under limits.voltage_max_v), others at
# 77/54/31 % of it: the 60 um sines around 37.5 um reach 67.5 um, which 130 V (61 um) left to
# the fit's extrapolation at the top reversal.
HYSTERESIS_PEAKS_V = (148.0, 148.0 * 100 / 130, 148.0 * 70 / 130, 148.0 * 40 / 130)


def ff_band_hz(rate_hz: float) -> tuple[float, float]:
    """(full-gain edge, zero from) of the 2-DOF inverse at ``rate_hz``."""
    cut = min(FF_CUTOFF_HZ, FF_CUTOFF_PER_RATE * rate_hz)
    return cut, FF_STOP_PER_CUTOFF * cut


def noise_band_hz(rate_hz: float) -> float:
    return min(NOISE_BAND_HZ, NOISE_BAND_PER_RATE * rate_hz)


def fit_band_hz(rate_hz: float) -> float:
    return min(FIT_BAND_HZ, FIT_BAND_PER_RATE * rate_hz)


def default_order(rate_hz: float) -> int:
    """Poles (= zeros) of the vibration model: eq. 8's five where the loop sees the paper's
    modes (>= 10 kHz); three below, where they alias to one mode (2 kHz: 1.88 kHz -> 119 Hz)
    and a fifth-order fit adds a spurious undamped pair."""
    return 5 if rate_hz >= 10000.0 else 3


# Minor loops after the triangles (the generalised model's record): triangles of +-a V
# around each offset, two periods each at MINOR_LOOP_HZ; the first set chooses the input map,
# the second, that no choice saw, validates it. Every loop stays at or below the triangles'
# peak (148 V, scaled with it): identify_stage drives no higher than --voltage-max-v (a
# loop of +-12 V around 140 V once reached the amplifier's 150 V, where a y axis pushed up
# by x's coupling pinned its ADC at the rail)
MINOR_LOOP_HZ = 10.0
MINOR_SELECT_V = ((10.0, 25.0, 40.0, 60.0, 80.0, 95.0, 115.0, 130.0), (3.0, 8.0))
MINOR_VALIDATE_V = ((15.0, 45.0, 75.0, 110.0, 136.0), (5.0, 12.0))


def minor_loops(rate_hz: float, start_v: float, offsets_v: Sequence[float],
                amplitudes_v: Sequence[float]) -> tuple[np.ndarray, list[MinorLoop]]:
    """(voltages, loops): from ``start_v`` a 50 ms ramp to each offset's low point, then two
    periods of a triangle of +-a V around it; ``loops`` holds the second period of each (the
    first leaves the operator state of the approach), as ``identification.MinorLoop`` with
    indices into the returned voltages."""
    n = int(rate_hz / MINOR_LOOP_HZ)
    ph = np.arange(n) / n
    tri = 2.0 * np.where(ph < 0.5, 2 * ph, 2 - 2 * ph) - 1.0
    parts, loops, last, k = [], [], start_v, 0
    for off in offsets_v:
        for a in amplitudes_v:
            ramp = np.linspace(last, off - a, int(0.05 * rate_hz))
            parts += [ramp, off + a * tri, off + a * tri]
            loops.append(MinorLoop(k + len(ramp) + n, n, 2.0 * a))
            k += len(ramp) + 2 * n
            last = off - a
    return np.concatenate(parts), loops


def minor_loop_table(rate_hz: float, major_v: np.ndarray, scale: float, path: str) -> np.ndarray:
    """The minor loops that follow the triangles ``major_v`` for the generalised model's
    record (``MINOR_SELECT_V``, ``MINOR_VALIDATE_V`` times ``scale``: the stage's peak over
    the simulated stage's 148 V), and their JSON for ``identify_hysteresis --minor-loops``
    written to ``path``, its indices into the record the tool fits (the triangles first; v_k
    is paired with y_{k+1}, hence one held sample more at the end)."""
    sel_off, sel_amp = MINOR_SELECT_V
    val_off, val_amp = MINOR_VALIDATE_V
    sel, sel_loops = minor_loops(rate_hz, float(major_v[-1]), [o * scale for o in sel_off],
                                 [x * scale for x in sel_amp])
    val, val_loops = minor_loops(rate_hz, float(sel[-1]), [o * scale for o in val_off],
                                 [x * scale for x in val_amp])
    a, b = len(major_v), len(major_v) + len(sel)
    spec = {'major_samples': a - 1, 'validate_from': b,
            'select': [[lp.start + a, lp.n, lp.span_v] for lp in sel_loops],
            'validate': [[lp.start + b, lp.n, lp.span_v] for lp in val_loops]}
    with open(path, 'w') as f:
        json.dump(spec, f)
    return np.concatenate([sel, val, val[-1:]])


def voltage_triangles(rate_hz: float, frequency_hz: float, peaks_v: Sequence[float]) -> np.ndarray:
    """Open-loop triangles from 0 V of decreasing peak (paper Fig. 6a), one period each."""
    n = int(rate_hz / frequency_hz)
    ph = np.arange(n) / n
    return np.concatenate([p * np.where(ph < 0.5, 2 * ph, 2 - 2 * ph) for p in peaks_v])


def identify_hysteresis(client: Any, volts: np.ndarray, method: str = 'lsq', skip_samples: int = 0,
                        minor_loops: str | None = None, compare: bool = True
                        ) -> tuple[Any, dict[str, Any], Any]:
    """§3.2: an open-loop voltage table, then ``identify_hysteresis`` on its bag (leaving out
    its first ``skip_samples``: a rest at 0 V). ``minor_loops``: the JSON of the minor loops
    the table ends with (``minor_loop_table``): the generalised model is fitted. ``compare``:
    the tool also fits by the other method (the report's LSQ against PSO; seconds of PSO).

    Loads the identified ``hysteresis.*`` into the node (the vibration run needs the
    compensated plant). Returns (run columns, tool JSON, parameter dict).
    """
    raw = client.run('hysteresis_identification', {}, kind='table', open_loop_voltage=True,
                     samples=[float(v) for v in volts], duration_s=len(volts) / client.rate_hz)
    path = os.path.join(client.out, 'params', 'hysteresis.yaml')
    loops = [] if minor_loops is None else ['--minor-loops', minor_loops]
    report = client.tool('identify_hysteresis', '--bag', _bag(client, 'hysteresis_identification'),
                         '--out', path, '--method', method, '--skip-samples', str(skip_samples),
                         *loops, *([] if compare else ['--no-comparison']))
    params = read_parameter_file(path)
    client.set_params(params)
    return raw, report, params


def operator_sweep(client: Any, counts: Sequence[int], method: str = 'lsq',
                   skip_samples: int = 0) -> dict[int, dict[str, Any]]:
    """``identify_hysteresis --operators n`` on the identification bag, for each n.

    Returns n -> {sigma_h_pct, e_maxh_pct, monotonic_limit_um, path}; the parameter files
    are written to params/hysteresis_n<n>.yaml, nothing is loaded.
    """
    out = {}
    for n in counts:
        path = os.path.join(client.out, 'params', f'hysteresis_n{n}.yaml')
        r = client.tool('identify_hysteresis', '--bag', _bag(client, 'hysteresis_identification'),
                        '--out', path, '--method', method, '--operators', str(n),
                        '--skip-samples', str(skip_samples), '--no-comparison')
        lim = r['monotonic_limit_m']
        out[n] = {'sigma_h_pct': r['fits'][method]['sigma_h_pct'],
                  'e_maxh_pct': r['fits'][method]['e_maxh_pct'],
                  'monotonic_limit_um': None if lim is None else lim * 1e6, 'path': path}
    return out


# Validation of each fitted inverse: a multi-amplitude sine (a major loop, then minor loops
# inside it: paper Fig. 7's waveform) over this share of the identified range, at this rate,
# open loop through the inverse alone. A record the fits did not see: sigma_h measures how
# well a fit reproduces its own triangles, and more operators always lower it; on the
# simulated stage the 15-30-operator fits had the lower sigma_h (0.70-0.58 % against 0.79 %)
# and twice the feedforward error of the 10-operator fit on a 60 um sine (2.0 % against
# 0.97 % at 1 Hz, offline): they had learnt the triangles, not the stage.
VALIDATION_RANGE_SHARE = 0.9
VALIDATION_HZ = 5.0


def validate_inverse(client: Any, name: str, params: Mapping[str, Any],
                     frequency_hz: float = VALIDATION_HZ) -> float:
    """One inverse P-I alone (no feedback, no 2-DOF, no notch) on the validation waveform
    over ``VALIDATION_RANGE_SHARE`` of the range it was identified on (``params``' own
    ``hysteresis.identified_*_m``). Returns e_rms [%] after the first period (eq. 12)."""
    lo, hi = params['hysteresis.identified_min_m'], params['hysteresis.identified_max_m']
    if not hi > lo:
        raise ValueError(f'{name}: the inverse does not say what range it was identified on')
    periods = 7                                # trajectories.DEFAULT_MULTI_LEVELS
    run = client.run(name, {**params, 'feedback.enabled': False, 'feedforward.enabled': True,
                            'two_dof.enabled': False, 'notch.enabled': False,
                            'lead.enabled': False, 'lag.enabled': False},
                     1.0 / frequency_hz, kind='multi_amplitude', offset=0.5 * (lo + hi),
                     amplitude=0.5 * VALIDATION_RANGE_SHARE * (hi - lo),
                     frequency_hz=frequency_hz, duration_s=periods / frequency_hz)
    keep = run['t'] >= 1.0 / frequency_hz
    return metrics.e_rms_pct(run['measured_m'][keep], run['reference_m'][keep])


def best_operator_count(sweep: Mapping[int, Mapping[str, Any]], position_max_m: float
                        ) -> int | None:
    """Of the counts whose inverse is increasing over the whole position range with the
    chain's 5 % margin (else its clamp would cut the stroke short), the one of lowest
    validation e_rms (``validate_inverse``; sigma_h where a row has none)."""
    ok = [n for n, r in sweep.items() if r['monotonic_limit_um'] is None
          or 0.95 * r['monotonic_limit_um'] * 1e-6 >= position_max_m]

    def score(n: int) -> float:
        r = sweep[n]
        return float(r.get('validation_erms_pct', r['sigma_h_pct']))
    return min(ok, key=score) if ok else None


def identify_vibration(client: Any, offset_m: float, amplitude_m: float, duration_s: float,
                       order: int | None = None, seed: int = 7) -> tuple[Any, dict[str, Any], str]:
    """§4.2: band-limited white noise on the hysteresis-compensated plant (no feedback, no
    notch), then ``identify_vibration``. Returns (run columns, tool JSON, model YAML path)."""
    rate = client.rate_hz
    order = default_order(rate) if order is None else order
    raw = client.run('vibration_identification',
                     {'feedback.enabled': False, 'notch.enabled': False,
                      'feedforward.enabled': True, 'two_dof.enabled': False},
                     kind='noise', offset=offset_m, amplitude=amplitude_m,
                     frequency_hz=noise_band_hz(rate), duration_s=duration_s, seed=seed)
    path = os.path.join(client.out, 'params', 'vibration_model.yaml')
    report = client.tool('identify_vibration', '--bag', _bag(client, 'vibration_identification'),
                         '--out', path, '--rate-hz', repr(rate),
                         '--f-max-hz', repr(fit_band_hz(rate)), '--order', str(order))
    return raw, report, path


def design(client: Any, model_path: str, feedback: str = 'paper') -> tuple[dict[str, Any], str]:
    """§4.1 and §5.1: ``design_controller`` for the loop rate, its parameter file holding the
    ``feedback`` design ('paper': PI + notch; 'best': design_controller's best feedback, with
    its lead and lag). Returns (tool JSON, YAML path)."""
    rate = client.rate_hz
    path = os.path.join(client.out, 'params', 'design.yaml')
    cut, stop = ff_band_hz(rate)
    report = client.tool('design_controller', '--model', model_path, '--out', path,
                         '--rate-hz', repr(rate), '--ff-cutoff-hz', repr(cut),
                         '--ff-stop-hz', repr(stop),
                         '--feedback', feedback)
    return report, path


def controller_values(design_report: Mapping[str, Any], design_path: str, rate_hz: float,
                      fit_band_hz: float, feedback: str = 'paper'
                      ) -> tuple[dict[str, Any], dict[str, Any], str]:
    """The parameters to run with, and why the notch is on or off.

    The notch is used only where it can act: a resonance in the model, its centre inside the
    band the model was fitted to and below the node's limit of 0.45 * rate_hz. Otherwise (a
    loop too slow to see the resonance, e.g. 1 kHz hardware) the notch stays off and the PI
    gains are the ones tuned without it. ``feedback`` 'best' takes the design's best
    feedback (PI + lead, with or without the notch) unless it needs a notch that cannot act.
    """
    notch = design_report['notch']
    if notch is None:
        usable, why = False, f'notch off: {design_report["notch_unusable"]}'
    else:
        f0 = notch['f0_hz']
        usable = f0 < NOTCH_MAX_PER_RATE * rate_hz and f0 <= fit_band_hz
        why = (f'notch at {f0:.1f} Hz (zeta1 {notch["zeta1"]:.4f}, zeta2 {notch["zeta2"]:g})'
               if usable else
               f'notch off: the least damped mode at {f0:.1f} Hz is beyond '
               f'{min(NOTCH_MAX_PER_RATE * rate_hz, fit_band_hz):.0f} Hz '
               f'(fit band {fit_band_hz:.0f} Hz, rate {rate_hz:g} Hz)')
    designed = read_parameter_file(design_path)
    best = design_report['discrete'].get('best') if feedback == 'best' else None
    if best is not None and (usable or not best['notch_enabled']):
        d, with_notch = best, bool(best['notch_enabled'])
        why = f"{best['structure']}, the best feedback at the same margins" + (
            f'; {why}' if with_notch else '')
        lead, lag = best['lead'], best.get('lag')
        values = {'lead.enabled': lead is not None, 'lag.enabled': lag is not None,
                  **({} if lead is None else {f'lead.{k}': v for k, v in lead.items()}),
                  **({} if lag is None else {f'lag.{k}': v for k, v in lag.items()})}
    else:
        d = design_report['discrete']['with_notch' if usable else 'without_notch']
        with_notch, values = usable, {'lead.enabled': False, 'lag.enabled': False}
    values.update({'notch.enabled': with_notch, 'pi.kp': d['kp'], 'pi.ki': d['ki'],
                   'two_dof.fir_taps': designed['two_dof.fir_taps']})
    for key in ('learning.cutoff_hz', 'learning.plant_taps'):   # older design files lack them
        if key in designed:
            values[key] = designed[key]
    if with_notch:
        values.update({f'notch.{k}': v for k, v in notch.items()})
    return values, d, why


def _bag(client: Any, name: str) -> str:
    return os.path.join(client.out, 'bags', name)
