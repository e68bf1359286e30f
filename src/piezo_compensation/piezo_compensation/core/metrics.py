"""Error figures exactly as the paper defines them (eq. 4, 5, 6, 12) and step metrics.

All percentages are of the range of the desired (or applied) signal.
"""

import numpy as np
from numpy import ndarray


def _range(x: ndarray) -> float:
    r = float(np.max(x) - np.min(x))
    if not r > 0:
        raise ValueError('the reference has zero range; percentages are undefined')
    return r


def e_rms_pct(y: ndarray, y_d: ndarray, range_m: float | None = None) -> float:
    """Eq. 12: RMS tracking error over the range of the desired signal [%]; ``range_m``
    given, over that range instead (a part of a trajectory, in % of the whole one's)."""
    y, y_d = np.asarray(y, float), np.asarray(y_d, float)
    return 100.0 * float(np.sqrt(np.mean((y - y_d) ** 2))) / (range_m or _range(y_d))


def e_mhe_pct(y: ndarray, y_d: ndarray) -> float:
    """Eq. 6 as docs/design.md §7 defines it: max |y - y_d| over the range of y_d [%]."""
    y, y_d = np.asarray(y, float), np.asarray(y_d, float)
    return 100.0 * float(np.max(np.abs(y - y_d))) / _range(y_d)


def sigma_h_pct(v: ndarray, v_pred: ndarray) -> float:
    """Eq. 4: standard deviation of the voltage prediction error over the voltage range."""
    v, v_pred = np.asarray(v, float), np.asarray(v_pred, float)
    return 100.0 * float(np.sqrt(np.sum((v - v_pred) ** 2) / (len(v) - 1))) / _range(v)


def e_maxh_pct(v: ndarray, v_pred: ndarray) -> float:
    """Eq. 5: maximum voltage prediction error over the voltage range [%].

    The paper prints max(v - v_p); we take the magnitude, the reading that cannot hide a
    large negative error.
    """
    v, v_pred = np.asarray(v, float), np.asarray(v_pred, float)
    return 100.0 * float(np.max(np.abs(v - v_pred))) / _range(v)


def rise_time_s(t: ndarray, y: ndarray, y0: float, y1: float) -> float:
    """10-90 % rise time of a step from y0 to y1 (NaN if never reached)."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    frac = (y - y0) / (y1 - y0)
    i10 = np.flatnonzero(frac >= 0.1)
    i90 = np.flatnonzero(frac >= 0.9)
    if len(i10) == 0 or len(i90) == 0:
        return float('nan')
    return float(t[i90[0]] - t[i10[0]])


def settling_time_s(t: ndarray, y: ndarray, y0: float, y1: float, band: float = 0.05
                    ) -> float:
    """Time from the step (t[0]) until y stays within band*|y1-y0| of y1 (NaN if never)."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    outside = np.flatnonzero(np.abs(y - y1) > band * abs(y1 - y0))
    if len(outside) == 0:
        return 0.0
    if outside[-1] == len(y) - 1:
        return float('nan')
    return float(t[outside[-1] + 1] - t[0])


def steady_state_error_pct(y_tail: ndarray, y1: float, y0: float) -> float:
    """Mean error over the end of a step, in % of the step size."""
    return 100.0 * abs(float(np.mean(y_tail)) - y1) / abs(y1 - y0)
