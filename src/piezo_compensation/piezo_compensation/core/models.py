"""The vibration model of eq. 8 as data: zeros, poles, gain, and how we normalise it.

Model YAML (written by ``identify_vibration``, read by ``design_controller`` and the sim)::

    vibration_model:
      zeros_rad_s: [[re, im], ...]     # continuous-time zeros [rad/s]
      poles_rad_s: [[re, im], ...]     # continuous-time poles [rad/s]
      gain: k0                         # as identified (or printed)
      normalise_dc: true               # scale so that G(0) = 1
      delay_s: 7.5e-05                 # identified with this delay [s] (see below)
      valid_max_hz: 3500.0             # optional: fitted up to here; margins not beyond

``delay_s``: an identified model describes the measured loop as G(jw) e^(-jw delay_s), the
zero-order hold and the sample of computation delay included (1.5 samples); the design
uses it that way and adds nothing. 0: a model of the stage alone (the paper's eq. 8, the
simulated stage's), which the loop sees through a zero-order hold and one sample of delay.

Why normalise: the hysteresis-compensated plant maps metres of reference to metres of
displacement, so its DC gain is 1 by construction. The printed k0 = -0.017996 gives
G(0) = 0.0486 with the printed zeros and poles (the printed values are rounded; the gain
belongs to a scaling the paper does not state), so we divide by G(0) and say so.
"""

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import control
import numpy as np
import yaml
from control.xferfcn import TransferFunction


@dataclass(frozen=True)
class VibrationModel:
    zeros: tuple[complex, ...]   # [rad/s]
    poles: tuple[complex, ...]   # [rad/s]
    gain: float
    normalise_dc: bool = True
    delay_s: float = 0.0  # identified with this delay, hold included (0: a stage alone)
    # Highest frequency the model was fitted to (None: trusted everywhere). Above it an
    # identified model only extrapolates, so the design tools do not evaluate margins there.
    valid_max_hz: float | None = None

    def dc_gain_raw(self) -> float:
        z, p = np.asarray(self.zeros), np.asarray(self.poles)
        return float(np.real(self.gain * np.prod(-z) / np.prod(-p)))

    def effective_gain(self) -> float:
        return self.gain / self.dc_gain_raw() if self.normalise_dc else self.gain

    def tf(self) -> TransferFunction:
        """Continuous-time transfer function (python-control), delay excluded."""
        num = np.real(np.poly(self.zeros)) * self.effective_gain()
        den = np.real(np.poly(self.poles))
        return control.tf(num, den)

    def resonances(self) -> list[tuple[float, float]]:
        """[(f_hz, zeta)] of the complex pole pairs, lowest frequency first."""
        out = []
        for p in self.poles:
            if p.imag > 1e-9:
                wn = abs(p)
                out.append((wn / (2 * math.pi), -p.real / wn))
        return sorted(out)

    def to_dict(self) -> dict[str, Any]:
        return {'vibration_model': {
            'zeros_rad_s': [[float(z.real), float(z.imag)] for z in self.zeros],
            'poles_rad_s': [[float(p.real), float(p.imag)] for p in self.poles],
            'gain': float(self.gain), 'normalise_dc': bool(self.normalise_dc),
            'delay_s': float(self.delay_s),
            **({} if self.valid_max_hz is None else {'valid_max_hz': float(self.valid_max_hz)})}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> 'VibrationModel':
        m = d.get('vibration_model', d)
        try:
            zeros = tuple(complex(a, b) for a, b in m['zeros_rad_s'])
            poles = tuple(complex(a, b) for a, b in m['poles_rad_s'])
            vmax = m.get('valid_max_hz')
            model = cls(zeros, poles, float(m['gain']), bool(m.get('normalise_dc', True)),
                        float(m.get('delay_s', 0.0)), None if vmax is None else float(vmax))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f'not a vibration model: {exc}') from None
        if len(zeros) > len(poles) or any(p.real >= 0 for p in poles):
            raise ValueError('vibration model must be proper and stable')
        return model


def load_model(path: str) -> VibrationModel:
    with open(path) as f:
        doc = yaml.safe_load(f)
    return VibrationModel.from_dict(doc or {})


def paper_model() -> VibrationModel:
    """Eq. 8 exactly as printed (normalised to unity DC gain by default)."""
    zeros = (121400 + 0j, 10555 + 4222j, 10555 - 4222j, -547.5 + 12510j, -547.5 - 12510j)
    poles = (-62080 + 0j, -8500 + 5749j, -8500 - 5749j, -502.5 + 11792j, -502.5 - 11792j)
    return VibrationModel(zeros, poles, -0.017996, True, 0.0)
