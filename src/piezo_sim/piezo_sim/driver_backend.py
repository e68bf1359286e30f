"""The simulated stage as a driver backend (``backend: sim``): the plant runs inside the
driver's sample loop.

Why: the hardware path (lifecycle driver, wall clock, fast loop, limits, watchdogs) then runs
end to end without hardware: ``run_hardware -p backend:=sim``. The plant is
``piezo_sim.plant.PiezoStagePlant`` at the driver's ``rate_hz`` with its own DAC and ADC
quantisation; it advances one sample per DAC write, in the graph's order: the reading of
sample k is y_k, the write of v_k gives y_{k+1}.

This package registers it with the driver through the entry point group
``piezo_stage_driver.backends`` (setup.py), which the driver reads when a backend it does
not know by itself is asked for: the driver never imports piezo_sim, and starting it on
real hardware never loads the plant or scipy.
"""

from collections.abc import Mapping
from typing import Any

from piezo_stage_driver.backends.base import FullScaleBackend

from .injected_faults import InjectedFaults
from .plant import PiezoStagePlant, PlantOutput, PlantParams


class SimBackend(FullScaleBackend):
    paced_by_writes = True           # the plant advances one sample per DAC write
    def __init__(self, rate_hz: float, dac_bits: int = 16, dac_full_scale_v: float = 10.0,
                 adc_bits: int = 16, adc_full_scale_v: float = 10.0,
                 amplifier_gain: float = 15.0, sensor_gain_m_per_v: float = 7.5e-6,
                 seed: int = 0, vibration_discrete: Any = None) -> None:
        self.plant = PiezoStagePlant(PlantParams(
            rate_hz=rate_hz, dac_bits=dac_bits, dac_full_scale_v=dac_full_scale_v,
            adc_bits=adc_bits, adc_full_scale_v=adc_full_scale_v,
            amplifier_gain=amplifier_gain, sensor_gain_m_per_v=sensor_gain_m_per_v,
            seed=seed), vibration_discrete)
        # what builds it again in the loop process, the discretised model included: there
        # scipy, which discretises it, is not loaded
        self._args = dict(rate_hz=rate_hz, dac_bits=dac_bits, dac_full_scale_v=dac_full_scale_v,
                          adc_bits=adc_bits, adc_full_scale_v=adc_full_scale_v,
                          amplifier_gain=amplifier_gain, sensor_gain_m_per_v=sensor_gain_m_per_v,
                          seed=seed, vibration_discrete=self.plant.discrete_vibration())
        super().__init__(dac_bits, dac_full_scale_v, adc_bits, adc_full_scale_v)
        self._gain = amplifier_gain
        self.held_dac_v = 0.0
        self._out = self.plant.step(0.0)
        self.faults = InjectedFaults()    # the soak's test hook (``inject``)

    def inject(self, write_failures: int = 0, adc_mode: str = 'normal',
               adc_samples: int = 0) -> str:
        """Test hook (the soak, through the loop process): ``InjectedFaults.set``."""
        return self.faults.set(write_failures, adc_mode, adc_samples)

    def injected_left(self) -> tuple[int, int]:
        """(writes, reads) of the injected faults still to come."""
        return self.faults.left()

    def write_voltage(self, dac_v: float) -> tuple[int, bool]:
        code, clamped = self._code(dac_v)
        self.faults.check_write()
        self.held_dac_v = self.dac.volts(code)
        self._out = self.plant.step(self.held_dac_v * self._gain)
        return code, clamped

    def read_voltage(self) -> tuple[float, int]:
        code, _ = self.adc.code(self._out.sensor_voltage_v)
        return self.faults.reading(self.adc, (self.adc.volts(code), code))

    def read_back_voltage(self) -> float:
        return self.held_dac_v

    def construction_args(self) -> dict[str, Any]:
        return dict(self._args)

    def state(self) -> tuple[Any, ...]:
        """The plant's state, what the DAC holds and the reading it gives, the injected
        faults still to come."""
        o = self._out
        return (self.plant.state(), self.held_dac_v,
                (o.position_m, o.sensor_voltage_v, o.adc_saturated, o.piezo_voltage_v),
                self.faults.state())

    def restore(self, state: tuple[Any, ...]) -> None:
        plant, self.held_dac_v, out, faults = state
        self.plant.restore(plant)
        self._out = PlantOutput(*out)
        self.faults.restore(faults)


def plant_fields(p: Mapping[str, Any]) -> dict[str, Any]:
    """The plant's fields the driver's parameters set (rate, converters, gains): a
    simulated stage is the device the driver is configured for."""
    return dict(rate_hz=float(p['rate_hz']), dac_bits=int(p['dac.bits']),
                dac_full_scale_v=float(p['dac.full_scale_v']), adc_bits=int(p['adc.bits']),
                adc_full_scale_v=float(p['adc.full_scale_v']),
                amplifier_gain=float(p['amplifier.gain']),
                sensor_gain_m_per_v=float(p['sensor.gain_m_per_v']))


def create_backend(p: Mapping[str, Any]) -> SimBackend:
    """The entry point: the driver's parameters -> the backend."""
    return SimBackend(**plant_fields(p))
