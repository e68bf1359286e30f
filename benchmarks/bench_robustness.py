"""The best feedback of the last `make demo` on a stage that is not its model (figures).

The design of ``results/`` (report.json's ``design.best`` and the 2-DOF inverse of
``results/params/design.yaml``, on the inverse P-I the main job tracked with) is run offline
on the simulated stage with its vibration gain 10 % off and its modes 3 % off, the
robustness set of the tracking targets: the margins on the identified model scaled the same
way (``design.scaled_model``), and first-sight e_rms of the 60 um sines at 1, 10, 50 and
100 Hz (held at the sine's offset first, as the main job's runs start; the first 20 % of
two periods left out, as in Table 2).

Then the same with the gain trim on (``gain_trim.enabled``, ``core/gain_trim.py``), after a
second of other motion at the offset (WARM_UPS: a 7 Hz sine of 30 um and one of 60 um peak
to peak), from which it reads the stage's gain; its estimates are printed beside the
figures. Without it the 50 and 100 Hz figures follow the gain error times |S| there, which
no feedback within the resonance's gain margin makes small. Two warm-ups because the
estimate also holds the P-I model's own error on the motion it saw, which depends on the
amplitude (on the simulated stage ~5 % at 30 um peak to peak, ~1 % at 60 um).

``--hysteresis-model generalised``: the same loop with only its inverse changed to the
generalised P-I (docs/design.md §12), identified offline on the nominal simulated stage as
the main job's scans-anywhere part does: whether the trim then reads the stage's gain.

    .venv/bin/python benchmarks/bench_robustness.py [--results results]
        [--hysteresis-model generalised]
"""

import argparse
import dataclasses
import json
import os
import sys

from piezo_bringup.experiments import gain_sets
from piezo_compensation.core import design, metrics
from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
from piezo_compensation.core.lag import LagParams
from piezo_compensation.core.lead import LeadParams
from piezo_compensation.core.models import load_model
from piezo_compensation.core.notch import NotchParams
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_compensation.tools.param_files import read_parameter_file
from piezo_sim.offline import OfflineStage
from piezo_sim.plant import PiezoStagePlant, PlantParams

RATE_HZ = 20000.0
AMPLITUDE_M, OFFSET_M = 30e-6, 37.5e-6
FREQS_HZ = (1.0, 10.0, 50.0, 100.0)
WARM_UPS = {f'{2 * a * 1e6:g} um p-p': TrajectorySpec('sine', amplitude=a, offset=OFFSET_M,
                                                     frequency_hz=7.0, duration_s=1.0)
            for a in (15e-6, 30e-6)}
VARIANTS = (('nominal', 1.0, 1.0), ('gain -10 %', 0.9, 1.0), ('gain +10 %', 1.1, 1.0),
            ('modes -3 %', 1.0, 0.97), ('modes +3 %', 1.0, 1.03))


def values_of(results: str) -> tuple[dict, dict]:
    """(parameter values of the two_dof_best runs, report.json's design.best)."""
    with open(os.path.join(results, 'report.json')) as f:
        report = json.load(f)
    best = report['design']['best']
    n = report['identification']['hysteresis']['tracking_operators']
    params = os.path.join(results, 'params')
    hyst = os.path.join(params, 'hysteresis.yaml' if n == 10 else f'hysteresis_n{n}.yaml')
    v = {**default_values(), 'rate_hz': RATE_HZ, **read_parameter_file(hyst)}
    v['two_dof.fir_taps'] = read_parameter_file(os.path.join(params, 'design.yaml'))[
        'two_dof.fir_taps']
    # the main job's own gain set of the 'two_dof_best' runs (the notch it loaded with it)
    v.update(gain_sets(report['design'], {})['two_dof_best'])
    if best['notch_enabled']:
        v.update({f'notch.{k}': x for k, x in report['design']['notch'].items()})
    return v, best


def first_sight_pct(values: dict, f_hz: float, gain: float, freq: float,
                    warm_up: TrajectorySpec | None = None) -> tuple[float, bool, float]:
    """(e_rms [%], whether the voltage reached its upper limit: the stage too weak to
    reach the sine's top, which no feedback can help; the trim's gain at the end, NaN
    without). With ``warm_up`` the gain trim is on and that motion runs before the sine."""
    plant = PiezoStagePlant(dataclasses.replace(PlantParams(rate_hz=RATE_HZ),
                                                vibration_gain_scale=gain,
                                                vibration_frequency_scale=freq))
    st = OfflineStage(plant, ControlLoop(settings_from_values(
        {**values, 'gain_trim.enabled': warm_up is not None})))
    st.run_trajectory(TrajectorySpec('steps', levels=(OFFSET_M,), step_period_s=0.3,
                                     duration_s=0.3))
    if warm_up is not None:
        st.run_trajectory(warm_up)
    dur = max(2.0 / f_hz, 0.1)
    rec = st.run_trajectory(TrajectorySpec('sine', amplitude=AMPLITUDE_M, offset=OFFSET_M,
                                           frequency_hz=f_hz, duration_s=dur))
    i0 = int(0.2 * len(rec.reference_m))
    if rec.fault.any():
        return float('nan'), False, float('nan')
    top = rec.voltage_v.max() >= values['limits.voltage_max_v'] - 1e-6
    return (metrics.e_rms_pct(rec.measured_m[i0:], rec.reference_m[i0:]), bool(top),
            st.loop.gain_trim)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--results', default='results')
    ap.add_argument('--hysteresis-model', choices=('modified_pi', 'generalised'),
                    default='modified_pi',
                    help="the inverse the loop tracks with: the main job's (eq. 2) or the "
                         'generalised one, identified offline')
    a = ap.parse_args()
    if not os.path.exists(os.path.join(a.results, 'report.json')):
        print(f'bench_robustness: nothing to run: no {a.results}/report.json (`make demo` '
              'writes it)')
        return
    try:
        values, best = values_of(a.results)
    except (OSError, KeyError) as exc:
        sys.exit(f'bench_robustness: {a.results}/ holds no usable design ({exc!r})')
    if a.hysteresis_model == 'generalised':
        from piezo_bringup.offline_identification import identify_hysteresis_offline
        from piezo_compensation.core.parameters import hysteresis_values
        fit, rep = identify_hysteresis_offline(PlantParams(rate_hz=RATE_HZ), 'generalised')
        values.update(hysteresis_values(fit.params))
        print(f"generalised P-I: input map {rep['input_map']}, "
              f"{len(fit.params.thresholds)} operators, held-out minor loops "
              f"{rep['minor_loop_validation_pct']['generalised']:.2f} %")
    model = load_model(os.path.join(a.results, 'params', 'vibration_model.yaml'))
    s = settings_from_values(values).chain
    lead = LeadParams(**best['lead']) if best.get('lead') else None
    lag = LagParams(best['lag']['zero_hz'], best['lag']['pole_hz']) if best.get('lag') else None
    kp, ki = s.pi_gains(True)          # the loop a run seen once plays (the lag's gains)
    notch = NotchParams(s.notch.f0_hz, s.notch.zeta1, s.notch.zeta2) \
        if best['notch_enabled'] else None
    print(f"best feedback {best['structure']}: kp {kp:.3g}, ki {ki:.4g}; "
          f'first-sight e_rms [%] of the 60 um sines, offline at {RATE_HZ:g} Hz')
    print(f"{'plant':12s} {'GM dB':>6s} {'PM deg':>6s} {'stable':>6s} " +
          ' '.join(f'{f:>7g} Hz' for f in FREQS_HZ) + '   50 / 100 Hz vs nominal')
    nominal = None
    for name, gain, freq in VARIANTS:
        fig = design.loop_figures(design.scaled_model(model, gain, freq), kp, ki, notch,
                                  RATE_HZ, lead_params=lead, lag_params=lag)
        e, short, _ = _row(values, gain, freq, None)
        nominal = nominal or e
        print(f'{name:12s} {fig.gain_margin_db:6.2f} {fig.phase_margin_deg:6.1f} '
              f"{'yes' if fig.stable else 'NO':>6s} " + ' '.join(f'{x:10.4f}' for x in e) +
              f'   {_ratio(e, nominal)}{short}', flush=True)
    for label, warm_up in WARM_UPS.items():
        print(f'with the gain trim on, after 1 s of a 7 Hz, {label} sine; ratios to the '
              'nominal plant without it, and to the nominal plant with it')
        print(f"{'plant':12s} {'trim':>20s} " + ' '.join(f'{f:>7g} Hz' for f in FREQS_HZ) +
              '   50 / 100 Hz vs nominal  (trim on)')
        trimmed = None
        for name, gain, freq in VARIANTS:
            e, short, g = _row(values, gain, freq, warm_up)
            trimmed = trimmed or e
            print(f'{name:12s} {min(g):8.4f} .. {max(g):8.4f} ' +
                  ' '.join(f'{x:10.4f}' for x in e) +
                  f'   {_ratio(e, nominal)}  ({_ratio(e, trimmed)}){short}', flush=True)


def _row(values: dict, gain: float, freq: float, warm_up: TrajectorySpec | None
         ) -> tuple[list[float], str, list[float]]:
    """e_rms at FREQS_HZ, the note when the stroke fell short, the trim's estimates."""
    runs = [first_sight_pct(values, f, gain, freq, warm_up) for f in FREQS_HZ]
    short = ' (the voltage at its limit: the stroke falls short of the top)' \
        if any(t for _, t, _ in runs) else ''
    return [x for x, _, _ in runs], short, [g for _, _, g in runs]


def _ratio(e: list[float], nominal: list[float]) -> str:
    return f'x{e[2] / nominal[2]:.2f} / x{e[3] / nominal[3]:.2f}'


if __name__ == '__main__':
    main()
