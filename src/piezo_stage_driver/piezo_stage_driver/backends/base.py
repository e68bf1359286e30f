"""The small interface every DAC/ADC backend implements, and the registry of backends.

A backend moves *converter* voltages: the driver core has already turned piezo volts into
DAC volts (amplifier gain) and turns ADC volts into metres (sensor gain). Each backend owns
its code conversion (a :class:`~piezo_stage_driver.calibration.LinearConverter`), because
the hardware knows its own scale: IIO publishes it in sysfs.

To add a backend (an NI-DAQmx card, a serial amplifier, ...): subclass :class:`Backend`,
implement the five methods, and register a factory with :func:`register`; the driver's
``backend`` parameter then selects it by name. See the README, "Adding a backend".
"""

import abc

_REGISTRY = {}


class BackendError(RuntimeError):
    """The device refused or failed an operation (the driver retries, then faults)."""


class Backend(abc.ABC):
    dac = None      # LinearConverter of the output channel, set by open()
    adc = None      # LinearConverter of the input channel, set by open()

    @abc.abstractmethod
    def open(self):
        """Open the device; fill ``self.dac`` and ``self.adc``."""

    @abc.abstractmethod
    def write_voltage(self, dac_v):
        """Write ``dac_v`` (converter volts) as the nearest legal code; return (code, clamped)."""

    @abc.abstractmethod
    def read_voltage(self):
        """Read the sensor channel once; return (adc_v, code)."""

    @abc.abstractmethod
    def read_back_voltage(self):
        """The DAC voltage the hardware holds now, or None if the device cannot tell."""

    @abc.abstractmethod
    def close(self):
        """Release the device. The DAC keeps its last value: write the safe voltage first."""


def register(name, factory):
    """Make ``factory(params: dict) -> Backend`` available as ``backend: <name>``."""
    _REGISTRY[name] = factory


def create(name, params):
    if name not in _REGISTRY:
        raise ValueError(f'unknown backend {name!r}; available: {", ".join(sorted(_REGISTRY))}')
    return _REGISTRY[name](params)


def names():
    return sorted(_REGISTRY)
