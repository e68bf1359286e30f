"""One control sample of the integrated controller (Fig. 11 of the paper).

reference -> clamp to position limits -> (-measured) -> [lag] -> PI -> [lead] -> notch ->
inverse P-I -> voltage clamp and slew limit -> voltage.  Switches: ``feedback_enabled`` off
means the PI is bypassed (its output is the reference: open-loop); ``lead_enabled`` on puts
the phase-lead section of ``lead.py`` after the PI (not in the paper: a feedback that buys
bandwidth, tuned by ``design.autotune_lead``); ``lag_enabled`` on puts the phase-lag of
``lag.py`` on the error before the PI (not in the paper: loop gain below a few tens of hertz,
placed by ``design.autotune_lag``, with its own PI gains ``lag_kp``, ``lag_ki``; bypassed,
with the PI back on ``kp``, ``ki``, during learning runs: ``bypass_lag``);
``notch_enabled`` off bypasses the
notch; ``feedforward_enabled`` off replaces the inverse P-I with the linear map
v = voltage_scale_v * y / position_scale_m (the paper's uncompensated open loop, Fig. 8);
``gain_trim.enabled`` on divides the command the inverse P-I gets by the stage's gain as
estimated online against the model (``gain_trim.py``; not in the paper; frozen during
learning runs).

The configuration is an immutable ``ChainConfig``; ``apply()`` swaps it in between two
samples, so a step never sees half of an update (C5), and PI gain changes are bumpless.
Safe state: ``latch_fault()`` freezes the integrator and ramps the output to the safe
voltage within the slew limit until ``reset_fault()``.
"""

import math
from dataclasses import dataclass, field, replace
from typing import Any

from piezo_common.fault_latch import FaultLatch, LatchHolder
from piezo_common.limits import OutputLimiter, VoltageLimits

from .gain_trim import GainTrim, GainTrimParams
from .hysteresis import HysteresisParams, ModifiedPrandtlIshlinskii, monotonic_input_limit_m
from .lag import LagParams, lag_biquad_coefficients
from .lead import LeadParams, lead_biquad_coefficients
from .notch import NotchParams, biquad_coefficients
from .pi_controller import PIController
from .sections import Biquad
from .snapshots import ChainState


@dataclass(frozen=True)
class ChainConfig:
    rate_hz: float = 20000.0
    feedforward_enabled: bool = True
    notch_enabled: bool = False
    feedback_enabled: bool = True
    hysteresis: HysteresisParams = field(default_factory=HysteresisParams)
    notch: NotchParams = field(default_factory=NotchParams)
    lead_enabled: bool = False
    lead: LeadParams = field(default_factory=LeadParams)
    lag_enabled: bool = False
    lag: LagParams = field(default_factory=LagParams)
    gain_trim: GainTrimParams = field(default_factory=GainTrimParams)
    kp: float = 0.1
    ki: float = 100.0
    # The PI's gains while the lag is in the loop (< 0: kp, ki): the loop with the lag is
    # tuned on its own (design_controller: to the tracking targets' gain margin, 6 dB); the
    # one without it, which learning runs play, keeps the margin learning needs (7 dB).
    lag_kp: float = -1.0
    lag_ki: float = -1.0
    limits: VoltageLimits = field(default_factory=VoltageLimits)
    position_min_m: float = 0.0
    position_max_m: float = 75e-6
    safe_voltage_v: float = 0.0

    def validated(self) -> 'ChainConfig':
        """Return self, or raise ValueError naming the offending parameter."""
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError('rate_hz must be > 0')
        self.hysteresis.validated()
        self.notch.validated(self.rate_hz)
        if self.lead_enabled:          # off, its frequencies may be anything (any rate)
            self.lead.validated(self.rate_hz)
        if self.lag_enabled:
            self.lag.validated(self.rate_hz)
        self.gain_trim.validated()
        self.limits.validated()
        for name in ('kp', 'ki'):
            g = getattr(self, name)
            if not math.isfinite(g) or g < 0:
                raise ValueError(f'pi.{name} = {g!r} must be a finite number >= 0')
            g = getattr(self, f'lag_{name}')
            if not math.isfinite(g):
                raise ValueError(f'lag.{name} = {g!r} must be finite (< 0: pi.{name})')
        if not (math.isfinite(self.position_min_m) and math.isfinite(self.position_max_m)
                and self.position_min_m < self.position_max_m):
            raise ValueError('limits.position_min_m must be < limits.position_max_m, finite')
        if not (self.limits.voltage_min_v <= self.safe_voltage_v <= self.limits.voltage_max_v):
            raise ValueError('safe_voltage_v must lie within the voltage limits')
        return self

    def with_(self, **changes: Any) -> 'ChainConfig':
        return replace(self, **changes)

    def pi_gains(self, lag_in_loop: bool) -> tuple[float, float]:
        """(kp, ki) the PI runs with, the lag in the loop (on, not bypassed) or not."""
        if lag_in_loop and self.lag_enabled:
            return (self.kp if self.lag_kp < 0 else self.lag_kp,
                    self.ki if self.lag_ki < 0 else self.lag_ki)
        return self.kp, self.ki


class CompensationChain(LatchHolder):
    """Stateful per-sample controller; every block's state is explicit and resettable."""

    def __init__(self, config: ChainConfig, initial_voltage_v: float | None = None) -> None:
        config.validated()
        self.config = config
        self.ts = 1.0 / config.rate_hz
        self.inverse = ModifiedPrandtlIshlinskii(config.hysteresis)
        self.notch = Biquad(biquad_coefficients(config.notch, config.rate_hz))
        self.lead = Biquad(_lead_coefficients(config))
        self.lag = Biquad(_lag_coefficients(config))
        self.lag_bypassed = False
        self.trim = GainTrim(config.gain_trim, config.rate_hz)
        self._trimmed_command_m = 0.0      # what the inverse P-I was given, after the trim
        self.pi = PIController(*config.pi_gains(True), self.ts)
        self.limiter = OutputLimiter(config.limits, self.ts, initial_voltage_v)
        self._set_integral_bounds(config)
        # the fault: this chain's own latch, or a stage's shared by every part of it
        # (``use_latch``; piezo_common.fault_latch)
        self.latch = FaultLatch()
        self.latch.join(self, 'compensation')
        # Published per sample (ControllerState):
        self.reference_m = self.error_m = self.pi_output_m = self.notch_output_m = 0.0
        self.voltage_v = self.limiter.last_v
        self.position_limited = False
        self._ff_active = False
        self._ff_last = 0.0
        self._inverse_limit_m = self._inverse_input_limit(config)
        self.inverse_clamped = 0           # +1 / -1: the inverse's input was clamped high / low

    @staticmethod
    def _inverse_input_limit(c: ChainConfig) -> float:
        # 95 % of the fold of the cubic: inside it the inverse P-I is increasing, so more
        # command always means more voltage (see hysteresis.monotonic_input_limit_m)
        return 0.95 * monotonic_input_limit_m(c.hysteresis)

    def _set_integral_bounds(self, c: ChainConfig) -> None:
        # The integrator only needs to reach the position range (plus its own size as margin
        # for model error); beyond that it would just be wind-up.
        span = c.position_max_m - c.position_min_m
        self.pi.integral_min = c.position_min_m - span
        self.pi.integral_max = c.position_max_m + span

    def apply(self, config: ChainConfig) -> None:
        """Take a new validated configuration at this sample boundary."""
        config.validated()
        old = self.config
        if config.rate_hz != old.rate_hz:
            raise ValueError('rate_hz is read-only')
        if config.hysteresis != old.hysteresis:
            self.inverse.set_params(config.hysteresis)
            self._inverse_limit_m = self._inverse_input_limit(config)
            self.trim.reset()              # its gain was against the old model
        if config.gain_trim != old.gain_trim:
            self.trim.set_time_constant(config.gain_trim.time_constant_s)
            if config.gain_trim.enabled and not old.gain_trim.enabled:
                self.trim.reset()          # an estimate from before may be stale
        self._apply_sections(config, old)
        gains = config.pi_gains(not self.lag_bypassed)
        if gains != old.pi_gains(not self.lag_bypassed):
            self.pi.set_gains(*gains)
        if config.limits != old.limits:
            self.limiter.set_limits(config.limits, self.ts)
        if config.feedback_enabled and not old.feedback_enabled:
            # Bumpless transfer from open loop: the integrator takes over the reference.
            self.pi.reset(self.reference_m)
            self.lag.reset_to(0.0)
        self._set_integral_bounds(config)
        self.config = config

    def _apply_sections(self, config: ChainConfig, old: ChainConfig) -> None:
        """The notch, lead and lag of ``config``: new coefficients, and a section switched on
        starts from the state that makes it transparent (no transient)."""
        if config.notch != old.notch:
            self.notch.set_coefficients(biquad_coefficients(config.notch, config.rate_hz))
        if (config.lead_enabled, config.lead) != (old.lead_enabled, old.lead):
            self.lead.set_coefficients(_lead_coefficients(config))
        if (config.lag_enabled, config.lag) != (old.lag_enabled, old.lag):
            self.lag.set_coefficients(_lag_coefficients(config))
        if config.lead_enabled and not old.lead_enabled:
            self.lead.reset_to(self.pi_output_m)
        if config.notch_enabled and not old.notch_enabled:
            self.notch.reset_to(self.pi_output_m)
        if config.lag_enabled and not old.lag_enabled:
            self.lag.reset_to(0.0)                  # on the error: from rest

    def snapshot(self) -> ChainState:
        return ChainState(tuple(self.inverse.state), self.notch.state, self.lead.state,
                          self.lag.state, self.lag_bypassed, self.pi.state(),
                          self.limiter.state(),
                          (self.reference_m, self.error_m, self.pi_output_m,
                           self.notch_output_m, self.voltage_v),
                          self.position_limited, self.fault_reason, self.fault,
                          self._ff_active, self._ff_last, self.inverse_clamped,
                          self.trim.state(), self._trimmed_command_m)

    def restore(self, s: ChainState) -> None:
        """The state of ``snapshot`` on a chain built from the same configuration."""
        if len(s.inverse) != len(self.inverse.state):
            raise ValueError(f'{len(s.inverse)} operator states for '
                             f'{len(self.inverse.state)} operators')
        self.inverse.state = list(s.inverse)
        self.notch.s1, self.notch.s2 = s.notch
        self.lead.s1, self.lead.s2 = s.lead
        self.lag.s1, self.lag.s2 = s.lag
        self.lag_bypassed = s.lag_bypassed
        self.pi.kp, self.pi.ki = self.config.pi_gains(not s.lag_bypassed)
        self.pi.restore(s.pi)
        self.limiter.restore(s.limiter)
        (self.reference_m, self.error_m, self.pi_output_m, self.notch_output_m,
         self.voltage_v) = s.outputs
        self.position_limited = s.position_limited
        self.latch.restore(self, s.fault_reason if s.fault else '')
        self._ff_active, self._ff_last, self.inverse_clamped = \
            s.ff_active, s.ff_last_m, s.inverse_clamped
        self.trim.restore(s.gain_trim)
        self._trimmed_command_m = s.trimmed_command_m

    def bypass_lag(self, bypassed: bool) -> None:
        """Run the PI on the plain error (True) or through the lag, when it is on (False);
        the section restarts from rest either way (it acts on the error, which is small).

        Why: a learning run cancels the periodic error itself, and learning with the lag
        in the loop (its gains tuned to 6 dB) was not robust: at 5 kHz with the plant's
        gain 10 % high it froze at 0.6-1.3 % where without it it reached 0.15-0.36 %.
        ``ControlLoop`` bypasses it once a learning run has observed its first period
        with it (``PeriodicLearner.observing``).
        The PI changes to the gains of the loop it is now in (``ChainConfig.pi_gains``),
        bumplessly."""
        if bypassed != self.lag_bypassed:
            self.lag_bypassed = bypassed
            self.lag.reset_to(0.0)
            gains = self.config.pi_gains(not bypassed)
            if gains != (self.pi.kp, self.pi.ki):
                self.pi.set_gains(*gains)       # bumpless

    def set_learning_run(self, learning: bool, lag_bypassed: bool) -> None:
        """A learning run starts (True) or ends: the gain trim frozen while it plays (the
        learner cancels the periodic error, a gain error included, against a plant that
        must not move under it); the lag bypassed (``bypass_lag``) once the run learns,
        after it has observed a period with the loop a run seen once plays."""
        self.bypass_lag(lag_bypassed)
        self.trim.frozen = learning

    def limit_hit(self) -> str:
        """What this step hit that a learning period must not learn from ('' if nothing):
        a fault, the voltage or slew limit, the position clamp."""
        lim = self.limiter
        if self.fault:
            return f'fault: {self.fault_reason}'
        if lim.saturated_high or lim.saturated_low:
            return 'the voltage limit was hit'
        if lim.slew_limited:
            return 'the slew limit was hit'
        if self.position_limited:
            return 'the reference was clamped to the position limits'
        return ''

    def latch_fault(self, reason: str) -> bool:
        """Safe state: integrator frozen, output ramps to the safe voltage. True if this
        latched a new fault (the first reason stays)."""
        return self.latch.latch(self, reason)

    def reset_fault(self) -> None:
        """Explicit reset (of the stage's fault, for every part that shares it)."""
        self.latch.reset()

    def fault_latched(self) -> None:
        self.pi.frozen = True

    def fault_cleared(self) -> None:
        """Back to control from the present output, integrator cleared."""
        self.pi.frozen = False
        self.pi.reset(0.0)
        self.inverse.reset()
        self.lead.reset_to(0.0)
        self.lag.reset_to(0.0)
        self.notch.reset_to(0.0)
        self.trim.restart()                # the stage's gain did not change; the signals did

    def _inverse_step(self, u: float) -> float:
        """The inverse P-I on ``u`` clamped inside its increasing range (noted for the
        PI's anti-windup at the next sample)."""
        top = self._inverse_limit_m
        if u > top:
            u, self.inverse_clamped = top, 1
        elif u < -top:
            u, self.inverse_clamped = -top, -1
        else:
            self.inverse_clamped = 0
        return self.inverse.step(u)

    def step_voltage(self, voltage_v: float, measured_m: float) -> float:
        """Open-loop voltage sample (identification runs): only the last stage acts."""
        if self.latch.reason:
            voltage_v = self.config.safe_voltage_v
        self.reference_m = self.error_m = self.pi_output_m = self.notch_output_m = 0.0
        self.position_limited = False
        self.trim.restart()                # this sample is not the model's: nothing learned
        self.voltage_v = self.limiter.step(voltage_v)
        return self.voltage_v

    def _feedback(self, c: ChainConfig, r: float, measured_m: float) -> float:
        """[lag on the error,] PI (anti-windup from the last stage's flags and the inverse's
        input clamp), then the lead section when it is on."""
        lim = self.limiter
        e = r - measured_m
        self.error_m = e
        if c.lag_enabled and not self.lag_bypassed:
            e = self.lag.step(e)        # what the PI integrates, and its anti-windup's sign
        clamped = self.inverse_clamped
        u = self.pi.step(e, lim.saturated_high or clamped > 0 or (lim.slew_limited and e > 0.0),
                         lim.saturated_low or clamped < 0 or (lim.slew_limited and e < 0.0))
        self.pi_output_m = u
        return self.lead.step(u) if c.lead_enabled else u

    def _open_loop(self, r: float, measured_m: float) -> float:
        self.error_m = r - measured_m
        self.pi_output_m = r
        return r

    def _switch_feedforward(self, feedforward_m: float | None) -> None:
        # Bumpless 2-DOF switching: with the feedforward on, u = u_ff + N(PI); the PI
        # integral (and the notch state) hand over / take back the feedforward's value.
        shift = -feedforward_m if feedforward_m is not None else self._ff_last
        self.pi.integral += shift
        self.lead.reset_to(self.pi_output_m + shift)
        self.notch.reset_to(self.pi_output_m + shift)
        self._ff_active = feedforward_m is not None

    def _within_position_limits(self, c: ChainConfig, r: float) -> float:
        """The user's reference clamped to the position limits (noted for the record)."""
        if r > c.position_max_m:
            self.position_limited = True
            return c.position_max_m
        if r < c.position_min_m:
            self.position_limited = True
            return c.position_min_m
        self.position_limited = False
        return r

    def step(self, reference_m: float, measured_m: float, feedforward_m: float | None = None,
             correction_m: float = 0.0) -> float:
        """One sample: returns the voltage [V] for the DAC (always finite, within limits).

        ``feedforward_m``: the 2-DOF feedforward for this sample [m] (``feedforward.py``),
        added after the notch, before the inverse P-I; None = one degree of freedom.
        ``correction_m``: a learned correction (``learning.py``, bounded there) added to the
        reference after the position clamp: the limits apply to the user's reference, the
        correction may reach past them (the voltage clamp and slew limit still hold).
        """
        c = self.config
        lim = self.limiter
        if not (math.isfinite(reference_m) and math.isfinite(measured_m)):
            # Never integrate or filter a non-finite number: hold the output (the node
            # rejects such samples before they get here; this is the last line).
            self.voltage_v = lim.step(self.voltage_v)
            return self.voltage_v
        if self.latch.reason:
            self.voltage_v = lim.step(c.safe_voltage_v)
            return self.voltage_v
        r = self._within_position_limits(c, reference_m) + correction_m
        self.reference_m = r
        if c.gain_trim.enabled:
            self.trim.update(self._trimmed_command_m, measured_m,
                             lim.saturated_high or lim.saturated_low or lim.slew_limited
                             or self.inverse_clamped != 0)
        ff = feedforward_m
        if (ff is not None) != self._ff_active and c.feedback_enabled:
            self._switch_feedforward(ff)
        if c.feedback_enabled:
            u = self._feedback(c, r, measured_m)
        else:
            u = self._open_loop(r, measured_m)
        if c.notch_enabled:
            u = self.notch.step(u)
        self.notch_output_m = u
        if ff is not None:
            self._ff_last = ff
            u = ff + u if c.feedback_enabled else ff
        if c.gain_trim.enabled:
            u *= self.trim.inverse_gain
            self._trimmed_command_m = u
        if c.feedforward_enabled:
            v = self._inverse_step(u)
        else:
            h = c.hysteresis
            v = h.voltage_scale_v * u / h.position_scale_m
        self.voltage_v = lim.step(v)
        return self.voltage_v


def _lead_coefficients(c: ChainConfig) -> tuple[float, ...]:
    """The lead section's biquad; a pass-through while it is off (its frequencies may then
    be invalid at this rate: a placeholder must not stop a configuration)."""
    if not c.lead_enabled:
        return (1.0, 0.0, 0.0, 0.0, 0.0)
    return lead_biquad_coefficients(c.lead, c.rate_hz)


def _lag_coefficients(c: ChainConfig) -> tuple[float, ...]:
    """The lag section's; a pass-through while it is off (as ``_lead_coefficients``)."""
    if not c.lag_enabled:
        return (1.0, 0.0, 0.0, 0.0, 0.0)
    return lag_biquad_coefficients(c.lag, c.rate_hz)
