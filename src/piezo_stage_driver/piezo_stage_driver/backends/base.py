"""The small interface every DAC/ADC backend implements, and the registry of backends.

A backend moves *converter* voltages: the driver core has already turned piezo volts into
DAC volts (amplifier gain) and turns ADC volts into metres (sensor gain). Each backend owns
its code conversion (a :class:`~piezo_stage_driver.calibration.LinearConverter`), because
the hardware knows its own scale: IIO publishes it in sysfs.

To add a backend (an NI-DAQmx card, a serial amplifier, ...): subclass :class:`Backend`,
implement the five methods, and give a factory ``(params) -> Backend`` as an entry point of
the group ``piezo_stage_driver.backends`` in your package's setup.py (``sim`` is one, in
piezo_sim), or :func:`register` it in a process you start yourself; the driver's ``backend``
parameter then selects it by name. See the README, "Adding a backend".
"""

import abc
from collections.abc import Callable, Mapping
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from ..calibration import LinearConverter

BackendFactory = Callable[[Mapping[str, Any]], 'Backend']
_REGISTRY: dict[str, BackendFactory] = {}
ENTRY_POINT_GROUP = 'piezo_stage_driver.backends'


class BackendError(RuntimeError):
    """The device refused or failed an operation (the driver retries, then faults)."""


class Backend(abc.ABC):
    dac: LinearConverter      # of the output channel, set by open()
    adc: LinearConverter      # of the input channel, set by open()

    @abc.abstractmethod
    def open(self) -> None:
        """Open the device; fill ``self.dac`` and ``self.adc``."""

    @abc.abstractmethod
    def write_voltage(self, dac_v: float) -> tuple[int, bool]:
        """Write ``dac_v`` (converter volts) as the nearest legal code; return (code, clamped)."""

    @abc.abstractmethod
    def read_voltage(self) -> tuple[float, int]:
        """Read the sensor channel once; return (adc_v, code)."""

    @abc.abstractmethod
    def read_back_voltage(self) -> float | None:
        """The DAC voltage the hardware holds now, or None if the device cannot tell."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the device. The DAC keeps its last value: write the safe voltage first."""


class FullScaleBackend(Backend):
    """A backend whose converters are given by resolution and full scale (the fake and the
    simulated stage): ``open()`` builds them; ``_code(dac_v)`` is the checked DAC code."""

    def __init__(self, dac_bits: int, dac_full_scale_v: float, adc_bits: int,
                 adc_full_scale_v: float) -> None:
        self._cfg = (dac_bits, dac_full_scale_v, adc_bits, adc_full_scale_v)
        self.is_open = False

    def open(self) -> None:
        db, dfs, ab, afs = self._cfg
        self.dac = LinearConverter.from_full_scale(db, dfs)
        self.adc = LinearConverter.from_full_scale(ab, afs)
        self.is_open = True

    def close(self) -> None:
        self.is_open = False

    def _code(self, dac_v: float) -> tuple[int, bool]:
        if not self.is_open:
            raise BackendError('write on a closed device')
        return self.dac.code(dac_v)


def register(name: str, factory: BackendFactory) -> None:
    """Make ``factory(params: dict) -> Backend`` available as ``backend: <name>``."""
    _REGISTRY[name] = factory


def _entry_points() -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def create(name: str, params: Mapping[str, Any]) -> Backend:
    """The backend ``name``: registered here, or an entry point loaded now (its package is
    imported only when asked for)."""
    factory = _REGISTRY.get(name)
    if factory is None:
        ep = _entry_points().get(name)
        if ep is None:
            raise ValueError(f'unknown backend {name!r}; available: {", ".join(names())}')
        factory = _REGISTRY[name] = ep.load()
    return factory(params)


def names() -> list[str]:
    return sorted(set(_REGISTRY) | set(_entry_points()))
