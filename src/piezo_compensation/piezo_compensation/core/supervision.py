"""Per-sample fault detection of the closed loop (docs/reliability.md B2, B3, B4, C3), without ROS.

Each detector turns a symptom that persists into a fault reason; the node latches it and the
chain goes to its safe state. All counters are plain ints/floats updated in O(1):

- bad samples: ``max_bad_samples`` non-finite measurements in a row (B3);
- ADC pinned: the ADC at a rail for longer than ``adc_dwell_s`` and for at least
  ``MIN_PINNED_SAMPLES`` samples in a row (B2). A stage at rest at 0 V reads the lower rail
  on about half of its samples (sensor noise around code 0); at 2 kHz a 5 ms dwell is 10
  samples, which noise alone fills about once a second. 64 in a row at p = 0.6 is ~1e-14
  per sample, while a pinned ADC fills them at any rate;
- divergence: |error| above ``divergence_error_max_m`` for longer than ``divergence_dwell_s``
  (B4: an inverted sensor drives the error away, the loop cannot pull it back);
- instability: the share of slew-limited samples, averaged over ``instability_window_s``,
  above ``instability_slew_fraction`` (C3). An unstable loop here oscillates near the
  resonance with a swing the slew limit cuts on most samples (55-100 % in the offline
  tests), while its error can stay below the divergence bound; a legitimate full-range
  step is slew-limited for ~15 samples (a share of ~7 % at its peak), a 100 Hz 60 um sine
  not at all.
"""

from dataclasses import dataclass

MIN_PINNED_SAMPLES = 64


@dataclass(frozen=True)
class SupervisorLimits:
    divergence_error_max_m: float = 30e-6
    divergence_dwell_s: float = 0.02
    adc_dwell_s: float = 0.005
    instability_window_s: float = 0.01
    instability_slew_fraction: float = 0.3
    max_bad_samples: int = 5


class LoopSupervisor:
    __slots__ = ('ts', 'lim', 'bad_in_row', 'adc_pinned', 'diverging', 'slew_share', '_alpha',
                 '_adc_pinned_max')

    def __init__(self, limits: SupervisorLimits, ts: float) -> None:
        self.ts = ts
        self.set_limits(limits)
        self.reset()

    def set_limits(self, limits: SupervisorLimits) -> None:
        self.lim = limits
        self._alpha = min(1.0, self.ts / limits.instability_window_s)
        self._adc_pinned_max = max(MIN_PINNED_SAMPLES, limits.adc_dwell_s / self.ts)

    def reset(self) -> None:
        self.bad_in_row = self.adc_pinned = self.diverging = 0
        self.slew_share = 0.0

    def state(self) -> tuple[int, int, int, float]:
        return (self.bad_in_row, self.adc_pinned, self.diverging, self.slew_share)

    def restore(self, state: tuple[int, int, int, float]) -> None:
        self.bad_in_row, self.adc_pinned, self.diverging, self.slew_share = state

    def measurement(self, finite: bool, adc_saturated: bool) -> str:
        """Check one measurement; returns a fault reason or ''."""
        if not finite:
            self.bad_in_row += 1
            if self.bad_in_row >= self.lim.max_bad_samples:
                return f'sensor: {self.bad_in_row} non-finite samples in a row'
        else:
            self.bad_in_row = 0
        if adc_saturated:
            self.adc_pinned += 1
            if self.adc_pinned > self._adc_pinned_max:
                return 'sensor: ADC pinned at a rail'
        else:
            self.adc_pinned = 0
        return ''

    def loop(self, error_m: float, slew_limited: bool) -> str:
        """Check one closed-loop step; returns a fault reason or ''."""
        if error_m > self.lim.divergence_error_max_m or \
                error_m < -self.lim.divergence_error_max_m:
            self.diverging += 1
            if self.diverging * self.ts > self.lim.divergence_dwell_s:
                return ('divergence: tracking error beyond bound '
                        '(unstable gains or inverted sensor?)')
        else:
            self.diverging = 0
        self.slew_share += self._alpha * ((1.0 if slew_limited else 0.0) - self.slew_share)
        if self.slew_share > self.lim.instability_slew_fraction:
            return (f'instability: slew-limited on {self.slew_share * 100:.0f} % of the last '
                    f'{self.lim.instability_window_s * 1e3:g} ms (oscillating loop)')
        return ''


class StreamWatchdog:
    """Loss of the sample stream, judged by a check that runs every ``check_period_s`` on
    the wall clock (the node's timer), without ROS.

    ``sample(now_s)`` records a sign of life; ``check(now_s)`` says whether the stream has
    been silent for longer than ``timeout_s`` while this checker itself ran on time. A
    check that comes more than two periods after the previous one means the process was not
    running (paused, starved of CPU, blocked by a caller): the samples that arrived
    meanwhile still wait in its queue, so that gap is no evidence against the stream and
    the measurement starts again. ``hold()`` stops judging (a planned stop of the stream,
    such as a deactivated driver); the next ``sample`` arms it again.
    """

    __slots__ = ('timeout_s', 'check_period_s', 'last_sample_s', '_last_check_s')

    def __init__(self, timeout_s: float, check_period_s: float, now_s: float) -> None:
        self.timeout_s = timeout_s
        self.check_period_s = check_period_s
        self.last_sample_s: float | None = None       # None: not armed
        self._last_check_s = now_s

    def sample(self, now_s: float) -> None:
        self.last_sample_s = now_s

    def hold(self) -> None:
        self.last_sample_s = None

    @property
    def armed(self) -> bool:
        return self.last_sample_s is not None

    def check(self, now_s: float) -> bool:
        """True once when the stream stopped (it disarms until the next sample)."""
        late = now_s - self._last_check_s > 2.0 * self.check_period_s
        self._last_check_s = now_s
        if self.last_sample_s is None:
            return False
        if late:
            self.last_sample_s = now_s
            return False
        if now_s - self.last_sample_s > self.timeout_s:
            self.last_sample_s = None
            return True
        return False
