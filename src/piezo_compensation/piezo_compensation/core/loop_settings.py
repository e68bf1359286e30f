"""One validated parameter set of a :class:`~.control_loop.ControlLoop`.

Frozen: the node builds a new one from its parameters (``parameters.settings_from_values``)
and hands it to the loop, which takes it at a sample boundary (``ControlLoop.request``).
"""

from collections import deque
from dataclasses import dataclass, field

from .chain import ChainConfig
from .learning import LearningSettings
from .supervision import SupervisorLimits

SETPOINT_MAX_ABS_M = 1.0        # a finite number beyond 1 m is no position of a piezo stage


@dataclass(frozen=True)
class LoopSettings:
    """One validated parameter set of the loop (``parameters.settings_from_values``)."""

    chain: ChainConfig
    supervision: SupervisorLimits
    two_dof_enabled: bool = False
    two_dof_taps: tuple[float, ...] = (1.0,)
    stream_preview: bool = False
    setpoint_max_age_s: float = 1.0
    learning: LearningSettings = field(default_factory=LearningSettings)

    def refusal_for(self, rate_hz: float, present_v: float) -> str:
        """Why a loop at ``rate_hz`` whose output is ``present_v`` must not take these
        settings ('' if it may): another rate (read-only), bad learning settings, or
        voltage limits that exclude the present output (the clamp would move it by more
        than the slew limit in one sample; such limits are reached step by step)."""
        if self.chain.rate_hz != rate_hz:
            return 'rate_hz is read-only'
        try:
            self.learning.validated(rate_hz)
        except ValueError as exc:
            return str(exc)
        lim = self.chain.limits
        if not lim.voltage_min_v <= present_v <= lim.voltage_max_v:
            return (f'limits.voltage_min_v..voltage_max_v = {lim.voltage_min_v:g}..'
                    f'{lim.voltage_max_v:g} V exclude the present output {present_v:.3f} V '
                    '(the output would jump past the slew limit); move the stage inside the '
                    'new range first')
        return ''

    def setpoint_refusal(self, position_m: float, age_s: float, last_m: float) -> str:
        """Why a setpoint is refused ('' if it is not): not finite, beyond 1 m, or stamped
        more than ``setpoint_max_age_s`` away from now (``age_s``; 0: unstamped). The loop
        keeps ``last_m``, its last valid one."""
        if not (position_m == position_m and abs(position_m) <= SETPOINT_MAX_ABS_M):
            return (f'setpoint {position_m!r} rejected (not a finite position in m); '
                    f'last valid {last_m:g} m kept')
        max_age = self.setpoint_max_age_s
        if not -max_age <= age_s <= max_age:
            return f'setpoint rejected: stamp {age_s:+.3f} s from now (limit {max_age:g} s)'
        return ''

    @property
    def preview_active(self) -> bool:
        """Streamed setpoints go through the preview FIR (they are delayed by P samples)."""
        return self.two_dof_enabled and self.stream_preview and len(self.two_dof_taps) > 1


class SettingsMailbox(deque[LoopSettings]):
    """The settings requested for the next sample boundary: one slot, the latest request
    wins. A deque because its append and popleft are atomic, so a request from the
    executor thread while the fast loop's thread steps is never lost or half taken, and
    its truth test (is one pending?) costs the per-sample path no Python call."""

    def __init__(self) -> None:
        super().__init__(maxlen=1)

    def latest(self, present: LoopSettings) -> LoopSettings:
        """The settings the next sample will run with: the pending ones, or ``present``."""
        try:
            return self[0]
        except IndexError:               # none pending (or taken by the loop just now)
            return present
