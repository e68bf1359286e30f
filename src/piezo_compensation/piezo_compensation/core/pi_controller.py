"""Discrete PI controller (eq. 10-11) with conditional-integration anti-windup.

u[k] = kp e[k] + I[k],  I[k+1] = I[k] + ki Ts e[k]  (forward Euler; I carries the integral
term in output units so a ki change is bumpless by construction; a kp change is made
bumpless by moving I by -(kp_new - kp_old) e[k-1]).

Anti-windup: the caller says after each sample whether the actuator was pushed against a
limit (``saturated_high``/``saturated_low``); integration in that direction is skipped, and
I is clamped to [integral_min, integral_max] in any case, so 10 s at the clamp cannot wind
the integrator beyond the reachable range.
"""


class PIController:
    __slots__ = ('kp', 'ki', 'ts', 'integral', 'integral_min', 'integral_max', '_last_error',
                 'frozen')

    def __init__(self, kp: float, ki: float, ts: float, integral_min: float = -float('inf'),
                 integral_max: float = float('inf')) -> None:
        self.kp, self.ki, self.ts = float(kp), float(ki), float(ts)
        self.integral = 0.0
        self.integral_min, self.integral_max = integral_min, integral_max
        self._last_error = 0.0
        self.frozen = False

    def set_gains(self, kp: float, ki: float) -> None:
        """Bumpless: the output for the last error is the same before and after."""
        self.integral -= (kp - self.kp) * self._last_error
        self.kp, self.ki = float(kp), float(ki)

    def reset(self, integral: float = 0.0) -> None:
        self.integral = integral
        self._last_error = 0.0

    def state(self) -> tuple[float, float, bool]:
        """(integral, last error, frozen): what the next step depends on beyond the gains."""
        return (self.integral, self._last_error, self.frozen)

    def restore(self, state: tuple[float, float, bool]) -> None:
        self.integral, self._last_error, self.frozen = state

    def step(self, error: float, saturated_high: bool = False, saturated_low: bool = False
             ) -> float:
        """Output for this sample; integrates this sample's error for the next one."""
        u = self.kp * error + self.integral
        self._last_error = error
        if not self.frozen and not ((saturated_high and error > 0.0)
                                    or (saturated_low and error < 0.0)):
            i = self.integral + self.ki * self.ts * error
            if i > self.integral_max:
                i = self.integral_max
            elif i < self.integral_min:
                i = self.integral_min
            self.integral = i
        return u
