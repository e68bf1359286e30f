"""The identification and design of ``identify_stage``, offline: on the simulated plant of
one axis, without ROS, in seconds (the benchmarks and the stage-of-axes experiments).

The same steps as through the graph (``stage_identification``): open-loop triangles ->
``fit_inverse`` (the inverse P-I), white noise on the compensated plant ->
``identify_vibration``, then ``design_controller`` for the rate (the best feedback or the
paper's PI + notch) with the 2-DOF inverse on. The graph's run and this one step the same
ControlLoop and plant in the same order, so their numbers differ only where the graph's
runs start from another state.
"""

import contextlib
import dataclasses
import io
import json
import os
from typing import Any

import numpy as np
import yaml

from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
from piezo_compensation.core.identification import (
    GeneralisedFit,
    InverseFit,
    fit_generalised,
    fit_inverse,
)
from piezo_compensation.core.parameters import (
    default_values,
    hysteresis_values,
    settings_from_values,
)
from piezo_compensation.core.vibration_id import identify_vibration
from piezo_compensation.tools import design_controller
from piezo_compensation.tools.param_files import read_parameter_file
from piezo_sim.offline import OfflineStage
from piezo_sim.plant import PiezoStagePlant, PlantParams

from . import stage_identification as sid


def offline_stage(values: dict[str, Any], plant: PlantParams) -> OfflineStage:
    """A fresh plant and loop, 10 ms at rest first (as a graph's run starts)."""
    st = OfflineStage(PiezoStagePlant(plant), ControlLoop(settings_from_values(values)))
    st.run(int(0.01 * plant.rate_hz))
    return st


def identify_hysteresis_offline(plant: PlantParams, model: str = 'modified_pi'
                                ) -> tuple[InverseFit, dict[str, Any]]:
    """The open-loop identification record on ``plant`` and the fit: ``modified_pi`` (the
    paper's eq. 2 on the triangles), or ``generalised`` (the triangles, then minor loops:
    the input map chosen on one set, ``identification.choose_input_map``, and validated on
    the other). Returns the fit and its figures (``minor_loop_validation_pct``: the
    held-out minor loops' error for the chosen model and for eq. 2 on the same record)."""
    rate_hz = plant.rate_hz
    v = {**default_values(), 'rate_hz': rate_hz, 'feedback.enabled': False}
    major = sid.voltage_triangles(rate_hz, 5.0, sid.HYSTERESIS_PEAKS_V)
    sel, sel_loops = sid.minor_loops(rate_hz, float(major[-1]), *sid.MINOR_SELECT_V)
    val, val_loops = sid.minor_loops(rate_hz, float(sel[-1]), *sid.MINOR_VALIDATE_V)
    # one sample more at the end: y pairs v_k with y_{k+1}, so the last loop needs it
    volts = major if model == 'modified_pi' else np.concatenate([major, sel, val, val[-1:]])
    rec = offline_stage(v, plant).run_trajectory(
        TrajectorySpec('table', samples=tuple(volts.tolist()), open_loop_voltage=True))
    y, u = rec.measured_m[1:], rec.voltage_v[:-1]          # v_k acts from sample k + 1
    n_major = len(major) - 1
    if model == 'modified_pi':
        return fit_inverse(y, u, 'lsq', 10), {}
    if model != 'generalised':
        raise ValueError(f"unknown hysteresis model '{model}' (modified_pi, generalised)")
    # u[j] is the voltage table's sample j: the minor loops start at len(major) in it
    shift = len(major) + len(sel)
    g = fit_generalised(y, u, n_major,
                        [dataclasses.replace(lp, start=lp.start + len(major)) for lp in sel_loops],
                        shift, [dataclasses.replace(lp, start=lp.start + shift)
                                for lp in val_loops])
    return g.fit, generalised_report(g)


def generalised_report(g: GeneralisedFit) -> dict[str, Any]:
    """The figures of a generalised fit, as the reports give them."""
    return {'input_map': list(g.fit.params.input_map),
            'minor_loop_selection_pct': g.selection_pct,
            'minor_loop_validation_pct': g.validation_pct,
            'sigma_h_pct': {'generalised': g.fit.sigma_h_pct,
                            'modified_pi': g.paper.sigma_h_pct}}


def identify_axis(plant: PlantParams, folder: str, feedback: str = 'best',
                  name: str = 'axis', model: str = 'modified_pi'
                  ) -> tuple[dict[str, Any], dict[str, Any]]:
    """(parameter values to run with, design JSON) for the plant ``plant``, as
    identify_stage finds them through the graph; files go to ``folder`` under ``name``.
    ``model``: the hysteresis model (``identify_hysteresis_offline``)."""
    rate_hz = plant.rate_hz
    v = {**default_values(), 'rate_hz': rate_hz}
    fit, hysteresis_report = identify_hysteresis_offline(plant, model)
    v.update(hysteresis_values(fit.params))
    st = offline_stage({**v, 'feedback.enabled': False, 'notch.enabled': False}, plant)
    rec = st.run_trajectory(TrajectorySpec('noise', offset=30e-6, amplitude=1e-6,
                                           frequency_hz=sid.noise_band_hz(rate_hz),
                                           duration_s=3.0, seed=7))
    order, band = sid.default_order(rate_hz), sid.fit_band_hz(rate_hz)
    vib = identify_vibration(rec.reference_m, rec.measured_m, rate_hz, order, order, band)
    model_path = os.path.join(folder, f'{name}_model_{rate_hz:g}.yaml')
    with open(model_path, 'w') as f:
        yaml.safe_dump(dataclasses.replace(vib.model, valid_max_hz=band).to_dict(), f)
    out = os.path.join(folder, f'{name}_design_{rate_hz:g}.yaml')
    text = io.StringIO()
    cut, stop = sid.ff_band_hz(rate_hz)
    with contextlib.redirect_stdout(text):
        design_controller.main(['--model', model_path, '--out', out, '--rate-hz', repr(rate_hz),
                                '--ff-cutoff-hz', repr(cut), '--ff-stop-hz', repr(stop),
                                '--feedback', feedback, '--json'])
    v.update(read_parameter_file(out))
    v['two_dof.enabled'] = True
    return v, {**json.loads(text.getvalue()), 'vibration_fit_error_pct': vib.fit_error_pct,
               'sigma_h_pct': fit.sigma_h_pct, 'hysteresis': hysteresis_report}
