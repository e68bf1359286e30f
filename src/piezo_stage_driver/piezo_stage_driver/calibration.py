"""Volts <-> converter codes, with the clamps that keep every code legal.

The IIO convention is used for both directions because it is what Linux converters expose:
``value_mV = (raw + offset) * scale``.  A parameter-only converter is the same thing with
``scale = full_scale / 2**bits`` and ``offset = 0`` (a 0-10 V 16-bit DAC writes code 32768 for
5 V, 65535 is the largest code, 9.99985 V).

A non-finite voltage never reaches ``round()``: it raises :class:`NonFiniteVoltageError`, and the
caller goes to its fault path (docs/reliability.md E7).
"""

import math
from dataclasses import dataclass


class NonFiniteVoltageError(ValueError):
    """A NaN or inf voltage was about to be converted to a code."""


@dataclass(frozen=True)
class LinearConverter:
    """One converter channel: ``volts = (code + offset) * lsb_v``, codes in [0, 2**bits - 1]."""

    bits: int
    lsb_v: float
    offset: float = 0.0

    @classmethod
    def from_full_scale(cls, bits: int, full_scale_v: float) -> 'LinearConverter':
        if not (isinstance(bits, int) and 1 <= bits <= 32):
            raise ValueError(f'converter bits must be an integer in 1..32, got {bits!r}')
        if not (math.isfinite(full_scale_v) and full_scale_v > 0):
            raise ValueError('converter full scale must be a positive voltage, '
                             f'got {full_scale_v!r}')
        return cls(bits, full_scale_v / 2 ** bits, 0.0)

    @classmethod
    def from_iio(cls, bits: int, scale_mv: float, offset: float) -> 'LinearConverter':
        if not (math.isfinite(scale_mv) and scale_mv > 0 and math.isfinite(offset)):
            raise ValueError(f'IIO scale must be > 0 and offset finite, got {scale_mv}, {offset}')
        return cls(bits, scale_mv * 1e-3, offset)

    @property
    def max_code(self) -> int:
        return (1 << self.bits) - 1

    def code(self, volts: float) -> tuple[int, bool]:
        """Nearest legal code for ``volts``; returns (code, clamped)."""
        if not math.isfinite(volts):
            raise NonFiniteVoltageError(f'non-finite voltage {volts!r} refused before conversion')
        raw = volts / self.lsb_v - self.offset
        if raw <= 0.0:
            return 0, raw < -0.5
        top = self.max_code
        if raw >= top:
            return top, raw > top + 0.5
        return int(round(raw)), False

    def volts(self, code: int) -> float:
        return (code + self.offset) * self.lsb_v

    def saturated(self, code: int) -> bool:
        """True when an ADC code sits on either rail (the input may be beyond it)."""
        return code <= 0 or code >= self.max_code
