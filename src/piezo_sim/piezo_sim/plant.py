"""The simulated stage of docs/design.md §6, without rclpy.

command [V] -> DAC (0-10 V, 16 bit, ZOH) -> amplifier (x15, clamp 0-150 V) -> asymmetric
rate-independent hysteresis -> creep -> vibration (eq. 8, unity DC, exact ZOH) -> strain
gauge (7.5 um/V, white noise) -> ADC (0-10 V, 16 bit) -> measured displacement [m].

The hysteresis is deliberately *not* the compensator's model: a classical (two-sided)
Prandtl-Ishlinskii bank of 48 play operators with an exponential density, followed by a
quadratic output map that makes the loops asymmetric. The compensator's 10 one-sided
operators and cubic therefore meet real model error, as on a real stack.

Creep: three first-order lags (0.1, 1, 10 s) in parallel with the instantaneous path,
static gain 1, so a held voltage drifts by ~2 % of the step over 10 s.

Timing (docs/design.md §4): ``step(v)`` is called with the command in force from t_k; it returns
the sample y(t_k) (taken just after the DAC update, so the biproper eq. 8 feed-through acts
at once) and advances every state to t_{k+1}. Streaming equals batch: ``run`` is a loop of
``step``.
"""

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from operator import mul
from typing import Any

import numpy as np

# (A, B, C, D) of the discretised vibration model, as nested tuples
VibrationMatrices = tuple[tuple[tuple[float, ...], ...], tuple[float, ...], tuple[float, ...],
                          float]


def paper_vibration_zpk() -> tuple[list[complex], list[complex], float]:
    """Eq. 8 zeros and poles [rad/s] and printed gain."""
    zeros = [121400.0, 10555 + 4222j, 10555 - 4222j, -547.5 + 12510j, -547.5 - 12510j]
    poles = [-62080.0, -8500 + 5749j, -8500 - 5749j, -502.5 + 11792j, -502.5 - 11792j]
    return zeros, poles, -0.017996


def linear_dynamics(creep_a: Sequence[float], creep_g: Sequence[float], creep_norm: float,
                    a: Sequence[Sequence[float]], b: Sequence[float], c: Sequence[float],
                    d: float) -> Callable[[float, list[float], list[float]], float]:
    """The plant's linear part as one function ``f(h, creep, x) -> y`` with every
    coefficient written into its code: creep input w = (h + sum g_i creep_i) * norm,
    output y = D w + C x, then creep_i <- a_i creep_i + (1 - a_i) h and x <- A x + B w (both
    in place).

    Why generated: the creep (3 lags) and the 5-state vibration cost 5 us a sample as loops
    over lists here and about 2 us as straight-line code over locals and constants, and the
    plant runs inside the driver's 20 kHz loop (backend ``sim``). Every sum runs in the order
    of the loops it replaces (left to right, as ``tests/test_plant_speed.py``'s reference
    plant writes them), and ``repr`` of a float reads back as the same float, so the numbers
    are the same. ``1 - a_i`` is written as the float it evaluates to, which is what the
    loop computed.
    """
    n, m = len(b), len(creep_a)
    w = ' + '.join(['h'] + [f'{creep_g[i]!r} * cr[{i}]' for i in range(m)])
    y = ' + '.join([f'{d!r} * w'] + [f'{c[j]!r} * x[{j}]' for j in range(n)])
    lines = [f'w = ({w}) * {creep_norm!r}', f'y = {y}']
    lines += [f'cr[{i}] = {creep_a[i]!r} * cr[{i}] + {1.0 - creep_a[i]!r} * h' for i in range(m)]
    if n:
        rows = [' + '.join([f'{a[i][j]!r} * x[{j}]' for j in range(n)] + [f'{b[i]!r} * w'])
                for i in range(n)]
        targets = ', '.join(f'x[{i}]' for i in range(n))
        lines.append(f'{targets}, = ({", ".join(rows)},)')
    body = ''.join(f'    {line}\n' for line in lines)
    namespace: dict[str, Any] = {}
    exec(f'def linear(h, cr, x):\n{body}    return y\n', namespace)  # noqa: S102
    linear: Callable[[float, list[float], list[float]], float] = namespace['linear']
    return linear


@dataclass(frozen=True)
class PlantParams:
    rate_hz: float = 20000.0
    dac_bits: int = 16
    dac_full_scale_v: float = 10.0
    amplifier_gain: float = 15.0
    amplifier_max_v: float = 150.0
    # hysteresis (normalised input u = V / amplifier_max_v)
    hysteresis_operators: int = 48
    hysteresis_threshold_max: float = 0.45
    hysteresis_decay: float = 8.0
    hysteresis_width: float = 0.22
    hysteresis_quadratic: float = 0.28
    stroke_m: float = 75e-6
    # creep
    creep_time_constants_s: tuple[float, ...] = (0.1, 1.0, 10.0)
    creep_gains: tuple[float, ...] = (0.007, 0.007, 0.007)
    # vibration
    vibration_enabled: bool = True
    vibration_zeros: tuple[complex, ...] = tuple(paper_vibration_zpk()[0])
    vibration_poles: tuple[complex, ...] = tuple(paper_vibration_zpk()[1])
    vibration_gain_scale: float = 1.0
    vibration_frequency_scale: float = 1.0
    # sensor and ADC
    sensor_gain_m_per_v: float = 7.5e-6
    sensor_noise_m: float = 3e-9
    adc_bits: int = 16
    adc_full_scale_v: float = 10.0
    sensor_sign: float = 1.0
    seed: int = 0


@dataclass(slots=True)
class PlantOutput:
    position_m: float
    sensor_voltage_v: float
    adc_saturated: bool
    piezo_voltage_v: float


class PiezoStagePlant:
    """Stateful plant; ``step`` is the per-sample path (plain floats, no numpy scalars)."""

    # Sensor noise is drawn a block at a time (a numpy call per sample costs more than the
    # plant). 256, not 4096: inside the driver's 10 kHz loop (backend sim) drawing 4096 took
    # ~150 us, a missed tick every 0.4 s; the generator's stream is the same either way.
    NOISE_BLOCK = 256
    # the state (``reset``, ``restore``)
    _play: list[float]
    _creep: list[float]
    _x: list[float]
    _rng: np.random.Generator
    _noise: list[float]

    def __init__(self, params: PlantParams = PlantParams(),
                 vibration_discrete: VibrationMatrices | None = None) -> None:
        """``vibration_discrete``: (A, B, C, D) of ``discrete_vibration()`` for these
        parameters, given when the plant is rebuilt elsewhere (the driver's loop process),
        where scipy, which discretises it, must not be loaded."""
        self.p = params
        self._build(vibration_discrete)
        self.reset()

    def discrete_vibration(self) -> VibrationMatrices:
        """(A, B, C, D) of the vibration model at the plant's rate, as nested tuples."""
        return (tuple(tuple(row) for row in self._A), tuple(self._B), tuple(self._C), self._D)

    def _build(self, vibration_discrete: VibrationMatrices | None = None) -> None:
        p = self.p
        n = p.hysteresis_operators
        self._r = [p.hysteresis_threshold_max * j / (n - 1) for j in range(n)]
        dens = [math.exp(-p.hysteresis_decay * r) for r in self._r]
        s = sum(dens)
        # weights: the r = 0 operator is the elastic part; the rest make the loop width
        self._w = [(1.0 - p.hysteresis_width) if j == 0 else p.hysteresis_width * d / (s - 1.0)
                   for j, d in enumerate(dens)]
        self._hyst_norm = self._hysteresis_major_top()
        # the per-sample path reads these as attributes, not through the frozen params
        self._vmax, self._q, self._stroke = p.amplifier_max_v, p.hysteresis_quadratic, p.stroke_m
        self._sign, self._noise_m = p.sensor_sign, p.sensor_noise_m
        self._sensor_gain = p.sensor_gain_m_per_v
        self._amp_gain = p.amplifier_gain
        ts = 1.0 / p.rate_hz
        self._creep_a = [math.exp(-ts / tau) for tau in p.creep_time_constants_s]
        self._creep_g = [float(g) for g in p.creep_gains]
        self._creep_norm = 1.0 / (1.0 + sum(self._creep_g))
        self._dac_lsb = p.dac_full_scale_v / (2 ** p.dac_bits - 1)
        self._dac_max_code = 2 ** p.dac_bits - 1
        self._adc_lsb = p.adc_full_scale_v / (2 ** p.adc_bits - 1)
        self._adc_max_code = 2 ** p.adc_bits - 1
        if p.vibration_enabled and vibration_discrete is not None:
            a, b, c, d = vibration_discrete
            self._A = [[float(v) for v in row] for row in a]
            self._B, self._C, self._D = [float(v) for v in b], [float(v) for v in c], float(d)
        elif p.vibration_enabled:
            from scipy import signal  # here: a plant rebuilt from its matrices needs none
            z = np.asarray(p.vibration_zeros) * p.vibration_frequency_scale
            pl = np.asarray(p.vibration_poles) * p.vibration_frequency_scale
            num = np.real(np.poly(z))
            den = np.real(np.poly(pl))
            num = num * (np.polyval(den, 0) / np.polyval(num, 0)) * p.vibration_gain_scale
            a, b, c, d, _ = signal.cont2discrete(signal.tf2ss(num, den), ts, method='zoh')
            self._A = [[float(v) for v in row] for row in a]
            self._B = [float(v) for v in b[:, 0]]
            self._C = [float(v) for v in c[0]]
            self._D = float(d[0, 0])
        else:
            self._A, self._B, self._C, self._D = [], [], [], 1.0
        self._linear = self._make_linear()

    def __getstate__(self) -> dict[str, Any]:
        """Pickled without its generated step function (``linear_dynamics``: made by exec,
        it pickles by no name), which ``__setstate__`` makes again: a simulated stage
        handed whole to a loop process (``DriverCore.snapshot(whole_backend=True)``)."""
        d = dict(self.__dict__)
        d.pop('_linear', None)
        return d

    def __setstate__(self, d: dict[str, Any]) -> None:
        self.__dict__.update(d)
        self._linear = self._make_linear()

    def _make_linear(self) -> Callable[[float, list[float], list[float]], float]:
        return linear_dynamics(self._creep_a, self._creep_g, self._creep_norm, self._A,
                               self._B, self._C, self._D)

    def state(self) -> tuple[Any, ...]:
        """What the next samples depend on beyond the parameters, as plain data: the play
        operators, the creep and vibration states, the noise generator and its block. The
        driver's loop process rebuilds the sim backend from its parameters and this
        (``SimBackend.restore``), so the stage goes on where it was, not from rest."""
        return (tuple(self._play), tuple(self._creep), tuple(self._x),
                self._rng.bit_generator.state, tuple(self._noise), self._noise_i, self.k,
                getattr(self, 'true_position_m', 0.0))

    def restore(self, state: tuple[Any, ...]) -> None:
        """The state of ``state()`` on a plant of the same parameters."""
        play, creep, x, rng, noise, self._noise_i, self.k, self.true_position_m = state
        if (len(play), len(creep), len(x)) != (len(self._play), len(self._creep), len(self._x)):
            raise ValueError('a plant state of other parameters')
        self._play, self._creep, self._x, self._noise = \
            list(play), list(creep), list(x), list(noise)
        self._rng.bit_generator.state = rng

    def _hysteresis_major_top(self) -> float:
        # Output of the hysteresis core at full input after a monotonic rise from 0.
        return self._shape(sum(w * max(1.0 - r, 0.0) for w, r in zip(self._w, self._r)))

    def _shape(self, s: float) -> float:
        q = self.p.hysteresis_quadratic
        return (1.0 - q) * s + q * s * s

    def reset(self) -> None:
        self._play = [0.0] * len(self._r)
        self._creep = [0.0] * len(self._creep_a)
        self._x = [0.0] * len(self._B)
        self._rng = np.random.default_rng(self.p.seed)
        self._noise = []
        self._noise_i = 0
        self.k = 0

    def piezo_voltage(self, command_v: float) -> float:
        """DAC quantisation of command/gain, then the amplifier's gain and clamp."""
        gain = self._amp_gain
        dac_v = command_v / gain
        lsb = self._dac_lsb
        code = round(dac_v / lsb) if dac_v - dac_v == 0.0 else 0    # 0 for NaN and +-inf
        top = self._dac_max_code
        code = 0 if code < 0 else top if code > top else code
        v = code * lsb * gain
        vmax = self._vmax
        return 0.0 if v < 0.0 else vmax if v > vmax else v

    def hysteresis(self, piezo_v: float) -> float:
        """Static (rate-independent) part: piezo voltage -> displacement [m].

        The play operators' states z_j form a curve over the sorted thresholds r_j whose
        slope is at most 1 (|z_j - z_(j+1)| <= r_(j+1) - r_j: true from rest and kept by
        every update). So when operator j does not move, no wider one can: the update stops
        there. Most samples move a few operators, not 48 (the plant cost 39 us a sample in
        the driver's loop; the numbers are the same: tests/test_plant_speed.py).
        """
        u = piezo_v / self._vmax
        play = self._play
        j = 0
        for r in self._r:
            z = play[j]
            lo = u - r
            if z < lo:
                play[j] = lo
            else:
                hi = u + r
                if z > hi:
                    play[j] = hi
                elif j:                   # r_0 = 0 always follows u; past it: unchanged
                    break
            j += 1
        s: float = sum(map(mul, self._w, play))   # the same order as a loop from 0.0
        q = self._q
        return self._stroke * ((1.0 - q) * s + q * s * s) / self._hyst_norm

    def step(self, command_v: float) -> PlantOutput:
        """Command in force from t_k -> measured sample at t_k; advance to t_{k+1}.

        The per-sample path of the driver's loop (backend ``sim``) at up to 20 kHz: plain
        floats and locals, the arithmetic in the order of the straightforward formulation
        (``tests/test_plant_speed.py`` checks the numbers against it)."""
        v = self.piezo_voltage(command_v)
        return self.sense(self._linear(self.hysteresis(v), self._creep, self._x), v)

    def move(self, command_v: float) -> tuple[float, float]:
        """The mechanics alone: (displacement [m] at t_k, piezo voltage [V]); advances the
        states as ``step`` does but takes no sensor sample. A stage of several axes
        (``stage_plant``) adds the cross-coupling between ``move`` and ``sense``."""
        v = self.piezo_voltage(command_v)
        return self._linear(self.hysteresis(v), self._creep, self._x), v

    def sense(self, y: float, piezo_v: float) -> PlantOutput:
        """The strain gauge and ADC on displacement ``y`` [m]: the measured sample."""
        self.true_position_m = y
        i = self._noise_i
        if i >= len(self._noise):
            self._noise = self._rng.standard_normal(self.NOISE_BLOCK).tolist()
            i = 0
        self._noise_i = i + 1
        sensor_v = self._sign * (y + self._noise_m * self._noise[i]) / self._sensor_gain
        lsb = self._adc_lsb
        code = round(sensor_v / lsb)
        top = self._adc_max_code
        saturated = code <= 0 or code >= top
        code = 0 if code < 0 else top if code > top else code
        meas_v = code * lsb
        self.k += 1
        return PlantOutput(meas_v * self._sensor_gain, meas_v, saturated, piezo_v)

    def run(self, commands_v: Sequence[float] | np.ndarray) -> np.ndarray:
        """Batch: measured positions [m] for a whole command array (a loop of step)."""
        return np.array([self.step(float(c)).position_m for c in commands_v])

