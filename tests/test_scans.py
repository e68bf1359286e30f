"""Raster and Lissajous scans of a stage (``core.scans``) and the image a probe records from
a raster (``core.scan_image``): geometry, the linear part, refusals with a reason."""

import math

import numpy as np
import pytest

from piezo_compensation.core.scan_image import grating_height, image_error_pct, raster_image
from piezo_compensation.core.scans import (
    LissajousScan,
    RasterScan,
    check_slew,
    check_tables,
    rounded_triangle,
)

RATE = 20000.0


def _raster(**kw: object) -> RasterScan:
    base = dict(fast_axis='x', slow_axis='y', fast_span_m=30e-6, slow_span_m=20e-6,
                fast_centre_m=37.5e-6, slow_centre_m=30e-6, lines=10, line_rate_hz=50.0)
    return RasterScan(**{**base, **kw})  # type: ignore[arg-type]


def test_raster_covers_its_area_one_trace_and_retrace_per_period() -> None:
    r = _raster()
    t = r.generate(RATE)
    n = r.period_samples(RATE)
    assert n == 400 and len(t['x']) == len(t['y']) == 10 * n
    assert t['x'].min() == pytest.approx(22.5e-6) and t['x'].max() == pytest.approx(52.5e-6)
    # the slow axis steps into every line, the first one too (from a pitch below), each
    # step centred on the turnaround: the table starts half way up the first step and ends
    # part of the way into a step towards a line past the area
    mask = r.linear_mask(RATE)
    first_linear, last_linear = int(np.argmax(mask)), len(mask) - 1 - int(np.argmax(mask[::-1]))
    pitch = 20e-6 / 9
    assert t['y'][first_linear] == pytest.approx(20e-6)
    assert t['y'][last_linear] == pytest.approx(40e-6)
    assert t['y'][0] == pytest.approx(20e-6 - pitch / 2)
    assert 40e-6 < t['y'][-1] < 40e-6 + pitch / 2
    # one maximum of the fast axis per line pair, at its middle
    assert [int(np.argmax(t['x'][i * n:(i + 1) * n])) for i in range(10)] == [n // 2] * 10


def test_the_linear_part_is_linear_and_the_turnarounds_bounded() -> None:
    r = _raster(line_rate_hz=100.0, linear_fraction=0.8)
    x = r.generate(RATE)['x']
    m = r.linear_mask(RATE)
    d = np.diff(x)
    inside = m[1:] & m[:-1]
    speed = np.abs(d[inside])
    assert speed.max() - speed.min() < 1e-9 * speed.max()
    # the velocity reverses at constant acceleration: the second difference never exceeds it
    accel = np.abs(np.diff(d)).max()
    turn = 0.2 * (r.period_samples(RATE) / 2)
    assert accel == pytest.approx(2 * speed.max() / turn, rel=0.02)
    assert np.mean(m) == pytest.approx(0.8, abs=0.01)


def test_rounded_triangle_is_continuous_and_reaches_the_ends() -> None:
    ph = np.linspace(0.0, 1.0, 4001)
    u = rounded_triangle(ph, 0.3)
    assert u[0] == pytest.approx(-1.0) and u[2000] == pytest.approx(1.0)
    assert np.abs(np.diff(u)).max() < 0.01


def test_the_staircase_steps_only_inside_the_turnaround() -> None:
    r = _raster()
    t = r.generate(RATE)
    moving = np.abs(np.diff(t['y'], prepend=t['y'][0])) > 0
    assert not np.any(moving & r.linear_mask(RATE))
    levels = np.unique(np.round(t['y'][r.linear_mask(RATE)] * 1e12))
    assert len(levels) == 10


@pytest.mark.parametrize('shape', ['staircase', 'ramp'])
def test_the_slow_axis_is_its_period_on_a_ramp(shape: str) -> None:
    r = _raster(slow_shape=shape)
    y = r.generate(RATE)['y']
    one, drift = r.slow_period(RATE)
    n = r.period_samples(RATE)
    np.testing.assert_allclose(np.tile(one, 10) + drift * np.arange(10 * n), y, rtol=0,
                               atol=1e-15)


def test_ramp_climbs_through_its_span() -> None:
    y = _raster(slow_shape='ramp').generate(RATE)['y']
    assert np.all(np.diff(y) > 0)
    assert y[-1] == pytest.approx(40e-6, rel=1e-3)


@pytest.mark.parametrize('kw, words', [
    (dict(slow_axis='x'), 'must differ'),
    (dict(fast_shape='saw'), 'fast_shape'),
    (dict(slow_shape='zigzag'), 'slow_shape'),
    (dict(lines=0), 'lines'),
    (dict(line_rate_hz=-1.0), 'line_rate_hz'),
    (dict(fast_span_m=math.nan), 'fast_span_m'),
    (dict(line_rate_hz=33.0), 'even, whole number'),
    (dict(line_rate_hz=2000.0), '16 at least'),
    (dict(linear_fraction=1.0), 'linear_fraction'),
])
def test_bad_rasters_are_refused_with_the_reason(kw: dict, words: str) -> None:
    with pytest.raises(ValueError, match=words):
        _raster(**kw).generate(RATE)


def test_lissajous_period_is_the_common_one() -> None:
    s = LissajousScan(('x', 'y'), (30e-6, 20e-6), (37.5e-6, 30e-6), (50.0, 45.0), periods=3)
    assert s.common_period_s() == pytest.approx(0.2)
    t = s.generate(RATE)
    n = s.period_samples(RATE)
    assert n == 4000 and len(t['x']) == 3 * n
    np.testing.assert_allclose(t['x'][:n], t['x'][n:2 * n])
    assert np.ptp(t['y']) == pytest.approx(20e-6, rel=1e-3)
    with pytest.raises(ValueError, match='two different axes'):
        LissajousScan(('x', 'x'), (1e-6, 1e-6), (0.0, 0.0), (1.0, 2.0)).generate(RATE)
    with pytest.raises(ValueError, match='1 mHz'):
        LissajousScan(('x', 'y'), (1e-6, 1e-6), (0.0, 0.0), (1.0, math.pi)).generate(RATE)


def test_tables_of_another_length_or_axis_are_refused() -> None:
    assert check_tables({'x': [1e-6, 2e-6], 'y': [0.0, 1e-6]}, ('x', 'y')) == 2
    with pytest.raises(ValueError, match='different lengths: x 2, y 3'):
        check_tables({'x': [1e-6, 2e-6], 'y': [0.0, 1e-6, 2e-6]}, ('x', 'y'))
    with pytest.raises(ValueError, match="unknown axis 'z'"):
        check_tables({'z': [0.0]}, ('x', 'y'))
    with pytest.raises(ValueError, match='finite'):
        check_tables({'x': [math.nan]}, ('x', 'y'))


def test_a_scan_beyond_the_slew_limit_is_refused_naming_a_rate_that_fits() -> None:
    r = _raster(line_rate_hz=1000.0, lines=2)
    x = r.generate(RATE)['x']
    check_slew('x', _raster(lines=2).generate(RATE)['x'], RATE, 2e6, 2e5, 50.0)   # fits
    with pytest.raises(ValueError, match=r'axis x: .* beyond limits.slew_rate_v_per_s .* '
                                         r'at most (\d+\.?\d*) Hz fits') as err:
        check_slew('x', x, RATE, 2e6, 2e4, 1000.0)
    fits = float(str(err.value).split('at most ')[1].split(' Hz')[0])
    check_slew('x', _raster(line_rate_hz=RATE / (2 * round(RATE / fits / 2) + 2), lines=2)
               .generate(RATE)['x'], RATE, 2e6, 2e4, fits)


def test_the_image_read_at_the_commanded_positions_is_the_grating() -> None:
    r = _raster(fast_span_m=30e-6, slow_span_m=30e-6, lines=40)
    t = r.generate(RATE)
    ideal = raster_image(r, RATE, t, pixels=60)
    assert ideal.shape == (40, 60) and np.isfinite(ideal).all()
    assert 0.15 < np.mean(ideal) < 0.35            # a quarter of the area is pits
    shifted = raster_image(r, RATE, {'x': t['x'] + 0.75e-6, 'y': t['y']}, pixels=60)
    assert image_error_pct(ideal, ideal) == 0.0
    # a quarter pitch off along x: a quarter of every pit's and plateau's width is wrong
    assert 15.0 < image_error_pct(shifted, ideal) < 35.0
    assert grating_height(np.array([0.1e-6, 2e-6]), np.array([0.1e-6, 0.1e-6])).tolist() == \
        [1.0, 0.0]
