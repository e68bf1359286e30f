"""Particle swarm optimisation within box bounds, seeded and reproducible.

Written by hand because scipy has no PSO and the paper identifies eq. 2 with one [41, 47];
we need it only to compare honestly with the exact least-squares fit on the same data.
Standard global-best PSO with constriction coefficients (Clerc & Kennedy 2002).
"""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy import ndarray


@dataclass
class PsoResult:
    x: np.ndarray
    cost: float
    iterations: int
    evaluations: int


def minimise(cost_batch: Callable[[ndarray], ndarray], lower: ndarray, upper: ndarray,
             n_particles: int = 60, iterations: int = 400, seed: int = 0, tolerance: float = 1e-12,
             patience: int = 60) -> PsoResult:
    """Minimise ``cost_batch(X) -> costs`` (X: [particles, dims]) within [lower, upper].

    Stops after ``iterations`` or when the best cost has improved by less than
    ``tolerance`` (relative) for ``patience`` iterations.
    """
    rng = np.random.default_rng(seed)
    lo = np.asarray(lower, dtype=float)
    hi = np.asarray(upper, dtype=float)
    span = hi - lo
    chi, c1, c2 = 0.7298, 1.49618, 1.49618
    x = lo + rng.random((n_particles, len(lo))) * span
    v = (rng.random(x.shape) - 0.5) * span * 0.2
    cost = cost_batch(x)
    best_x, best_cost = x.copy(), cost.copy()
    g = int(np.argmin(best_cost))
    evaluations = n_particles
    stall = 0
    it = 0
    for it in range(1, iterations + 1):  # noqa: B007 - it is returned
        r1, r2 = rng.random(x.shape), rng.random(x.shape)
        v = chi * (v + c1 * r1 * (best_x - x) + c2 * r2 * (best_x[g] - x))
        v = np.clip(v, -span, span)
        x = np.clip(x + v, lo, hi)
        cost = cost_batch(x)
        evaluations += n_particles
        better = cost < best_cost
        best_x[better], best_cost[better] = x[better], cost[better]
        g_new = int(np.argmin(best_cost))
        old = best_cost[g]
        if best_cost[g_new] < old - tolerance * max(abs(old), 1e-300):
            stall = 0
        else:
            stall += 1
        g = g_new
        if stall >= patience:
            break
    return PsoResult(best_x[g].copy(), float(best_cost[g]), it, evaluations)
