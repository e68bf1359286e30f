"""The small interface every DAC/ADC backend implements, and the registry of backends.

A backend moves *converter* voltages: the driver core has already turned piezo volts into
DAC volts (amplifier gain) and turns ADC volts into metres (sensor gain). Each backend owns
its code conversion (a :class:`~piezo_stage_driver.calibration.LinearConverter`), because
the hardware knows its own scale: IIO publishes it in sysfs.

To add a backend (an NI-DAQmx card, a serial amplifier, ...): subclass :class:`Backend`,
implement the five methods, and give a factory ``(params) -> Backend`` as an entry point of
the group ``piezo_stage_driver.backends`` in your package's setup.py (``sim`` is one, in
piezo_sim), or :func:`register` it in a process you start yourself; the driver's ``backend``
parameter then selects it by name. See docs/guide.md, "Adding a backend".
"""

import abc
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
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
    # True for a simulated device that advances one sample per write (no clock of its own):
    # a tick the loop misses delays its run without changing its samples, so a loop on it
    # may run beyond the rate that fits this machine (counted, not refused)
    paced_by_writes = False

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

    # ------------------------------------------------------------ as data (``handover``)
    def construction_args(self) -> dict[str, Any] | None:
        """The keyword arguments that build this backend again with its class, as plain
        data; None (the default): it cannot be built in another process."""
        return None

    def state(self) -> Any:
        """What the backend holds that the device does not (a simulated stage's plant, a
        fake's write log), as plain data; None for a real device, which holds its own."""
        return None

    def restore(self, state: Any) -> None:  # noqa: B027 - optional: a device holds its own
        """Take ``state`` (of ``state()``) on a backend built from the same arguments."""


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


@dataclass(frozen=True)
class BackendHandover:
    """A backend as data, to be built again where it is used (the driver's loop process):
    its class by import path, its construction arguments, its ``state()``. Never a device:
    the receiver opens it."""

    factory: str                              # 'package.module:Class'
    kwargs: tuple[tuple[str, Any], ...]
    state: Any = None


def handover(backend: Backend) -> BackendHandover:
    """``backend`` as a :class:`BackendHandover`; ValueError if it cannot be built again
    elsewhere (its class gives no ``construction_args``)."""
    args = backend.construction_args()
    cls = type(backend)
    if args is None:
        raise ValueError(f'the {cls.__name__} backend cannot be handed to another process: '
                         'it gives no construction_args()')
    return BackendHandover(f'{cls.__module__}:{cls.__qualname__}', tuple(sorted(args.items())),
                           backend.state())


def rebuild(h: BackendHandover) -> Backend:
    """The backend of ``h``, closed, in the state it was handed over in."""
    module, _, name = h.factory.partition(':')
    cls = getattr(importlib.import_module(module), name)
    backend: Backend = cls(**dict(h.kwargs))
    if h.state is not None:
        backend.restore(h.state)
    return backend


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
