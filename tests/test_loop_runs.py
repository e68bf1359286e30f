"""A run of the loop built alone (``core.loop_runs``): what ``ControlLoop.start_prepared``
queues, from a prepared run, the settings, a run id, a start index and the present
reference."""

import dataclasses

import numpy as np
import pytest

from piezo_compensation.core import feedforward
from piezo_compensation.core.loop_runs import (
    TrajectorySpec,
    learning_run,
    plain_run,
    prepare_run,
)
from piezo_compensation.core.parameters import default_values, settings_from_values

SINE = TrajectorySpec('sine', duration_s=0.02, amplitude=10e-6, offset=37.5e-6,
                      frequency_hz=50.0)


def _settings(two_dof):
    v = default_values()
    v.update({'two_dof.enabled': two_dof})
    return settings_from_values(v)


def test_a_plain_run_starts_where_it_is_told_with_its_exact_preview():
    s = _settings(True)
    prepared = prepare_run(s, SINE)
    run = plain_run(prepared, s, run_id=7, start_k=123, reference_m=30e-6)
    assert (run.run_id, run.start_k, run.n_samples) == (7, 123, len(prepared.values))
    c = s.chain
    expected = feedforward.apply(s.two_dof_taps,
                                 np.asarray(prepared.values).clip(c.position_min_m,
                                                                  c.position_max_m),
                                 before_m=30e-6)
    np.testing.assert_allclose(run.ff, expected, rtol=0, atol=1e-15)
    assert plain_run(prepared, _settings(False), 1, 0, 0.0).ff is None


def test_a_decoupling_reference_without_the_2dof_feedforward_is_refused():
    s = _settings(False)
    prepared = dataclasses.replace(prepare_run(s, SINE),
                                   feedforward_reference_m=np.zeros(len(SINE.generate(
                                       s.chain.rate_hz))))
    with pytest.raises(ValueError, match='two_dof.enabled'):
        plain_run(prepared, s, 1, 0, 0.0)


def test_a_learning_run_fades_in_only_from_inside_the_span_and_needs_its_design():
    s = _settings(True)
    prepared = prepare_run(s, SINE, learn=True, periods=3)
    n = len(prepared.values)
    inside = learning_run(prepared, s, 2, 50, 37.5e-6, None)
    assert inside.learner.fade_from_m == 37.5e-6 and inside.n_samples == 3 * n
    assert inside.start_k == 50 and inside.learner.n == n
    assert learning_run(prepared, s, 2, 50, 0.0, None).learner.fade_from_m is None
    with pytest.raises(ValueError, match='learning design'):
        learning_run(dataclasses.replace(prepared, design=None), s, 2, 50, 0.0, None)
