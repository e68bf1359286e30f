"""Direct-inverse identification of the modified P-I model (paper §3.2).

The fit is of *voltage as a function of displacement* (the inverse hysteresis), so the
identified model cascades straight before the plant. With the thresholds fixed (eq. 3) the
model is linear in theta = (p1, p2, b_0 .. b_{n-1}), so bounded linear least squares finds
the exact optimum; PSO (as in the paper) minimises the same cost for comparison.

Bounds the physics needs: the actuator's loops turn counter-clockwise in the (v, y) plane,
so the inverse loops (y, v) turn clockwise. A one-sided play operator with positive weight
makes counter-clockwise loops; the inverse therefore needs b_i <= 0 for every r_i > 0.
b_0 multiplies F_0[x] = x, the same regressor as p2; it is fixed to 0 to keep the
problem well posed (its effect is carried by p2).

The generalised model (``HysteresisParams.input_map``, on ``dense_thresholds``) is linear
in theta for a fixed map, so ``fit_inverse`` fits it the same way, to the major loop and
the selection minor loops together; ``choose_input_map`` picks the map (a grid, then
Nelder-Mead from its best) by how each fit holds the selection loops, and
``fit_generalised`` judges the result on held-out minor loops no fit or choice saw
(docs/design.md §12).
"""

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy import ndarray
from scipy.optimize import lsq_linear, minimize
from scipy.signal import savgol_filter

from . import metrics, pso
from .hysteresis import (
    HysteresisParams,
    ModifiedPrandtlIshlinskii,
    default_thresholds,
    dense_thresholds,
    input_map,
    monotonic_input_limit_m,
    play_operators_batch,
)

# The maps choose_input_map tries: c2 and c3 of z = x + c2 x^2 + c3 x^3 (those that do not
# increase over the stroke are left out)
INPUT_MAP_GRID = tuple((c2, c3) for c2 in (-0.6, -0.4, -0.2, 0.0)
                       for c3 in (-0.15, 0.0, 0.15, 0.3))
MAP_REFINE_EVALUATIONS = 30      # Nelder-Mead fits after the grid (each ~0.2 s at 20 kHz)
MAP_REFINE_STEP = 0.01           # and the map's resolution it stops at
GENERALISED_OPERATORS = 16       # the generalised model's operators (dense_thresholds)
# Weight of the minor loops' shapes against the major loop in the generalised fit
# (``fit_inverse``'s ``shape_loops``): 0.25 / 0.35 / 0.5 / 1 gave held-out minor loops of
# 0.67 / 0.62 / 0.59 / 0.63 % on the simulated stage, 0.5 the best on the stages of other
# hysteresis too (docs/design.md §12)
SHAPE_WEIGHT = 0.5
# A map whose fit folds over (``monotonic_input_limit_m``) below this times the record's
# top is refused: the chain clamps its input short of the fold, so a scan at the top of
# the stroke would be cut (a fit folding at 0.96 of its record read 35 % on a 5 um scan
# at 67.5 um). Creep at the triangles' top reversal pulls the fits towards it.
FOLD_MARGIN = 1.1


@dataclass
class InverseFit:
    params: HysteresisParams
    method: str
    sigma_h_pct: float
    e_maxh_pct: float
    fit_s: float
    predicted_v: np.ndarray


def regressors(y_m: ndarray, thresholds: list[float], position_scale_m: float,
               input_map_c: tuple[Any, ...] = (0.0, 0.0)) -> ndarray:
    """Matrix Phi with v / voltage_scale = Phi @ theta (columns x^3, z, F_r0..F_rn-1[z],
    z = the input map of x; z = x for the paper's model)."""
    x = np.asarray(y_m, float) / position_scale_m
    z = input_map(x, input_map_c)
    ops, _ = play_operators_batch(z, thresholds)
    return np.column_stack([x ** 3, z, ops])


def _bounds(n_ops: int, thresholds: list[float], coeff_limit: float) -> tuple[ndarray, ndarray]:
    lo = np.full(n_ops + 2, -coeff_limit)
    hi = np.full(n_ops + 2, coeff_limit)
    for i, r in enumerate(thresholds):
        if r > 0:
            hi[2 + i] = 0.0                     # clockwise inverse loops
        else:
            lo[2 + i] = hi[2 + i] = 0.0         # b_0 collinear with p2
    lo[1], hi[1] = 0.0, 2.0 * coeff_limit        # voltage rises with displacement
    return lo, hi


def _result(theta: ndarray, thresholds: list[float], pos_scale: float, v_scale: float, v: ndarray,
            phi: ndarray, method: str, fit_s: float, input_map_c: tuple[Any, ...]) -> InverseFit:
    params = HysteresisParams(
        p1=float(theta[0]), p2=float(theta[1]),
        weights=tuple(float(b) for b in theta[2:]), thresholds=tuple(thresholds),
        position_scale_m=pos_scale, voltage_scale_v=v_scale,
        input_map=tuple(float(c) for c in input_map_c))
    v_pred = v_scale * (phi @ theta)
    return InverseFit(params, method, metrics.sigma_h_pct(v, v_pred),
                      metrics.e_maxh_pct(v, v_pred), fit_s, v_pred)


def _with_fixed(lo: ndarray, hi: ndarray, free_values: ndarray) -> ndarray:
    """The whole theta: ``free_values`` where lo < hi, the bound where they are equal
    (b_0, collinear with p2, fixed at 0)."""
    theta = np.where(lo < hi, 0.0, lo)
    theta[lo < hi] = free_values
    return theta


def _lsq(phi: ndarray, target: ndarray, lo: ndarray, hi: ndarray) -> ndarray:
    """theta by bounded least squares."""
    free = lo < hi
    return _with_fixed(lo, hi, lsq_linear(phi[:, free], target,
                                          bounds=(lo[free], hi[free]), method='bvls').x)


def _pso_fit(phi: ndarray, target: ndarray, lo: ndarray, hi: ndarray,
             seed: int, pso_options: Mapping[str, Any] | None) -> ndarray:
    """theta by PSO (the paper's method): least squares of phi theta - target within the
    bounds."""
    free = lo < hi

    def cost(particles: ndarray) -> ndarray:
        full = np.zeros((particles.shape[0], len(lo)))
        full[:, free] = particles
        res = phi @ full.T - target[:, None]
        return np.asarray(np.einsum('ij,ij->j', res, res))

    opts = dict(n_particles=80, iterations=2000, patience=300, seed=seed)
    opts.update(pso_options or {})
    return _with_fixed(lo, hi, pso.minimise(cost, lo[free], hi[free], **opts).x)


def _record(y_m: ndarray, v_v: ndarray, n_operators: int) -> tuple[ndarray, ndarray]:
    """(y, v) as float arrays; ValueError unless they can be fitted."""
    y, v = np.asarray(y_m, float), np.asarray(v_v, float)
    if y.shape != v.shape or y.ndim != 1 or len(y) < n_operators + 3:
        raise ValueError('y and v must be 1-D arrays of equal length > n_operators + 2')
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(v))):
        raise ValueError('identification data contain NaN or inf')
    if np.ptp(y) == 0.0 or np.ptp(v) == 0.0:
        # else lstsq fails on 0 / 0 with "SVD did not converge" (a loop that faulted and
        # held its safe voltage gives such a record: a noise-free simulated sensor once)
        raise ValueError(f'identification record does not move (y spans {np.ptp(y):g} m, '
                         f'v {np.ptp(v):g} V): did the stage fault, or its amplifier stay off?')
    return y, v


def fit_inverse(y_m: ndarray, v_v: ndarray, method: str = 'lsq', n_operators: int = 10,
                position_scale_m: float | None = None, voltage_scale_v: float = 150.0,
                seed: int = 0, coeff_limit: float = 1.0,
                pso_options: Mapping[str, Any] | None = None,
                input_map_c: tuple[Any, ...] = (0.0, 0.0), fit_samples: int | None = None,
                thresholds: Sequence[float] | None = None,
                shape_loops: Sequence['MinorLoop'] = (),
                shape_weight: float = SHAPE_WEIGHT) -> InverseFit:
    """Fit eq. 2 (with ``input_map_c``, the generalised model of that map) to a record of
    displacement y [m] and applied voltage v [V]: to its first ``fit_samples`` (default
    all; ``predicted_v`` covers the whole record, the figures the fitted part) and, lsq
    only, the shapes of the minor ``shape_loops`` anywhere in it (``_shape_rows``).
    ``thresholds`` default to eq. 3's for ``n_operators``; ``position_scale_m`` to max(y)
    (eq. 3: ||y_h||_inf = 1). Bounds: |p1| <= coeff_limit, 0 <= p2 <= 2 coeff_limit,
    -coeff_limit <= b_i <= 0 (wide margins with voltage_scale_v the stroke voltage)."""
    thr = default_thresholds(n_operators) if thresholds is None else [float(r) for r in thresholds]
    n_operators = len(thr)
    y, v = _record(y_m, v_v, n_operators)
    n_fit = len(y) if fit_samples is None else int(fit_samples)
    pos_scale = float(position_scale_m or np.max(np.abs(y[:n_fit])))
    t0 = time.perf_counter()
    phi_all = regressors(y, thr, pos_scale, input_map_c)
    phi, target = phi_all[:n_fit], v[:n_fit] / voltage_scale_v
    lo, hi = _bounds(n_operators, thr, coeff_limit)
    if method == 'lsq':
        a, b = _shape_rows(phi, target, phi_all, v / voltage_scale_v, shape_loops,
                           shape_weight, voltage_scale_v)
        theta = _lsq(a, b, lo, hi)
    elif shape_loops:
        raise ValueError('shape_loops need the lsq method')
    elif method == 'pso':
        theta = _pso_fit(phi, target, lo, hi, seed, pso_options)
    else:
        raise ValueError(f"unknown method '{method}' (lsq or pso)")
    fit_s = time.perf_counter() - t0
    fit = _result(theta, thr, pos_scale, voltage_scale_v, v[:n_fit], phi, method,
                  fit_s, input_map_c)
    if n_fit < len(y):
        fit.predicted_v = voltage_scale_v * (phi_all @ theta)
    return fit


def _shape_rows(phi: ndarray, target: ndarray, phi_all: ndarray, target_all: ndarray,
                loops: Sequence['MinorLoop'], weight: float, v_scale: float
                ) -> tuple[ndarray, ndarray]:
    """The least-squares system of ``fit_inverse``: the first samples (``phi``,
    ``target``) as they are, then each of ``loops`` with its mean left out, scaled by its
    span and by ``weight`` times the root of the first samples' count over the loops'
    (so that ``weight`` = 1 gives the loops together the first samples' say).

    Why: minor loops are a few percent of a record's samples and tenths of its span, so
    a plain fit is the major loop's, and its slopes inside small loops are what is left;
    weighed by their span the loops pull the fit towards what ``minor_loop_error_pct``
    judges and a scan's first sight needs (docs/design.md §12)."""
    if not loops or weight == 0.0:
        return phi, target
    span = float(np.ptp(target)) or 1.0
    rows, rhs = [phi / span], [target / span]
    for lp in loops:
        s = slice(lp.start, lp.start + lp.n)
        w = weight * np.sqrt(len(phi) / (len(loops) * lp.n)) * v_scale / lp.span_v
        rows.append((phi_all[s] - phi_all[s].mean(axis=0)) * w)
        rhs.append((target_all[s] - target_all[s].mean()) * w)
    return np.vstack(rows), np.concatenate(rhs)


@dataclass(frozen=True)
class MinorLoop:
    """One steady minor loop of a record: samples ``start`` .. ``start + n`` (one period),
    its voltage span [V]."""

    start: int
    n: int
    span_v: float


def minor_loop_error_pct(predicted_v: ndarray, v_v: ndarray, loops: list[MinorLoop]
                         ) -> float:
    """How a model predicts the minor loops of a record (``predicted_v``: its voltages for
    the record's displacement, evaluated in order from its start): the rms over ``loops``
    of each loop's voltage prediction error with its mean left out, in % of its span.

    Why the mean is left out: over a minor loop the creep and the loop's offset move the
    voltage the model predicts as a whole, which the feedback's integrator takes away; what
    a scan's first sight owes to the model is the loop's slope and shape."""
    vp, v = np.asarray(predicted_v, float), np.asarray(v_v, float)
    errs = [np.std(vp[lp.start:lp.start + lp.n] - v[lp.start:lp.start + lp.n]) / lp.span_v
            for lp in loops]
    return 100.0 * float(np.sqrt(np.mean(np.square(errs))))


@dataclass
class MapChoice:
    """``choose_input_map``'s pick, with every map's minor-loop error [%]."""

    fit: InverseFit
    minor_loop_error_pct: float
    tried: dict[tuple[float, ...], float]


class _MapSearch:
    """Each map's fit and its minor-loop error, once per map (Nelder-Mead revisits)."""

    def __init__(self, y: ndarray, v: ndarray, n_fit: int, loops: list[MinorLoop],
                 thresholds: list[float], shape_weight: float) -> None:
        self.y, self.v, self.n_fit, self.loops, self.thresholds = y, v, n_fit, loops, thresholds
        self.shape_weight = shape_weight
        self.tried: dict[tuple[float, ...], float] = {}
        self.fits: dict[tuple[float, ...], InverseFit] = {}

    def error(self, c: Sequence[float]) -> float:
        key = tuple(round(float(x), 6) for x in c)
        if key not in self.tried:
            try:
                HysteresisParams(input_map=key).validated()
            except ValueError:
                return float('inf')       # a map that does not increase over the stroke
            fit = fit_inverse(self.y, self.v, 'lsq', input_map_c=key, fit_samples=self.n_fit,
                              thresholds=self.thresholds, shape_loops=self.loops,
                              shape_weight=self.shape_weight)
            if monotonic_input_limit_m(fit.params) < FOLD_MARGIN * fit.params.position_scale_m:
                return float('inf')       # folds over inside the stroke it was fitted to
            self.tried[key] = minor_loop_error_pct(fit.predicted_v, self.v, self.loops)
            self.fits[key] = fit
        return self.tried[key]

    def best(self) -> tuple[float, ...]:
        return min(self.tried, key=self.tried.__getitem__)


def choose_input_map(y_m: ndarray, v_v: ndarray, n_fit: int, loops: list[MinorLoop],
                     thresholds: Sequence[float] | None = None,
                     grid: tuple[Any, ...] = INPUT_MAP_GRID,
                     refine_evaluations: int = MAP_REFINE_EVALUATIONS,
                     shape_weight: float = SHAPE_WEIGHT) -> MapChoice:
    """The generalised model, fitted to the record's first ``n_fit`` samples and the
    shapes of the minor ``loops`` (weighed by ``shape_weight``, 0: the first samples alone;
    ``fit_inverse``'s ``shape_loops``), whose map holds those loops best
    (``minor_loop_error_pct``, the whole record evaluated in order so that each loop meets
    the operator state the record left): every map of ``grid``, then Nelder-Mead from the
    best of them. ``thresholds``: the operators' (default ``dense_thresholds``). The
    paper's model, map (0, 0), is on the grid: it is kept when no map does better.

    Why a search and not one fit: with the map free the model is no longer linear in its
    coefficients; for a fixed map it is, so the map (two numbers) is searched and every
    candidate fitted exactly by least squares. Why the loops judge and not the residual:
    the residual is dominated by the major loop, which ranks maps differently from the
    small loops a scan runs on (docs/design.md §12)."""
    thr = dense_thresholds(GENERALISED_OPERATORS) if thresholds is None else list(thresholds)
    search = _MapSearch(np.asarray(y_m, float), np.asarray(v_v, float), n_fit, loops, thr,
                        shape_weight)
    for c in grid:
        search.error(c)
    if not search.tried:
        raise ValueError('no input map of the grid could be fitted')
    if refine_evaluations > 0:
        start = np.asarray(search.best(), float)
        minimize(search.error, start, method='Nelder-Mead',
                 options={'maxfev': refine_evaluations, 'xatol': MAP_REFINE_STEP,
                          'fatol': 1e-4, 'initial_simplex': start + np.array(
                              [[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]])})
    best = search.best()
    return MapChoice(search.fits[best], search.tried[best], search.tried)


def smoothed_displacement(y_m: ndarray, loop_samples: int) -> ndarray:
    """The measured displacement with its sensor noise smoothed out: a quadratic
    Savitzky-Golay filter (zero phase) over 1 % of a minor loop's period, at least 5 samples.

    Why: the noise reverses the measured displacement every few samples (30 000 runs in a
    146 000-sample record at 20 kHz), so the play operators take the sample loop, 0.23 s a
    map the search tries; smoothed, 113 runs and the monotone-run path: the search 10.4 ->
    2.0 s, the same map, the held-out loops 0.657 -> 0.660 %. The filter takes out 3.0 nm
    rms on the simulated stage's 3 nm noise, so it removes the noise and not the loops.
    The chain inverts the setpoint, which has no noise, so fitting on a noise-free input
    is also closer to its use."""
    window = max(5, 2 * (int(loop_samples) // 200) + 1)
    y = np.asarray(y_m, float)
    return y if len(y) <= window else np.asarray(savgol_filter(y, window, 2))


@dataclass
class GeneralisedFit:
    """``fit_generalised``'s result: the chosen model fitted to the major loop and the
    selection loops, how it and the paper's eq. 2 predict the held-out minor loops [%], the
    error on the selection loops [%] of the map chosen, eq. 2's fit (to the major loop, as
    the paper fits it) for comparison. Both fits' sigma_h are over the major loop."""

    fit: InverseFit
    paper: InverseFit
    selection_pct: float
    validation_pct: dict[str, Any]


def fit_generalised(y_m: ndarray, v_v: ndarray, n_major: int, select: list[MinorLoop],
                    validate_from: int, validate: list[MinorLoop],
                    n_operators: int = GENERALISED_OPERATORS) -> GeneralisedFit:
    """The generalised model from one open-loop record: its first ``n_major`` samples the
    major loop (the triangles), then minor loops up to ``validate_from``; the model (on
    ``dense_thresholds(n_operators)``) is fitted to the major loop and the shapes of the
    ``select`` loops, and its map chosen by those loops (``choose_input_map``); ``validate``
    (from ``validate_from`` on, seen by no fit and no choice) say how well it and eq. 2
    (10 operators on the triangles, the paper's fit) predict loops they were not fitted
    to. Loop indices are into the record (y_m, v_v paired: v_k with the displacement it
    caused)."""
    y, v = np.asarray(y_m, float), np.asarray(v_v, float)
    if not n_major < validate_from <= len(y) or any(
            lp.start < n_major or lp.start + lp.n > validate_from for lp in select) or any(
            lp.start < validate_from or lp.start + lp.n > len(y) for lp in validate):
        raise ValueError(f'minor loops outside their part of the {len(y)}-sample record '
                         f'(major loop 0..{n_major}, selection ..{validate_from}, validation '
                         'after)')
    thr = dense_thresholds(n_operators)
    ys = smoothed_displacement(y, min(lp.n for lp in (*select, *validate)))
    chosen = choose_input_map(ys[:validate_from], v[:validate_from], n_major, select, thr)
    # the chosen fit (its figures over the major loop) predicting the whole record, in
    # order, for the held-out loops
    new = dataclasses.replace(chosen.fit, predicted_v=ModifiedPrandtlIshlinskii(
        chosen.fit.params).evaluate(ys)[0])
    paper = fit_inverse(y, v, 'lsq', 10, fit_samples=n_major)      # as the paper fits it
    return GeneralisedFit(new, paper, chosen.minor_loop_error_pct, {
        'generalised': minor_loop_error_pct(new.predicted_v, v, validate),
        'modified_pi': minor_loop_error_pct(paper.predicted_v, v, validate)})
