"""The main job's two-axis part: a simulated XY stage identified axis by axis with its
cross-coupling, then rasters and a Lissajous scan, the scans as images (offline).

Offline, in lockstep timing: the stage's plant (``piezo_sim.stage_plant``) and its
controller (``core.stage_loop.StageLoop``, one ``ControlLoop`` per axis on one sample index)
stepped in the graph's order, without ROS. For one axis the project holds the graph to the
offline run to 1e-9 (``tests/test_graph_lockstep.py``); a graph of several axes in one
lockstep loop is not built yet, so these figures are the offline ones and the report says so
(``raster.run_through``).

Steps:
1. every axis identified and designed as ``identify_stage`` does (``offline_identification``:
   open-loop triangles, white noise, ``design_controller --feedback best``);
2. the coupling: each axis' white-noise run (open loop through its inverse P-I) with the
   others held, every sensor recorded (``core.coupling.identify``: the static matrix and a
   frequency response per pair), held against the simulated matrix;
3. rasters of ``SPAN_M`` square, ``LINES`` lines, the fast axis at ``LINE_RATES_HZ`` (one
   trace and one retrace a period) for the open loop (the nominal linear map), the paper's
   chain (inverse P-I + notch + PI), the best first-sight loop (2-DOF, best feedback) without
   and with the decoupling (static; dynamic too), and learned with the static decoupling
   (both axes learn per line pair, the slow one its line step on the ramp of one pitch a
   period; the first periods play the best first-sight loop, decoupled);
4. the slow axis' error from coupling: its measured motion minus that of the same run on the
   same stage with the coupling set to zero (the same noise, the same everything else);
5. a Lissajous scan at first sight and learned, both decoupled;
6. the images: a 3 um calibration grating read at the stage's true positions beside the
   same read at the commanded ones.

    python -m piezo_bringup.stage_scans --out results [--stage-file xy_stage_sim.yaml]
"""

import argparse
import dataclasses
import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from piezo_compensation.core.control_loop import ControlLoop
from piezo_compensation.core.coupling import CouplingModel, identify
from piezo_compensation.core.parameters import settings_from_values
from piezo_compensation.core.scan_image import image_error_pct, raster_image
from piezo_compensation.core.scans import LissajousScan, RasterScan
from piezo_compensation.core.stage_loop import StageLoop, StageRun
from piezo_compensation.core.trajectories import generate
from piezo_compensation.tools.param_files import read_parameter_file
from piezo_sim.offline import OfflineRecord, OfflineStageOfAxes
from piezo_sim.stage_plant import StageParams, StagePlant, stage_params_from_values

from . import stage_identification as sid
from .experiments import gain_sets
from .offline_identification import identify_axis

RATE_HZ = 20000.0
WALL_CLOCK_RATE_HZ = 10000.0                 # hardware.yaml's rate_hz
MODES = {'lockstep': RATE_HZ, 'wall_clock': WALL_CLOCK_RATE_HZ}
WALL_CLOCK_THROUGH = ('the wall-clock fast loop of both axes (piezo_runtime.fast_loop, one '
                      'tick reads every ADC, steps every axis and writes every DAC) through '
                      'one DriverCore per axis on the channels of one simulated stage, in a '
                      'process of its own without ROS nodes (stage_wall_clock); the axes '
                      'identified offline at its rate, the coupling on the wall clock')
SPAN_M, CENTRE_M = 30e-6, 37.5e-6          # 30 x 30 um around mid-stroke
LINES = 100
LINE_RATES_HZ = (50.0, 100.0)
LEARN_PERIOD = 20                            # the learned figure: line pair 20 (Table 2's rule)
LISSAJOUS = LissajousScan(('x', 'y'), (SPAN_M, SPAN_M), (CENTRE_M, CENTRE_M), (50.0, 45.0),
                          (0.0, math.pi / 2.0), periods=10)
PITCH_M = 3e-6
RUN_THROUGH = ('offline, in the lockstep order: the stage graph (stage_sim_node + stage_node) '
               'gives the same samples to 1e-15 m (tests/test_stage_graph.py) at ~3000 '
               'samples/s, too slow for these runs within the main job')
HOLD_S = 0.3                                 # at the scan's first point before it starts
COUPLING_NOISE = dict(offset=30e-6, amplitude=1e-6, duration_s=3.0)
# (label, gain set of experiments.gain_sets, decoupling, learn)
CONFIGS = (('open_loop', 'open_loop_linear', '', False),
           ('paper', 'with_vc', '', False),
           ('best_without_decoupling', 'two_dof_best', '', False),
           ('best', 'two_dof_best', 'static', False),
           ('best_dynamic_decoupling', 'two_dof_best', 'dynamic', False),
           ('learned', 'two_dof_best', 'static', True))
IMAGE_CONFIGS = ('open_loop', 'paper', 'best', 'learned')
LEARNING_CONFIGS = frozenset(label for label, _, _, learn in CONFIGS if learn)


def default_stage_file() -> str:
    """The installed ``config/xy_stage_sim.yaml`` (or the source tree's)."""
    try:
        from ament_index_python.packages import get_package_share_directory
        share = get_package_share_directory('piezo_bringup')
        return os.path.join(share, 'config', 'xy_stage_sim.yaml')
    except Exception:  # noqa: BLE001 - no ament index: the source tree
        here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        return os.path.join(here, 'config', 'xy_stage_sim.yaml')


@dataclasses.dataclass
class AxisDesign:
    values: dict[str, Any]                 # parameter values as identified and designed
    design: dict[str, Any]                 # design_controller's JSON (and the fit figures)

    def run_values(self, gain_set: str) -> dict[str, Any]:
        """The values of one of the main job's gain sets on this axis' identification."""
        sets = gain_sets(self.design['discrete'], {})
        v = {**self.values, **sets[gain_set]}
        notch = self.design.get('notch')
        if v.get('notch.enabled') and notch:
            v.update({f'notch.{k}': x for k, x in notch.items()})
        return v


class StageScans:
    """The steps of the module docstring on one simulated stage."""

    def __init__(self, params: StageParams, out: str,
                 progress: Callable[[str], None] = print, quick: bool = False,
                 mode: str = 'lockstep', hysteresis_model: str = 'generalised') -> None:
        """``quick``: 10 lines at 100 Hz only, a Lissajous scan of 4 periods, a coupling
        run of 1.5 s (the test suite's main job). ``mode``: 'lockstep' (offline, in the
        graph's order, 20 kHz) or 'wall_clock' (the fast loop of every axis against the
        simulated stage, at hardware.yaml's rate: ``stage_wall_clock``). ``hysteresis_model``:
        each axis' inverse, 'modified_pi' (the paper's eq. 2) or 'generalised'
        (``offline_identification.identify_hysteresis_offline``)."""
        self.hysteresis_model = hysteresis_model
        self.lines = 10 if quick else LINES
        self.line_rates_hz = (100.0,) if quick else LINE_RATES_HZ
        self.lissajous = dataclasses.replace(LISSAJOUS, periods=4) if quick else LISSAJOUS
        self.coupling_s = 1.5 if quick else COUPLING_NOISE['duration_s']
        self.learn_period = min(LEARN_PERIOD, self.lines)
        if mode not in MODES:
            raise ValueError(f'mode {mode!r}: one of {", ".join(MODES)}')
        self.mode = mode
        self.rate_hz = rate = MODES[mode]
        if params.rate_hz != rate:
            params = dataclasses.replace(params, plants=tuple(
                dataclasses.replace(p, rate_hz=rate) for p in params.plants))
        self.params = params
        self.axes = params.axes
        self.out = out
        self.progress = progress
        self.designs: dict[str, AxisDesign] = {}
        self.coupling: CouplingModel | None = None
        self.records: dict[tuple[Any, ...], dict[str, OfflineRecord]] = {}
        self._wall_clock: Any = None                 # the WallClockStage in use
        self.wall_clock_timing: list[dict[str, Any]] = []      # of every one closed

    # ------------------------------------------------------------ identification
    def identify_axes(self) -> dict[str, Any]:
        out = {}
        with tempfile.TemporaryDirectory() as folder:
            for a, plant in zip(self.axes, self.params.plants):
                t0 = time.monotonic()
                values, design = identify_axis(plant, folder, 'best', a,
                                               self.hysteresis_model)
                self.designs[a] = AxisDesign(values, design)
                b = design['discrete']['best']
                lag = b.get('lag') or {}
                out[a] = {'sigma_h_pct': design['sigma_h_pct'],
                          'vibration_fit_error_pct': design['vibration_fit_error_pct'],
                          'structure': b['structure'], 'kp': lag.get('kp', b['kp']),
                          'ki': lag.get('ki', b['ki']),
                          'gain_margin_db': b['gain_margin_db'],
                          'phase_margin_deg': b['phase_margin_deg'],
                          'tracking_bandwidth_hz': b['tracking_bandwidth_hz'],
                          'wall_s': time.monotonic() - t0}
                self.progress(f'axis {a}: sigma_h {design["sigma_h_pct"]:.3f} %, '
                              f'{b["structure"]}, GM {b["gain_margin_db"]:.2f} dB, '
                              f'{b["tracking_bandwidth_hz"]:.0f} Hz')
        return out

    def stage(self, gain_set: str, coupled: bool = True, extra: Mapping[str, Any] | None = None
              ) -> Any:
        """The stage and its controller of ``gain_set``: offline (lockstep) or on the wall
        clock (a ``WallClockStage``, to be closed: ``with``)."""
        params = self.params if coupled else dataclasses.replace(
            self.params, static=_zeros(len(self.axes)), dynamic=_zeros(len(self.axes)))
        self.close_wall_clock()
        if self.mode == 'lockstep':
            loops = [ControlLoop(settings_from_values({**self.designs[a].run_values(gain_set),
                                                       **(extra or {})})) for a in self.axes]
            return OfflineStageOfAxes(StagePlant(params), StageLoop(self.axes, loops))
        from .stage_wall_clock import PER_RUN_CALIBRATION_S, WallClockStage
        loops = [ControlLoop(settings_from_values({**self.designs[a].run_values(gain_set),
                                                   **(extra or {}), 'lockstep': False}),
                             lockstep=False) for a in self.axes]
        self._wall_clock = WallClockStage(params, StageLoop(self.axes, loops),
                                          calibration_s=PER_RUN_CALIBRATION_S)
        return self._wall_clock

    def close_wall_clock(self) -> None:
        """Stop the wall-clock stage in use (one loop at a time); keep its timing."""
        wc, self._wall_clock = self._wall_clock, None
        if wc is not None:
            wc.close()
            self.wall_clock_timing.append(wc.timing())

    def identify_coupling(self) -> dict[str, Any]:
        """Each axis excited with white noise, the others held; the model and the figures."""
        runs = {}
        n_noise = int(self.coupling_s * self.rate_hz)
        for j, src in enumerate(self.axes):
            st = self.stage('feedforward', extra={'notch.enabled': False})
            hold = {a: COUPLING_NOISE['offset'] for a in self.axes}
            self._hold(st, hold)
            noise = generate('noise', self.rate_hz, self.coupling_s,
                             COUPLING_NOISE['amplitude'], COUPLING_NOISE['offset'],
                             sid.noise_band_hz(self.rate_hz), seed=7 + j)
            tables = {a: noise if a == src else np.full(n_noise, hold[a]) for a in self.axes}
            rec = st.run_stage(StageRun(tables))
            runs[src] = {a: rec[a].measured_m for a in self.axes}
        self.coupling = model = identify(self.axes, runs, self.rate_hz)
        simulated = StagePlant(self.params).coupling_matrix()
        peaks = {f'{p.source}->{p.target}': _peak(p) for p in model.pairs}
        self.progress('coupling identified: ' + ', '.join(
            f'{self.axes[i]}<-{self.axes[j]} {model.static[i][j] * 100:.3f} % (simulated '
            f'{simulated[i][j] * 100:.3f} %)' for i in range(len(self.axes))
            for j in range(len(self.axes)) if i != j))
        return {'axes': list(self.axes), 'identified': [list(r) for r in model.static],
                'simulated': simulated, 'dynamic_peaks': peaks,
                'simulated_dynamic': [list(r) for r in self.params.dynamic]}

    # ------------------------------------------------------------ runs
    def _hold(self, st: Any, positions: Mapping[str, float]) -> None:
        reason = st.stage.set_setpoints(positions)
        if reason:
            raise RuntimeError(reason)
        st.run(int(HOLD_S * self.rate_hz))

    def run_raster(self, scan: RasterScan, gain_set: str, decoupling: str, learn: bool,
                   coupled: bool = True) -> tuple[dict[str, OfflineRecord], list[Any]]:
        tables = scan.generate(self.rate_hz)
        st = self.stage(gain_set, coupled, {'learning.enabled': True} if learn else None)
        self._hold(st, {a: float(t[0]) for a, t in tables.items()})
        run = StageRun(tables, decoupling=self.coupling if decoupling else None,
                       dynamic_decoupling=decoupling == 'dynamic',
                       line_rate_hz=scan.line_rate_hz, name='raster')
        if learn:
            slow, drift = scan.slow_period(self.rate_hz)
            run = dataclasses.replace(
                run, learn_axes=(scan.fast_axis, scan.slow_axis), periods=scan.lines,
                learn_tables={scan.fast_axis: scan.one_period(self.rate_hz), scan.slow_axis: slow},
                learn_drift={scan.slow_axis: drift})
        rec = st.run_stage(run)
        return rec, [r.erms_pct for r in st.learning_reports[scan.fast_axis]]

    def raster_section(self, f_hz: float) -> dict[str, Any]:
        scan = RasterScan('x', 'y', SPAN_M, SPAN_M, CENTRE_M, CENTRE_M, self.lines, f_hz)
        tables = scan.generate(self.rate_hz)
        n = scan.period_samples(self.rate_hz)
        linear = scan.linear_mask(self.rate_hz)
        # the same runs on the stage without coupling (and without decoupling, which would
        # then add the error it takes off): what the slow axis' error owes to coupling is
        # the difference
        reference, _ = self.run_raster(scan, 'two_dof_best', '', False, coupled=False)
        ref_ld, _ = self.run_raster(scan, 'two_dof_best', '', True, coupled=False)
        # (learned: both axes learn their line pair, the slow one on its ramp of one pitch
        # a period, from the decoupled first-sight loop; what the coupling leaves is
        # learned away with the rest)
        section: dict[str, Any] = {'fast': {}, 'slow': {}, 'configs': {}}
        for label, gain_set, dec, learn in CONFIGS:
            rec, periods = self.run_raster(scan, gain_set, dec, learn)
            self.records[(f_hz, label)] = rec
            row: dict[str, Any] = {}
            # a learning run's line pair 0 fades in from the held point (not the table: a
            # third of the span off at its start), so its whole-run figures start at line
            # pair 1; 3.2 % of the span, with it, said nothing about what was learned
            keep = slice(n if learn else 0, None)
            for role, a in (('fast', scan.fast_axis), ('slow', scan.slow_axis)):
                e = rec[a].measured_m - tables[a]
                lines = _per_line(e, n)
                base = (ref_ld if learn else reference)[a].measured_m
                row[role] = {'erms_pct': _pct(e[keep]),
                             'linear_erms_pct': _pct(e[keep][linear[keep]]),
                             'per_line_erms_pct': lines,
                             'coupling_erms_pct': _pct((rec[a].measured_m - base)[keep])}
                if learn:
                    p = self.learn_period
                    row[role]['learned_erms_pct'] = lines[p - 1]
                    row[role]['learned_linear_erms_pct'] = _pct(
                        e[(p - 1) * n:p * n][linear[(p - 1) * n:p * n]])
            if learn:
                row['fast']['erms_pct_per_period'] = periods
            row['fault'] = any(bool(r.fault.any()) for r in rec.values())
            section['configs'][label] = row
        c = section['configs']
        for role in ('fast', 'slow'):
            section[role] = {
                'first_sight_erms_pct': c['best'][role]['erms_pct'],
                'first_sight_linear_erms_pct': c['best'][role]['linear_erms_pct'],
                'paper_erms_pct': c['paper'][role]['erms_pct'],
                'open_loop_erms_pct': c['open_loop'][role]['erms_pct'],
                'learned_erms_pct': c['learned'][role]['learned_erms_pct'],
                'learned_linear_erms_pct': c['learned'][role]['learned_linear_erms_pct']}
        section['slow']['coupling_erms_pct'] = {
            'without_decoupling': c['best_without_decoupling']['slow']['coupling_erms_pct'],
            'with_decoupling': c['best']['slow']['coupling_erms_pct'],
            'with_dynamic_decoupling': c['best_dynamic_decoupling']['slow']['coupling_erms_pct']}
        section['learned_line_pair'] = self.learn_period
        section['images'] = self.images(scan, f_hz)
        section['scan'] = {'fast_axis': 'x', 'slow_axis': 'y', 'span_um': SPAN_M * 1e6,
                           'centre_um': CENTRE_M * 1e6, 'lines': self.lines,
                           'line_rate_hz': f_hz,
                           'fast_shape': scan.fast_shape, 'slow_shape': scan.slow_shape,
                           'linear_fraction': scan.linear_fraction}
        s = section
        self.progress(
            f'raster {f_hz:g} Hz: fast {s["fast"]["first_sight_erms_pct"]:.4f} % (linear part '
            f'{s["fast"]["first_sight_linear_erms_pct"]:.4f} %), slow from coupling '
            f'{s["slow"]["coupling_erms_pct"]["without_decoupling"]:.4f} -> '
            f'{s["slow"]["coupling_erms_pct"]["with_decoupling"]:.4f} % with decoupling; '
            f'learned (line pair {self.learn_period}) fast '
            f'{s["fast"]["learned_erms_pct"]:.4f} %, '
            f'slow {s["slow"]["learned_erms_pct"]:.4f} %')
        return section

    def images(self, scan: RasterScan, f_hz: float) -> dict[str, Any]:
        """Per configuration the image at the true positions and its wrong pixels [%]."""
        tables = scan.generate(self.rate_hz)
        ideal = raster_image(scan, self.rate_hz, tables, pitch_m=PITCH_M)
        out = {'ideal': ideal}
        for label in IMAGE_CONFIGS:
            rec = self.records[(f_hz, label)]
            out[label] = raster_image(scan, self.rate_hz, {a: r.true_position_m
                                                      for a, r in rec.items()},
                                      pitch_m=PITCH_M)
        # a learning run's first row is line pair 0, faded in (its whole-run figures
        # start at line pair 1 too: ``raster_section``)
        return {'arrays': out, 'wrong_pixels_pct': {
            label: image_error_pct(*((out[label][1:], ideal[1:]) if label in LEARNING_CONFIGS
                                     else (out[label], ideal)))
            for label in IMAGE_CONFIGS}}

    def lissajous_section(self) -> dict[str, Any]:
        scan = self.lissajous
        tables = scan.generate(self.rate_hz)
        n = scan.period_samples(self.rate_hz)
        out: dict[str, Any] = {'scan': {'axes': list(scan.axes), 'frequencies_hz': list(
            scan.frequencies_hz), 'span_um': SPAN_M * 1e6, 'periods': scan.periods}}
        st = self.stage('two_dof_best')
        self._hold(st, {a: float(t[0]) for a, t in tables.items()})
        rec = st.run_stage(StageRun(tables, decoupling=self.coupling, name='lissajous'))
        self.records[('lissajous', 'best')] = rec
        for a in scan.axes:
            e = rec[a].measured_m - tables[a]
            out[a] = {'first_sight_erms_pct': _pct(e[n:]), 'per_period_erms_pct':
                      _per_line(e, n)}
        st = self.stage('two_dof_best', extra={'learning.enabled': True})
        self._hold(st, {a: float(t[0]) for a, t in tables.items()})
        st.run_stage(StageRun(tables, learn_axes=scan.axes, periods=scan.periods,
                              decoupling=self.coupling,
                              learn_tables=scan.one_period(self.rate_hz), name='lissajous'))
        for a in scan.axes:
            per = [r.erms_pct for r in st.learning_reports[a]]
            out[a]['learned_erms_pct_per_period'] = per
            out[a]['learned_erms_pct'] = per[-1]
        self.progress('Lissajous ' + ', '.join(
            f'{a} first sight {out[a]["first_sight_erms_pct"]:.4f} %, learned '
            f'{out[a]["learned_erms_pct"]:.4f} %' for a in scan.axes))
        return out

    # ------------------------------------------------------------ all of it
    def run(self) -> dict[str, Any]:
        t0 = time.monotonic()
        report: dict[str, Any] = {'run_through': RUN_THROUGH, 'axes': list(self.axes),
                        'rate_hz': self.rate_hz, 'hysteresis_model': self.hysteresis_model}
        report['identification'] = self.identify_axes()
        report['coupling'] = self.identify_coupling()
        report['raster'] = {}
        for f in self.line_rates_hz:
            report['raster'][f'{f:g}'] = {self.mode: self.raster_section(f)}
        report['lissajous'] = {self.mode: self.lissajous_section()}
        self.close_wall_clock()
        if self.mode == 'wall_clock':
            report['run_through'] = WALL_CLOCK_THROUGH
            report['timing'] = _timing(self.wall_clock_timing)
        report['wall_s'] = time.monotonic() - t0
        return report


def _timing(stages: list[dict[str, Any]]) -> dict[str, Any]:
    """The wall-clock loops' ticks, missed grid points and worst tick over every run."""
    ticks = sum(t['ticks'] for t in stages)
    missed = sum(t['missed'] for t in stages)
    run_ticks = sum(t['run_ticks'] for t in stages)
    run_missed = sum(t['run_missed'] for t in stages)
    return {'loops': len(stages), 'ticks': ticks, 'missed': missed,
            'missed_pct': 100.0 * missed / max(1, ticks + missed),
            'run_ticks': run_ticks, 'run_missed': run_missed,
            'run_missed_pct': 100.0 * run_missed / max(1, run_ticks + run_missed),
            'overruns': sum(t['overruns'] for t in stages),
            'exceptions': sum(t['exceptions'] for t in stages),
            'tick_cost_max_us': max((t.get('tick_cost_max_us', 0.0) for t in stages),
                                    default=0.0),
            'tick_cost_mean_us': float(np.mean([t.get('tick_cost_mean_us', math.nan)
                                                for t in stages])) if stages else 0.0,
            'loop_cpu_max_pct': max((t.get('loop_cpu_max_pct', 0.0) for t in stages),
                                    default=0.0)}


def _zeros(n: int) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(0.0 for _ in range(n)) for _ in range(n))


def _pct(e: np.ndarray) -> float:
    return 100.0 * float(np.sqrt(np.mean(np.asarray(e) ** 2))) / SPAN_M


def _per_line(e: np.ndarray, n: int) -> list[float]:
    k = len(e) // n
    return [_pct(e[i * n:(i + 1) * n]) for i in range(k)]


def _peak(p: Any) -> dict[str, Any]:
    f, h, c = p.peak(sid.noise_band_hz(RATE_HZ))
    return {'f_hz': f, 'share': h, 'coherence': c}


def strip_arrays(report: dict[str, Any]) -> dict[str, Any]:
    """The report without the image arrays (JSON)."""
    out: dict[str, Any] = json.loads(json.dumps(report, default=lambda o: None))
    for f in out.get('raster', {}).values():
        for mode in f.values():
            mode.get('images', {}).pop('arrays', None)
    return out


def wall_clock_part(params: StageParams, out: str, t0: float, quick: bool,
                    hysteresis_model: str = 'generalised') -> dict[str, Any]:
    """The same experiments on the wall-clock fast loop (``stage_wall_clock``), at
    hardware.yaml's rate; a failure is reported, never a reason to lose the lockstep part."""
    scans = StageScans(params, out, lambda s: print(
        f'[stage {time.monotonic() - t0:6.1f} s] wall clock: {s}', flush=True), quick,
        mode='wall_clock', hysteresis_model=hysteresis_model)
    try:
        return scans.run()
    except Exception as exc:  # noqa: BLE001 - the report says why the rows are missing
        scans.close_wall_clock()
        print(f'[stage] wall clock: failed: {exc!r}', flush=True)
        return {'error': repr(exc)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', default='results')
    ap.add_argument('--quick', action='store_true', help='short runs (the test suite)')
    ap.add_argument('--stage-file', default=None,
                    help='a sim parameter file with axes and coupling (default: the installed '
                         'config/xy_stage_sim.yaml)')
    ap.add_argument('--no-wall-clock', action='store_true',
                    help='the lockstep runs only (not the wall-clock fast loop)')
    ap.add_argument('--hysteresis-model', choices=('modified_pi', 'generalised'),
                    default='generalised',
                    help="each axis' inverse hysteresis: the generalised direct inverse "
                    "(the play operators on an input map chosen by held-out minor loops) or "
                    "the paper's eq. 2")
    a = ap.parse_args(argv)
    params = stage_params_from_values(read_parameter_file(a.stage_file or default_stage_file()))
    os.makedirs(os.path.join(a.out, 'figures'), exist_ok=True)
    t0 = time.monotonic()
    scans = StageScans(params, a.out,
                       lambda s: print(f'[stage {time.monotonic() - t0:6.1f} s] {s}',
                                       flush=True), a.quick,
                       hysteresis_model=a.hysteresis_model)
    report = scans.run()
    if not a.no_wall_clock:
        report['wall_clock'] = wall_clock_part(params, a.out, t0, a.quick, a.hysteresis_model)
        for f, section in report['wall_clock'].pop('raster', {}).items():
            report['raster'].setdefault(f, {}).update(section)
        report['lissajous'].update(report['wall_clock'].pop('lissajous', {}))
    from .stage_figures import write_figures
    write_figures(scans, report, a.out)
    with open(os.path.join(a.out, 'stage_scans.json'), 'w') as f:
        json.dump(strip_arrays(report), f, indent=1)


if __name__ == '__main__':
    main()
