"""In-memory backend for tests and dry runs: a write log and injectable faults.

The ADC reads a static loopback of the DAC (``fake.loopback_m_per_v`` metres per piezo volt
through the sensor gain) on top of ``sensor_offset_v`` (a bridge offset, so that 0 V does not
read as an ADC pinned at its lower rail), so a closed loop on it settles. Faults are switched
on by setting attributes: ``write_failures`` (next n writes raise), ``adc_mode`` ('normal',
'frozen', 'pinned_low', 'pinned_high', 'nan', 'error').
"""

import collections
import math
import time
from collections.abc import Mapping
from typing import Any

from .base import BackendError, FullScaleBackend, register

LogEntry = tuple[float, float, int]      # (monotonic s, dac_v, code) of one write


class FakeBackend(FullScaleBackend):
    def __init__(self, dac_bits: int = 16, dac_full_scale_v: float = 10.0, adc_bits: int = 16,
                 adc_full_scale_v: float = 10.0, amplifier_gain: float = 15.0,
                 sensor_gain_m_per_v: float = 7.5e-6, loopback_m_per_v: float = 0.5e-6,
                 initial_dac_v: float = 0.0, sensor_offset_v: float = 0.1,
                 log_limit: int | None = None) -> None:
        super().__init__(dac_bits, dac_full_scale_v, adc_bits, adc_full_scale_v)
        self._args = dict(dac_bits=dac_bits, dac_full_scale_v=dac_full_scale_v,
                          adc_bits=adc_bits, adc_full_scale_v=adc_full_scale_v,
                          amplifier_gain=amplifier_gain, sensor_gain_m_per_v=sensor_gain_m_per_v,
                          loopback_m_per_v=loopback_m_per_v, initial_dac_v=initial_dac_v,
                          sensor_offset_v=sensor_offset_v, log_limit=log_limit)
        self._adc_v_per_dac_v = amplifier_gain * loopback_m_per_v / sensor_gain_m_per_v
        self.sensor_offset_v = sensor_offset_v
        self.held_dac_v = initial_dac_v     # survives close(): a real DAC holds its value
        # (monotonic s, dac_v, code) per successful write; a list (tests slice it), or the
        # last log_limit writes for long dry runs so memory stays flat
        self.log: list[LogEntry] | collections.deque[LogEntry] = (
            [] if log_limit is None else collections.deque(maxlen=log_limit))
        self.write_failures = 0
        self.adc_mode = 'normal'
        self._frozen: tuple[float, int] | None = None

    def write_voltage(self, dac_v: float) -> tuple[int, bool]:
        code, clamped = self._code(dac_v)
        if self.write_failures > 0:
            self.write_failures -= 1
            raise BackendError('injected DAC write failure')
        self.held_dac_v = self.dac.volts(code)
        self.log.append((time.monotonic(), self.held_dac_v, code))
        return code, clamped

    def read_voltage(self) -> tuple[float, int]:
        mode = self.adc_mode
        if mode == 'error':
            raise BackendError('injected ADC read failure')
        if mode == 'nan':
            return math.nan, -1
        if mode == 'pinned_low':
            return self.adc.volts(0), 0
        if mode == 'pinned_high':
            return self.adc.volts(self.adc.max_code), self.adc.max_code
        if mode == 'frozen' and self._frozen is not None:
            return self._frozen
        code, _ = self.adc.code(self.sensor_offset_v + self.held_dac_v * self._adc_v_per_dac_v)
        reading = (self.adc.volts(code), code)
        self._frozen = reading
        return reading

    def read_back_voltage(self) -> float:
        return self.held_dac_v

    def construction_args(self) -> dict[str, Any]:
        return dict(self._args)

    def state(self) -> tuple[Any, ...]:
        """What the DAC holds, the write log, the injected faults."""
        return (self.held_dac_v, tuple(self.log), self.write_failures, self.adc_mode,
                self._frozen)

    def restore(self, state: tuple[Any, ...]) -> None:
        held, log, self.write_failures, self.adc_mode, self._frozen = state
        self.held_dac_v = held
        self.log.clear()
        self.log.extend(log)


def _factory(p: Mapping[str, Any]) -> FakeBackend:
    return FakeBackend(p['dac.bits'], p['dac.full_scale_v'], p['adc.bits'], p['adc.full_scale_v'],
                       p['amplifier.gain'], p['sensor.gain_m_per_v'], p['fake.loopback_m_per_v'],
                       log_limit=10000)


register('fake', _factory)
