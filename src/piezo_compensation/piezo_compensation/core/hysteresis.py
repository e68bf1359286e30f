"""Modified Prandtl-Ishlinskii model with one-sided play operators (paper eq. 1-3).

Used in the direct-inverse way: the model maps the desired displacement ``y`` [m] to the
piezo voltage ``v`` [V] (eq. 2), so no model inversion is ever computed.

Normalisation: ``x = y / position_scale_m`` (so thresholds are on [0, 1], eq. 3 with
``||y||_inf = 1``), ``v = voltage_scale_v * (p1 x^3 + p2 z + sum_i b_i F_{r_i}[z])`` with
``z = x + c2 x^2 + c3 x^3`` (``input_map`` = (c2, c3)). With the map (0, 0), the default,
z = x and this is the paper's eq. 2. A map other than that makes it a generalised P-I: the
play operators act on a memoryless map of the input, so the minor loops change width and
slope along the stroke where eq. 2 gives every minor loop the shape it has at mid-stroke.
Why the map is chosen by minor loops, not by the major loop's fit: docs/design.md §12.

State is explicit (one float per operator) so that sample-by-sample and whole-array
evaluation give identical numbers, and so that state can be saved and restored.
"""

from dataclasses import dataclass, field

import numpy as np
from numpy import float64, ndarray

MAP_MONOTONIC_TO = 1.5          # the input map must increase up to here (normalised input)


def input_map(x: ndarray, c: tuple[float, ...]) -> ndarray:
    """z = x + c2 x^2 + c3 x^3: what the play operators and the linear term see."""
    return np.asarray(x + c[0] * x * x + c[1] * x * x * x)


def _check_input_map(c: tuple[float, ...]) -> None:
    """ValueError unless ``c`` is (c2, c3), finite, and the map increases over the stroke."""
    if len(c) != 2 or not all(np.isfinite(c)):
        raise ValueError('hysteresis.input_map must be two finite numbers (c2, c3)')
    x = np.linspace(0.0, MAP_MONOTONIC_TO, 601)
    if np.any(1.0 + 2.0 * c[0] * x + 3.0 * c[1] * x * x <= 0.0):
        raise ValueError(f'hysteresis.input_map ({c[0]:g}, {c[1]:g}) must increase over the '
                         f'normalised stroke 0..{MAP_MONOTONIC_TO:g}')


def default_thresholds(n_operators: int = 10) -> list[float]:
    """Eq. 3 on the normalised input: r_i = i/n, i = 0 .. n-1."""
    return [i / n_operators for i in range(n_operators)]


def dense_thresholds(n_operators: int = 16, top: float = 0.9) -> list[float]:
    """r_i = top (i / (n-1))^2: thresholds dense where minor loops are small.

    Why: a play operator of threshold r only makes loops wider than r; with eq. 3's
    spacing of 0.1 (7.5 um on a 75 um stroke) a 5 um scan meets none but F_0 and the
    model has no hysteresis to cancel there. Quadratic spacing puts six of sixteen
    thresholds at or below 0.1 (eq. 3: two) and keeps the widest at eq. 3's 0.9
    (docs/design.md §12)."""
    if n_operators < 2:
        raise ValueError('dense_thresholds needs at least 2 operators')
    return [top * (i / (n_operators - 1)) ** 2 for i in range(n_operators)]


@dataclass(frozen=True)
class HysteresisParams:
    """Coefficients of eq. 2 (dimensionless, on normalised input and output)."""

    p1: float = 0.0
    p2: float = 1.0
    weights: tuple[float, ...] = (0.0,) * 10
    thresholds: tuple[float, ...] = tuple(default_thresholds(10))
    position_scale_m: float = 75e-6
    voltage_scale_v: float = 150.0
    input_map: tuple[float, ...] = (0.0, 0.0)   # (c2, c3): z = x + c2 x^2 + c3 x^3; (0, 0): eq. 2

    def validated(self) -> 'HysteresisParams':
        """Return self, or raise ValueError saying what is wrong."""
        for name in ('p1', 'p2', 'position_scale_m', 'voltage_scale_v'):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f'hysteresis.{name} must be finite')
        if self.position_scale_m <= 0 or self.voltage_scale_v <= 0:
            raise ValueError('hysteresis scales must be > 0')
        if len(self.weights) != len(self.thresholds):
            raise ValueError(
                f'hysteresis.weights has {len(self.weights)} entries but '
                f'hysteresis.thresholds has {len(self.thresholds)}')
        if len(self.thresholds) == 0:
            raise ValueError('hysteresis.thresholds must not be empty')
        if not all(np.isfinite(self.weights)) or not all(np.isfinite(self.thresholds)):
            raise ValueError('hysteresis weights and thresholds must be finite')
        if self.thresholds[0] != 0.0:
            raise ValueError('hysteresis.thresholds must start at 0 (eq. 3)')
        if any(b <= a for a, b in zip(self.thresholds, self.thresholds[1:])):
            raise ValueError('hysteresis.thresholds must be strictly increasing')
        _check_input_map(self.input_map)
        return self

    @property
    def is_paper_model(self) -> bool:
        """Eq. 2 itself (no input map)."""
        return tuple(self.input_map) == (0.0, 0.0)


def monotonic_input_limit_m(params: HysteresisParams) -> float:
    """Largest |y| [m] up to which eq. 2 is increasing in y on every branch.

    Why: with p1 < 0 the cubic folds over (an identified model has p1 = -0.11, p2 = 1.16:
    at x = 1.87, 114 um for a 61 um scale); an input past the fold gives *less* voltage
    for more input, a positive feedback that winds the PI up until the output sits at
    0 V. On any branch the operators that move are those of the lowest thresholds (a play
    operator follows once the input has moved its threshold away from a reversal), so the
    slowest slope is 3 p1 x^2 + p2 + (the smallest sum of the first k weights, k = 0..n);
    the limit is where it reaches zero (inf if it never does).
    """
    order = np.argsort(params.thresholds)
    prefix = np.concatenate([[0.0], np.cumsum(np.asarray(params.weights, float)[order])])
    slope0 = params.p2 + float(prefix.min())
    if not params.is_paper_model:
        return _mapped_monotonic_limit_m(params, slope0)
    if params.p1 >= 0.0:
        return float('inf') if slope0 > 0.0 else 0.0
    if slope0 <= 0.0:
        return 0.0
    return float(np.sqrt(slope0 / (-3.0 * params.p1))) * params.position_scale_m


def _mapped_monotonic_limit_m(params: HysteresisParams, slope0: float) -> float:
    """``monotonic_input_limit_m`` with an input map: the slowest slope is 3 p1 x^2 +
    z'(x) slope0, found on a fine grid (no closed form) up to ``MAP_MONOTONIC_TO``, where
    the map is known to increase."""
    c2, c3 = params.input_map
    x = np.linspace(0.0, MAP_MONOTONIC_TO, 15001)
    slope = 3.0 * params.p1 * x * x + (1.0 + 2.0 * c2 * x + 3.0 * c3 * x * x) * slope0
    bad = np.flatnonzero(slope <= 0.0)
    top = MAP_MONOTONIC_TO if not len(bad) else float(x[bad[0] - 1]) if bad[0] > 0 else 0.0
    return top * params.position_scale_m


def play_operators_batch(x: ndarray, thresholds: list[float],
                         state: list[float] | list[float64] | None = None
                         ) -> tuple[ndarray, ndarray]:
    """One-sided play operators F_r[x] over a whole array (Fig. 3).

    ``F_r[x](k) = max(x(k) - r, min(x(k), F_r[x](k-1)))``: the output lags a rising
    input by r and follows a falling one. ``state`` holds F_r[x](k-1) per operator
    (default 0: a stage that starts retracted). Returns (outputs [len(x), n], final state).

    Why not the recursion sample by sample: after one step every output sits in
    [x - r, x], so while x does not fall the recursion is max(x(k) - r, F(k-1)) and while
    it does not rise min(x(k), F(k-1)): on a monotone run the output is the run's first
    value clipped by x - r (rising) or x (falling), one vectorised operation per run.
    Identification records (triangles, minor loops) have a few hundred runs in 10^5
    samples; a noisy input with runs of a sample or two keeps the sample loop. The
    same max / min on the same operands as the recursion: equal to it bit for bit.
    """
    x = np.asarray(x, dtype=float)
    r = np.asarray(thresholds, dtype=float)
    z = np.zeros(len(r)) if state is None else np.array(state, dtype=float)
    out = np.empty((len(x), len(r)))
    if not len(x):
        return out, z
    z = np.maximum(x[0] - r, np.minimum(x[0], z))     # the step that brings z into [x - r, x]
    out[0] = z
    starts = _monotone_run_starts(x)
    if len(starts) > len(x) // 8 or bool((r < 0.0).any()):
        for k in range(1, len(x)):                    # sequential in time, across operators
            z = np.maximum(x[k] - r, np.minimum(x[k], z))
            out[k] = z
        return out, z
    for a, b in zip(starts, np.append(starts[1:], len(x))):
        seg = x[a:b, None]
        out[a:b] = np.maximum(seg - r, z) if x[b - 1] >= x[a - 1] else np.minimum(seg, z)
        z = out[b - 1]
    return out, z.copy()


def _monotone_run_starts(x: ndarray) -> ndarray:
    """Indices k >= 1 where a run of x that does not change direction starts (the first
    step's direction, then each reversal; a flat step belongs to the run it is in)."""
    d = np.sign(np.diff(x))
    nz = np.flatnonzero(d)
    if not len(nz):
        return np.array([1])
    # the direction each step belongs to: the last non-zero one before it (the first
    # non-zero for the leading flat steps)
    idx = np.maximum.accumulate(np.where(d != 0, np.arange(len(d)), 0))
    idx[:nz[0]] = nz[0]
    direction = d[idx]
    return np.concatenate([[1], 1 + np.flatnonzero(direction[1:] != direction[:-1]) + 1])


@dataclass
class ModifiedPrandtlIshlinskii:
    """Streaming evaluator of eq. 2 with caller-visible state (like lfilter's zi/zf)."""

    params: HysteresisParams
    state: list[float] = field(default_factory=list)   # empty: all operators at 0

    def __post_init__(self) -> None:
        self.params.validated()
        self._load(self.params)
        if not self.state:
            self.state = [0.0] * len(self._r)

    def _load(self, params: HysteresisParams) -> None:
        # Plain Python floats: the per-sample path must not call numpy on scalars.
        self._r = [float(r) for r in params.thresholds]
        self._b = [float(b) for b in params.weights]
        self._p1 = float(params.p1)
        self._p2 = float(params.p2)
        self._inv_pos = 1.0 / float(params.position_scale_m)
        self._vscale = float(params.voltage_scale_v)
        self._c2, self._c3 = (float(c) for c in params.input_map)

    def set_params(self, params: HysteresisParams) -> None:
        """Take new coefficients at a sample boundary; operator states are kept."""
        params.validated()
        if len(params.thresholds) != len(self._r):
            self.state = [0.0] * len(params.thresholds)
        self.params = params
        self._load(params)

    def step(self, y_m: float) -> float:
        """One sample: desired displacement [m] -> voltage [V]."""
        x = y_m * self._inv_pos
        x2 = x * x
        u = x + self._c2 * x2 + self._c3 * x2 * x        # the operators' input (z above)
        z = self.state
        acc = self._p1 * x2 * x + self._p2 * u
        for i, r in enumerate(self._r):
            zi = z[i]
            lo = u - r
            if zi > u:
                zi = u
            if zi < lo:
                zi = lo
            z[i] = zi
            acc += self._b[i] * zi
        return self._vscale * acc

    def evaluate(self, y_m: ndarray, state: list[float64] | None = None
                 ) -> tuple[ndarray, list[float64]]:
        """Whole array; returns (voltages [V], final state). Does not touch self.state."""
        x = np.asarray(y_m, dtype=float) * self._inv_pos
        u = input_map(x, (self._c2, self._c3))
        ops, zf = play_operators_batch(u, self._r, self.state if state is None else state)
        v = self._vscale * (self._p1 * x ** 3 + self._p2 * u + ops @ np.asarray(self._b))
        return v, list(zf)

    def reset(self) -> None:
        self.state = [0.0] * len(self._r)
