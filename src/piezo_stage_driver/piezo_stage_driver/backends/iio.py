"""Linux Industrial I/O (IIO) backend through sysfs.

Expects, under ``iio.device_path`` (e.g. ``/sys/bus/iio/devices/iio:device0``):

- ``out_voltage<N>_raw`` (read/write): the DAC code of channel N = ``iio.dac_channel``;
- ``in_voltage<M>_raw`` (read): the ADC code of channel M = ``iio.adc_channel``, under
  ``iio.adc_device_path`` when it is set: on most boards the DAC and the ADC are two chips,
  two IIO devices (empty, the default: the same device as the DAC);
- optionally ``..._scale`` (mV per LSB) and ``..._offset`` (LSB), per channel or shared
  (``out_voltage_scale``); without them the ``dac.*`` / ``adc.*`` parameters define the scale.

Files are opened once and accessed with ``pread``/``pwrite`` at offset 0, so a sample costs two
system calls and no Python file objects. Outside ``/sys`` (the fake trees tests build) a write is
followed by a truncate, since a regular file would otherwise keep the tail of a longer value.
"""

import os
from collections.abc import Mapping
from typing import Any

from ..calibration import LinearConverter
from .base import Backend, BackendError, register


def _read_number(path: str) -> float:
    with open(path) as f:
        return float(f.read().strip())


class IioBackend(Backend):
    def __init__(self, device_path: str, dac_channel: int, adc_channel: int, dac_bits: int,
                 dac_full_scale_v: float, adc_bits: int, adc_full_scale_v: float,
                 adc_device_path: str = '') -> None:
        self.device_path = device_path
        self.adc_device_path = adc_device_path or device_path
        self.dac_channel, self.adc_channel = int(dac_channel), int(adc_channel)
        self._dac_default = (int(dac_bits), float(dac_full_scale_v))
        self._adc_default = (int(adc_bits), float(adc_full_scale_v))
        self._out_fd: int | None = None
        self._in_fd: int | None = None
        self._truncate = not os.path.realpath(device_path).startswith('/sys/')
        self._args = dict(device_path=device_path, dac_channel=self.dac_channel,
                          adc_channel=self.adc_channel, dac_bits=int(dac_bits),
                          dac_full_scale_v=float(dac_full_scale_v), adc_bits=int(adc_bits),
                          adc_full_scale_v=float(adc_full_scale_v),
                          adc_device_path=adc_device_path)

    def _converter(self, direction: str, channel: int, bits: int, full_scale_v: float
                   ) -> LinearConverter:
        folder = self.device_path if direction == 'out' else self.adc_device_path

        def attr(name: str) -> float | None:
            for p in (f'{direction}_voltage{channel}_{name}', f'{direction}_voltage_{name}'):
                path = os.path.join(folder, p)
                if os.path.exists(path):
                    return _read_number(path)
            return None
        scale, offset = attr('scale'), attr('offset')
        if scale is None:
            return LinearConverter.from_full_scale(bits, full_scale_v)
        return LinearConverter.from_iio(bits, scale, offset or 0.0)

    def open(self) -> None:
        for folder in {self.device_path, self.adc_device_path}:
            if not os.path.isdir(folder):
                raise BackendError(f'IIO device {folder!r} does not exist')
        out = os.path.join(self.device_path, f'out_voltage{self.dac_channel}_raw')
        inp = os.path.join(self.adc_device_path, f'in_voltage{self.adc_channel}_raw')
        for path in (out, inp):
            if not os.path.exists(path):
                raise BackendError(f'IIO attribute {path!r} missing (wrong channel?)')
        try:
            self.dac = self._converter('out', self.dac_channel, *self._dac_default)
            self.adc = self._converter('in', self.adc_channel, *self._adc_default)
            self._out_fd = os.open(out, os.O_RDWR)
            self._in_fd = os.open(inp, os.O_RDONLY)
        except (OSError, ValueError) as exc:
            self.close()
            raise BackendError(f'cannot open IIO device {self.device_path!r}: {exc}') from exc

    def write_voltage(self, dac_v: float) -> tuple[int, bool]:
        code, clamped = self.dac.code(dac_v)
        data = b'%d\n' % code
        fd = self._out_fd
        if fd is None:
            raise BackendError('DAC write on a closed device')
        try:
            os.pwrite(fd, data, 0)
            if self._truncate:
                os.ftruncate(fd, len(data))
        except OSError as exc:
            raise BackendError(f'DAC write failed: {exc}') from exc
        return code, clamped

    def _read_code(self, fd: int | None) -> int:
        if fd is None:
            raise BackendError('IIO read on a closed device')
        try:
            return int(os.pread(fd, 32, 0))
        except (OSError, TypeError, ValueError) as exc:
            raise BackendError(f'IIO read failed: {exc}') from exc

    def read_voltage(self) -> tuple[float, int]:
        code = self._read_code(self._in_fd)
        return self.adc.volts(code), code

    def read_back_voltage(self) -> float:
        return self.dac.volts(self._read_code(self._out_fd))

    def close(self) -> None:
        for fd in (self._out_fd, self._in_fd):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._out_fd = self._in_fd = None

    def construction_args(self) -> dict[str, Any]:
        """The device path and channels: the loop process opens the files itself (the
        device holds its state: ``state()`` stays None)."""
        return dict(self._args)


def _factory(p: Mapping[str, Any]) -> IioBackend:
    return IioBackend(p['iio.device_path'], p['iio.dac_channel'], p['iio.adc_channel'],
                      p['dac.bits'], p['dac.full_scale_v'], p['adc.bits'], p['adc.full_scale_v'],
                      p.get('iio.adc_device_path', ''))


register('iio', _factory)
