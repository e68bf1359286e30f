"""Loop design: margins, closed-loop bandwidth and automatic PI tuning (§4.1, §5.1).

Every figure is computed for the continuous model (as the paper does) and for the discrete
loop at ``rate_hz`` as the node runs it: zero-order hold on the plant, one sample of
computation delay (the command from sample k is applied from t_{k+1}), the Tustin notch
and the forward-Euler PI of ``pi_controller``. python-control carries the sample time on
every discrete system.

Margins and bandwidth come from the frequency response on a dense log grid (vectorised, so
the tuner can scan thousands of gain pairs); a test checks them against
``control.stability_margins``.
"""

import math
from dataclasses import dataclass, replace

import control
import numpy as np
from control.xferfcn import TransferFunction
from numpy import ndarray

from .lag import LagParams, lag_polynomials
from .lead import LeadParams, lead_polynomials
from .models import VibrationModel
from .notch import NotchParams, notch_polynomials


@dataclass
class LoopFigures:
    gain_margin_db: float
    phase_margin_deg: float
    bandwidth_hz: float
    peak_db: float
    stable: bool
    tracking_bandwidth_hz: float = float('nan')
    # -20 log10 |L| at the top of the grid: beyond the band the model was fitted to the phase
    # is unknown, so a design must keep the loop gain there below 0 dB by the GM it asks for
    edge_margin_db: float = float('inf')

    def as_dict(self) -> dict[str, float]:
        return {'gain_margin_db': self.gain_margin_db, 'phase_margin_deg': self.phase_margin_deg,
                'bandwidth_hz': self.bandwidth_hz, 'peak_db': self.peak_db,
                'tracking_bandwidth_hz': self.tracking_bandwidth_hz}


def frequency_grid_hz(rate_hz: float | None = None, f_max_hz: float | None = None, n: int = 4000
                      ) -> ndarray:
    top = f_max_hz or (0.4999 * rate_hz if rate_hz else 2e4)
    return np.logspace(-1, math.log10(top), n)


def model_grid_hz(model: VibrationModel, rate_hz: float | None = None, n: int = 4000) -> ndarray:
    """Design grid: up to Nyquist (or 20 kHz), but not beyond the band the model was fitted
    to (``valid_max_hz``): a margin read off an extrapolation would steer the design."""
    top = 0.4999 * rate_hz if rate_hz else 2e4
    if model.valid_max_hz:
        top = min(top, model.valid_max_hz)
    return frequency_grid_hz(f_max_hz=top, n=n)


def plant(model: VibrationModel, rate_hz: float | None = None, delay_samples: int = 1
          ) -> TransferFunction:
    """Plant as the controller sees it: continuous, or ZOH + ``delay_samples`` of
    computation delay at rate_hz (the loop has one: the command of sample k acts from
    k + 1; other values are for the delay sweep)."""
    g = model.tf()
    if rate_hz is None:
        return g
    ts = 1.0 / rate_hz
    d = control.tf([1], [1, 0], ts) ** delay_samples if delay_samples else 1
    return control.sample_system(g, ts, method='zoh') * d


def plant_response(model: VibrationModel, f_hz: ndarray, rate_hz: float | None = None,
                   delay_samples: int = 1) -> ndarray:
    """The plant's frequency response as the controller sees it, at ``f_hz``.

    An identified model (``delay_s`` > 0) is used exactly as it was identified: its fit
    divided ``delay_s`` (the zero-order hold's half sample and the sample of computation)
    out of the measured response, so G(jw) e^(-jw delay_s) is the measured loop, and
    ``delay_samples`` other than 1 shifts it by whole samples (the delay sweep). Sampling
    it again with a zero-order hold and adding one sample, as for a stage model alone,
    differs from the measurement for a model with direct feed-through (about 4 % at 50 Hz,
    8 % at 100 Hz and 50 % at 1 kHz for the simulated stage's), and every design figure
    would inherit that. A stage model alone (``delay_s`` 0, the paper's eq. 8): ZOH plus
    ``delay_samples`` (``plant``). Continuous (``rate_hz`` None): the model itself.
    """
    f_hz = np.asarray(f_hz, float)
    if rate_hz is None or model.delay_s <= 0.0:
        return response(plant(model, rate_hz, delay_samples), f_hz)
    w = 2j * np.pi * f_hz
    g = np.asarray(model.tf()(w)).reshape(-1)
    return g * np.exp(-w * (model.delay_s + (delay_samples - 1) / rate_hz))


def pi_tf(kp: float, ki: float, rate_hz: float | None = None) -> TransferFunction:
    if rate_hz is None:
        return control.tf([kp, ki], [1, 0])
    ts = 1.0 / rate_hz
    return control.tf([kp, ki * ts - kp], [1, -1], ts)


def notch_tf(params: NotchParams) -> TransferFunction:
    """Continuous-time eq. 7 as a python-control transfer function."""
    return control.tf(*notch_polynomials(params))


def notch_discrete(params: NotchParams, rate_hz: float) -> TransferFunction:
    """Tustin, pre-warped at f0, with the sample time carried by the system (the loop's
    ``notch.biquad_coefficients`` are held to it by the tests)."""
    params.validated(rate_hz)
    return control.sample_system(notch_tf(params), 1.0 / rate_hz, method='tustin',
                                 prewarp_frequency=2 * math.pi * params.f0_hz)


def notch_from_model(sys_ct: TransferFunction) -> NotchParams:
    """§4.1 design: centre on the least damped complex pole pair of ``sys_ct``, zeta2 = 1."""
    poles = np.asarray(control.poles(sys_ct))
    cplx = poles[np.abs(poles.imag) > 1e-9]
    if len(cplx) == 0:
        raise ValueError('the model has no resonance (no complex poles) to notch')
    wn = np.abs(cplx)
    zeta = -cplx.real / wn
    i = int(np.argmin(zeta))
    return NotchParams(f0_hz=float(wn[i] / (2 * math.pi)), zeta1=float(zeta[i]), zeta2=1.0)


def lead_tf(params: LeadParams) -> TransferFunction:
    """Continuous-time lead section, DC gain 1."""
    return control.tf(*lead_polynomials(params))


def lead_discrete(params: LeadParams, rate_hz: float) -> TransferFunction:
    """Tustin at ``rate_hz`` (no pre-warping: the section has no centre frequency)."""
    params.validated(rate_hz)
    return control.sample_system(lead_tf(params), 1.0 / rate_hz, method='tustin')


def lag_tf(params: LagParams) -> TransferFunction:
    """Continuous-time lag section, high-frequency gain 1."""
    return control.tf(*lag_polynomials(params))


def lag_discrete(params: LagParams, rate_hz: float) -> TransferFunction:
    """Tustin at ``rate_hz`` (no pre-warping)."""
    params.validated(rate_hz)
    return control.sample_system(lag_tf(params), 1.0 / rate_hz, method='tustin')


def section_coefficients(sysd: TransferFunction) -> tuple[float, ...]:
    """(b0, b1, b2, a1, a2), a0 normalised to 1, of a discrete section of order <= 2
    (a first-order one gets b2 = a2 = 0): ``sections.Biquad``'s form of a system."""
    num = np.asarray(sysd.num[0][0], float)
    den = np.asarray(sysd.den[0][0], float)
    if len(num) > len(den) or len(den) > 3:
        raise ValueError('not a proper section of order <= 2')
    num = np.concatenate([np.zeros(len(den) - len(num)), num]) / den[0]
    den = den / den[0]
    num, den = np.pad(num, (0, 3 - len(num))), np.pad(den, (0, 3 - len(den)))
    return tuple(float(c) for c in (num[0], num[1], num[2], den[1], den[2]))


def notch_sys(notch_params: NotchParams, rate_hz: float | None = None) -> TransferFunction:
    return notch_tf(notch_params) if rate_hz is None else notch_discrete(notch_params, rate_hz)


def lead_sys(lead_params: LeadParams, rate_hz: float | None = None) -> TransferFunction:
    return lead_tf(lead_params) if rate_hz is None else lead_discrete(lead_params, rate_hz)


def lag_sys(lag_params: LagParams, rate_hz: float | None = None) -> TransferFunction:
    return lag_tf(lag_params) if rate_hz is None else lag_discrete(lag_params, rate_hz)


def response(sys: TransferFunction, f_hz: ndarray) -> ndarray:
    """Complex frequency response at f_hz (continuous or discrete system)."""
    return np.asarray(sys(np.exp(2j * np.pi * f_hz * sys.dt) if sys.isdtime() else
                          2j * np.pi * f_hz)).reshape(-1)


def _crossings(x: ndarray) -> ndarray:
    return np.flatnonzero(np.sign(x[:-1]) != np.sign(x[1:]))


def figures_from_response(L: ndarray, f_hz: ndarray) -> LoopFigures:
    """GM, PM, -3 dB bandwidth and |T| peak from an open-loop response L(f).

    GM: the smallest 1/|L| where the phase crosses -180 deg (mod 360); PM: the smallest
    180 + phase where |L| crosses 1; bandwidth: first frequency where |T| < -3 dB.
    Stability (for a stable L with no open-loop RHP poles) requires GM > 0 dB and PM > 0.
    """
    mag = np.abs(L)
    ph = np.unwrap(np.angle(L))
    # distance from -180 deg (mod 360) in (-pi, pi]: zero at a phase crossover
    w = np.mod(ph, 2 * np.pi) - np.pi
    gm_db = math.inf
    for i in _crossings(w):
        if abs(w[i + 1] - w[i]) < np.pi:          # a real crossing, not the wrap jump
            frac = w[i] / (w[i] - w[i + 1])
            m = mag[i] + (mag[i + 1] - mag[i]) * frac
            gm_db = min(gm_db, -20 * math.log10(m))
    pm_deg = math.inf
    for i in _crossings(mag - 1.0):
        frac = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        p = ph[i] + (ph[i + 1] - ph[i]) * frac
        pm_deg = min(pm_deg, math.degrees(np.mod(p, 2 * np.pi) - np.pi))
    T = L / (1 + L)
    tmag = np.abs(T)
    below = np.flatnonzero(tmag < 10 ** (-3 / 20))
    bw = float(f_hz[below[0]]) if len(below) else float(f_hz[-1])
    peak_db = float(20 * np.log10(np.max(tmag)))
    # Tracking bandwidth: first frequency where the error ratio |S| = |1 - T| exceeds -3 dB.
    # |T| of a PI loop can hover near -3 dB over a wide band (kp/(1+kp) plateau), which makes
    # the -3 dB bandwidth a poor tuning objective; |S| is what the tracking error follows.
    above = np.flatnonzero(np.abs(1.0 / (1.0 + L)) > 10 ** (-3 / 20))
    tbw = float(f_hz[above[0]]) if len(above) else float(f_hz[-1])
    edge_db = -20 * math.log10(max(float(mag[-1]), 1e-300))
    return LoopFigures(float(gm_db), float(pm_deg), bw, peak_db, gm_db > 0 and pm_deg > 0, tbw,
                       edge_db)


def _filters_response(f: ndarray, rate_hz: float | None, notch_params: NotchParams | None,
                      lead_params: LeadParams | None, lag_params: LagParams | None = None
                      ) -> ndarray:
    """[lead] * [notch] (the sections between the PI and the plant) * [lag] (before it)."""
    r = np.ones(len(f), complex)
    if lag_params is not None:
        r = r * response(lag_sys(lag_params, rate_hz), f)
    if notch_params is not None:
        r = r * response(notch_sys(notch_params, rate_hz), f)
    if lead_params is not None:
        r = r * response(lead_sys(lead_params, rate_hz), f)
    return r


def open_loop_response(model: VibrationModel, kp: float, ki: float,
                       notch_params: NotchParams | None, lead_params: LeadParams | None,
                       lag_params: LagParams | None, rate_hz: float | None, f_hz: ndarray,
                       delay_samples: int = 1) -> ndarray:
    """L(f) = plant [* notch] [* lead] * PI [* lag]: what the margins, the crossover and
    |S| are read from."""
    f = np.asarray(f_hz, float)
    return np.asarray(plant_response(model, f, rate_hz, delay_samples)
                      * response(pi_tf(kp, ki, rate_hz), f)
                      * _filters_response(f, rate_hz, notch_params, lead_params, lag_params))


def loop_figures(model: VibrationModel, kp: float, ki: float,
                 notch_params: NotchParams | None = None, rate_hz: float | None = None,
                 f_hz: ndarray | None = None, delay_samples: int = 1,
                 lead_params: LeadParams | None = None, lag_params: LagParams | None = None
                 ) -> LoopFigures:
    """Margins and bandwidth of the loop [lag *] PI [* lead] [* notch] * plant."""
    f = model_grid_hz(model, rate_hz) if f_hz is None else f_hz
    return figures_from_response(open_loop_response(
        model, kp, ki, notch_params, lead_params, lag_params, rate_hz, f, delay_samples), f)


def plant_gain_margin_db(model: VibrationModel, notch_params: NotchParams | None = None,
                         rate_hz: float | None = None) -> float:
    """GM of the plant (optionally with notch) under unit proportional feedback."""
    f = model_grid_hz(model, rate_hz)
    L = plant_response(model, f, rate_hz)
    if notch_params is not None:
        L = L * response(notch_sys(notch_params, rate_hz), f)
    return figures_from_response(L, f).gain_margin_db


@dataclass
class TuningResult:
    kp: float
    ki: float
    figures: LoopFigures
    candidates: int
    s_at_1hz_max: float         # the |S(1 Hz)| bound the gains were found under


# |S(1 Hz)| bounds tried in turn: a slow loop (a 1-2 kHz hardware rate, where the delay and
# an aliased resonance leave little gain) cannot reach 1 %; a weaker integral action that is
# stable with margins is more use to it than no design at all. The bound used is reported.
S_AT_1HZ_STEPS = (0.01, 0.03, 0.1, 0.3)


def _meets(fig: LoopFigures, gm_min_db: float, pm_min_deg: float, peak_max_db: float) -> bool:
    """The loop of ``fig`` is stable and meets the margins and the |T| peak."""
    return bool(fig.stable and fig.gain_margin_db >= gm_min_db
                and fig.edge_margin_db >= gm_min_db and fig.phase_margin_deg >= pm_min_deg
                and fig.peak_db <= peak_max_db)


def _tracking_bandwidths(base: ndarray, integral: ndarray, f: ndarray, kp_grid: ndarray,
                         ki_grid: ndarray, peak_max_db: float, gm_min_db: float
                         ) -> dict[tuple[float, float], float]:
    """The tracking bandwidth of every (kp, ki) that meets the two cheap conditions (the |T|
    peak, |L| at the top of the band), vectorised a kp row at a time. ``autotune_pi``
    checks the margins, the costly part, only for these, in order of falling bandwidth
    until one meets them: the same pick as checking every pair (ties keep the grid order),
    ~10x faster. L = kp base + ki base I is split into real and imaginary parts once and
    every condition compares squared magnitudes (|S| > s: |1 + L|^2 < 1/s^2; |T| <= t:
    |L|^2 <= t^2 |1 + L|^2): no complex division or square root per (kp, ki, f), a sixth
    of the time of the complex form on the design's 81 x 1500 rows."""
    tbw = {}
    # |S| > -3 dB: |1 + L|^2 < 10^(3/10); |T| peak and the edge as squares as well
    d2_max, t_limit2 = 10 ** (3 / 10), 10 ** (peak_max_db / 10)
    edge_limit2 = 10 ** (-gm_min_db / 10)
    ki_arr = np.asarray(ki_grid, float)
    bi = base[None, :] * (ki_arr[:, None] * integral[None, :])      # the ki part of L
    bi_re, bi_im = np.ascontiguousarray(bi.real), np.ascontiguousarray(bi.imag)
    b_re, b_im = base.real[None, :], base.imag[None, :]
    for kp in kp_grid:
        l_re, l_im = bi_re + kp * b_re, bi_im + kp * b_im
        l2 = l_re * l_re + l_im * l_im
        d2 = (l_re + 1.0) ** 2 + l_im * l_im                         # |1 + L|^2
        above = d2 < d2_max
        first = np.where(above.any(axis=1), above.argmax(axis=1), len(f) - 1)
        possible = np.all(l2 <= t_limit2 * d2, axis=1) & (l2[:, -1] <= edge_limit2)
        for ki, i, ok in zip(ki_arr, first, possible):
            if ok:
                tbw[(float(kp), float(ki))] = float(f[i])
    return tbw


def autotune_pi(model: VibrationModel, notch_params: NotchParams | None = None,
                rate_hz: float | None = None, gm_min_db: float = 7.0, pm_min_deg: float = 45.0,
                peak_max_db: float = 3.0, kp_grid: ndarray | None = None,
                ki_grid: ndarray | None = None, s_at_1hz_max: float = 0.01,
                delay_samples: int = 1, lead_params: LeadParams | None = None,
                lag_params: LagParams | None = None) -> TuningResult:
    """PI gains of largest tracking bandwidth (|S| < -3 dB) meeting GM, PM and |T| peak,
    with |L| at the top of the model's band at least GM below 0 dB (``edge_margin_db``).
    Exhaustive over a (kp, ki) grid: 2-D and cheap, simpler to trust than a local optimiser
    that can stop on a margin edge. ``s_at_1hz_max`` bounds |S(1 Hz)| so that the integral
    action is real (a large kp with a negligible ki would win on |S| alone, leaving a static
    error); when no gains meet it, the looser bounds of ``S_AT_1HZ_STEPS`` are tried."""
    f = model_grid_hz(model, rate_hz, n=1500)
    base = plant_response(model, f, rate_hz, delay_samples) * \
        _filters_response(f, rate_hz, notch_params, lead_params, lag_params)
    kp_grid = np.linspace(0.0, 1.5, 61) if kp_grid is None else kp_grid
    ki_grid = np.logspace(1, 5, 81) if ki_grid is None else ki_grid
    i1 = int(np.argmin(np.abs(f - 1.0)))
    # C = kp + ki * I(f), linear in the gains (pi_tf): one response, then plain arithmetic
    integral = response(pi_tf(0.0, 1.0, rate_hz), f)
    s_1hz = {(float(kp), float(ki)): abs(1.0 / (1.0 + base[i1] * (kp + ki * integral[i1])))
             for kp in kp_grid for ki in ki_grid}
    tbw = _tracking_bandwidths(base, integral, f, kp_grid, ki_grid, peak_max_db, gm_min_db)
    figures = {}            # each pair once, only when needed
    for bound in sorted({s_at_1hz_max, *(b for b in S_AT_1HZ_STEPS if b > s_at_1hz_max)}):
        ranked = sorted((k for k, s1 in s_1hz.items() if s1 <= bound and k in tbw),
                        key=lambda k: -tbw[k])
        for key in ranked:
            if key not in figures:
                figures[key] = figures_from_response(base * (key[0] + key[1] * integral), f)
            if not _meets(figures[key], gm_min_db, pm_min_deg, peak_max_db):
                continue
            kp, ki = key
            return TuningResult(kp, ki, loop_figures(model, kp, ki, notch_params, rate_hz,
                                                     delay_samples=delay_samples,
                                                     lead_params=lead_params,
                                                     lag_params=lag_params),
                                len(s_1hz), bound)
    raise ValueError('no PI gains on the grid meet the margins; relax them or check the model')


# ---------------------------------------------------------------- PI + lead
# Lead zeros tried, as shares of the rate (1, 1.6, 2.5 kHz at 20 kHz), the pole a multiple
# of the zero, the low-pass off or at a quarter of the rate: 12 sections at most (fewer at
# low rates, where poles pass 0.45 rate_hz), each with the PI tuned on the full grid (~1 s
# each; a coarse grid first ranked the sections wrongly: its best was worse than PI alone).
LEAD_ZEROS_PER_RATE = (0.05, 0.08, 0.125)
LEAD_POLE_RATIOS = (3.0, 5.0)
LEAD_LOWPASS_PER_RATE = (0.0, 0.25)


@dataclass
class LeadTuning:
    lead: LeadParams
    pi: TuningResult
    candidates: int


def lead_candidates(rate_hz: float) -> list[LeadParams]:
    out = []
    for zero in LEAD_ZEROS_PER_RATE:
        for ratio in LEAD_POLE_RATIOS:
            for lp in LEAD_LOWPASS_PER_RATE:
                p = LeadParams(zero * rate_hz, zero * ratio * rate_hz, lp * rate_hz)
                try:
                    out.append(p.validated(rate_hz))
                except ValueError:
                    continue            # the pole (or low-pass) beyond 0.45 rate_hz
    return out


def autotune_lead(model: VibrationModel, notch_params: NotchParams | None, rate_hz: float,
                  gm_min_db: float = 7.0, pm_min_deg: float = 45.0) -> LeadTuning:
    """PI + lead of largest tracking bandwidth with the margins ``autotune_pi`` asks for.

    The lead cannot take out delay; what it gives back is phase near crossover, and the
    gain margin limits how much (measured on eq. 8 as identified, 20 kHz, GM 7 dB: PI
    205 Hz, PI + lead 213 Hz). ValueError when no section admits gains."""
    best: tuple[float, LeadParams, TuningResult] | None = None
    candidates = lead_candidates(rate_hz)
    for p in candidates:
        try:
            r = autotune_pi(model, notch_params, rate_hz, gm_min_db, pm_min_deg, lead_params=p)
        except ValueError:
            continue
        bw = r.figures.tracking_bandwidth_hz
        if best is None or bw > best[0]:
            best = (bw, p, r)
    if best is None:
        raise ValueError('no lead section admits PI gains that meet the margins')
    return LeadTuning(best[1], best[2], len(candidates))


# ---------------------------------------------------------------- + lag
# The lag's zero a decade below the loop's gain crossover (the classical placement: it costs
# about atan(0.1) = 6 degrees of phase there), its pole LAG_DC_GAIN times lower (~1 Hz on
# the simulated stage at 20 kHz): 30x the loop gain far below the zero, for a closed-loop
# tail of about 1 / (2 pi zero) (~5 ms) after a step. Placed by rule, not searched: a search
# would need an objective, and the tracking bandwidth (|S| < -3 dB) only ever falls with it.
LAG_ZERO_PER_CROSSOVER = 0.1
LAG_DC_GAIN = 30.0


@dataclass
class LagTuning:
    lag: LagParams
    pi: TuningResult
    crossover_hz: float           # of the loop the lag was placed for


def gain_crossover_hz(model: VibrationModel, kp: float, ki: float,
                      notch_params: NotchParams | None, lead_params: LeadParams | None,
                      rate_hz: float) -> float:
    """First frequency where |L| falls under 1 (the loop without a lag)."""
    f = model_grid_hz(model, rate_hz)
    L = open_loop_response(model, kp, ki, notch_params, lead_params, None, rate_hz, f)
    below = np.flatnonzero(np.abs(L) < 1.0)
    if not len(below):
        raise ValueError('the loop gain never falls under 1 on the model band')
    return float(f[below[0]])


def autotune_lag(model: VibrationModel, notch_params: NotchParams | None,
                 lead_params: LeadParams | None, rate_hz: float, kp: float, ki: float,
                 gm_min_db: float = 7.0, pm_min_deg: float = 45.0) -> LagTuning:
    """A lag placed for the loop (kp, ki [, lead] [, notch]) by the rule above, then the PI
    tuned again with it in the loop, to the same margins (``autotune_pi``). ValueError when
    no gains meet them."""
    fc = gain_crossover_hz(model, kp, ki, notch_params, lead_params, rate_hz)
    zero = LAG_ZERO_PER_CROSSOVER * fc
    lag = LagParams(zero, zero / LAG_DC_GAIN).validated(rate_hz)
    r = autotune_pi(model, notch_params, rate_hz, gm_min_db, pm_min_deg,
                    lead_params=lead_params, lag_params=lag)
    return LagTuning(lag, r, fc)


def sensitivity_at(model: VibrationModel, kp: float, ki: float,
                   notch_params: NotchParams | None, lead_params: LeadParams | None,
                   lag_params: LagParams | None, rate_hz: float, f_hz: ndarray) -> ndarray:
    """|S| = 1 / |1 + L| at ``f_hz``: the share of the feedforward's residual left there."""
    L = open_loop_response(model, kp, ki, notch_params, lead_params, lag_params, rate_hz, f_hz)
    return np.abs(1.0 / (1.0 + L))


# ---------------------------------------------------------------- what the notch can give
NOTCH_WIDTHS = (0.1, 0.2, 0.35, 0.5, 0.7, 1.0)   # zeta2 tried (zeta1 stays the model's)
MIN_NOTCH_DEPTH_DB = 6.0                          # shallower is no vibration compensation


def notch_width_sweep(model: VibrationModel, notch_params: NotchParams, rate_hz: float,
                      zeta2_values: tuple[float, ...] = NOTCH_WIDTHS, gm_min_db: float = 7.0,
                      pm_min_deg: float = 45.0) -> list[dict[str, float | bool]]:
    """The PI tuned (``autotune_pi``, same margins) for each notch width zeta2: the joint
    notch + PI design is the row of largest tracking bandwidth. Notches shallower than
    ``MIN_NOTCH_DEPTH_DB`` at f0 are left out."""
    rows: list[dict[str, float | bool]] = []
    for z2 in zeta2_values:
        depth_db = -20 * math.log10(notch_params.zeta1 / z2)
        if depth_db < MIN_NOTCH_DEPTH_DB:
            continue
        n = NotchParams(notch_params.f0_hz, notch_params.zeta1, z2)
        try:
            r = autotune_pi(model, n, rate_hz, gm_min_db, pm_min_deg)
        except ValueError:
            rows.append({'zeta2': z2, 'depth_db': depth_db, 'feasible': False})
            continue
        rows.append({'zeta2': z2, 'depth_db': depth_db, 'feasible': True, 'kp': r.kp,
                     'ki': r.ki, 'tracking_bandwidth_hz': r.figures.tracking_bandwidth_hz,
                     'gain_margin_db': r.figures.gain_margin_db,
                     'phase_margin_deg': r.figures.phase_margin_deg})
    return rows


def delay_sweep(model: VibrationModel, notch_params: NotchParams | None, rate_hz: float,
                delays: tuple[int, ...] = (0, 1, 2, 3), gm_min_db: float = 7.0,
                pm_min_deg: float = 45.0) -> list[dict[str, float]]:
    """Tracking bandwidth of the tuned PI without and with the notch if the loop had
    ``delay`` samples of computation delay (ours has 1): where the bandwidth grows as the
    delay falls, phase lag, not the resonance, is what limits the gains."""
    rows = []
    for d in delays:
        row = {'delay_samples': float(d), 'delay_us': 1e6 * d / rate_hz}
        for tag, n in (('without_notch', None), ('with_notch', notch_params)):
            try:
                r = autotune_pi(model, n, rate_hz, gm_min_db, pm_min_deg, delay_samples=d)
                row[f'{tag}_tracking_bandwidth_hz'] = r.figures.tracking_bandwidth_hz
            except ValueError:
                row[f'{tag}_tracking_bandwidth_hz'] = float('nan')
        rows.append(row)
    return rows


def rhp_zeros_hz(model: VibrationModel) -> list[float]:
    """|z| / 2 pi of the model's right-half-plane zeros: each bounds the bandwidth any
    feedback can reach (roughly to |z| / 2) whatever the notch does."""
    return sorted(float(abs(z)) / (2 * math.pi) for z in np.atleast_1d(model.tf().zeros())
                  if z.real > 0)


# ------------------------------------------------------------ the learning's loop model
PLANT_TAPS_S = 0.04       # the plant's impulse response kept: its 1.88 kHz mode (zeta ~0.04)
                          # has decayed below 1e-5 of its peak by then
LEARNING_GAIN_TOLERANCE = 0.10    # the plant's gain may be off by this (robustness target)
LEARNING_MODE_TOLERANCE = 0.03    # ... and its modes by this share of their frequency
LEARNING_CONTRACTION_MAX = 0.9    # a harmonic contracting slower than this is not learned:
                                  # it would take 20+ periods and sum the noise of 5


def scaled_model(model: VibrationModel, gain_scale: float, frequency_scale: float
                 ) -> VibrationModel:
    """``model`` with its gain times ``gain_scale`` and every pole and zero (so every mode)
    at ``frequency_scale`` times its frequency, DC gain unchanged but for ``gain_scale``."""
    z = tuple(frequency_scale * complex(x) for x in model.zeros)
    p = tuple(frequency_scale * complex(x) for x in model.poles)
    k = model.gain * frequency_scale ** (len(p) - len(z))
    return replace(model, zeros=z, poles=p, gain=gain_scale * k)


def _taper_above(f_hz: ndarray, start_hz: float, stop_hz: float) -> ndarray:
    w = np.clip((f_hz - start_hz) / (stop_hz - start_hz), 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * w))


def plant_taps(model: VibrationModel, rate_hz: float, duration_s: float = PLANT_TAPS_S
               ) -> tuple[tuple[float, ...], float]:
    """The plant as the loop sees it (``plant_response``, the identified delay included) as
    taps h[-P..P], P = duration_s * rate_hz, and the largest error of their response relative
    to the model's peak gain. Lags below 0 carry the fractional part of an identified delay
    (1.5 samples is not a whole shift), which no causal filter holds.

    Why taps: the learning needs the plant at the harmonics of whatever period a run has,
    and the node takes numbers, not a model file; taps evaluate at any period exactly by one
    FFT (``feedforward.periodic_response``)."""
    p = int(round(duration_s * rate_hz))
    m = 1 << max(14, (8 * p).bit_length())
    f = np.fft.rfftfreq(m, 1.0 / rate_hz)
    # Faded to 0 from 0.45 to 0.5 of the rate (the learning stops at 0.45): a fractional
    # delay leaves the response complex at Nyquist, a jump in the periodic spectrum whose
    # taps would decay only as 1/lag.
    g = plant_response(model, f, rate_hz) * _taper_above(f, 0.45 * rate_hz, 0.5 * rate_hz)
    h = np.fft.irfft(g, m)
    taps = np.concatenate([h[-p:], h[:p + 1]])
    fc = f[f <= 0.45 * rate_hz][::max(1, m // 1024)]
    lags = np.arange(-p, p + 1)
    check = np.exp(-2j * np.pi * np.outer(fc, lags) / rate_hz) @ taps
    err = float(np.max(np.abs(check - plant_response(model, fc, rate_hz)))
                / np.max(np.abs(g)))
    return tuple(float(t) for t in taps), err


@dataclass(frozen=True)
class LearningCutoff:
    cutoff_hz: float
    limited_by: str               # what set it, in words
    worst_contraction: float      # max |1 - gain T_true / T| below the cut, over the set


def learning_cutoff(model: VibrationModel, kp: float, ki: float, notch_params: NotchParams | None,
                    lead_params: LeadParams | None, rate_hz: float, learning_gain: float = 0.9,
                    max_per_rate: float = 0.45, lag_params: LagParams | None = None
                    ) -> LearningCutoff:
    """The highest frequency up to which iterative learning on this loop converges for every
    plant within the robustness set (gain +-10 %, modes +-3 %), and below the model's fitted
    band and ``max_per_rate`` of the rate.

    The learning inverts T = G (C + F) / (1 + G C). For a true plant G' = G (1 + d),
    T'/T = (1 + d) / (1 + d T_fb) with T_fb = G C / (1 + G C), and the update contracts
    where |1 - gain T'/T| < 1, here <= ``LEARNING_CONTRACTION_MAX`` (the 2-DOF inverse F
    cancels from T'/T: one cut serves the loop with and without it). Feedback shrinks the
    model error where it has gain (T_fb ~ 1); beyond, near a lightly damped mode, a 3 %
    shift of the mode makes d large and the update diverges there: the cut lies below the
    first such frequency."""
    if not 0.0 < learning_gain < 2.0:
        raise ValueError(f'the learning gain {learning_gain:g} must be in (0, 2)')
    top = max_per_rate * rate_hz
    why = f'{max_per_rate:g} of the rate'
    if model.valid_max_hz is not None and model.valid_max_hz < top:
        top, why = model.valid_max_hz, "the vibration model's fitted band"
    f = np.arange(1.0, top + 1.0, 1.0)
    g = plant_response(model, f, rate_hz)
    c = response(pi_tf(kp, ki, rate_hz), f) * _filters_response(f, rate_hz, notch_params,
                                                                 lead_params, lag_params)
    t_fb = g * c / (1.0 + g * c)
    worst = np.zeros(len(f))
    for gs in (1.0 - LEARNING_GAIN_TOLERANCE, 1.0 + LEARNING_GAIN_TOLERANCE):
        for fs in (1.0 - LEARNING_MODE_TOLERANCE, 1.0, 1.0 + LEARNING_MODE_TOLERANCE):
            d = plant_response(scaled_model(model, gs, fs), f, rate_hz) / g - 1.0
            worst = np.maximum(worst, np.abs(1.0 - learning_gain * (1.0 + d) / (1.0 + d * t_fb)))
    bad = np.flatnonzero(worst > LEARNING_CONTRACTION_MAX)
    if len(bad):
        i = int(bad[0])
        top = float(f[i - 1]) if i > 0 else 0.0
        why = (f'from {f[i]:.0f} Hz the update would contract by less than '
               f'{LEARNING_CONTRACTION_MAX:g} a period (or diverge) for a plant within gain '
               f'+-{LEARNING_GAIN_TOLERANCE:.0%} and modes +-{LEARNING_MODE_TOLERANCE:.0%}')
    below = f <= top
    return LearningCutoff(top, why, float(worst[below].max()) if below.any() else 0.0)
