"""The image a scanning probe records from a raster: a synthetic sample read where the stage
really was, put on the pixel grid where the scan meant it to be (no rclpy, no scipy).

Why: a tracking error of 0.3 % is a number; the same error as a bent or sheared calibration
grating is what a microscope user sees. ``grating_height`` is a square-pit calibration
grating (pits of half the pitch in both directions, like the 3 um gratings AFM users
calibrate with); ``raster_image`` bins the samples of each trace's linear part by their
commanded fast-axis position into ``pixels`` columns, one image row per line, and averages
the heights read at the given positions. Read at the commanded positions the image is the
ideal one; read at the stage's true positions it shows what the tracking error does.
"""

from collections.abc import Mapping

import numpy as np
from numpy import ndarray

from .scans import RasterScan


def grating_height(x_m: ndarray, y_m: ndarray, pitch_m: float = 3e-6) -> ndarray:
    """1 inside a pit, 0 on the plateau: pits of pitch/2 x pitch/2 on a ``pitch_m`` grid."""
    fx = np.mod(np.asarray(x_m, float) / pitch_m, 1.0)
    fy = np.mod(np.asarray(y_m, float) / pitch_m, 1.0)
    return ((fx < 0.5) & (fy < 0.5)).astype(float)


def raster_image(scan: RasterScan, rate_hz: float, read_at_m: Mapping[str, ndarray],
                 pixels: int = 100, pitch_m: float = 3e-6) -> ndarray:
    """Heights read at ``read_at_m`` (per axis, one value per sample of the scan), as an
    image of ``scan.lines`` rows (traces) by ``pixels`` columns of the commanded fast
    position; a pixel no sample fell in is NaN."""
    commanded = scan.generate(rate_hz)
    fast = commanded[scan.fast_axis]
    keep = scan.linear_mask(rate_hz) & scan.trace_mask(rate_hz)
    n = len(fast)
    for a, v in read_at_m.items():
        if len(v) != n:
            raise ValueError(f'axis {a}: {len(v)} positions for a scan of {n} samples')
    # the grating's two directions along the fast and the slow axis (it is the same both ways)
    h = grating_height(read_at_m[scan.fast_axis], read_at_m[scan.slow_axis], pitch_m)
    lo = scan.fast_centre_m - 0.5 * scan.fast_span_m * scan.linear_fraction
    width = scan.fast_span_m * scan.linear_fraction
    col = np.clip(((fast - lo) / width * pixels).astype(int), 0, pixels - 1)
    row = np.arange(n) // scan.period_samples(rate_hz)
    sums = np.zeros((scan.lines, pixels))
    counts = np.zeros((scan.lines, pixels))
    np.add.at(sums, (row[keep], col[keep]), h[keep])
    np.add.at(counts, (row[keep], col[keep]), 1.0)
    with np.errstate(invalid='ignore', divide='ignore'):
        return np.where(counts > 0, sums / counts, np.nan)


def image_error_pct(image: ndarray, ideal: ndarray) -> float:
    """Share of pixels whose height differs from the ideal image's by more than half [%]:
    the pixels the tracking error put on the wrong side of a pit's edge."""
    ok = np.isfinite(image) & np.isfinite(ideal)
    if not ok.any():
        return float('nan')
    return 100.0 * float(np.mean(np.abs(image[ok] - ideal[ok]) > 0.5))
