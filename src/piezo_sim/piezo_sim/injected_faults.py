"""Faults a simulated backend plays on request (the soaks' test hook): DAC writes that
raise, ADC readings that are NaN, pinned at a rail or frozen. One definition for the
single-axis ``SimBackend`` and the stage's ``SimStageChannel``."""

import math
from typing import Any

from piezo_stage_driver.backends.base import BackendError

ADC_MODES = ('normal', 'nan', 'pinned_high', 'pinned_low', 'frozen')


class InjectedFaults:
    """What is still to come: ``write_failures`` writes that raise, ``adc_left`` readings
    of ``adc_mode``; and the last true reading (what 'frozen' repeats)."""

    def __init__(self) -> None:
        self.write_failures = 0
        self.adc_mode, self.adc_left = 'normal', 0
        self.last_reading: tuple[float, int] | None = None

    def set(self, write_failures: int = 0, adc_mode: str = 'normal',
            adc_samples: int = 0) -> str:
        """The next ``write_failures`` writes raise (a DAC that stops answering: many), the
        next ``adc_samples`` reads are ``adc_mode``; what was set."""
        if adc_mode not in ADC_MODES:
            raise ValueError(f'unknown adc_mode {adc_mode!r}: one of {", ".join(ADC_MODES)}')
        self.write_failures = int(write_failures)
        self.adc_mode, self.adc_left = adc_mode, int(adc_samples)
        return f'{write_failures} write failures, {adc_samples} reads {adc_mode}'

    def left(self) -> tuple[int, int]:
        """(writes, reads) of the injected faults still to come."""
        return self.write_failures, self.adc_left

    def check_write(self) -> None:
        """Raise if this write is one of the failures still to come."""
        if self.write_failures:
            self.write_failures -= 1
            raise BackendError('injected DAC write failure')

    def reading(self, adc: Any, true_reading: tuple[float, int]) -> tuple[float, int]:
        """What this read returns: an injected reading while some are to come, else the
        true one (kept for 'frozen')."""
        if self.adc_left:
            self.adc_left -= 1
            injected = self._injected(adc)
            if injected is not None:
                return injected
        self.last_reading = true_reading
        return true_reading

    def _injected(self, adc: Any) -> tuple[float, int] | None:
        mode = self.adc_mode
        if mode == 'nan':
            return math.nan, -1
        if mode == 'pinned_high':
            return adc.volts(adc.max_code), adc.max_code
        if mode == 'pinned_low':
            return adc.volts(0), 0
        if mode == 'frozen':
            return self.last_reading
        return None

    def state(self) -> tuple[Any, ...]:
        return (self.write_failures, self.adc_mode, self.adc_left, self.last_reading)

    def restore(self, state: tuple[Any, ...]) -> None:
        self.write_failures, self.adc_mode, self.adc_left, self.last_reading = state
