"""The main job's experiments as data: what each runs, with which gains, and what it yields.

One row per recorded run (name, gain set, trajectory, evaluation window); the runner loop in
``paper_demo`` (the main job) plays them in order through the graph, and :func:`evaluate`
turns the recorded columns into the typed result tree that becomes ``report.json``. Paper
references: Figs. 7, 8, 13, 14 (multi-amplitude and step runs), Table 2 / Fig. 16 (sines),
Fig. 15 (triangle).
"""

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from piezo_compensation.core import metrics

SINE_FREQS_HZ = (1, 10, 50, 100)
SINE_AMPLITUDE_M, SINE_OFFSET_M = 30e-6, 37.5e-6        # 60 um peak to peak, mid-stroke
NOMINAL_STROKE_M = 75e-6                                # data-sheet stroke at 150 V
# Tracking gain sets of Table 2 and Fig. 15: ours (tuned on the identified model), 2-DOF
# with the paper's feedback (PI + notch) and with the best feedback (design_controller's
# 'best': PI [+ lead] [+ notch] [+ lag] at the same margins), and the paper's Table 1 gains on
# the same identified plant (like with like).
TRACKING = ('without_vc', 'with_vc', 'two_dof', 'two_dof_best', 'paper_gains_without_vc',
            'paper_gains_with_vc')
FIRST_SIGHT = ('without_vc', 'with_vc', 'two_dof', 'two_dof_best')   # modes that do not learn
PAPER_GAINS = {'paper_gains_without_vc': (0.1, 100.0, False),
               'paper_gains_with_vc': (0.1, 400.0, True)}
# Learning runs (iterative learning control on the 2-DOF loop): periods per run. 1 Hz needs
# fewer: its error is the sensor's noise from the first period (8 periods read 0.0061-0.0064 %
# each), and each of its periods is 20 000 samples of the graph, a second on the wall clock.
LEARNED_PERIODS = {1: 4, 10: 20, 50: 20, 100: 20, 'triangle': 20}
QUICK_LEARNED_PERIODS = 3
STEP_LEVELS_M = (10e-6, 30e-6, 50e-6, 30e-6, 10e-6)
STEP_PERIOD_S = 0.01


@dataclass(frozen=True)
class Experiment:
    """One recorded run: ``gains`` names a set of :func:`gain_sets`; the metrics use the
    samples from ``window_s`` after the run start (the transient is left out)."""

    name: str
    gains: str
    trajectory: Mapping[str, object]
    window_s: float
    group: str

    @property
    def learned_periods(self) -> int:
        """Periods of a learning run (0: not one)."""
        periods: Any = self.trajectory.get('periods', 0)
        return int(periods) if self.trajectory.get('learn') else 0


def sine_duration_s(f_hz: float, quick: bool) -> float:
    """Two periods (at least 0.1 s), 1 Hz one and a quarter: the window (the last 80 %) is
    then one whole period, 20 000 samples of sensor noise and hysteresis residue, where two
    periods spent 8 s of the main job's critical path (six runs, lockstep and wall clock) on
    1.6 periods. The quick test run keeps a third of 1 Hz."""
    if quick:
        return max(0.3 / f_hz if f_hz == 1 else 2.0 / f_hz, 0.04)
    if f_hz == 1:
        return 1.25
    return max(2.0 / f_hz, 0.1)


def paper_experiments(quick: bool) -> list[Experiment]:
    """Every run of the main job after identification, in the order they are played."""
    fm = 20.0 if quick else 5.0
    ma = dict(kind='multi_amplitude', amplitude=25e-6, offset=30e-6, frequency_hz=fm,
              duration_s=7 / fm)
    table = [Experiment('fig8_open_loop', 'open_loop_linear', ma, 1 / fm, 'hysteresis'),
             Experiment('fig7_feedforward', 'feedforward', ma, 1 / fm, 'hysteresis'),
             Experiment('fig14_feedback', 'with_vc', ma, 1 / fm, 'hysteresis'),
             Experiment('fig13_step', 'with_vc',
                        dict(kind='steps', levels=list(STEP_LEVELS_M),
                             step_period_s=STEP_PERIOD_S,
                             duration_s=STEP_PERIOD_S * len(STEP_LEVELS_M)), 0.0, 'step')]
    for f in SINE_FREQS_HZ:
        dur = sine_duration_s(f, quick)
        sine = dict(kind='sine', amplitude=SINE_AMPLITUDE_M, offset=SINE_OFFSET_M,
                    frequency_hz=float(f))
        for tag in TRACKING:
            table.append(Experiment(f'sine_{f}hz_{tag}', tag, dict(sine, duration_s=dur),
                                    0.2 * dur, f'sine_{f}'))
        table.append(learned(f'sine_{f}hz_learned', sine, LEARNED_PERIODS[f], quick,
                             f'sine_{f}'))
    tri = dict(kind='triangle', amplitude=SINE_AMPLITUDE_M, offset=SINE_OFFSET_M,
               frequency_hz=50.0)
    for tag in TRACKING:
        table.append(Experiment(f'fig15_triangle_{tag}', tag, dict(tri, duration_s=0.1), 0.02,
                                'triangle_50hz'))
    table.append(learned('fig15_triangle_learned', tri, LEARNED_PERIODS['triangle'], quick,
                         'triangle_50hz'))
    return table


def learned(name: str, trajectory: Mapping[str, object], periods: int, quick: bool,
            group: str) -> Experiment:
    """A learning run of ``periods`` periods on the 2-DOF gains; its window is the last
    period (the learned figure is the period the learning ended with)."""
    p = QUICK_LEARNED_PERIODS if quick else periods
    period_s = 1.0 / float(trajectory['frequency_hz'])   # type: ignore[arg-type]
    return Experiment(name, 'learned', dict(trajectory, learn=True, periods=p,
                                            duration_s=p * period_s),
                      (p - 1) * period_s, group)


def feedback_gains_text(design: Mapping[str, Any]) -> str:
    """'kp 0.2 ki 1585' of a designed feedback, or with a lag that has gains of its own
    (``design_controller``'s best), both sets: the lag's, then those of learning runs."""
    lag = design.get('lag') or {}
    plain = f"kp {design['kp']:.3g} ki {design['ki']:.4g}"
    if 'kp' not in lag:
        return plain
    return (f"kp {lag['kp']:.3g} ki {lag['ki']:.4g} with the lag ({plain} in learning runs, "
            'once they learn; they bypass it then)')


def gain_sets(discrete_design: Mapping[str, Mapping[str, float]],
              hysteresis_scale: Mapping[str, float]) -> dict[str, dict[str, object]]:
    """The parameter sets the experiments name, from the design for the loop's rate.

    ``open_loop_linear`` drives the stage through its nominal linear map (150 V <-> the
    75 um stroke of the data sheet), the paper's uncompensated open loop of Fig. 8;
    ``feedforward`` is the identified inverse P-I alone (Fig. 7).
    """
    def closed(kp: float, ki: float, notch: bool, two_dof: bool = False,
               lead: Mapping[str, float] | None = None,
               lag: Mapping[str, float] | None = None) -> dict[str, Any]:
        return {'notch.enabled': notch, 'feedback.enabled': True, 'feedforward.enabled': True,
                'pi.kp': kp, 'pi.ki': ki, 'two_dof.enabled': two_dof,
                'lead.enabled': lead is not None, 'lag.enabled': lag is not None,
                **({} if lead is None else {f'lead.{k}': v for k, v in lead.items()}),
                **({} if lag is None else {f'lag.{k}': v for k, v in lag.items()})}
    wo, wi = discrete_design['without_notch'], discrete_design['with_notch']
    best = discrete_design['best']
    best_set = closed(best['kp'], best['ki'], bool(best['notch_enabled']), two_dof=True,
                      lead=best['lead'], lag=best.get('lag'))  # type: ignore[arg-type]
    sets = {
        'open_loop_linear': {'feedforward.enabled': False, 'feedback.enabled': False,
                             'two_dof.enabled': False, 'hysteresis.voltage_scale_v': 150.0,
                             'hysteresis.position_scale_m': NOMINAL_STROKE_M},
        'feedforward': dict(hysteresis_scale, **{'feedforward.enabled': True,
                                                 'feedback.enabled': False,
                                                 'two_dof.enabled': False}),
        'without_vc': closed(wo['kp'], wo['ki'], False),
        'with_vc': closed(wi['kp'], wi['ki'], True),
        'two_dof': closed(wi['kp'], wi['ki'], True, two_dof=True),
        'two_dof_best': best_set,
        # learning starts from the best first-sight loop: its first periods play it
        'learned': dict(best_set, **{'learning.enabled': True}),
    }
    for tag, (kp, ki, notch) in PAPER_GAINS.items():
        sets[tag] = closed(kp, ki, notch)
    return sets


# ---------------------------------------------------------------- the result tree
@dataclass
class HysteresisResult:
    open_loop_emhe_pct: float
    feedforward_emhe_pct: float
    feedback_emhe_pct: float
    feedback_erms_pct: float
    open_loop_linear_map_um_per_150v: float
    lsq_line_um_per_150v: float


@dataclass
class StepResult:
    rise_time_ms: float
    settling_time_ms: float
    steady_state_error_pct: float


@dataclass
class TrajectoryResult:
    """e_rms [%] of one trajectory (a Table 2 sine, the Fig. 15 triangle) under every gain
    set of :data:`TRACKING` and learned, and the best of the first-sight ones."""

    without_vc_erms_pct: float
    with_vc_erms_pct: float
    two_dof_erms_pct: float
    two_dof_best_erms_pct: float
    paper_gains_without_vc_erms_pct: float
    paper_gains_with_vc_erms_pct: float
    learned_erms_pct: float
    learned_periods: int
    best_first_sight_erms_pct: float
    best_first_sight_mode: str

    def erms_pct(self, gains: str) -> float:
        """The figure of the gain set named ``gains`` (one of :data:`TRACKING`, 'learned')."""
        value: float = getattr(self, f'{gains}_erms_pct')
        return value

    @classmethod
    def of_runs(cls, erms_by_gains: Mapping[str, float], learned_periods: int
                ) -> 'TrajectoryResult':
        """From the e_rms of each gain set's run; a set missing or unknown is a TypeError."""
        first_sight = {g: erms_by_gains[g] for g in FIRST_SIGHT}
        best = min(first_sight, key=first_sight.__getitem__)
        return cls(**{f'{g}_erms_pct': float(v) for g, v in erms_by_gains.items()},
                   learned_periods=learned_periods, best_first_sight_erms_pct=first_sight[best],
                   best_first_sight_mode=best)


@dataclass
class LearningResult:
    """One learning run: e_rms [%] of each period, and its worst period beside its
    trajectory's best first sight (a run that observes first,
    ``PeriodicLearner.observing``, never plays a period above it)."""

    erms_pct_per_period: list[float]
    first_sight_erms_pct: float
    worst_period_erms_pct: float
    worst_period_over_first_sight: float

    @classmethod
    def beside(cls, per_period: list[float], first_sight_erms_pct: float) -> 'LearningResult':
        worst = max(per_period)
        return cls(per_period, first_sight_erms_pct, worst, worst / first_sight_erms_pct)


@dataclass
class Results:
    """What the experiments yield; ``as_json()`` gives the report.json sections and
    ``from_json`` reads them back (report.md and the summary are written from this)."""

    hysteresis: HysteresisResult
    step: StepResult
    sine: dict[str, TrajectoryResult]              # by frequency in Hz, '1' ... '100'
    triangle_50hz: TrajectoryResult
    learning: dict[str, LearningResult]            # by experiment name

    def as_json(self) -> dict[str, object]:
        return asdict(self)

    @classmethod
    def from_json(cls, report: Mapping[str, Any]) -> 'Results':
        """The sections of a report.json (other sections are ignored)."""
        return cls(HysteresisResult(**report['hysteresis']), StepResult(**report['step']),
                   {f: TrajectoryResult(**r) for f, r in report['sine'].items()},
                   TrajectoryResult(**report['triangle_50hz']),
                   {n: LearningResult(**r) for n, r in report['learning'].items()})


def _window(run: Mapping[str, np.ndarray], t0_s: float) -> dict[str, np.ndarray]:
    m = run['t'] >= t0_s
    return {k: v[m] for k, v in run.items()}


def erms_pct(run: Mapping[str, np.ndarray], window_s: float) -> float:
    w = _window(run, window_s)
    return metrics.e_rms_pct(w['measured_m'], w['reference_m'])


def emhe_pct(run: Mapping[str, np.ndarray], window_s: float) -> float:
    w = _window(run, window_s)
    return metrics.e_mhe_pct(w['measured_m'], w['reference_m'])


def lsq_line_um_per_150v(hysteresis_run: Mapping[str, np.ndarray]) -> float:
    """Stroke at 150 V of the least-squares line through the identification loop (v_k acts
    from sample k + 1)."""
    y, v = hysteresis_run['measured_m'][1:], hysteresis_run['voltage_v'][:-1]
    return 150.0 * float(np.dot(y, y) / np.dot(v, y)) * 1e6


def erms_pct_per_period(run: Mapping[str, np.ndarray], periods: int) -> list[float]:
    """e_rms (eq. 12) of each period of a learning run, from its recorded columns, in % of
    the trajectory's range (the whole run's): period 0 fades in from where the stage stood
    (``learning.fade_in_weights``), and its own smaller range would inflate its figure."""
    n = len(run['t']) // periods
    y_d = run['reference_m'][:n * periods]
    span = float(y_d.max() - y_d.min())
    return [metrics.e_rms_pct(run['measured_m'][j * n:(j + 1) * n], y_d[j * n:(j + 1) * n],
                              span) for j in range(periods)]


def step_result(run: Mapping[str, np.ndarray]) -> StepResult:
    """The 10 -> 30 um step of Fig. 13 (second level of the staircase)."""
    t, y = run['t'], run['measured_m']
    m = (t >= STEP_PERIOD_S) & (t < 2 * STEP_PERIOD_S)
    tt, yy = t[m] - STEP_PERIOD_S, y[m]
    y0, y1 = STEP_LEVELS_M[0], STEP_LEVELS_M[1]
    return StepResult(1e3 * metrics.rise_time_s(tt, yy, y0, y1),
                      1e3 * metrics.settling_time_s(tt, yy, y0, y1),
                      metrics.steady_state_error_pct(yy[-40:], y1, y0))


def evaluate(table: list[Experiment], runs: Mapping[str, Mapping[str, np.ndarray]],
             hysteresis_run: Mapping[str, np.ndarray]) -> Results:
    """The result tree from the recorded runs of ``table``."""
    by = {x.name: x for x in table}

    def win(name: str) -> float:
        return by[name].window_s
    hy = HysteresisResult(
        open_loop_emhe_pct=emhe_pct(runs['fig8_open_loop'], win('fig8_open_loop')),
        feedforward_emhe_pct=emhe_pct(runs['fig7_feedforward'], win('fig7_feedforward')),
        feedback_emhe_pct=emhe_pct(runs['fig14_feedback'], win('fig14_feedback')),
        feedback_erms_pct=erms_pct(runs['fig14_feedback'], win('fig14_feedback')),
        open_loop_linear_map_um_per_150v=NOMINAL_STROKE_M * 1e6,
        lsq_line_um_per_150v=lsq_line_um_per_150v(hysteresis_run))
    trajectories: dict[str, list[Experiment]] = {}
    for x in table:
        if x.group.startswith('sine_') or x.group == 'triangle_50hz':
            trajectories.setdefault(x.group, []).append(x)
    of: dict[str, TrajectoryResult] = {}
    learning: dict[str, LearningResult] = {}
    for group, xs in trajectories.items():
        of[group] = TrajectoryResult.of_runs(
            {x.gains: erms_pct(runs[x.name], x.window_s) for x in xs},
            max(x.learned_periods for x in xs))
        for x in xs:
            if x.learned_periods:
                learning[x.name] = LearningResult.beside(
                    erms_pct_per_period(runs[x.name], x.learned_periods),
                    of[group].best_first_sight_erms_pct)
    return Results(hy, step_result(runs['fig13_step']),
                   {g.split('_')[1]: r for g, r in of.items() if g.startswith('sine_')},
                   of['triangle_50hz'], learning)
