"""A simulated stage of one to three axes: one :class:`PiezoStagePlant` per axis and the
cross-coupling between them, without rclpy.

Why coupling at all: a flexure XY stage is one monolithic mechanism, and the motion of one
axis shows on the sensor of the other (published XY flexures show 0.6-3 % static coupling,
more near the resonances, from machining tolerances and sensor misalignment). A controller
that ignores it leaves the slow axis of a raster wobbling at the fast axis' line rate.

Model, per sample (``step``): every axis moves on its own (``PiezoStagePlant.move``: its
hysteresis, creep and vibration); then the displacement of axis i is

    y_i = m_i + sum_j ( static[i][j] * m_j + dynamic[i][j] * bp_j(m_j) ),   j != i

where m_j is axis j's own motion and bp_j a band-pass of unit peak gain at axis j's main
resonance (its ``vibration_frequency_scale`` times 1878 Hz, damping 0.043): the static part
is a fixed share of the other axis' motion, the dynamic part vanishes at DC and rises near
that axis' resonance. Only then does each axis' sensor take its sample (``sense``). The
coupling acts on the true displacements (first order: an axis' own motion, not the motion it
already took from the others).

One axis: no coupling term at all, and the samples equal a bare ``PiezoStagePlant``'s to the
bit (``tests/test_stage_plant.py``).
"""

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from piezo_compensation.core.sections import Biquad, tustin_coefficients
from piezo_compensation.core.stage_loop import check_axis_names

from .plant import PiezoStagePlant, PlantOutput, PlantParams

MAIN_RESONANCE_HZ = 1878.0        # eq. 8's lightly damped pair (docs/design.md, the stage)
MAIN_RESONANCE_ZETA = 0.043


@dataclass(frozen=True)
class StageParams:
    """Every axis' plant and the coupling between them (rows: the axis that sees the
    motion, columns: the axis that makes it; the diagonal is ignored)."""

    axes: tuple[str, ...] = ('x',)
    plants: tuple[PlantParams, ...] = (PlantParams(),)
    static: tuple[tuple[float, ...], ...] = ((0.0,),)
    dynamic: tuple[tuple[float, ...], ...] = ((0.0,),)

    def __post_init__(self) -> None:
        n = len(self.axes)
        check_axis_names(self.axes)
        if len(self.plants) != n:
            raise ValueError(f'{len(self.plants)} plants for {n} axes')
        if len({p.rate_hz for p in self.plants}) != 1:
            raise ValueError('every axis of a stage runs at one rate')
        for name, m in (('coupling.static', self.static), ('coupling.dynamic', self.dynamic)):
            if len(m) != n or any(len(row) != n for row in m):
                raise ValueError(f'{name} must be {n} x {n} for axes {list(self.axes)}')
            for i, row in enumerate(m):
                for j, c in enumerate(row):
                    if i != j and not (math.isfinite(c) and abs(c) <= 0.2):
                        raise ValueError(f'{name}[{self.axes[i]}][{self.axes[j]}] = {c!r} '
                                         'must be finite and within +-0.2 (20 %)')

    @property
    def rate_hz(self) -> float:
        return self.plants[0].rate_hz


def _band_pass(params: PlantParams) -> Biquad:
    """Unit peak gain at the axis' main resonance, zero at DC (Tustin, pre-warped there)."""
    f = MAIN_RESONANCE_HZ * params.vibration_frequency_scale
    w = 2.0 * math.pi * f
    z = MAIN_RESONANCE_ZETA
    return Biquad(tustin_coefficients((2.0 * z * w, 0.0), (1.0, 2.0 * z * w, w * w),
                                      params.rate_hz, prewarp_hz=f))


class StagePlant:
    """N axes stepped together: ``step(commands_v)`` -> one ``PlantOutput`` per axis."""

    def __init__(self, params: StageParams = StageParams()) -> None:
        self.p = params
        self.axes = params.axes
        self.plants = [PiezoStagePlant(p) for p in params.plants]
        n = len(self.axes)
        # the coupling as (i, j, static, dynamic) for the pairs that have any
        self._pairs = [(i, j, params.static[i][j], params.dynamic[i][j])
                       for i in range(n) for j in range(n)
                       if i != j and (params.static[i][j] or params.dynamic[i][j])]
        self._band = [_band_pass(p) for p in params.plants]
        self._own = [0.0] * n
        self._bp = [0.0] * n
        self._v = [0.0] * n

    @property
    def true_positions_m(self) -> list[float]:
        return [p.true_position_m for p in self.plants]

    def step(self, commands_v: Sequence[float]) -> list[PlantOutput]:
        """Every axis' command in force from t_k -> every axis' measured sample at t_k."""
        plants = self.plants
        if not self._pairs:                      # uncoupled (one axis): the bare plants
            return [pl.step(c) for pl, c in zip(plants, commands_v)]
        own, bp, volts = self._own, self._bp, self._v
        for i, pl in enumerate(plants):
            own[i], volts[i] = pl.move(commands_v[i])
            bp[i] = self._band[i].step(own[i])
        y = list(own)
        for i, j, c_static, c_dynamic in self._pairs:
            y[i] += c_static * own[j] + c_dynamic * bp[j]
        return [pl.sense(y[i], volts[i]) for i, pl in enumerate(plants)]

    def coupling_matrix(self) -> list[list[float]]:
        """The static coupling as simulated (identity on the diagonal), rows as
        ``StageParams``: what identification should find at low frequency."""
        n = len(self.axes)
        return [[1.0 if i == j else self.p.static[i][j] for j in range(n)] for i in range(n)]


# ------------------------------------------------------------ from parameter values
PLANT_VALUE_FIELDS = {        # sim_node's parameter name -> PlantParams field
    'dac.bits': 'dac_bits', 'dac.full_scale_v': 'dac_full_scale_v',
    'amplifier.gain': 'amplifier_gain', 'amplifier.max_v': 'amplifier_max_v',
    'stroke_m': 'stroke_m', 'hysteresis.width': 'hysteresis_width',
    'hysteresis.quadratic': 'hysteresis_quadratic', 'creep.gains': 'creep_gains',
    'creep.time_constants_s': 'creep_time_constants_s',
    'vibration.enabled': 'vibration_enabled', 'vibration.gain_scale': 'vibration_gain_scale',
    'vibration.frequency_scale': 'vibration_frequency_scale',
    'sensor.gain_m_per_v': 'sensor_gain_m_per_v', 'sensor.noise_m': 'sensor_noise_m',
    'sensor.sign': 'sensor_sign', 'adc.bits': 'adc_bits',
    'adc.full_scale_v': 'adc_full_scale_v', 'seed': 'seed',
}
_INT_FIELDS = {'dac_bits', 'adc_bits', 'seed'}
_TUPLE_FIELDS = {'creep_gains', 'creep_time_constants_s'}


def stage_params_from_values(values: Mapping[str, Any]) -> StageParams:
    """A stage from flat parameter values, as a sim's parameter file holds them:

    ``axes`` (list of names, default ``[x]``), ``rate_hz``, any plant parameter of
    ``sim_node`` for every axis (``seed``, ``vibration.frequency_scale``, ...) or for one
    axis under its name (``y.vibration.frequency_scale``), and ``coupling.static`` /
    ``coupling.dynamic`` as N x N row-major lists (row: the axis that sees the motion).
    Unknown names raise ValueError, so a typo never passes silently."""
    axes = tuple(str(a) for a in values.get('axes', ['x']))
    check_axis_names(axes)
    n = len(axes)
    known = {'axes', 'rate_hz', 'coupling.static', 'coupling.dynamic'} | set(PLANT_VALUE_FIELDS)
    per_axis: dict[str, dict[str, Any]] = {a: {} for a in axes}
    shared: dict[str, Any] = {}
    for name, v in values.items():
        head, _, rest = name.partition('.')
        if head in per_axis and rest in PLANT_VALUE_FIELDS:
            per_axis[head][PLANT_VALUE_FIELDS[rest]] = v
        elif name in PLANT_VALUE_FIELDS:
            shared[PLANT_VALUE_FIELDS[name]] = v
        elif name not in known:
            raise ValueError(f'unknown stage parameter {name!r} (axes {list(axes)})')
    rate = float(values.get('rate_hz', PlantParams().rate_hz))
    plants = tuple(_plant(rate, {**shared, **per_axis[a]}) for a in axes)
    return StageParams(axes, plants, _matrix(values, 'coupling.static', n),
                       _matrix(values, 'coupling.dynamic', n))


def _plant(rate_hz: float, fields: dict[str, Any]) -> PlantParams:
    typed: dict[str, Any] = {k: int(v) if k in _INT_FIELDS else tuple(float(x) for x in v)
             if k in _TUPLE_FIELDS else v if isinstance(v, bool) else float(v)
             for k, v in fields.items()}
    return dataclasses.replace(PlantParams(rate_hz=rate_hz), **typed)


def _matrix(values: Mapping[str, Any], name: str, n: int) -> tuple[tuple[float, ...], ...]:
    flat = [float(x) for x in values.get(name, [0.0] * (n * n))]
    if len(flat) != n * n:
        raise ValueError(f'{name} holds {len(flat)} values; {n} axes need {n * n} '
                         '(row-major, row = the axis that sees the motion)')
    return tuple(tuple(flat[i * n:(i + 1) * n]) for i in range(n))
