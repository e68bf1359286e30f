"""report.md, figures and the terminal summary of the main job, from measured data only.

The only numbers not computed from the graph's recordings are the paper's, in the
"paper" column, for comparison.
"""

import os

import matplotlib
import numpy as np

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402

from piezo_compensation.core.hysteresis import HysteresisParams, ModifiedPrandtlIshlinskii  # noqa
from piezo_compensation.core.vibration_id import frequency_response  # noqa: E402

PAPER_SINE = {'1': (0.23, 0.0071), '10': (2.34, 0.040), '50': (10.07, 0.32),
              '100': (14.57, 0.93)}


def _rows(R):
    h, s, d = R['hysteresis'], R['step'], R['design']
    ih = R['identification']['hysteresis']
    rows = [
        ('sigma_h of the inverse fit (LSQ) [%]', ih['sigma_h_pct'], 0.55),
        ('e_maxh of the inverse fit (LSQ) [%]', ih['e_maxh_pct'], 1.29),
        ('sigma_h of the inverse fit (PSO) [%]', ih['pso']['sigma_h_pct'], 0.55),
        ('e_mhe open loop (Fig. 8) [%]', h['open_loop_emhe_pct'], 13.19),
        ('e_mhe feedforward (Fig. 7) [%]', h['feedforward_emhe_pct'], 2.46),
        ('e_mhe feedback + notch (Fig. 14) [%]', h['feedback_emhe_pct'], 0.068),
        ('e_rms feedback + notch (Fig. 14) [%]', h['feedback_erms_pct'], 0.0072),
        ('plant GM without / with notch [dB]',
         f"{d['gain_margin_db']['plant']:.2f} / {d['gain_margin_db']['plant_with_notch']:.2f}",
         '5.4 / 21.7'),
        ('PI without notch: kp, ki', f"{d['without_notch']['kp']:.3g}, "
         f"{d['without_notch']['ki']:.4g}", '0.1, 100'),
        ('PI without notch: GM dB / PM deg / BW Hz',
         f"{d['without_notch']['gain_margin_db']:.2f} / "
         f"{d['without_notch']['phase_margin_deg']:.0f} / "
         f"{d['without_notch']['bandwidth_hz']:.0f}", '7.34 / 115 / 67'),
        ('PI with notch: kp, ki', f"{d['with_notch']['kp']:.3g}, {d['with_notch']['ki']:.4g}",
         '0.1, 400'),
        ('PI with notch: GM dB / PM deg / BW Hz',
         f"{d['with_notch']['gain_margin_db']:.2f} / {d['with_notch']['phase_margin_deg']:.0f}"
         f" / {d['with_notch']['bandwidth_hz']:.0f}", '7.02 / 54 / 605'),
        ('step rise time 10-90 % [ms]', s['rise_time_ms'], 0.7),
        ('step settling time 5 % [ms]', s['settling_time_ms'], 2.0),
        ('step steady-state error [%]', s['steady_state_error_pct'], 0.0),
    ]
    for f, (p0, p1) in PAPER_SINE.items():
        r = R['sine'][f]
        rows.append((f'sine {f} Hz e_rms without VC [%]', r['without_vc_erms_pct'], p0))
        rows.append((f'sine {f} Hz e_rms with VC [%]', r['with_vc_erms_pct'], p1))
        rows.append((f'sine {f} Hz e_rms 2-DOF (beyond the paper) [%]',
                     r['two_dof_erms_pct'], f'target <= {p1 / 3:.3g}' if f in ('50', '100')
                     else f'target <= {p1:.3g}'))
    t = R['triangle_50hz']
    rows.append(('50 Hz triangle e_rms noVC / VC / 2-DOF [%]',
                 f"{t['without_vc_erms_pct']:.3g} / {t['with_vc_erms_pct']:.3g} / "
                 f"{t['two_dof_erms_pct']:.3g}", '-'))
    return rows


def _fmt(x):
    return f'{x:.4g}' if isinstance(x, float) else str(x)


def print_summary(R):
    print('\n' + '=' * 78)
    print(f"{'figure':48s} {'ours':>14s} {'paper':>14s}")
    print('-' * 78)
    for name, ours, paper in _rows(R):
        print(f'{name:48s} {_fmt(ours):>14s} {_fmt(paper):>14s}')
    lp = R['loop']
    print('-' * 78)
    print(f"graph: {lp['steps']} lockstep samples in {lp['wall_s']:.1f} s = "
          f"{lp['steps_per_s']:.0f} samples/s, missed {lp['missed_steps']}; "
          f"total {R['total_wall_s']:.1f} s")


def _save(fig, out, name):
    fig.tight_layout()
    fig.savefig(os.path.join(out, 'figures', name), dpi=110)
    plt.close(fig)


def _tracking(out, name, title, d, window):
    fig, ax = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    t = d['t'] * 1e3
    ax[0].plot(t, d['reference_m'] * 1e6, label='desired $y_d$')
    ax[0].plot(t, d['measured_m'] * 1e6, '--', label='measured $y$')
    ax[0].set_ylabel('displacement [µm]')
    ax[0].legend()
    ax[0].set_title(title)
    ax[1].plot(t, (d['measured_m'] - d['reference_m']) * 1e6, color='C3')
    ax[1].axvline(window * 1e3, color='k', lw=0.8, ls=':')
    ax[1].set_ylabel('error $y - y_d$ [µm]')
    ax[1].set_xlabel('time [ms]')
    _save(fig, out, name)


def _loop(out, name, title, d, window):
    m = d['t'] >= window
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot(d['reference_m'][m] * 1e6, d['measured_m'][m] * 1e6)
    lim = [d['reference_m'][m].min() * 1e6, d['reference_m'][m].max() * 1e6]
    ax.plot(lim, lim, 'k:', lw=0.8, label='ideal')
    ax.set_xlabel('desired displacement [µm]')
    ax.set_ylabel('measured displacement [µm]')
    ax.set_title(title)
    ax.legend()
    _save(fig, out, name)


def _fig12(out, R):
    """Open loop C*G and closed loop T with and without the notch, designed gains, on the
    identified model, discrete at the loop rate (as the node runs it)."""
    from piezo_compensation.core import design
    from piezo_compensation.core.models import load_model
    from piezo_compensation.core.notch import NotchParams
    model = load_model(os.path.join(out, 'params', 'vibration_model.yaml'))
    rate = R['sample_rate_hz']
    f = design.model_grid_hz(model, rate, n=2000)
    g = design.response(design.plant(model, rate), f)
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
    for a, t, yl in ((ax[0], '(a) open loop |C G|', 'dB'), (ax[1], '(a) open loop phase',
                                                           'deg'),
                     (ax[2], '(b) closed loop |T|', 'dB')):
        a.set_title(f'Fig. 12 {t}')
        a.set_xlabel('frequency [Hz]')
        a.set_ylabel(yl)
        a.grid(True, which='both', alpha=0.3)
        a.legend(fontsize=7)
    ax[1].axhline(-180, color='k', lw=0.6)
    ax[2].axhline(-3, color='k', lw=0.6, ls=':')
    _save(fig, out, 'fig12_loop_with_without_notch.png')


def write_all(out, R, raw, hparams):
    os.makedirs(os.path.join(out, 'figures'), exist_ok=True)
    _fig12(out, R)
    # Fig. 6: inverse hysteresis, measured vs model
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
    w = R['experiments']
    for key, exp, name, title in (
            ('fig8', 'fig8_open_loop', 'fig08_open_loop', 'Fig. 8 open loop'),
            ('fig7', 'fig7_feedforward', 'fig07_feedforward', 'Fig. 7 feedforward (inverse P-I)'),
            ('fig14', 'fig14_feedback', 'fig14_feedback', 'Fig. 14 PI + notch + inverse P-I')):
        win = w[exp]['window_s'][0]
        _tracking(out, f'{name}_time.png', title, raw[key], win)
        _loop(out, f'{name}_loop.png', title + ': output vs input', raw[key], win)
    # Fig. 10: frequency response of the compensated plant, measured vs model vs notch
    dv = raw['vib_id']
    f, h, _ = frequency_response(dv['notch_output_m'], dv['measured_m'], R['sample_rate_hz'])
    m = (f > 10) & (f < 5000)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.semilogx(f[m], 20 * np.log10(np.abs(h[m])), label='measured (H1, through the graph)')
    from piezo_compensation.core import design
    from piezo_compensation.core.models import load_model, paper_model
    for model, lab, st in ((load_model(os.path.join(out, 'params', 'vibration_model.yaml')),
                            'identified 5th-order model', '--'),
                           (paper_model(), "paper's eq. 8 (unity DC gain)", ':')):
        g = design.response(model.tf(), f[m])
        ax.semilogx(f[m], 20 * np.log10(np.abs(g)), st, label=lab)
    ax.set_xlabel('frequency [Hz]')
    ax.set_ylabel('|y / y_h| [dB]')
    res = R['identification']['vibration']['resonances']
    for r in res:
        ax.axvline(r['f_hz'], color='k', ls=':', lw=0.8)
    ax.set_title('Fig. 10 hysteresis-compensated plant; dotted: identified resonances')
    ax.legend()
    _save(fig, out, 'fig10_frequency_response.png')
    _tracking(out, 'fig13_step.png', 'Fig. 13 step-like trajectory (PI + notch)', raw['fig13'],
              0.0)
    for tag in ('without_vc', 'with_vc', 'two_dof'):
        _tracking(out, f'fig15_triangle_50hz_{tag}.png', f'Fig. 15 50 Hz triangle, {tag}',
                  raw[f'fig15_{tag}'], 0.02)
    fig, axs = plt.subplots(3, 4, figsize=(16, 9))
    for j, fq in enumerate(('1', '10', '50', '100')):
        for i, tag in enumerate(('without_vc', 'with_vc', 'two_dof')):
            dd = raw[f'sine_{fq}hz_{tag}']
            axs[i, j].plot(dd['t'] * 1e3, dd['reference_m'] * 1e6, label='desired')
            axs[i, j].plot(dd['t'] * 1e3, dd['measured_m'] * 1e6, '--', label='measured')
            axs[i, j].set_title(f'{fq} Hz {tag}: e_rms '
                                f"{R['sine'][fq][tag + '_erms_pct']:.3g} %")
            axs[i, j].set_xlabel('time [ms]')
            axs[i, j].set_ylabel('µm')
    axs[0, 0].legend()
    _save(fig, out, 'fig16_sines.png')
    _write_md(out, R)


def _write_md(out, R):
    lines = ['# Results: the paper end to end through the running graph', '',
             f"Sample rate {R['sample_rate_hz']:g} Hz, lockstep simulation; every number in "
             'the "ours" column is computed from the bags in `bags/`; the "paper" column is '
             'copied from the paper for comparison.', '',
             '| figure | ours | paper |', '|---|---|---|']
    for name, ours, paper in _rows(R):
        lines.append(f'| {name} | {_fmt(ours)} | {_fmt(paper)} |')
    lines += ['', '## Table 2: sine tracking e_rms [%] over 60 um', '',
              '| f | without VC | with VC | 2-DOF (ours, beyond the paper) | paper without VC '
              '| paper with VC |', '|---|---|---|---|---|---|']
    for f, (p0, p1) in PAPER_SINE.items():
        r = R['sine'][f]
        lines.append(f"| {f} Hz | {_fmt(r['without_vc_erms_pct'])} | "
                     f"{_fmt(r['with_vc_erms_pct'])} | {_fmt(r['two_dof_erms_pct'])} | "
                     f'{p0} | {p1} |')
    lp = R['loop']
    lines += ['', f"Graph: {lp['steps']} samples in {lp['wall_s']:.1f} s "
              f"({lp['steps_per_s']:.0f} samples/s), missed {lp['missed_steps']}.", '',
              '## Why ours differ', '',
              '- The design uses the vibration model identified through the graph from our '
              'simulated stage (eq. 8 normalised to unity DC gain), evaluated only up to the '
              f"{R['identification']['vibration'].get('valid_max_hz', 3500):g} Hz it was "
              'fitted to. Its plant gain margin is '
              f"{R['design']['gain_margin_db']['plant']:.2f} dB without and "
              f"{R['design']['gain_margin_db']['plant_with_notch']:.2f} dB with the notch "
              '(paper 5.4 / 21.7 dB): with unity DC gain the resonance peak already crosses '
              '0 dB, which the printed k0 hides (it gives DC 0.0486). So Table 1 gains give '
              'a far lower bandwidth here, and the automatic tuning (largest |S| bandwidth '
              'with GM >= 7 dB, PM >= 45 deg) picks larger gains; the notch raises the plant '
              'margin but the tuned gains come out the same with and without it, because the '
              'phase lag of ZOH + one-sample delay, not the resonance, limits them.',
              '- Sine tracking with VC is limited by the non-minimum-phase zeros of eq. 8 '
              '(the plant alone lags ~12 deg at 100 Hz): a causal feedback loop cannot reach '
              "the paper's 0.32 % / 0.93 % at 50 / 100 Hz. The 2-DOF rows add a stable "
              'inverse of the identified model as feedforward (feedforward.py); what is left '
              'is mostly the inverse P-I model error, which only feedback reduces.',
              '', '## Figures', '']
    for f in sorted(os.listdir(os.path.join(out, 'figures'))):
        lines.append(f'![{f}](figures/{f})')
    with open(os.path.join(out, 'report.md'), 'w') as fh:
        fh.write('\n'.join(lines) + '\n')
