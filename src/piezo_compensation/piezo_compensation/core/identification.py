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
"""

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy import ndarray
from scipy.optimize import lsq_linear

from . import metrics, pso
from .hysteresis import HysteresisParams, default_thresholds, play_operators_batch


@dataclass
class InverseFit:
    params: HysteresisParams
    method: str
    sigma_h_pct: float
    e_maxh_pct: float
    fit_s: float
    predicted_v: np.ndarray


def regressors(y_m: ndarray, thresholds: list[float], position_scale_m: float) -> ndarray:
    """Matrix Phi with v / voltage_scale = Phi @ theta (columns x^3, x, F_r0..F_rn-1)."""
    x = np.asarray(y_m, float) / position_scale_m
    ops, _ = play_operators_batch(x, thresholds)
    return np.column_stack([x ** 3, x, ops])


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
            phi: ndarray, method: str, fit_s: float) -> InverseFit:
    params = HysteresisParams(
        p1=float(theta[0]), p2=float(theta[1]),
        weights=tuple(float(b) for b in theta[2:]), thresholds=tuple(thresholds),
        position_scale_m=pos_scale, voltage_scale_v=v_scale)
    v_pred = v_scale * (phi @ theta)
    return InverseFit(params, method, metrics.sigma_h_pct(v, v_pred),
                      metrics.e_maxh_pct(v, v_pred), fit_s, v_pred)


def _pso_fit(phi: ndarray, target: ndarray, lo: ndarray, hi: ndarray, free: ndarray,
             seed: int, pso_options: Mapping[str, Any] | None) -> ndarray:
    """The free coefficients by PSO (the paper's method): least squares of phi theta -
    target within the bounds."""
    def cost(particles: ndarray) -> ndarray:
        full = np.zeros((particles.shape[0], len(lo)))
        full[:, free] = particles
        res = phi @ full.T - target[:, None]
        return np.einsum('ij,ij->j', res, res)

    opts = dict(n_particles=80, iterations=2000, patience=300, seed=seed)
    opts.update(pso_options or {})
    return pso.minimise(cost, lo[free], hi[free], **opts).x


def fit_inverse(y_m: ndarray, v_v: ndarray, method: str = 'lsq', n_operators: int = 10,
                position_scale_m: float | None = None, voltage_scale_v: float = 150.0,
                seed: int = 0, coeff_limit: float = 1.0,
                pso_options: Mapping[str, Any] | None = None) -> InverseFit:
    """Fit eq. 2 to a record of displacement y [m] and applied voltage v [V].

    ``position_scale_m`` defaults to max(y) (eq. 3: ||y_h||_inf normalised to 1).
    Bounds (both methods): |p1| <= coeff_limit, 0 <= p2 <= 2 coeff_limit,
    -coeff_limit <= b_i <= 0; with voltage_scale_v the stroke voltage these hold wide margins.
    """
    y = np.asarray(y_m, float)
    v = np.asarray(v_v, float)
    if y.shape != v.shape or y.ndim != 1 or len(y) < n_operators + 3:
        raise ValueError('y and v must be 1-D arrays of equal length > n_operators + 2')
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(v))):
        raise ValueError('identification data contain NaN or inf')
    pos_scale = float(position_scale_m or np.max(np.abs(y)))
    thresholds = default_thresholds(n_operators)
    t0 = time.perf_counter()
    phi = regressors(y, thresholds, pos_scale)
    target = v / voltage_scale_v
    lo, hi = _bounds(n_operators, thresholds, coeff_limit)
    free = lo < hi                                   # b_0 is fixed at 0
    theta = np.zeros(len(lo))
    if method == 'lsq':
        theta[free] = lsq_linear(phi[:, free], target, bounds=(lo[free], hi[free]),
                                 method='bvls').x
    elif method == 'pso':
        theta[free] = _pso_fit(phi, target, lo, hi, free, seed, pso_options)
    else:
        raise ValueError(f"unknown method '{method}' (lsq or pso)")
    fit_s = time.perf_counter() - t0
    return _result(theta, thresholds, pos_scale, voltage_scale_v, v, phi, method, fit_s)
