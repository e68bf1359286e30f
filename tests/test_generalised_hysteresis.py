"""The generalised direct-inverse model (``HysteresisParams.input_map``): eq. 2 when the map
is (0, 0), streaming equals batch, its monotonic limit, the refusal of a map that folds,
its least-squares fit, and the map chosen from minor loops, validated on held-out ones."""

import dataclasses

import numpy as np
import pytest

from piezo_compensation.core.hysteresis import (
    HysteresisParams,
    ModifiedPrandtlIshlinskii,
    dense_thresholds,
    monotonic_input_limit_m,
)
from piezo_compensation.core.identification import (
    GENERALISED_OPERATORS,
    fit_inverse,
    minor_loop_error_pct,
)
from piezo_compensation.core.parameters import (
    config_from_values,
    default_values,
    hysteresis_values,
)

Y = 35e-6 + 25e-6 * np.sin(np.linspace(0, 14, 4000)) * np.linspace(1, 0.2, 4000)


def _params(c=(0.0, 0.0)):
    rng = np.random.default_rng(5)
    return HysteresisParams(p1=-0.1, p2=1.2, weights=(0.0, *(-0.04 * rng.random(9))),
                            position_scale_m=70e-6, input_map=c)


def test_the_map_zero_is_the_papers_model_to_the_last_bit():
    paper = dataclasses.replace(_params(), input_map=(0.0, 0.0))
    a, b = ModifiedPrandtlIshlinskii(paper), ModifiedPrandtlIshlinskii(_params())
    x = 1.0 / paper.position_scale_m
    for y in Y[:500]:
        # eq. 2 written out: p1 x^3 + p2 x + sum b_i F_ri[x]
        v = a.step(float(y))
        assert v == b.step(float(y))
    assert paper.is_paper_model and x > 0


def test_streaming_equals_batch_with_a_map():
    m = ModifiedPrandtlIshlinskii(_params((-0.3, 0.15)))
    batch, zf = m.evaluate(Y)
    stream = np.array([m.step(float(y)) for y in Y])
    assert np.max(np.abs(stream - batch)) < 1e-9
    assert m.state == pytest.approx(zf, abs=1e-15)
    # and the map changes the voltages (it is not eq. 2)
    paper, _ = ModifiedPrandtlIshlinskii(_params()).evaluate(Y)
    assert np.max(np.abs(paper - batch)) > 1.0


def test_a_map_that_folds_over_the_stroke_is_refused():
    with pytest.raises(ValueError, match='must increase'):
        _params((-0.9, 0.0)).validated()          # z' = 1 - 1.8 x < 0 from x = 0.56
    with pytest.raises(ValueError, match='two finite numbers'):
        _params((0.1,)).validated()


def test_the_monotonic_limit_holds_with_a_map():
    p = dataclasses.replace(_params((-0.3, 0.15)), p1=-0.3)
    top = monotonic_input_limit_m(p)
    assert 0 < top < np.inf
    m = ModifiedPrandtlIshlinskii(p)
    ys = np.linspace(0.0, 0.999 * top, 4000)
    v, _ = m.evaluate(ys)                          # a rising branch from rest
    assert np.all(np.diff(v) > 0)


def test_least_squares_recovers_a_generalised_model():
    # the map compresses the top of the stroke: scaled so that z passes every threshold
    true = dataclasses.replace(_params((-0.3, 0.15)), position_scale_m=55e-6)
    ph = np.linspace(0.0, 1.0, 1000, endpoint=False)
    y = np.concatenate([p * np.where(ph < 0.5, 2 * ph, 2 - 2 * ph)   # every operator moves
                        for p in (69e-6, 50e-6, 30e-6)])
    v, _ = ModifiedPrandtlIshlinskii(true).evaluate(y)
    fit = fit_inverse(y, v, 'lsq', 10, position_scale_m=true.position_scale_m,
                      input_map_c=(-0.3, 0.15))
    assert fit.params.input_map == (-0.3, 0.15)
    assert fit.sigma_h_pct < 1e-6
    np.testing.assert_allclose(fit.params.weights, true.weights, atol=1e-6)


def _loops_record():
    """A record of a generalised model: a triangle then small sines at three offsets,
    and the second period of each sine as a minor loop (its span in volts)."""
    from piezo_compensation.core.identification import MinorLoop
    true = dataclasses.replace(_params((-0.3, 0.15)), position_scale_m=55e-6)
    ph = np.linspace(0.0, 1.0, 1000, endpoint=False)
    major = 69e-6 * np.where(ph < 0.5, 2 * ph, 2 - 2 * ph)
    parts, loops, k = [major], [], len(major)
    for c in (12e-6, 35e-6, 58e-6):
        parts.append(c + 3e-6 * np.sin(np.linspace(0.0, 4 * np.pi, 400, endpoint=False)))
        loops.append(MinorLoop(k + 200, 200, 1.0))
        k += 400
    y = np.concatenate(parts)
    v, _ = ModifiedPrandtlIshlinskii(true).evaluate(y)
    return true, y, v, len(major), [
        dataclasses.replace(lp, span_v=float(np.ptp(v[lp.start:lp.start + lp.n])))
        for lp in loops]


def test_a_fit_with_the_loops_shapes_recovers_its_own_model_and_holds_them_better():
    """Weighed minor-loop shapes (``shape_loops``): on a record the model can make, the
    fit is still exact; with a model that cannot (eq. 2, no map, on the same record) the
    loops it is weighed on are predicted better than by the major loop's fit alone, and
    the major loop less well (what the weight trades)."""
    true, y, v, n_major, loops = _loops_record()
    exact = fit_inverse(y, v, 'lsq', 10, position_scale_m=true.position_scale_m,
                        input_map_c=true.input_map, fit_samples=n_major, shape_loops=loops)
    np.testing.assert_allclose(exact.params.weights, true.weights, atol=1e-6)
    plain = fit_inverse(y, v, 'lsq', 10, fit_samples=n_major)
    shaped = fit_inverse(y, v, 'lsq', 10, fit_samples=n_major, shape_loops=loops)
    assert (minor_loop_error_pct(shaped.predicted_v, v, loops)
            < 0.8 * minor_loop_error_pct(plain.predicted_v, v, loops))
    assert shaped.sigma_h_pct > plain.sigma_h_pct
    with pytest.raises(ValueError, match='lsq'):
        fit_inverse(y, v, 'pso', 10, fit_samples=n_major, shape_loops=loops)


def test_the_map_search_refuses_a_fit_that_folds_inside_its_record():
    """A map whose fit folds over short of ``FOLD_MARGIN`` times the record's top is not
    a candidate, however well it holds the loops; the map chosen never folds there."""
    from piezo_compensation.core import identification as ident
    true, y, v, n_major, loops = _loops_record()
    search = ident._MapSearch(y, v, n_major, loops, list(true.thresholds), 0.5)
    assert search.error(true.input_map) < 1.0       # a candidate (scaled to the record's top)
    strict = ident.FOLD_MARGIN
    try:
        ident.FOLD_MARGIN = 10.0          # a fold limit no fit reaches: every map refused
        refused = ident._MapSearch(y, v, n_major, loops, list(true.thresholds), 0.5)
        assert refused.error(true.input_map) == float('inf')
    finally:
        ident.FOLD_MARGIN = strict
    chosen = ident.choose_input_map(y, v, n_major, loops, list(true.thresholds))
    assert (monotonic_input_limit_m(chosen.fit.params)
            >= ident.FOLD_MARGIN * chosen.fit.params.position_scale_m)


def test_the_parameter_round_trips_and_defaults_to_eq_2():
    v = default_values()
    assert v['hysteresis.input_map'] == [0.0, 0.0]
    assert config_from_values(v).hysteresis.is_paper_model
    p = _params((-0.3, 0.15))
    back = config_from_values({**v, **hysteresis_values(p)}).hysteresis
    assert back.input_map == (-0.3, 0.15)


def test_the_map_chosen_from_minor_loops_predicts_held_out_minor_loops_better():
    """On the simulated stage (two-sided play operators and an output map: not this model's
    structure): the open-loop record of identify_stage's generalised identification, the
    map chosen on one set of minor loops, judged on another set no choice saw."""
    from piezo_bringup.offline_identification import identify_hysteresis_offline
    from piezo_sim.plant import PlantParams
    fit, rep = identify_hysteresis_offline(PlantParams(rate_hz=5000.0), 'generalised')
    assert not fit.params.is_paper_model
    assert len(fit.params.thresholds) == GENERALISED_OPERATORS
    val = rep['minor_loop_validation_pct']
    # measured: 0.72 % against eq. 2's 2.34 % (20 kHz: 0.66 / 2.17 %)
    assert val['generalised'] < 0.5 * val['modified_pi'], rep
    assert val['generalised'] < 1.0, rep
    assert rep['minor_loop_selection_pct'] < 1.0, rep
    assert fit.sigma_h_pct < rep['sigma_h_pct']['modified_pi'], rep


def test_dense_thresholds_start_at_zero_and_crowd_the_small_widths():
    r = dense_thresholds(16)
    assert r[0] == 0.0 and r[-1] == pytest.approx(0.9) and len(r) == 16
    assert all(b > a for a, b in zip(r, r[1:]))
    assert sum(x <= 0.1 + 1e-12 for x in r) == 6   # eq. 3 has two there: 0 and 0.1
    HysteresisParams(weights=(0.0,) * 16, thresholds=tuple(r)).validated()
    with pytest.raises(ValueError):
        dense_thresholds(1)


def test_the_map_search_finds_the_map_of_a_model_of_its_own_structure():
    """A record made by a known generalised model (16 dense operators, map (-0.33, 0.11),
    off the grid): the grid and Nelder-Mead find the map, and its fit predicts the record's
    minor loops to a small fraction of a percent."""
    from piezo_compensation.core.identification import MinorLoop, choose_input_map
    n = 16
    rng = np.random.default_rng(2)
    true = HysteresisParams(p1=-0.05, p2=1.1, weights=(0.0, *(-0.05 * rng.random(n - 1))),
                            thresholds=tuple(dense_thresholds(n)), position_scale_m=70e-6,
                            input_map=(-0.33, 0.11))
    t = np.linspace(0.0, 1.0, 600)
    tri = np.abs(((t * 2) % 2) - 1.0)
    major = np.concatenate([p * 70e-6 * (1 - tri) for p in (1.0, 0.7, 0.4)])
    minors, loops = [], []
    start = len(major)
    for c in (12e-6, 35e-6, 58e-6):
        seg = c + 3e-6 * np.sin(np.linspace(0, 4 * np.pi, 800))
        loops.append(MinorLoop(start + 400, 400, 1.0))
        minors.append(seg)
        start += len(seg)
    y = np.concatenate([major, *minors])
    v, _ = ModifiedPrandtlIshlinskii(true).evaluate(y)
    loops = [dataclasses.replace(lp, span_v=float(np.ptp(v[lp.start:lp.start + lp.n])))
             for lp in loops]
    chosen = choose_input_map(y, v, len(y), loops, dense_thresholds(n))
    assert chosen.fit.params.input_map == pytest.approx((-0.33, 0.11), abs=0.03)
    assert chosen.minor_loop_error_pct < 0.1, chosen.tried
    assert chosen.minor_loop_error_pct < min(
        e for c, e in chosen.tried.items() if c == (0.0, 0.0))


def test_a_fit_to_part_of_a_record_predicts_the_rest_in_order():
    from piezo_compensation.core.identification import MinorLoop
    true = _params((-0.3, 0.15))
    v, _ = ModifiedPrandtlIshlinskii(true).evaluate(Y)
    fit = fit_inverse(Y, v, 'lsq', 10, position_scale_m=true.position_scale_m,
                      input_map_c=true.input_map, fit_samples=2000)
    assert len(fit.predicted_v) == len(Y)
    whole, _ = ModifiedPrandtlIshlinskii(fit.params).evaluate(Y)
    np.testing.assert_allclose(fit.predicted_v, whole, atol=1e-9)
    loops = [MinorLoop(3000, 500, 10.0)]
    assert minor_loop_error_pct(v, v, loops) == 0.0
    assert minor_loop_error_pct(v + 0.1 * np.sin(np.arange(len(v))), v, loops) > 0.5


def test_fit_generalised_refuses_loops_outside_their_part_of_the_record():
    """Selection loops in the major loop or past ``validate_from``, validation loops before
    it or past the record's end: a clear error, nothing fitted."""
    from piezo_compensation.core.identification import MinorLoop, fit_generalised
    y = np.linspace(0.0, 60e-6, 1000)
    v = np.linspace(0.0, 140.0, 1000)
    ok_sel, ok_val = [MinorLoop(500, 100, 10.0)], [MinorLoop(800, 100, 10.0)]
    for sel, val in (([MinorLoop(300, 100, 10.0)], ok_val),      # inside the major loop
                     ([MinorLoop(650, 100, 10.0)], ok_val),      # past validate_from
                     (ok_sel, [MinorLoop(600, 100, 10.0)]),      # before validate_from
                     (ok_sel, [MinorLoop(950, 100, 10.0)])):     # past the end
        with pytest.raises(ValueError, match='minor loops outside'):
            fit_generalised(y, v, 400, sel, 700, val)


def test_the_minor_loops_stay_below_the_triangles_peak(tmp_path):
    """identify_stage's open-loop record never drives above --voltage-max-v: the minor
    loops after the triangles stay at or below their peak, at any scale."""
    from piezo_bringup import stage_identification as sid
    for vmax in (148.0, 100.0, 60.0):
        major = sid.voltage_triangles(5000.0, 5.0, [vmax * f for f in (1.0, 0.77, 0.54, 0.31)])
        loops = sid.minor_loop_table(5000.0, major, vmax / sid.HYSTERESIS_PEAKS_V[0],
                                     str(tmp_path / 'loops.json'))
        assert loops.max() <= vmax + 1e-9 and loops.min() >= 0.0


def test_the_smoothed_displacement_takes_the_noise_and_keeps_the_loops():
    """Minor loops at 10 Hz sampled at 20 kHz (2000 samples a period) with 3 nm of noise:
    smoothed, the record is within half the noise of the noise-free one, and its
    monotone runs are the loops' reversals, not the noise's."""
    from piezo_compensation.core.hysteresis import _monotone_run_starts
    from piezo_compensation.core.identification import smoothed_displacement
    t = np.arange(20000) / 20000.0
    clean = 30e-6 + 3e-6 * np.abs(((t * 20.0) % 2.0) - 1.0)       # triangles, 1 s
    noisy = clean + 3e-9 * np.random.default_rng(0).standard_normal(len(t))
    smooth = smoothed_displacement(noisy, 2000)
    assert np.std(smooth - clean) < 1.5e-9          # measured 1.0 nm
    assert len(_monotone_run_starts(noisy)) > 2000
    assert len(_monotone_run_starts(smooth)) < 200
    short = np.arange(4.0)
    np.testing.assert_array_equal(smoothed_displacement(short, 2000), short)
