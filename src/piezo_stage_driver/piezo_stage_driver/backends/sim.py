"""The simulated stage as a driver backend: the plant runs inside the driver's sample loop.

Why: the hardware path (lifecycle driver, wall clock, fast loop, limits, watchdogs) then runs
end to end without hardware: ``run_hardware -p backend:=sim``. The plant is
``piezo_sim.plant.PiezoStagePlant`` at the driver's ``rate_hz`` with its own DAC and ADC
quantisation; it advances one sample per DAC write, in the graph's order: the reading of
sample k is y_k, the write of v_k gives y_{k+1}. piezo_sim (and scipy) is imported only
when this backend is created, so starting the driver on real hardware never loads them.
"""

from collections.abc import Mapping
from typing import Any

from .base import FullScaleBackend, register


class SimBackend(FullScaleBackend):
    def __init__(self, rate_hz: float, dac_bits: int = 16, dac_full_scale_v: float = 10.0,
                 adc_bits: int = 16, adc_full_scale_v: float = 10.0,
                 amplifier_gain: float = 15.0, sensor_gain_m_per_v: float = 7.5e-6,
                 seed: int = 0) -> None:
        from piezo_sim.plant import PiezoStagePlant, PlantParams
        self.plant = PiezoStagePlant(PlantParams(
            rate_hz=rate_hz, dac_bits=dac_bits, dac_full_scale_v=dac_full_scale_v,
            adc_bits=adc_bits, adc_full_scale_v=adc_full_scale_v,
            amplifier_gain=amplifier_gain, sensor_gain_m_per_v=sensor_gain_m_per_v,
            seed=seed))
        super().__init__(dac_bits, dac_full_scale_v, adc_bits, adc_full_scale_v)
        self._gain = amplifier_gain
        self.held_dac_v = 0.0
        self._out = self.plant.step(0.0)

    def write_voltage(self, dac_v: float) -> tuple[int, bool]:
        code, clamped = self._code(dac_v)
        self.held_dac_v = self.dac.volts(code)
        self._out = self.plant.step(self.held_dac_v * self._gain)
        return code, clamped

    def read_voltage(self) -> tuple[float, int]:
        out = self._out
        code, _ = self.adc.code(out.sensor_voltage_v)
        return self.adc.volts(code), code

    def read_back_voltage(self) -> float:
        return self.held_dac_v


def _factory(p: Mapping[str, Any]) -> SimBackend:
    return SimBackend(float(p['rate_hz']), p['dac.bits'], p['dac.full_scale_v'], p['adc.bits'],
                      p['adc.full_scale_v'], p['amplifier.gain'], p['sensor.gain_m_per_v'])


register('sim', _factory)
