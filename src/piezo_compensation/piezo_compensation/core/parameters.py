"""The compensation node's ROS parameters (docs/design.md §5) as plain data, without rclpy.

``SPECS`` lists every parameter: name, default, description with unit, read-only flag.
``config_from_values`` turns a full name -> value mapping into a validated ``ChainConfig``
(or raises ValueError with the reason), so the node's set-parameters callback and the
offline tools share one validation; ``settings_from_values`` does the same for the whole
``ControlLoop``. ``hysteresis_values`` goes the other way, for the parameter YAML the
identification tool writes.
"""

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from piezo_common.limits import VoltageLimits

from .chain import ChainConfig
from .control_loop import LoopSettings
from .feedforward import validate_taps
from .gain_trim import GainTrimParams
from .hysteresis import HysteresisParams
from .lag import LagParams
from .lead import LeadParams
from .learning import LearningSettings
from .notch import NotchParams
from .supervision import SupervisorLimits

# name -> value of the node's parameters (bool, float, or a list of floats; checked at run
# time by check_types, since ROS types them per name).
ParamValues = Mapping[str, Any]


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: Any                             # a ROS parameter's value (bool, number, text, list)
    description: str
    read_only: bool = False


_D = ChainConfig()
_L = LearningSettings()
SPECS = (
    ParamSpec('rate_hz', _D.rate_hz, 'control rate [Hz]; fixed at start-up', True),
    ParamSpec('lockstep', True, 'step once per displacement sample (true) or on a wall-clock '
              'timer at rate_hz (false)', True),
    ParamSpec('fast_loop.enabled', False, "stepped by the driver's fast loop in this "
              'process (run_hardware): no stepping on displacement or a timer here', True),
    ParamSpec('feedforward.enabled', _D.feedforward_enabled,
              'inverse P-I hysteresis compensation on (off: linear volts per metre)'),
    ParamSpec('notch.enabled', _D.notch_enabled, 'notch filter (eq. 7) on'),
    ParamSpec('feedback.enabled', _D.feedback_enabled, 'PI feedback on (off: open loop)'),
    ParamSpec('lead.enabled', _D.lead_enabled,
              'phase-lead section after the PI (not in the paper; design_controller tunes it '
              'with the PI, "best" design)'),
    ParamSpec('lead.zero_hz', _D.lead.zero_hz, 'lead zero [Hz], < lead.pole_hz'),
    ParamSpec('lead.pole_hz', _D.lead.pole_hz, 'lead pole [Hz], < 0.45 rate_hz'),
    ParamSpec('lead.lowpass_hz', _D.lead.lowpass_hz,
              'low-pass pole after the lead [Hz], < 0.45 rate_hz; 0 = none'),
    ParamSpec('lag.enabled', _D.lag_enabled,
              'phase-lag on the error before the PI (not in the paper; design_controller '
              'places it a decade below the crossover, "best" design)'),
    ParamSpec('lag.zero_hz', _D.lag.zero_hz, 'lag zero [Hz], > lag.pole_hz, < 0.45 rate_hz'),
    ParamSpec('lag.pole_hz', _D.lag.pole_hz,
              'lag pole [Hz], > 0; zero_hz / pole_hz is its low-frequency gain'),
    ParamSpec('lag.kp', _D.lag_kp,
              'PI proportional gain while the lag is in the loop [-]; < 0: pi.kp (learning '
              'runs bypass the lag and use pi.kp)'),
    ParamSpec('lag.ki', _D.lag_ki,
              'PI integral gain while the lag is in the loop [1/s]; < 0: pi.ki'),
    ParamSpec('gain_trim.enabled', _D.gain_trim.enabled,
              "divide the command by the stage's gain as estimated online against the "
              'model (not in the paper; off: the model as identified)'),
    ParamSpec('gain_trim.time_constant_s', _D.gain_trim.time_constant_s,
              "forgetting time of the gain trim's estimate [s], 0.01-3600"),
    ParamSpec('hysteresis.p1', _D.hysteresis.p1, 'cubic coefficient of g(y) (eq. 2) [-]'),
    ParamSpec('hysteresis.p2', _D.hysteresis.p2, 'linear coefficient of g(y) (eq. 2) [-]'),
    ParamSpec('hysteresis.weights', list(_D.hysteresis.weights),
              'play operator weights b(r_i) (eq. 2) [-]'),
    ParamSpec('hysteresis.thresholds', list(_D.hysteresis.thresholds),
              'play operator thresholds r_i, normalised, strictly increasing from 0 (eq. 3)'),
    ParamSpec('hysteresis.position_scale_m', _D.hysteresis.position_scale_m,
              'displacement that normalises to 1 [m]'),
    ParamSpec('hysteresis.voltage_scale_v', _D.hysteresis.voltage_scale_v,
              'voltage of a normalised output of 1 [V]'),
    ParamSpec('hysteresis.input_map', list(_D.hysteresis.input_map),
              "(c2, c3) of the operators' input z = x + c2 x^2 + c3 x^3 [-]; [0, 0]: the "
              "paper's eq. 2 (docs/design.md §12: a map chosen from minor loops)"),
    ParamSpec('hysteresis.identified_min_m', 0.0,
              'lowest displacement of the record the model was fitted to [m] (written by '
              'identify_hysteresis; equal to the max: unknown)'),
    ParamSpec('hysteresis.identified_max_m', 0.0,
              'highest displacement of that record [m]; a reference beyond the range is '
              'flagged (the inverse P-I extrapolates there)'),
    ParamSpec('notch.f0_hz', _D.notch.f0_hz, 'notch centre frequency [Hz], < 0.45 rate_hz'),
    ParamSpec('notch.zeta1', _D.notch.zeta1, 'notch numerator damping [-], > 0'),
    ParamSpec('notch.zeta2', _D.notch.zeta2, 'notch denominator damping [-], > 0'),
    ParamSpec('pi.kp', _D.kp, 'proportional gain (metres of command per metre of error) [-]'),
    ParamSpec('pi.ki', _D.ki, 'integral gain [1/s]'),
    ParamSpec('limits.voltage_min_v', _D.limits.voltage_min_v, 'lowest piezo voltage [V]'),
    ParamSpec('limits.voltage_max_v', _D.limits.voltage_max_v, 'highest piezo voltage [V]'),
    ParamSpec('limits.slew_rate_v_per_s', _D.limits.slew_rate_v_per_s,
              'largest voltage rate of change [V/s]'),
    ParamSpec('limits.position_min_m', _D.position_min_m, 'lowest reference [m]'),
    ParamSpec('limits.position_max_m', _D.position_max_m, 'highest reference [m]'),
    ParamSpec('safe_voltage_v', _D.safe_voltage_v, 'voltage of the safe state [V]'),
    ParamSpec('watchdog.timeout_s', 1.0,
              'displacement older than this (wall clock) -> safe state [s]. 1 s: when a new '
              'reader of displacement is matched (a viewer starting), Fast DDS stalls the '
              'writer ~0.33 s, which a lockstep simulation survives; hardware.yaml uses '
              '0.05 s'),
    ParamSpec('divergence.error_max_m', 30e-6,
              'tracking error above this for divergence.dwell_s -> safe state [m]'),
    ParamSpec('divergence.dwell_s', 0.02, 'time the error may stay above the bound [s]'),
    ParamSpec('two_dof.enabled', False,
              '2-DOF: model-inverse feedforward (two_dof.fir_taps) in parallel with PI + '
              'notch on built-in trajectories (exact preview)'),
    ParamSpec('two_dof.fir_taps', [1.0],
              'stable inverse of the vibration model, lags -P..P (odd count, DC gain 1), '
              'from design_controller --two-dof [-]'),
    ParamSpec('two_dof.stream_preview', False,
              'also on setpoint messages: the reference is then delayed by P samples '
              '(the preview latency, P = (len(two_dof.fir_taps) - 1) / 2)'),
    ParamSpec('instability.window_s', 0.01,
              'averaging window of the slew-limited share (instability detector) [s]'),
    ParamSpec('instability.slew_fraction', 0.3,
              'slew-limited share of samples above which the loop counts as unstable [-]'),
    ParamSpec('adc.saturation_dwell_s', 0.005,
              'ADC pinned at a rail for longer than this (and >= 64 samples) -> safe state [s]'),
    ParamSpec('setpoint.max_age_s', 1.0,
              'setpoints stamped older than this (vs the node clock) are rejected [s]'),
    ParamSpec('learning.enabled', _L.enabled,
              'learning runs update their table after each period (false: they replay the '
              'stored table unchanged)'),
    ParamSpec('learning.gain', _L.gain, 'learning gain, in (0, 2) [-]'),
    ParamSpec('learning.cutoff_hz', _L.cutoff_hz,
              'harmonics above this (and above 0.45 rate_hz) are not learned; '
              'design_controller sets it where the update still converges for the plant '
              'model with its gain +-10 % and modes +-3 % [Hz]'),
    ParamSpec('learning.plant_taps', list(_L.plant_taps),
              'the identified plant as the loop sees it (reference metres -> measured '
              'metres, delay included), lags -P..P, from design_controller; the learning '
              'inverts the loop built on it. [0.0]: no model, G = 1/two_dof.fir_taps, '
              "valid only inside that inverse's band [-]"),
    ParamSpec('learning.max_periods', _L.max_periods,
              'periods of a learning run that asks for 0 [-]'),
    ParamSpec('learning.max_correction_m', _L.max_correction_m,
              'bound on the learned correction of the reference [m]'),
    ParamSpec('learning.monitor_periods', _L.monitor_periods,
              'period e_rms growing this many times in a row freezes learning on the best '
              'table [-]'),
)
SPEC_BY_NAME = {s.name: s for s in SPECS}
_BOOL = {'feedforward.enabled', 'notch.enabled', 'feedback.enabled', 'lead.enabled', 'lag.enabled',
         'gain_trim.enabled', 'lockstep',
         'fast_loop.enabled',
         'two_dof.enabled', 'two_dof.stream_preview', 'learning.enabled'}
_ARRAYS = {'hysteresis.weights', 'hysteresis.thresholds', 'hysteresis.input_map',
           'two_dof.fir_taps', 'learning.plant_taps'}


def default_values() -> dict[str, Any]:
    return {s.name: s.default for s in SPECS}


def _number(values: ParamValues, name: str) -> float:
    v = values[name]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f'{name} must be a number, got {type(v).__name__}')
    if not math.isfinite(v):
        raise ValueError(f'{name} must be finite, got {v!r}')
    return float(v)


def check_types(values: ParamValues) -> None:
    """Type check of every known parameter (ROS typing is per name, so is ours)."""
    for name, v in values.items():
        if name not in SPEC_BY_NAME:
            continue
        if name in _BOOL:
            if not isinstance(v, bool):
                raise ValueError(f'{name} must be a bool')
        elif name in _ARRAYS:
            if isinstance(v, (str, bytes)) or not hasattr(v, '__len__'):
                raise ValueError(f'{name} must be a list of numbers')
            for x in v:
                if isinstance(x, bool) or not isinstance(x, (int, float)) \
                        or not math.isfinite(x):
                    raise ValueError(f'{name} must hold finite numbers only')
        else:
            _number(values, name)


def config_from_values(values: ParamValues) -> ChainConfig:
    """Full mapping of parameter values -> validated ChainConfig (ValueError on any fault)."""
    check_types(values)
    g = ChainConfig(
        rate_hz=_number(values, 'rate_hz'),
        feedforward_enabled=values['feedforward.enabled'],
        notch_enabled=values['notch.enabled'],
        feedback_enabled=values['feedback.enabled'],
        hysteresis=HysteresisParams(
            p1=_number(values, 'hysteresis.p1'), p2=_number(values, 'hysteresis.p2'),
            weights=tuple(float(x) for x in values['hysteresis.weights']),
            thresholds=tuple(float(x) for x in values['hysteresis.thresholds']),
            position_scale_m=_number(values, 'hysteresis.position_scale_m'),
            voltage_scale_v=_number(values, 'hysteresis.voltage_scale_v'),
            input_map=tuple(float(x) for x in values['hysteresis.input_map'])),
        notch=NotchParams(_number(values, 'notch.f0_hz'), _number(values, 'notch.zeta1'),
                          _number(values, 'notch.zeta2')),
        lead_enabled=values['lead.enabled'],
        lead=LeadParams(_number(values, 'lead.zero_hz'), _number(values, 'lead.pole_hz'),
                        _number(values, 'lead.lowpass_hz')),
        lag_enabled=values['lag.enabled'],
        lag=LagParams(_number(values, 'lag.zero_hz'), _number(values, 'lag.pole_hz')),
        gain_trim=GainTrimParams(values['gain_trim.enabled'],
                                 _number(values, 'gain_trim.time_constant_s')),
        kp=_number(values, 'pi.kp'), ki=_number(values, 'pi.ki'),
        lag_kp=_number(values, 'lag.kp'), lag_ki=_number(values, 'lag.ki'),
        limits=VoltageLimits(_number(values, 'limits.voltage_min_v'),
                             _number(values, 'limits.voltage_max_v'),
                             _number(values, 'limits.slew_rate_v_per_s')),
        position_min_m=_number(values, 'limits.position_min_m'),
        position_max_m=_number(values, 'limits.position_max_m'),
        safe_voltage_v=_number(values, 'safe_voltage_v'))
    supervisor_limits_from_values(values)
    identified_range_m(values)
    validate_taps([float(t) for t in values['two_dof.fir_taps']])
    if _number(values, 'setpoint.max_age_s') <= 0:
        raise ValueError('setpoint.max_age_s must be > 0')
    return g.validated()


def identified_range_m(values: ParamValues) -> tuple[float, float] | None:
    """(lowest, highest) displacement the hysteresis was identified over, or None if not
    known (both 0, the default). ValueError if the lowest is above the highest."""
    lo = _number(values, 'hysteresis.identified_min_m')
    hi = _number(values, 'hysteresis.identified_max_m')
    if lo > hi:
        raise ValueError('hysteresis.identified_min_m must be <= hysteresis.identified_max_m')
    return None if lo == hi else (lo, hi)


def outside_identified_range(span_m: tuple[float, float],
                             identified_m: tuple[float, float] | None) -> str:
    """'' or a warning: a reference from ``span_m[0]`` to ``span_m[1]`` leaves the range
    the hysteresis model was identified over (beyond it the inverse P-I extrapolates)."""
    if identified_m is None:
        return ''
    lo, hi = identified_m
    if span_m[0] >= lo and span_m[1] <= hi:
        return ''
    return (f'the reference spans {span_m[0] * 1e6:.2f}-{span_m[1] * 1e6:.2f} um, beyond the '
            f'{lo * 1e6:.2f}-{hi * 1e6:.2f} um the hysteresis was identified over: the '
            'inverse P-I extrapolates there (identify over more stroke)')


def supervisor_limits_from_values(values: ParamValues
                                  ) -> SupervisorLimits:
    for name in ('watchdog.timeout_s', 'divergence.error_max_m', 'divergence.dwell_s',
                 'adc.saturation_dwell_s', 'instability.window_s',
                 'instability.slew_fraction'):
        if _number(values, name) <= 0:
            raise ValueError(f'{name} must be > 0')
    return SupervisorLimits(
        divergence_error_max_m=_number(values, 'divergence.error_max_m'),
        divergence_dwell_s=_number(values, 'divergence.dwell_s'),
        adc_dwell_s=_number(values, 'adc.saturation_dwell_s'),
        instability_window_s=_number(values, 'instability.window_s'),
        instability_slew_fraction=_number(values, 'instability.slew_fraction'))


def hysteresis_values(params: HysteresisParams) -> dict[str, float | list[float]]:
    return {'hysteresis.p1': params.p1, 'hysteresis.p2': params.p2,
            'hysteresis.weights': list(params.weights),
            'hysteresis.thresholds': list(params.thresholds),
            'hysteresis.position_scale_m': params.position_scale_m,
            'hysteresis.voltage_scale_v': params.voltage_scale_v,
            'hysteresis.input_map': list(params.input_map)}


def settings_from_values(values: ParamValues) -> LoopSettings:
    """Full mapping of parameter values -> validated LoopSettings (ValueError on any fault)."""
    chain = config_from_values(values)
    return LoopSettings(
        chain=chain, supervision=supervisor_limits_from_values(values),
        two_dof_enabled=bool(values['two_dof.enabled']),
        two_dof_taps=tuple(float(t) for t in values['two_dof.fir_taps']),
        stream_preview=bool(values['two_dof.stream_preview']),
        setpoint_max_age_s=_number(values, 'setpoint.max_age_s'),
        learning=learning_settings_from_values(values, chain.rate_hz))


def _whole(values: ParamValues, name: str) -> int:
    v = _number(values, name)
    if v != int(v):
        raise ValueError(f'{name} must be a whole number, got {v!r}')
    return int(v)


def learning_settings_from_values(values: ParamValues, rate_hz: float) -> LearningSettings:
    return LearningSettings(
        enabled=bool(values['learning.enabled']), gain=_number(values, 'learning.gain'),
        cutoff_hz=_number(values, 'learning.cutoff_hz'),
        max_periods=_whole(values, 'learning.max_periods'),
        max_correction_m=_number(values, 'learning.max_correction_m'),
        monitor_periods=_whole(values, 'learning.monitor_periods'),
        plant_taps=tuple(float(t) for t in values['learning.plant_taps'])).validated(rate_hz)
