"""report.md, figures and the terminal summary of the main job, from measured data only.

The only numbers not computed from the graph's recordings are the paper's (the "paper"
column) and our own targets (the "target" column, with a met / missed mark). Rows that are
calibration targets of the simulated stage say so: matching the paper there shows the
simulator is calibrated, not that the controller works. Every sentence of "Why ours differ"
is built from the numbers it cites.
"""

import os
from collections.abc import Mapping
from typing import Any

import matplotlib
import numpy as np

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402

from piezo_compensation.core import design  # noqa: E402
from piezo_compensation.core.hysteresis import (
    HysteresisParams,
    ModifiedPrandtlIshlinskii,  # noqa: E402
)
from piezo_compensation.core.models import load_model, paper_model  # noqa: E402
from piezo_compensation.core.notch import NotchParams  # noqa: E402
from piezo_compensation.core.vibration_id import frequency_response  # noqa: E402

from . import scans_anywhere  # noqa: E402
from .experiments import (  # noqa: E402
    SINE_FREQS_HZ,
    TRACKING,
    Experiment,
    Results,
    TrajectoryResult,
    feedback_gains_text,
)
from .stage_report import stage_md, stage_summary  # noqa: E402

# Table 2 of the paper: e_rms [%] without / with vibration compensation.
PAPER_SINE = {'1': (0.23, 0.0071), '10': (2.34, 0.040), '50': (10.07, 0.32),
              '100': (14.57, 0.93)}
# Our targets beyond the paper. 2-DOF on a trajectory seen once: the paper's with-VC figure.
# Learned (a trajectory repeated): the paper's with-VC figure at 1 and 10 Hz, a third of it
# at 50 and 100 Hz; the 50 Hz triangle 0.3 %.
TWO_DOF_TARGET = {f: p1 for f, (_, p1) in PAPER_SINE.items()}
LEARNED_TARGET = {f: (p1 if f in ('1', '10') else p1 / 3) for f, (_, p1) in PAPER_SINE.items()}
LEARNED_TRIANGLE_TARGET = 0.3
CALIBRATION = ' (calibration target of the simulated stage)'
LABEL = {'without_vc': 'without VC (tuned)', 'with_vc': 'with VC (tuned)',
         'two_dof': '2-DOF', 'two_dof_best': '2-DOF, best feedback',
         'paper_gains_without_vc': 'paper gains without VC',
         'paper_gains_with_vc': 'paper gains with VC', 'learned': 'learned (ILC, 2-DOF)'}
COLUMNS = (*TRACKING, 'learned')      # Table 2 and Fig. 16, one column / row per gain set

Row = tuple[str, object, object, object]      # name, ours, paper, target (<= value or '')


def _rows(R: Mapping[str, Any], res: Results) -> list[Row]:
    h, s, d = res.hysteresis, res.step, R['design']
    ih = R['identification']['hysteresis']
    wo, wi = d['without_notch'], d['with_notch']
    rows: list[Row] = [
        ('sigma_h of the inverse fit (LSQ) [%]', ih['sigma_h_pct'], 0.55, ''),
        ('e_maxh of the inverse fit (LSQ) [%]', ih['e_maxh_pct'], 1.29, ''),
        ('sigma_h of the inverse fit (PSO) [%]', ih['pso']['sigma_h_pct'], 0.55, ''),
        ('sigma_h (LSQ) with ' + ' / '.join(ih['by_operators']) + ' operators [%]',
         ' / '.join(f"{r['sigma_h_pct']:.3g}" for r in ih['by_operators'].values()), 0.55, ''),
        ('e_maxh (LSQ) with ' + ' / '.join(ih['by_operators']) + ' operators [%]',
         ' / '.join(f"{r['e_maxh_pct']:.3g}" for r in ih['by_operators'].values()), 1.29, ''),
        ('e_rms of each inverse alone on the validation record, ' + ' / '.join(ih['by_operators'])
         + ' operators [%]', ' / '.join(_fmt(r.get('validation_erms_pct'))
                                        for r in ih['by_operators'].values()), '-', ''),
        ('operators of the inverse used for tracking', str(ih['tracking_operators']), '10', ''),
        ('e_mhe open loop (Fig. 8) [%]' + CALIBRATION, h.open_loop_emhe_pct, 13.19, ''),
        ('e_mhe feedforward (Fig. 7) [%]', h.feedforward_emhe_pct, 2.46, ''),
        ('e_mhe feedback + notch (Fig. 14) [%]', h.feedback_emhe_pct, 0.068, ''),
        ('e_rms feedback + notch (Fig. 14) [%]', h.feedback_erms_pct, 0.0072, ''),
        ('plant GM without / with notch [dB]',
         f"{d['gain_margin_db']['plant']:.2f} / {d['gain_margin_db']['plant_with_notch']:.2f}",
         '5.4 / 21.7', ''),
        ('PI without notch: kp, ki', f"{wo['kp']:.3g}, {wo['ki']:.4g}", '0.1, 100', ''),
        ('PI without notch: GM dB / PM deg / BW Hz',
         f"{wo['gain_margin_db']:.2f} / {wo['phase_margin_deg']:.0f} / "
         f"{wo['bandwidth_hz']:.0f}", '7.34 / 115 / 67', ''),
        ('PI with notch: kp, ki', f"{wi['kp']:.3g}, {wi['ki']:.4g}", '0.1, 400', ''),
        ('PI with notch: GM dB / PM deg / BW Hz',
         f"{wi['gain_margin_db']:.2f} / {wi['phase_margin_deg']:.0f} / "
         f"{wi['bandwidth_hz']:.0f}", '7.02 / 54 / 605', ''),
        ('tracking bandwidth |S| < -3 dB without / with notch [Hz]',
         f"{wo['tracking_bandwidth_hz']:.0f} / {wi['tracking_bandwidth_hz']:.0f}", '-', ''),
        ('tracking bandwidth with / without notch (target >= 2)',
         wi['tracking_bandwidth_hz'] / wo['tracking_bandwidth_hz'], '-', 'x2'),
        ('best feedback at the same margins (column "2-DOF, best feedback"): '
         'GM dB / PM deg / tracking BW Hz (target >= 200 Hz)',
         f"{_best_structure(d['best'])}: {d['best']['gain_margin_db']:.2f} / "
         f"{d['best']['phase_margin_deg']:.0f} / {d['best']['tracking_bandwidth_hz']:.0f}",
         '-', ''),
        ('step rise time 10-90 % [ms]', s.rise_time_ms, 0.7, ''),
        ('step settling time 5 % [ms]', s.settling_time_ms, 2.0, ''),
        ('step steady-state error [%]', s.steady_state_error_pct, 0.0, ''),
    ]
    for f, (p0, p1) in PAPER_SINE.items():
        r = res.sine[f]
        rows.append((f'sine {f} Hz e_rms without VC [%]', r.without_vc_erms_pct, p0, ''))
        rows.append((f'sine {f} Hz e_rms with VC [%]', r.with_vc_erms_pct, p1, ''))
        rows.append((f'sine {f} Hz e_rms 2-DOF (beyond the paper) [%]',
                     r.two_dof_erms_pct, '-', TWO_DOF_TARGET[f]))
        rows.append((f"sine {f} Hz e_rms best first sight ({LABEL[r.best_first_sight_mode]}; "
                     "target: the paper's with VC) [%]", r.best_first_sight_erms_pct, p1, p1))
        rows.append((f'sine {f} Hz e_rms learned, period {r.learned_periods} [%]',
                     r.learned_erms_pct, '-', LEARNED_TARGET[f]))
        lr = res.learning[f'sine_{f}hz_learned']
        rows.append((f'sine {f} Hz learning: its worst period (target: first sight) [%]',
                     lr.worst_period_erms_pct, '-', lr.first_sight_erms_pct))
    t = res.triangle_50hz
    rows.append(('50 Hz triangle e_rms noVC / VC / 2-DOF [%]',
                 f'{t.without_vc_erms_pct:.3g} / {t.with_vc_erms_pct:.3g} / '
                 f'{t.two_dof_erms_pct:.3g}', '-', ''))
    rows.append((f'50 Hz triangle e_rms learned, period {t.learned_periods} [%]',
                 t.learned_erms_pct, '-', LEARNED_TRIANGLE_TARGET))
    lr = res.learning['fig15_triangle_learned']
    rows.append(('50 Hz triangle learning: its worst period (target: first sight) [%]',
                 lr.worst_period_erms_pct, '-', lr.first_sight_erms_pct))
    return rows


def _best_structure(b: Mapping[str, Any]) -> str:
    """'PI + lead (zero 2500 Hz, pole 7500 Hz), kp 0.3, ki 1778' and the like."""
    lead = b.get('lead')
    sec = '' if not lead else (f" (zero {lead['zero_hz']:.0f} Hz, pole {lead['pole_hz']:.0f} Hz"
                               + (f", low-pass {lead['lowpass_hz']:.0f} Hz"
                                  if lead['lowpass_hz'] else '') + ')')
    lag = b.get('lag')
    if lag:
        sec += (f" (lag zero {lag['zero_hz']:.1f} Hz, pole {lag['pole_hz']:.2f} Hz, with kp "
                f"{lag['kp']:.3g}, ki {lag['ki']:.4g}; learning runs bypass it)")
    return f"{b['structure']}{sec}, kp {b['kp']:.3g}, ki {b['ki']:.4g}"


def _fmt(x: object) -> str:
    return f'{x:.4g}' if isinstance(x, float) else str(x)


def _mark(ours: object, target: object) -> str:
    if target == 'x2':                       # a ratio that must reach 2
        return 'met' if isinstance(ours, float) and ours >= 2.0 else 'missed'
    if not isinstance(target, float):
        return ''
    return 'met' if isinstance(ours, float) and ours <= target else 'missed'


def _target(target: object) -> str:
    if target == 'x2':
        return '>= 2'
    return f'<= {target:.3g}' if isinstance(target, float) else ''


def print_summary(R: Mapping[str, Any]) -> None:
    """The terminal summary of a report (report.json's tree)."""
    res = Results.from_json(R)
    print('\n' + '=' * 96)
    print(f"{'figure':58s} {'ours':>10s} {'paper':>12s} {'target':>8s}")
    print('-' * 96)
    for name, ours, paper, target in _rows(R, res):
        tgt = f'{_target(target)} {_mark(ours, target)}'.strip()
        print(f'{name[:58]:58s} {_fmt(ours):>10s} {_fmt(paper):>12s} {tgt}')
    lp = R['loop']
    print('-' * 96)
    print(f"graph: {lp['steps']} lockstep samples in {lp['wall_s']:.1f} s = "
          f"{lp['steps_per_s']:.0f} samples/s, missed {lp['missed_steps']}; "
          f"total {R['total_wall_s']:.1f} s")
    w = R.get('wall_clock')
    if w is not None:
        rate = w.get('rate_hz', float('nan'))
        cells = ', '.join(f"{f} Hz {_fmt(r.get('best_first_sight_erms_pct'))} / "
                          f"{_fmt(r.get('learned_erms_pct'))}"
                          for f, r in w.get('sine', {}).items())
        print(f"wall clock ({rate:g} Hz, first sight / learned e_rms %): {cells or 'none'}"
              + (f"; NOT COMPLETE: {w['error']}" if 'error' in w else '')
              + f"; {w['wall_s']:.0f} s")
    for line in stage_summary(R):
        print(line)
    if 'scans_anywhere' in R:
        for line in scans_anywhere.summary_lines(R['scans_anywhere']):
            print(line)
    if 'error' in R.get('stage', {}):
        print(f"two-axis stage: NOT COMPLETE: {R['stage']['error']}")


# ---------------------------------------------------------------- figures, one each
def _save(fig: Any, out: str, name: str) -> None:
    fig.tight_layout()
    fig.savefig(os.path.join(out, 'figures', name), dpi=110)
    plt.close(fig)


def _time_plot(out: str, name: str, title: str, d: Mapping[str, Any], window_s: float) -> None:
    fig, ax = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    t = d['t'] * 1e3
    ax[0].plot(t, d['reference_m'] * 1e6, label='desired $y_d$')
    ax[0].plot(t, d['measured_m'] * 1e6, '--', label='measured $y$')
    ax[0].set_ylabel('displacement [µm]')
    ax[0].legend()
    ax[0].set_title(title)
    ax[1].plot(t, (d['measured_m'] - d['reference_m']) * 1e6, color='C3')
    ax[1].axvline(window_s * 1e3, color='k', lw=0.8, ls=':')
    ax[1].set_ylabel('error $y - y_d$ [µm]')
    ax[1].set_xlabel('time [ms]')
    _save(fig, out, name)


def _loop_plot(out: str, name: str, title: str, d: Mapping[str, Any], window_s: float) -> None:
    m = d['t'] >= window_s
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot(d['reference_m'][m] * 1e6, d['measured_m'][m] * 1e6)
    lim = [d['reference_m'][m].min() * 1e6, d['reference_m'][m].max() * 1e6]
    ax.plot(lim, lim, 'k:', lw=0.8, label='ideal')
    ax.set_xlabel('desired displacement [µm]')
    ax.set_ylabel('measured displacement [µm]')
    ax.set_title(title)
    ax.legend()
    _save(fig, out, name)


def fig06_inverse_hysteresis(out: str, raw: Mapping[str, Any], hparams: Mapping[str, Any]) -> None:
    """Fig. 6: the open-loop identification run and the inverse model over it."""
    d = raw['hyst_id']
    p = HysteresisParams(p1=hparams['hysteresis.p1'], p2=hparams['hysteresis.p2'],
                         weights=tuple(hparams['hysteresis.weights']),
                         thresholds=tuple(hparams['hysteresis.thresholds']),
                         position_scale_m=hparams['hysteresis.position_scale_m'],
                         voltage_scale_v=hparams['hysteresis.voltage_scale_v'])
    y, v = d['measured_m'][1:], d['voltage_v'][:-1]
    vp, _ = ModifiedPrandtlIshlinskii(p).evaluate(y)
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(d['t'][:-1] * 1e3, v, label='applied')
    ax[0].set_xlabel('time [ms]')
    ax[0].set_ylabel('voltage [V]')
    ax[0].set_title('Fig. 6(a) applied voltage')
    ax[1].plot(y * 1e6, v, label='measured')
    ax[1].plot(y * 1e6, vp, '--', label='model (eq. 2, LSQ)')
    ax[1].set_xlabel('displacement [µm]')
    ax[1].set_ylabel('voltage [V]')
    ax[1].set_title('Fig. 6(b) inverse hysteresis loops')
    ax[1].legend()
    _save(fig, out, 'fig06_inverse_hysteresis.png')


def fig07_08_14_multi_amplitude(out: str, raw: Mapping[str, Any],
                                by: Mapping[str, Experiment]) -> None:
    """Figs. 8, 7, 14: open loop, feedforward, feedback + notch over time and as loops."""
    for exp, stem, title in (
            ('fig8_open_loop', 'fig08_open_loop', 'Fig. 8 open loop'),
            ('fig7_feedforward', 'fig07_feedforward', 'Fig. 7 feedforward (inverse P-I)'),
            ('fig14_feedback', 'fig14_feedback', 'Fig. 14 PI + notch + inverse P-I')):
        win = by[exp].window_s
        _time_plot(out, f'{stem}_time.png', title, raw[exp], win)
        _loop_plot(out, f'{stem}_loop.png', title + ': output vs input', raw[exp], win)


def fig10_frequency_response(out: str, R: Mapping[str, Any], raw: Mapping[str, Any]) -> None:
    """Fig. 10: measured response of the compensated plant, identified and paper models."""
    dv = raw['vib_id']
    f, h, _ = frequency_response(dv['notch_output_m'], dv['measured_m'], R['sample_rate_hz'])
    m = (f > 10) & (f < 5000)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.semilogx(f[m], 20 * np.log10(np.abs(h[m])), label='measured (H1, through the graph)')
    for model, lab, st in ((load_model(_model_path(out)), 'identified model', '--'),
                           (paper_model(), "paper's eq. 8 (unity DC gain)", ':')):
        g = design.response(model.tf(), f[m])
        ax.semilogx(f[m], 20 * np.log10(np.abs(g)), st, label=lab)
    ax.set_xlabel('frequency [Hz]')
    ax.set_ylabel('|y / y_h| [dB]')
    for r in R['identification']['vibration']['resonances']:
        ax.axvline(r['f_hz'], color='k', ls=':', lw=0.8)
    ax.set_title('Fig. 10 hysteresis-compensated plant; dotted: identified resonances')
    ax.legend()
    _save(fig, out, 'fig10_frequency_response.png')


def fig12_loop_with_without_notch(out: str, R: Mapping[str, Any]) -> None:
    """Fig. 12: open loop C*G and closed loop T with and without the notch, designed gains,
    identified model, discrete at the loop rate (as the node runs it)."""
    model = load_model(_model_path(out))
    rate = R['sample_rate_hz']
    f = design.model_grid_hz(model, rate, n=2000)
    g = design.plant_response(model, f, rate)
    n = R['design']['notch']
    notch = design.response(design.notch_sys(NotchParams(n['f0_hz'], n['zeta1'], n['zeta2']),
                                             rate), f)
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    for tag, nf in (('without_notch', 1.0), ('with_notch', notch)):
        d = R['design'][tag]
        L = g * nf * design.response(design.pi_tf(d['kp'], d['ki'], rate), f)
        T = L / (1 + L)
        lab = (f"{tag.replace('_', ' ')}: kp {d['kp']:.3g}, ki {d['ki']:.4g}, "
               f"GM {d['gain_margin_db']:.1f} dB, PM {d['phase_margin_deg']:.0f} deg")
        ax[0].semilogx(f, 20 * np.log10(np.abs(L)), label=lab)
        ax[1].semilogx(f, np.degrees(np.unwrap(np.angle(L))), label=tag)
        ax[2].semilogx(f, 20 * np.log10(np.abs(T)),
                       label=f"{tag}: -3 dB at {d['bandwidth_hz']:.0f} Hz")
    for a, t, yl in ((ax[0], '(a) open loop |C G|', 'dB'),
                     (ax[1], '(a) open loop phase', 'deg'), (ax[2], '(b) closed loop |T|', 'dB')):
        a.set_title(f'Fig. 12 {t}')
        a.set_xlabel('frequency [Hz]')
        a.set_ylabel(yl)
        a.grid(True, which='both', alpha=0.3)
        a.legend(fontsize=7)
    ax[1].axhline(-180, color='k', lw=0.6)
    ax[2].axhline(-3, color='k', lw=0.6, ls=':')
    _save(fig, out, 'fig12_loop_with_without_notch.png')


def fig13_step(out: str, raw: Mapping[str, Any]) -> None:
    _time_plot(out, 'fig13_step.png', 'Fig. 13 step-like trajectory (PI + notch)',
               raw['fig13_step'], 0.0)


def fig15_triangles(out: str, raw: Mapping[str, Any], by: Mapping[str, Experiment]) -> None:
    for tag in COLUMNS:
        name = f'fig15_triangle_{tag}'
        _time_plot(out, f'{name}.png', f'Fig. 15 50 Hz triangle, {LABEL[tag]}', raw[name],
                   by[name].window_s)


def fig16_sines(out: str, res: Results, raw: Mapping[str, Any]) -> None:
    """Fig. 16 / Table 2: every sine run, one column per frequency, one row per gain set."""
    fig, axs = plt.subplots(len(COLUMNS), len(SINE_FREQS_HZ), figsize=(16, 3 * len(COLUMNS)),
                            squeeze=False)
    for j, fq in enumerate(str(f) for f in SINE_FREQS_HZ):
        for i, tag in enumerate(COLUMNS):
            dd = raw[f'sine_{fq}hz_{tag}']
            if tag == 'learned':      # its last two periods (a run holds up to 20)
                t_last = dd['t'][-1] - 2.0 / float(fq)
                dd = {k: v[dd['t'] > t_last] for k, v in dd.items()}
            a = axs[i, j]
            a.plot(dd['t'] * 1e3, dd['reference_m'] * 1e6, label='desired')
            a.plot(dd['t'] * 1e3, dd['measured_m'] * 1e6, '--', label='measured')
            a.set_title(f'{fq} Hz {LABEL[tag]}: e_rms {res.sine[fq].erms_pct(tag):.3g} %',
                        fontsize=9)
            a.set_xlabel('time [ms]')
            a.set_ylabel('µm')
    axs[0, 0].legend()
    _save(fig, out, 'fig16_sines.png')


def fig_learning_convergence(out: str, res: Results) -> None:
    """e_rms of every period of each learning run (log scale), with the trajectory's best
    first sight dashed (no period should be above it) and the paper's with-VC figures of
    the same frequencies dotted."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, (name, d) in enumerate(sorted(res.learning.items())):
        e = d.erms_pct_per_period
        ax.semilogy(range(len(e)), e, 'o-', ms=3, color=f'C{i}', label=name)
        ax.axhline(d.first_sight_erms_pct, color=f'C{i}', ls='--', lw=0.8)
        f = name.split('_')[1].removesuffix('hz')
        if f in PAPER_SINE:
            ax.axhline(PAPER_SINE[f][1], color=f'C{i}', ls=':', lw=0.8)
    ax.set_xlabel('period')
    ax.set_ylabel('e_rms [%] (eq. 12)')
    ax.set_title("Learning: e_rms per period; dashed: its first sight; dotted: the paper's "
                 'with VC')
    ax.grid(True, which='both', alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, out, 'learning_convergence.png')


def fig_vc_sweep(out: str, R: Mapping[str, Any]) -> None:
    """What the notch can give: tracking bandwidth against notch width (PI retuned for
    each) and against the loop's computation delay, without and with the notch."""
    sw = R['design'].get('vc_sweep')
    if not sw:
        return
    wo = R['design']['without_notch']['tracking_bandwidth_hz']
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    rows = [r for r in sw['notch_width'] if r['feasible']]
    ax[0].plot([r['zeta2'] for r in rows], [r['tracking_bandwidth_hz'] for r in rows], 'o-',
               label='with notch, PI retuned')
    ax[0].axhline(wo, color='k', ls=':', label='without notch')
    ax[0].axhline(2 * wo, color='C3', ls='--', label='target: 2 x without')
    ax[0].set_xlabel('notch width zeta2 (depth zeta1 / zeta2)')
    ax[0].set_ylabel('tracking bandwidth |S| < -3 dB [Hz]')
    ax[0].set_title('against notch width (GM >= 7 dB, PM >= 45 deg)')
    d = sw['delay']
    for tag in ('without_notch', 'with_notch'):
        ax[1].plot([r['delay_us'] for r in d], [r[f'{tag}_tracking_bandwidth_hz'] for r in d],
                   'o-', label=tag.replace('_', ' '))
    ax[1].axvline(1e6 / R['sample_rate_hz'], color='k', ls=':', lw=0.8, label='this loop')
    ax[1].set_xlabel('computation delay [us]')
    ax[1].set_title('against loop delay (ZOH always)')
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
    _save(fig, out, 'vc_sweep.png')


def _model_path(out: str) -> str:
    return os.path.join(out, 'params', 'vibration_model.yaml')


def write_all(out: str, R: Mapping[str, Any], raw: Mapping[str, Any], hparams: Mapping[str, Any],
              table: list[Experiment]) -> None:
    """report.md and every figure, from a report (report.json's tree) and the raw runs."""
    os.makedirs(os.path.join(out, 'figures'), exist_ok=True)
    res = Results.from_json(R)
    by = {x.name: x for x in table}
    fig06_inverse_hysteresis(out, raw, hparams)
    fig07_08_14_multi_amplitude(out, raw, by)
    fig10_frequency_response(out, R, raw)
    fig12_loop_with_without_notch(out, R)
    fig13_step(out, raw)
    fig15_triangles(out, raw, by)
    fig16_sines(out, res, raw)
    fig_learning_convergence(out, res)
    fig_vc_sweep(out, R)
    _write_md(out, R, res)


# ---------------------------------------------------------------- report.md
def _resonance_peak(out: str, rate_hz: float) -> tuple[float, float]:
    """(peak |G| in dB, its frequency in Hz) of the identified model, in its valid band."""
    model = load_model(_model_path(out))
    f = design.model_grid_hz(model, rate_hz, n=4000)
    g = np.abs(design.response(model.tf(), f))
    i = int(np.argmax(g))
    return 20 * np.log10(g[i]), float(f[i])


def why_operators(R: Mapping[str, Any]) -> str:
    """Which operator count the tracking uses, and why the others were left."""
    ih = R['identification']['hysteresis']
    parts = []
    for n, r in ih['by_operators'].items():
        lim = r['monotonic_limit_um']
        fold = 'increasing everywhere' if lim is None else f'increasing up to {lim:.0f} um'
        parts.append(f"n = {n}: sigma_h {r['sigma_h_pct']:.3g} %, validation e_rms "
                     f"{_fmt(r.get('validation_erms_pct'))} %, {fold}")
    return (f"Hysteresis model order: {'; '.join(parts)}. Tracking uses n = "
            f"{ih['tracking_operators']}, the lowest error on the validation record (the "
            'inverse alone, open loop, on a multi-amplitude sine over 90 % of the identified '
            'range: a record no fit saw) among the fits that stay increasing over the 75 um '
            "position range with the 5 % margin of the chain's clamp (a fitted cubic with "
            'p1 < 0 and negative weights folds over, and past the fold more command gives less '
            "voltage). sigma_h is the error on the fit's own triangles: more operators always "
            'lower it, and need not track better.')


def why_margins(R: Mapping[str, Any], peak_db: float, peak_hz: float) -> str:
    gm = R['design']['gain_margin_db']
    s = (f"The design uses the vibration model identified through the graph, evaluated up "
         f"to the {R['identification']['vibration'].get('valid_max_hz', float('nan')):g} Hz "
         f"it was fitted to. Its plant gain margin is {gm['plant']:.2f} dB without and "
         f"{gm['plant_with_notch']:.2f} dB with the notch (paper 5.4 / 21.7 dB). ")
    if peak_db > 0:
        s += (f'With the unity DC gain of the compensated plant the resonance peaks at '
              f'{peak_db:+.1f} dB ({peak_hz:.0f} Hz), so it crosses 0 dB by itself; the '
              'printed k0 of eq. 8, which gives DC 0.0486, hides this in the paper.')
    else:
        s += (f'The resonance peaks at {peak_db:+.1f} dB ({peak_hz:.0f} Hz), below 0 dB.')
    return s


def why_gains(R: Mapping[str, Any]) -> str:
    wo, wi = R['design']['without_notch'], R['design']['with_notch']
    b0 = wo.get('tracking_bandwidth_hz', float('nan'))
    b1 = wi.get('tracking_bandwidth_hz', float('nan'))
    tuning = ('The automatic tuning (largest tracking bandwidth |S| < -3 dB with GM >= 7 dB, '
              'PM >= 45 deg)')
    if (wo['kp'], wo['ki']) == (wi['kp'], wi['ki']):
        return (f"{tuning} picks the same gains with and without the notch (kp {wo['kp']:.3g},"
                f" ki {wo['ki']:.4g}): the notch does not move the limit of these gains.")
    change = 'raises' if b1 > b0 else 'lowers'
    return why_vc(R, f"{tuning} gives kp {wo['kp']:.3g}, ki {wo['ki']:.4g} without and kp "
            f"{wi['kp']:.3g}, ki {wi['ki']:.4g} with the notch, which {change} the tracking "
            f'bandwidth from {b0:.0f} to {b1:.0f} Hz (paper: ki 100 -> 400, bandwidth 65 -> '
            f'605 Hz).')


def why_vc(R: Mapping[str, Any], gains: str) -> str:
    """The gains sentence, and what the notch-width and delay sweeps say limits them."""
    sw = R['design'].get('vc_sweep')
    if not sw:
        return gains
    rows = [r for r in sw['notch_width'] if r['feasible']]
    d = {r['delay_samples']: r for r in sw['delay']}
    zeros = ', '.join(f'{z:.0f}' for z in sw['rhp_zeros_hz']) or 'none'
    span = (f"{min(r['tracking_bandwidth_hz'] for r in rows):.0f}-"
            f"{max(r['tracking_bandwidth_hz'] for r in rows):.0f} Hz") if rows else 'n/a'
    nd = d.get(0.0, {})
    nd_wo = nd.get('without_notch_tracking_bandwidth_hz', float('nan'))
    nd_wi = nd.get('with_notch_tracking_bandwidth_hz', float('nan'))
    wo = R['design']['without_notch']['tracking_bandwidth_hz']
    best = max((r['tracking_bandwidth_hz'] for r in rows), default=float('nan'))
    text = (f"{gains} Notch widths tuned jointly with the PI ({len(rows)} widths >= 6 dB "
            f'deep, each with its PI retuned) give {span} (this design: zeta2 '
            f"{R['design']['notch']['zeta2']:g}). Without any computation delay the loop "
            f'would reach {nd_wo:.0f} Hz without and {nd_wi:.0f} Hz with the notch; the '
            f'identified model has right-half-plane zeros at {zeros} Hz.')
    if best < 2 * wo:
        text += (' No notch width reaches twice the bandwidth without one: the gain margin '
                 'is set at a phase crossover below the resonance (phase lag of those zeros, '
                 'the hold and the delay), where a notch only adds lag (vc_sweep.png).')
    return text


def why_tracking(res: Results) -> str:
    parts = []
    for f in ('50', '100'):
        r = res.sine[f]
        wo, wi, two = r.without_vc_erms_pct, r.with_vc_erms_pct, r.two_dof_erms_pct
        rel = 'better than' if wi < wo else 'no better than'
        parts.append(f'at {f} Hz with VC is {rel} without VC ({wi:.3g} vs {wo:.3g} %; paper '
                     f'{PAPER_SINE[f][1]} vs {PAPER_SINE[f][0]} %) and 2-DOF reaches '
                     f'{two:.3g} % (target {TWO_DOF_TARGET[f]:.3g} %, '
                     f'{_mark(two, TWO_DOF_TARGET[f])})')
    pg = res.sine['100']
    paper = (f"With the paper's own Table 1 gains on our identified plant the 100 Hz sine "
             f'gives {pg.paper_gains_without_vc_erms_pct:.3g} % without and '
             f'{pg.paper_gains_with_vc_erms_pct:.3g} % with VC.')
    return 'Sine tracking: ' + '; '.join(parts) + '. ' + paper + ' ' + why_learned(res)


def why_learned(res: Results) -> str:
    """What learning reached, and what is left: read off the runs' own period figures."""
    parts = []
    for f in PAPER_SINE:
        r = res.sine[f]
        e = res.learning[f'sine_{f}hz_learned'].erms_pct_per_period
        parts.append(f'{f} Hz {e[0]:.3g} -> {r.learned_erms_pct:.3g} % in '
                     f'{r.learned_periods} periods (target {LEARNED_TARGET[f]:.3g} %, '
                     f'{_mark(r.learned_erms_pct, LEARNED_TARGET[f])})')
    return ('Learning on the 2-DOF loop (the same trajectory period after period): '
            + '; '.join(parts) + '. What it cannot learn is above learning.cutoff_hz, where '
            'the stable inverse the learning relies on ends (below the resonance).')


def _wall_clock_md(R: Mapping[str, Any], res: Results) -> list[str]:
    """Table 2's first-sight and learned columns on the wall clock beside lockstep."""
    w = R.get('wall_clock')
    if w is None:
        return []
    lines = ['', '## Table 2 on the wall clock: the hardware path with the simulated stage', '']
    st = w.get('stage', {})
    lines.append(f"{w['source']}; {w.get('rate_hz', st.get('rate_hz', float('nan'))):g} Hz "
                 f"(lockstep: {R['sample_rate_hz']:g} Hz); {w['wall_s']:.0f} s; the stage's "
                 f"fast loop: {st.get('samples', '?')} samples, {st.get('lost', '?')} lost; "
                 f"exit code {st.get('exit_code', '?')}.")
    if 'identification' in w:
        i, d = w['identification'], w['identification']['design']
        lines.append(f"Identified there: sigma_h {i['sigma_h_pct']:.3f} %, vibration fit "
                     f"{i['vibration_fit_error_pct']:.2f} %; {i['feedback']}; "
                     f"{feedback_gains_text(d)}, GM "
                     f"{d['gain_margin_db']:.2f} dB, |S| < -3 dB to "
                     f"{d['tracking_bandwidth_hz']:.0f} Hz.")
    if 'error' in w:
        lines.append(f"Not complete: {w['error']}")
    lines += ['', '| | best first sight, lockstep | best first sight, wall clock | learned, '
              'lockstep | learned, wall clock |', '|---|---|---|---|---|']
    rows: list[tuple[str, TrajectoryResult, Mapping[str, Any]]] = [
        (f'{f} Hz', res.sine[f], w.get('sine', {}).get(f, {})) for f in PAPER_SINE]
    rows.append(('50 Hz triangle', res.triangle_50hz, w.get('triangle_50hz', {})))
    for name, lock, wall in rows:
        lines.append(f'| {name} | {_fmt(lock.best_first_sight_erms_pct)} | '
                     f"{_fmt(wall.get('best_first_sight_erms_pct'))} | "
                     f'{_fmt(lock.learned_erms_pct)} | '
                     f"{_fmt(wall.get('learned_erms_pct'))} |")
    return lines


def _write_md(out: str, R: Mapping[str, Any], res: Results) -> None:
    lines = ['# Results: the paper end to end through the running graph', '',
             f"Sample rate {R['sample_rate_hz']:g} Hz, lockstep simulation; every number in "
             'the "ours" column is computed from the bags in `bags/`; the "paper" column is '
             "copied from the paper; the \"target\" column holds this project's own targets "
             'beyond the paper.', '',
             '| figure | ours | paper | target |', '|---|---|---|---|']
    for name, ours, paper, target in _rows(R, res):
        tgt = f'{_target(target)} ({_mark(ours, target)})' if _target(target) else ''
        lines.append(f'| {name} | {_fmt(ours)} | {_fmt(paper)} | {tgt} |')
    lines += ['', '## Table 2: sine tracking e_rms [%] over 60 um', '',
              '| f | ' + ' | '.join(LABEL[t] for t in COLUMNS) +
              ' | best first sight | paper without VC | paper with VC |',
              '|---' * (len(COLUMNS) + 4) + '|']
    for f, (p0, p1) in PAPER_SINE.items():
        r = res.sine[f]
        lines.append(f'| {f} Hz | ' + ' | '.join(_fmt(r.erms_pct(t)) for t in COLUMNS)
                     + f' | {_fmt(r.best_first_sight_erms_pct)} | {p0} | {p1} |')
    t = res.triangle_50hz
    lines.append('| 50 Hz triangle | ' + ' | '.join(_fmt(t.erms_pct(x)) for x in COLUMNS)
                 + f' | {_fmt(t.best_first_sight_erms_pct)} | - | - |')
    lines += _wall_clock_md(R, res)
    lines += stage_md(R)
    if 'scans_anywhere' in R:
        lines += scans_anywhere.md_lines(R['scans_anywhere'])
    lp = R['loop']
    peak_db, peak_hz = _resonance_peak(out, R['sample_rate_hz'])
    lines += ['', f"Graph: {lp['steps']} samples in {lp['wall_s']:.1f} s "
              f"({lp['steps_per_s']:.0f} samples/s), missed {lp['missed_steps']}.", '',
              '## Why ours differ', '']
    lines += [f'- {why_operators(R)}', f'- {why_margins(R, peak_db, peak_hz)}',
              f'- {why_gains(R)}', f'- {why_tracking(res)}']
    lines += ['', '## Figures', '']
    for f in sorted(os.listdir(os.path.join(out, 'figures'))):
        lines.append(f'![{f}](figures/{f})')
    with open(os.path.join(out, 'report.md'), 'w') as fh:
        fh.write('\n'.join(lines) + '\n')
