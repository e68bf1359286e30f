"""design_controller: notch and PI gains from a vibration model YAML (§4.1, §5.1).

    ros2 run piezo_compensation design_controller --model MODEL.yaml --out DESIGN.yaml
    ros2 run piezo_compensation design_controller --model MODEL.yaml --json

Prints plant gain margins with and without the notch, the paper's Table 1 gains and the
automatic tuning (largest bandwidth with GM >= 7 dB, PM >= 45 deg), for the continuous
model and for the discrete loop at --rate-hz (ZOH + one sample of computation delay), and
the best feedback at the same margins on the discrete loop: of PI, PI + notch, PI + lead
and PI + lead + notch, the one of largest tracking bandwidth (``lead.py``), with a lag on
the error placed a decade below its crossover (``lag.py``): neither is in the paper.
The YAML is a ROS parameter file with notch.* and pi.* of the with-notch design (the
paper's; ``--feedback best``: the best one, lead.* and lag.* included), and two_dof.fir_taps: the
stable inverse of the model for 2-DOF tracking (feedforward.py; enable it with
two_dof.enabled), and the learning's loop model: learning.plant_taps (the model as the loop
sees it) and learning.cutoff_hz (where the update converges for the model's gain +-10 % and
modes +-3 %, design.learning_cutoff).
"""

import argparse
import json
import sys
from typing import Any

import numpy as np

from ..core import design, feedforward
from ..core.feedforward import InverseFir
from ..core.lead import LeadParams
from ..core.models import VibrationModel, load_model
from ..core.notch import NotchParams
from .param_files import write_parameter_file

PAPER: dict[str, Any] = {'plant_gm_db': 5.4, 'plant_notch_gm_db': 21.7,
         'without_notch': {'kp': 0.1, 'ki': 100.0, 'gain_margin_db': 7.34,
                           'phase_margin_deg': 115.0, 'bandwidth_hz': 67.0},
         'with_notch': {'kp': 0.1, 'ki': 400.0, 'gain_margin_db': 7.02,
                        'phase_margin_deg': 54.0, 'bandwidth_hz': 605.0}}


def usable_notch(model: VibrationModel, rate_hz: float) -> tuple[NotchParams | None, str | None]:
    """(notch, None) or (None, why not): the model may have no resonance, or its least
    damped one may be beyond what the loop rate can realise (0.45 * rate_hz)."""
    try:
        return design.notch_from_model(model.tf()).validated(rate_hz), None
    except ValueError as exc:
        return None, str(exc)


def _tuning(model: VibrationModel, notch: NotchParams | None, rate: float | None,
            gm_min_db: float, pm_min_deg: float) -> dict[str, Any]:
    return _tuned(design.autotune_pi(model, notch, rate, gm_min_db, pm_min_deg))


def _tuned(result: Any) -> dict[str, Any]:
    """A ``design.TuningResult`` as the JSON report's dict."""
    return {'kp': result.kp, 'ki': result.ki, **result.figures.as_dict(),
            's_at_1hz_max': result.s_at_1hz_max}


def joint_notch(model: VibrationModel, notch: NotchParams, rate_hz: float, gm_min_db: float,
                pm_min_deg: float) -> tuple[NotchParams, list[dict[str, Any]]]:
    """The notch width tuned jointly with the PI: of the widths of ``design.NOTCH_WIDTHS``
    (at least 6 dB deep), the one whose tuned PI gives the largest tracking bandwidth on the
    discrete loop. Returns (notch, the sweep's rows)."""
    rows = design.notch_width_sweep(model, notch, rate_hz, gm_min_db=gm_min_db,
                                    pm_min_deg=pm_min_deg)
    ok = [r for r in rows if r['feasible']]
    if not ok:
        return notch, rows
    best = max(ok, key=lambda r: r['tracking_bandwidth_hz'])
    return NotchParams(notch.f0_hz, notch.zeta1, best['zeta2']), rows


def vc_sweep(model: VibrationModel, notch: NotchParams, rate_hz: float,
             width_rows: list[dict[str, Any]], gm_min_db: float, pm_min_deg: float
             ) -> dict[str, Any]:
    """What the notch can give this plant: bandwidth against notch width and loop delay,
    and the right-half-plane zeros that bound any feedback."""
    return {'notch_width': width_rows,
            'delay': design.delay_sweep(model, notch, rate_hz, gm_min_db=gm_min_db,
                                        pm_min_deg=pm_min_deg),
            'rhp_zeros_hz': design.rhp_zeros_hz(model)}


def run_design(model: VibrationModel, rate_hz: float, gm_min_db: float = 7.0,
               pm_min_deg: float = 45.0, notch_width: str | float | None = None
               ) -> tuple[NotchParams | None, dict[str, Any]]:
    """Margins and PI tunings without and (where a notch is usable) with the notch, and
    the sweeps of what the notch can give (``vc_sweep``).

    ``notch_width`` None: the model's notch as it comes (zeta2 = 1, the default: on the
    demo's stage the joint design gains 131 vs 122 Hz of tracking bandwidth with a 7 dB
    notch that leaves the learned errors 25-35 % higher); 'auto': zeta2 tuned jointly with
    the PI (``joint_notch``); a number: that zeta2.
    """
    notch, why_not = usable_notch(model, rate_hz)
    sweep = None
    if notch is not None:
        tuned, rows = joint_notch(model, notch, rate_hz, gm_min_db, pm_min_deg)
        if notch_width == 'auto':
            notch = tuned
        elif notch_width is not None:
            notch = NotchParams(notch.f0_hz, notch.zeta1, float(notch_width)).validated(rate_hz)
        sweep = vc_sweep(model, notch, rate_hz, rows, gm_min_db, pm_min_deg)
    out: dict[str, Any] = {
        'notch': None if notch is None else {'f0_hz': notch.f0_hz, 'zeta1': notch.zeta1,
                                             'zeta2': notch.zeta2},
        'notch_unusable': why_not, 'rate_hz': rate_hz, 'vc_sweep': sweep}
    for label, rate in (('continuous', None), ('discrete', rate_hz)):
        d: dict[str, Any] = {'gain_margin_db': {
            'plant': design.plant_gain_margin_db(model, None, rate),
            'plant_with_notch': None if notch is None else
            design.plant_gain_margin_db(model, notch, rate)}}
        for name, n in (('without_notch', None), ('with_notch', notch)):
            if name == 'with_notch' and notch is None:
                d[name] = None
                continue
            pk = PAPER[name]
            t1 = design.loop_figures(model, pk['kp'], pk['ki'], n, rate)
            d[name] = dict(_tuning(model, n, rate, gm_min_db, pm_min_deg),
                           table1_gains={'kp': pk['kp'], 'ki': pk['ki'], **t1.as_dict()})
        out[label] = d
    return notch, out


# the gain margin the loop with the lag is tuned to (best_feedback: why it differs)
LAG_GM_MIN_DB = 6.0


def best_feedback(model: VibrationModel, notch: NotchParams | None, rate_hz: float,
                  discrete: dict[str, Any], gm_min_db: float, pm_min_deg: float,
                  lag_gm_min_db: float = LAG_GM_MIN_DB) -> dict[str, Any]:
    """The best feedback on the discrete loop at the same margins: of PI and PI + notch as
    tuned in ``discrete``, PI + lead and PI + lead + notch tuned here
    (``design.autotune_lead``), the one of largest tracking bandwidth; then a lag on its
    error placed a decade below its crossover and the PI tuned again with it
    (``design.autotune_lag``) to ``lag_gm_min_db``, kept when gains meet the margins.
    Returns the pick with every candidate's bandwidth, and what the lag changed
    (``without_lag``, ``s_at_hz``). ``kp``, ``ki`` are the PI's gains without the lag
    (``pi.*``: what learning runs play, at ``gm_min_db``); ``lag`` holds the section and the
    gains with it (``lag.*``); the margins and bandwidths are those of the loop with it.

    Why two margins: learning runs bypass the lag, and learning with the plant's gain 10 %
    off needs GM 7 dB (at 6 dB a 5 kHz 100 Hz scan converged to 0.31 % only, against 0.15 %);
    a run seen once needs the bandwidth, and the tracking targets ask GM >= 6 dB. On the
    simulated stage at 20 kHz: PI + lead + lag at 7 dB 185 Hz, first sight 0.0061 / 0.034 /
    0.207 / 0.396 % at 1 / 10 / 50 / 100 Hz; at 6 dB 205 Hz, 0.0063 / 0.031 / 0.189 /
    0.370 % (offline).

    The lag is not chosen by bandwidth: the |S| < -3 dB point only falls with it (204 ->
    185 Hz on the simulated stage's identified model at 20 kHz), while |S| falls 18x at
    1 Hz and 3x at 10 Hz, where a first-sight run's error is; offline, first sight 0.0074 /
    0.042 / 0.197 / 0.367 % at 1 / 10 / 50 / 100 Hz without it, 0.0061 / 0.034 / 0.207 /
    0.396 % with it."""
    options: list[tuple[str, dict[str, Any], bool, dict[str, float] | None]] = \
        [('PI', discrete['without_notch'], False, None)]
    if discrete['with_notch'] is not None:
        options.append(('PI + notch', discrete['with_notch'], True, None))
    for n in ((None, notch) if notch is not None else (None,)):
        try:
            lt = design.autotune_lead(model, n, rate_hz, gm_min_db, pm_min_deg)
        except ValueError:
            continue
        tuned = _tuned(lt.pi)
        lead_of_n = {'zero_hz': lt.lead.zero_hz, 'pole_hz': lt.lead.pole_hz,
                     'lowpass_hz': lt.lead.lowpass_hz}
        options.append(('PI + lead + notch' if n is not None else 'PI + lead', tuned,
                        n is not None, lead_of_n))
    name, tuned, with_notch, lead = max(options, key=lambda o: o[1]['tracking_bandwidth_hz'])
    keep = ('kp', 'ki', 'gain_margin_db', 'phase_margin_deg', 'bandwidth_hz',
            'tracking_bandwidth_hz', 's_at_1hz_max')
    used_notch = notch if with_notch else None
    lead_p = None if lead is None else LeadParams(**lead)
    best: dict[str, Any] = {
        'structure': name, **{k: tuned[k] for k in keep}, 'notch_enabled': with_notch,
        'lead_enabled': lead is not None, 'lead': lead, 'lag_enabled': False, 'lag': None,
        'candidates': {o[0]: o[1]['tracking_bandwidth_hz'] for o in options}}
    before = design.sensitivity_at(model, tuned['kp'], tuned['ki'], used_notch, lead_p, None,
                                   rate_hz, np.asarray(LAG_REPORT_HZ))
    try:
        lg = design.autotune_lag(model, used_notch, lead_p, rate_hz, tuned['kp'], tuned['ki'],
                                 lag_gm_min_db, pm_min_deg)
    except ValueError as exc:
        best['lag_refused'] = str(exc)
        return best
    with_lag = _tuned(lg.pi)
    after = design.sensitivity_at(model, lg.pi.kp, lg.pi.ki, used_notch, lead_p, lg.lag,
                                  rate_hz, np.asarray(LAG_REPORT_HZ))
    best['candidates'][f'{name} + lag'] = with_lag['tracking_bandwidth_hz']
    best['without_lag'] = {**{k: tuned[k] for k in keep},
                           's_at_hz': dict(zip(LAG_REPORT_KEYS, map(float, before)))}
    best.update({k: with_lag[k] for k in keep if k not in ('kp', 'ki')},
                structure=f'{name} + lag', lag_enabled=True,
                lag={'zero_hz': lg.lag.zero_hz, 'pole_hz': lg.lag.pole_hz,
                     'kp': lg.pi.kp, 'ki': lg.pi.ki},
                lag_gm_min_db=lag_gm_min_db, lag_crossover_hz=lg.crossover_hz,
                s_at_hz=dict(zip(LAG_REPORT_KEYS, map(float, after))))
    return best


# |S| reported with and without the lag, where the feedforward's residual lives
LAG_REPORT_HZ = (1.0, 10.0, 50.0, 100.0)
LAG_REPORT_KEYS = tuple(f'{f:g}' for f in LAG_REPORT_HZ)


def run_two_dof(model: VibrationModel, rate_hz: float, preview_samples: int,
                cutoff_hz: float, stop_hz: float) -> tuple[InverseFir, dict[str, Any]]:
    fir = feedforward.design_inverse_fir(model, rate_hz, preview_samples, cutoff_hz, stop_hz)
    return fir, {'preview_samples': fir.preview_samples, 'cutoff_hz': fir.cutoff_hz,
                 'stop_hz': fir.stop_hz, 'max_gain': fir.max_gain,
                 'in_band_error': fir.model_fit_error, 'taps': len(fir.taps)}


def run_learning(model: VibrationModel, rate_hz: float, d: dict[str, Any],
                 notch: NotchParams | None, learning_gain: float
                 ) -> tuple[tuple[float, ...], dict[str, Any]]:
    """The learning's loop model for the feedback ``d``: the plant as taps (the identified
    delay in them) and the cut-off where the update converges for the robustness set
    (``design.learning_cutoff``). Returns (plant taps, report dict)."""
    lead = d.get('lead')
    # the loop learning runs play: the lag bypassed, the PI on its own gains (kp, ki)
    cut = design.learning_cutoff(model, d['kp'], d['ki'], notch,
                                 None if lead is None else LeadParams(**lead), rate_hz,
                                 learning_gain)
    taps, err = design.plant_taps(model, rate_hz)
    return taps, {'cutoff_hz': cut.cutoff_hz, 'limited_by': cut.limited_by,
                  'worst_contraction': cut.worst_contraction, 'learning_gain': learning_gain,
                  'plant_taps': len(taps), 'plant_taps_error': err}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--model', required=True, help='vibration model YAML')
    ap.add_argument('--out', help='parameter YAML to write (notch.*, pi.*)')
    ap.add_argument('--rate-hz', type=float, default=20000.0)
    ap.add_argument('--gm-min-db', type=float, default=7.0)
    ap.add_argument('--pm-min-deg', type=float, default=45.0)
    ap.add_argument('--lag-gm-min-db', type=float, default=LAG_GM_MIN_DB,
                    help='gain margin of the loop with the lag (--feedback best); learning '
                         'runs bypass the lag and keep --gm-min-db')
    ap.add_argument('--preview-samples', type=int, default=80,
                    help='2-DOF inverse: preview P (taps at lags -P..P)')
    ap.add_argument('--ff-cutoff-hz', type=float, default=1000.0,
                    help='2-DOF inverse: full gain up to here')
    ap.add_argument('--ff-stop-hz', type=float, default=1500.0,
                    help='2-DOF inverse: zero gain from here (keep it below the notch)')
    ap.add_argument('--notch-width', default='model',
                    help="notch zeta2: 'model' (zeta2 = 1 as the model's notch comes, the "
                         "default), 'auto' (tuned jointly with the PI) or a number")
    ap.add_argument('--feedback', choices=('paper', 'best'), default='paper',
                    help="what --out holds: 'paper' (PI + notch, as in the paper) or 'best' "
                         '(of PI, PI + notch, PI + lead, PI + lead + notch, the largest '
                         'tracking bandwidth at the same margins, with its lag)')
    ap.add_argument('--learning-gain', type=float, default=0.9,
                    help='learning.gain the cut-off is designed for (the node default 0.9)')
    ap.add_argument('--json', action='store_true', help='one JSON document on stdout')
    a = ap.parse_args(argv)
    try:
        model = load_model(a.model)
        width = None if a.notch_width == 'model' else (
            a.notch_width if a.notch_width == 'auto' else float(a.notch_width))
        notch, out = run_design(model, a.rate_hz, a.gm_min_db, a.pm_min_deg, width)
        out['discrete_plant'] = (f'as identified, its {model.delay_s * 1e6:.1f} us delay included'
                                 if model.delay_s > 0 else 'ZOH + 1 sample delay')
        out['discrete']['best'] = best_feedback(model, notch, a.rate_hz, out['discrete'],
                                                a.gm_min_db, a.pm_min_deg, a.lag_gm_min_db)
        d = out['discrete']['with_notch' if notch is not None else 'without_notch']
        used_notch = notch
        if a.feedback == 'best':
            d = out['discrete']['best']
            used_notch = notch if d['notch_enabled'] else None
        fir, out['two_dof'] = run_two_dof(model, a.rate_hz, a.preview_samples,
                                          a.ff_cutoff_hz, a.ff_stop_hz)
        plant, out['learning'] = run_learning(model, a.rate_hz, d, used_notch, a.learning_gain)
    except (ValueError, OSError) as exc:
        sys.exit(f'design_controller: {exc}')
    if a.out:
        _write_parameters(a, notch, out, fir, d, plant)
    if a.json:
        print(json.dumps(out))
        return
    _print_summary(a, notch, out)
    if a.out:
        print(f'wrote {a.out}')


def _write_parameters(a: argparse.Namespace, notch: NotchParams | None, out: dict[str, Any],
                      fir: InverseFir, d: dict[str, Any], plant: tuple[float, ...]) -> None:
    """The design as a ROS parameter file, with where it came from in its header."""
    values: dict[str, Any] = {
        'pi.kp': d['kp'], 'pi.ki': d['ki'], 'two_dof.fir_taps': list(fir.taps),
        'learning.cutoff_hz': out['learning']['cutoff_hz'], 'learning.plant_taps': list(plant)}
    lead = d.get('lead') if a.feedback == 'best' else None
    values['lead.enabled'] = lead is not None
    if lead is not None:
        values.update({f'lead.{k}': v for k, v in lead.items()})
    lag = d.get('lag') if a.feedback == 'best' else None
    values['lag.enabled'] = lag is not None
    if lag is not None:
        values.update({f'lag.{k}': v for k, v in lag.items()})
    if a.feedback == 'best' and not d['notch_enabled']:
        values = {'notch.enabled': False, **values}
        what = f"{d['structure']} (the best feedback at the same margins)"
    elif notch is not None:
        values = {'notch.enabled': True, 'notch.f0_hz': notch.f0_hz,
                  'notch.zeta1': notch.zeta1, 'notch.zeta2': notch.zeta2, **values}
        what = 'Notch (eq. 7) and PI (eq. 11)' if lead is None else \
            f"{d['structure']} (the best feedback at the same margins)"
    else:
        values = {'notch.enabled': False, **values}
        what = f'PI (eq. 11) without a notch ({out["notch_unusable"]})'
    write_parameter_file(
        a.out, values,
        f'{what} designed by design_controller from {a.model}\n'
        f"for the discrete loop at {a.rate_hz:g} Hz: GM {d['gain_margin_db']:.2f} dB, "
        f"PM {d['phase_margin_deg']:.1f} deg, bandwidth {d['bandwidth_hz']:.0f} Hz, "
        f"|S(1 Hz)| <= {d['s_at_1hz_max']:g}.\n"
        f'two_dof.fir_taps: stable inverse, preview {fir.preview_samples} samples, '
        f'full gain to {fir.cutoff_hz:g} Hz, zero from {fir.stop_hz:g} Hz, '
        f'max |F| {fir.max_gain:.3f}.\n'
        f"learning.cutoff_hz: {out['learning']['cutoff_hz']:g} Hz "
        f"({out['learning']['limited_by']}).\n"
        f"learning.plant_taps: the model as the loop sees it, delay included, "
        f"{out['learning']['plant_taps']} taps.")


def _print_summary(a: argparse.Namespace, notch: NotchParams | None, out: dict[str, Any]
                   ) -> None:
    if notch is not None:
        print(f'notch: f0 {notch.f0_hz:.1f} Hz, zeta1 {notch.zeta1:.4f}, '
              f'zeta2 {notch.zeta2:.2f}')
    else:
        print(f'no notch: {out["notch_unusable"]}')
    for label in ('continuous', 'discrete'):
        o = out[label]
        print(f'--- {label} ({a.rate_hz:g} Hz, {out["discrete_plant"]})' if label == 'discrete'
              else f'--- {label} model (as in the paper)')
        gm = o['gain_margin_db']
        with_notch = 'n/a' if gm['plant_with_notch'] is None else \
            f"{gm['plant_with_notch']:6.2f} dB"
        print(f"plant GM {gm['plant']:6.2f} dB -> with notch {with_notch}   "
              f'(paper 5.4 -> 21.7 dB)')
        print(f"{'design':34s} {'kp':>6s} {'ki':>8s} {'GM dB':>7s} {'PM deg':>7s} {'BW Hz':>7s}"
              f" {'|S|<-3dB Hz':>11s}")
        for name in ('without_notch', 'with_notch'):
            if o[name] is None:
                continue
            r, t, p = o[name], o[name]['table1_gains'], PAPER[name]
            for tag, x in ((f'{name}: Table 1 gains', t), (f'{name}: automatic', r),
                           (f'{name}: paper Table 1', p)):
                print(f"{tag:34s} {x['kp']:6.3f} {x['ki']:8.1f} {x['gain_margin_db']:7.2f} "
                      f"{x['phase_margin_deg']:7.1f} {x['bandwidth_hz']:7.1f} "
                      f"{x.get('tracking_bandwidth_hz', float('nan')):11.1f}")
            if r['s_at_1hz_max'] > 0.01:
                print(f'{"":34s} (no gains reach |S(1 Hz)| <= 0.01 here: tuned for '
                      f"<= {r['s_at_1hz_max']:g})")
    b = out['discrete']['best']
    lead = '' if b['lead'] is None else (
        f", lead zero {b['lead']['zero_hz']:.0f} Hz, pole {b['lead']['pole_hz']:.0f} Hz"
        + (f", low-pass {b['lead']['lowpass_hz']:.0f} Hz" if b['lead']['lowpass_hz'] else ''))
    if b.get('lag'):
        lead += (f", lag zero {b['lag']['zero_hz']:.1f} Hz, pole {b['lag']['pole_hz']:.2f} Hz"
                 f" with kp {b['lag']['kp']:.3f}, ki {b['lag']['ki']:.1f} (GM >= "
                 f"{b['lag_gm_min_db']:g} dB; without it, in learning runs, the kp and ki "
                 'before)')
    print(f"best feedback at the same margins: {b['structure']}: kp {b['kp']:.3f}, ki "
          f"{b['ki']:.1f}{lead}; GM {b['gain_margin_db']:.2f} dB, PM "
          f"{b['phase_margin_deg']:.1f} deg, |S| < -3 dB to {b['tracking_bandwidth_hz']:.1f} Hz"
          ' (' + ', '.join(f'{k} {v:.0f} Hz' for k, v in b['candidates'].items()) + ')')
    if b.get('lag'):
        s0, s1 = b['without_lag']['s_at_hz'], b['s_at_hz']
        print('  the lag (a decade below the crossover, '
              f"{b['lag_crossover_hz']:.0f} Hz): |S| at " + ', '.join(
                  f'{f} Hz {s0[f]:.4f} -> {s1[f]:.4f}' for f in s1))
    t = out['two_dof']
    print(f"2-DOF inverse: {t['taps']} taps, preview {t['preview_samples']} samples "
          f"({t['preview_samples'] / a.rate_hz * 1e3:.1f} ms), full gain to {t['cutoff_hz']:g} "
          f"Hz, zero from {t['stop_hz']:g} Hz, max |F| {t['max_gain']:.3f}, "
          f"max |G F - W| {t['in_band_error']:.4f}")
    ln = out['learning']
    print(f"learning: plant as {ln['plant_taps']} taps (error {ln['plant_taps_error']:.1e}), "
          f"learned up to {ln['cutoff_hz']:.0f} Hz: {ln['limited_by']}")


if __name__ == '__main__':
    main()
