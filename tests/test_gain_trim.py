"""The gain trim: the estimator on made-up signals (gain, holds, clamps, freezing, bounds,
state as a value), and on the offline plant with its gain 10 % off, first sight after other
motion."""

import dataclasses
import math

import numpy as np
import pytest

from piezo_compensation.core import feedforward as ffm
from piezo_compensation.core import metrics
from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
from piezo_compensation.core.gain_trim import GAIN_MAX, GainTrim, GainTrimParams
from piezo_compensation.core.identification import fit_inverse
from piezo_compensation.core.models import paper_model
from piezo_compensation.core.parameters import (
    default_values,
    hysteresis_values,
    settings_from_values,
)
from piezo_sim.offline import OfflineStage
from piezo_sim.plant import PiezoStagePlant, PlantParams

RATE = 10000.0


def _feed(trim, gain, seconds, amplitude_m=10e-6, f_hz=9.0, clamp_top_m=math.inf,
          creep_m_per_s=0.0):
    """A sine command; the 'stage' moves ``gain`` times it one sample later, plus a slow
    creep ramp and an offset (not gain), its output clamped at ``clamp_top_m``."""
    n = int(seconds * RATE)
    t = np.arange(n) / RATE
    u = 30e-6 + amplitude_m * np.sin(2 * np.pi * f_hz * t)
    last_u, clamped = u[0], False
    def stage_m(command_m, k):
        return gain * command_m + 2e-6 + creep_m_per_s * t[k]

    for k in range(n):
        trim.update(last_u, min(stage_m(last_u, k), clamp_top_m), clamped)
        clamped = stage_m(u[k], k) > clamp_top_m
        last_u = u[k]


def test_it_reads_the_stage_gain_through_creep_and_offset():
    trim = GainTrim(GainTrimParams(True, 0.5), RATE)
    _feed(trim, 1.1, 3.0, creep_m_per_s=1e-6)
    assert trim.gain == pytest.approx(1.1, abs=0.002)
    assert trim.inverse_gain == pytest.approx(1 / trim.gain)


def test_a_hold_teaches_it_nothing():
    trim = GainTrim(GainTrimParams(True, 0.5), RATE)
    _feed(trim, 1.2, 2.0, amplitude_m=0.0, creep_m_per_s=2e-6)
    assert trim.gain == 1.0 and trim.excitation_m < 1e-6


def test_clamped_samples_are_left_out():
    """The stage stopped at its top for part of each period: what it did there is not gain."""
    trim = GainTrim(GainTrimParams(True, 0.5), RATE)
    _feed(trim, 1.1, 8.0, clamp_top_m=42e-6, f_hz=1.0)
    assert trim.gain == pytest.approx(1.1, abs=0.01)
    # and without the flag the clamp is read as a lower gain
    blind = GainTrim(GainTrimParams(True, 0.5), RATE)
    n = int(8.0 * RATE)
    u = 30e-6 + 10e-6 * np.sin(2 * np.pi * 1.0 * np.arange(n) / RATE)
    for k in range(1, n):
        blind.update(u[k - 1], min(1.1 * u[k - 1] + 2e-6, 42e-6), False)
    assert blind.gain < 1.08


def test_frozen_it_holds_then_follows_again():
    trim = GainTrim(GainTrimParams(True, 0.5), RATE)
    _feed(trim, 1.1, 2.0)
    trim.frozen = True
    _feed(trim, 0.9, 2.0)
    assert trim.gain == pytest.approx(1.1, abs=0.003)
    trim.frozen = False
    _feed(trim, 0.9, 3.0)
    assert trim.gain == pytest.approx(0.9, abs=0.003)


def test_the_estimate_stays_within_its_bounds():
    trim = GainTrim(GainTrimParams(True, 0.5), RATE)
    _feed(trim, 2.0, 2.0)
    assert trim.gain == GAIN_MAX


def test_its_state_is_a_value():
    a = GainTrim(GainTrimParams(True, 0.5), RATE)
    _feed(a, 1.05, 0.7)
    b = GainTrim(GainTrimParams(True, 0.5), RATE)
    b.restore(a.state())
    _feed(a, 1.05, 0.3)
    _feed(b, 1.05, 0.3)
    assert a.state() == b.state()


@pytest.mark.parametrize('bad', [0.0, -1.0, math.nan, 1e9])
def test_a_bad_time_constant_is_refused(bad):
    v = {**default_values(), 'gain_trim.enabled': True, 'gain_trim.time_constant_s': bad}
    with pytest.raises(ValueError, match='gain_trim.time_constant_s'):
        settings_from_values(v)


# ---------------------------------------------------------------- on the offline plant
@pytest.fixture(scope='module')
def values():
    """PI + notch + 2-DOF at 10 kHz, the hysteresis fitted to the plant's own triangles
    (as identify_stage does, over the whole stroke)."""
    base = {**default_values(), 'rate_hz': RATE}
    n = int(RATE / 5.0)
    ph = np.arange(n) / n
    volts = np.concatenate([p * np.where(ph < 0.5, 2 * ph, 2 - 2 * ph)
                            for p in (148.0, 113.8, 79.7, 45.5)])
    rec = OfflineStage(PiezoStagePlant(PlantParams(rate_hz=RATE)), ControlLoop(
        settings_from_values(base))).run_trajectory(
            TrajectorySpec('table', samples=tuple(volts.tolist()), open_loop_voltage=True))
    fit = fit_inverse(rec.measured_m[1:], rec.voltage_v[:-1], 'lsq', 10)
    taps = ffm.design_inverse_fir(paper_model(), RATE, preview_samples=60, cutoff_hz=1000.0,
                                  stop_hz=1500.0).taps
    return {**base, **hysteresis_values(fit.params), 'pi.kp': 0.2, 'pi.ki': 1200.0,
            'notch.enabled': True, 'notch.f0_hz': 1878.0, 'notch.zeta1': 0.0426,
            'two_dof.enabled': True, 'two_dof.fir_taps': list(taps)}


def _first_sight(values, gain, trim):
    """e_rms [%] of a 50 Hz, 50 um sine seen once, after a second of other motion (a 7 Hz,
    30 um sine), and the trim's estimate at the end."""
    plant = dataclasses.replace(PlantParams(rate_hz=RATE), vibration_gain_scale=gain)
    st = OfflineStage(PiezoStagePlant(plant), ControlLoop(settings_from_values(
        {**values, 'gain_trim.enabled': trim})))
    st.run(200)
    st.run_trajectory(TrajectorySpec('sine', amplitude=15e-6, offset=37.5e-6,
                                     frequency_hz=7.0, duration_s=1.0))
    rec = st.run_trajectory(TrajectorySpec('sine', amplitude=25e-6, offset=37.5e-6,
                                           frequency_hz=50.0, duration_s=0.04))
    assert not rec.fault.any() and rec.voltage_v.max() < 150.0
    i0 = len(rec.reference_m) // 5
    return metrics.e_rms_pct(rec.measured_m[i0:], rec.reference_m[i0:]), st.loop.gain_trim


def test_with_the_gain_10_percent_off_first_sight_stays_near_nominal(values):
    """Measured: nominal 0.30 % (trim off) / 0.32 % (on, reading 1.04: the 10-operator fit's
    own gain on this motion); gain +10 %: 1.08 % off, 0.40 % on; -10 %: 0.95 % / 0.30 %."""
    nominal, off = _first_sight(values, 1.0, False)
    assert math.isnan(off)
    with_trim, g_nominal = _first_sight(values, 1.0, True)
    assert with_trim < 1.25 * nominal
    for gain in (1.1, 0.9):
        untrimmed, _ = _first_sight(values, gain, False)
        trimmed, g = _first_sight(values, gain, True)
        assert untrimmed > 2.5 * nominal, (gain, untrimmed, nominal)
        assert trimmed < 1.6 * nominal, (gain, trimmed, nominal)
        assert g / g_nominal == pytest.approx(gain, abs=0.015)


def test_a_learning_run_freezes_it(values):
    plant = dataclasses.replace(PlantParams(rate_hz=RATE), vibration_gain_scale=1.1)
    loop = ControlLoop(settings_from_values({**values, 'gain_trim.enabled': True}))
    st = OfflineStage(PiezoStagePlant(plant), loop)
    st.run(200)
    st.run_trajectory(TrajectorySpec('sine', amplitude=15e-6, offset=37.5e-6,
                                     frequency_hz=7.0, duration_s=0.5))
    before = loop.gain_trim
    spec = TrajectorySpec('sine', amplitude=20e-6, offset=37.5e-6, frequency_hz=20.0)
    st.run_trajectory(spec, learn=True, periods=10)
    assert loop.gain_trim == before
    assert st.learning_reports[-1].erms_pct < 0.3 * st.learning_reports[1].erms_pct
    st.run_trajectory(TrajectorySpec('sine', amplitude=15e-6, offset=37.5e-6,
                                     frequency_hz=7.0, duration_s=0.5))
    assert loop.gain_trim != before          # a plain run again: it follows the stage
