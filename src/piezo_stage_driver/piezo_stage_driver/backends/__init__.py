"""DAC/ADC backends of the driver; importing this package registers the built-in ones."""

from . import fake, iio, sim  # noqa: F401  (registration side effect)
from .base import Backend, BackendError, create, names, register  # noqa: F401
