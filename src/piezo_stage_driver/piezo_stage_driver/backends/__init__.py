"""DAC/ADC backends of the driver; importing this package registers the built-in ones (iio,
fake). Other packages add theirs through the entry point group ``piezo_stage_driver.backends``
(piezo_sim registers ``sim``)."""

from . import fake, iio  # noqa: F401  (registration side effect)
from .base import (  # noqa: F401  (the package's interface)
    ENTRY_POINT_GROUP,
    Backend,
    BackendError,
    BackendHandover,
    create,
    handover,
    names,
    rebuild,
    register,
)

__all__ = ['ENTRY_POINT_GROUP', 'Backend', 'BackendError', 'BackendHandover', 'create', 'handover',
           'names', 'rebuild', 'register']
