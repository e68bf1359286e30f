"""The driver's logic without ROS: lifecycle states, the last-stage limits, watchdog, faults.

The split follows control_toolbox's Pid / PidROS: :class:`DriverCore` owns the backend and
every safety rule, and is tested on the fake backend in milliseconds; ``driver_node`` only
maps lifecycle transitions, topics, timers and diagnostics onto it.

Voltage chain of one write: commanded piezo volts -> :class:`OutputLimiter` (NaN guard,
``limits.voltage_*`` clamp, slew limit) -> / ``amplifier.gain`` -> DAC volts -> the backend's
converter (nearest legal code). The slew limit holds on every path, the safe-state ramps
included, because each of them goes through the same limiter one sample at a time.
"""

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

from piezo_common.fault_latch import FaultLatch, LatchHolder
from piezo_common.limits import OutputLimiter, VoltageLimits

from .backends import Backend, BackendError, BackendHandover, handover, rebuild
from .calibration import NonFiniteVoltageError

UNCONFIGURED, INACTIVE, ACTIVE = 'unconfigured', 'inactive', 'active'


@dataclass(frozen=True)
class DriverConfig:
    rate_hz: float = 2000.0
    amplifier_gain: float = 15.0             # piezo volts per DAC volt
    sensor_gain_m_per_v: float = 7.5e-6      # metres per ADC volt
    safe_voltage_v: float = 0.0              # piezo volts
    watchdog_timeout_s: float = 0.05
    limits: VoltageLimits = field(default_factory=VoltageLimits)
    write_retries: int = 2                   # immediate retries of one failed write
    max_failed_writes: int = 3               # consecutive failed samples -> fault
    max_bad_reads: int = 5                   # consecutive rejected ADC samples -> fault

    def validated(self) -> 'DriverConfig':
        self.limits.validated()
        finite = (self.rate_hz, self.amplifier_gain, self.sensor_gain_m_per_v,
                  self.safe_voltage_v, self.watchdog_timeout_s)
        if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in finite):
            raise ValueError('driver parameters must be finite numbers')
        if self.rate_hz <= 0 or self.amplifier_gain <= 0 or self.watchdog_timeout_s <= 0:
            raise ValueError('rate_hz, amplifier.gain and watchdog.timeout_s must be > 0')
        if self.sensor_gain_m_per_v == 0:
            raise ValueError('sensor.gain_m_per_v must not be 0')
        if not self.limits.voltage_min_v <= self.safe_voltage_v <= self.limits.voltage_max_v:
            raise ValueError('safe_voltage_v must lie inside limits.voltage_min_v..max_v')
        if self.write_retries < 0 or self.max_failed_writes < 1 or self.max_bad_reads < 1:
            raise ValueError('write_retries >= 0, max_failed_writes >= 1, max_bad_reads >= 1')
        return self


@dataclass
class DriverCounters:
    writes: int = 0
    write_errors: int = 0
    failed_writes: int = 0            # samples whose write failed after every retry
    dac_clamps: int = 0               # code clamped to the converter's range
    limit_clamps: int = 0             # voltage clamped to limits.voltage_*
    slew_limited: int = 0
    rejected_commands: int = 0        # NaN / inf commands
    ignored_commands: int = 0         # arrived while not active or while faulted
    watchdog_trips: int = 0
    samples: int = 0
    bad_reads: int = 0
    adc_saturated: int = 0
    faults: int = 0


@dataclass(frozen=True)
class DriverCoreState:
    """A :class:`DriverCore` as data (``DriverCore.snapshot``): what its next samples
    depend on, and its backend as a ``BackendHandover`` (never an open device: whoever
    rebuilds it opens it where it is used, the driver's loop process)."""

    config: DriverConfig
    # a Backend itself only for a stage's channels that share one device model (a
    # simulated coupled stage: ``snapshot(whole_backend=True)``), pickled with the others
    backend: 'BackendHandover | Backend'
    lifecycle: str
    fault_reason: str
    counters: tuple[tuple[str, int], ...]
    limiter: tuple[float, bool, bool, bool] | None     # None before configure
    command_v: float | None
    last_command_s: float | None                       # time.monotonic(): one clock per host
    failed_in_row: int
    bad_in_row: int


class Sample:
    """One ADC reading, reused: the hot path fills it, it does not allocate."""

    __slots__ = ('position_m', 'adc_v', 'code', 'saturated')

    def __init__(self) -> None:
        self.position_m = self.adc_v = 0.0
        self.code = 0
        self.saturated = False


class DriverCore(LatchHolder):
    def __init__(self, config: DriverConfig, backend: Backend,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.cfg = config.validated()
        self.backend = backend
        self.clock, self.sleep = clock, sleep
        self.ts = 1.0 / config.rate_hz
        self.state = UNCONFIGURED
        # the fault: this core's own latch, or a stage's that every part of it shares
        # (``use_latch``; piezo_common.fault_latch)
        self.latch = FaultLatch()
        self.latch.join(self, 'driver')
        self.n = DriverCounters()
        self.limiter: OutputLimiter | None = None      # from configure on
        self._command_v: float | None = None
        self._last_command_s: float | None = None
        self._failed_in_row = 0
        self._bad_in_row = 0
        self._sample = Sample()

    # ------------------------------------------------------------ state as a value
    def snapshot(self, whole_backend: bool = False) -> DriverCoreState:
        """The core as data; ValueError if its backend cannot be built elsewhere.
        ``whole_backend``: a backend that gives no construction arguments goes as itself
        (closed), for the snapshots of a stage's channels pickled together: channels that
        share one model (``SimStageChannel``) then arrive sharing it."""
        lim = self.limiter
        try:
            backend: BackendHandover | Backend = handover(self.backend)
        except ValueError:
            if not whole_backend:
                raise
            backend = self.backend
        return DriverCoreState(self.cfg, backend, self.state, self.fault_reason,
                               tuple(asdict(self.n).items()),
                               None if lim is None else lim.state(), self._command_v,
                               self._last_command_s, self._failed_in_row, self._bad_in_row)

    @classmethod
    def from_snapshot(cls, s: DriverCoreState, clock: Callable[[], float] = time.monotonic,
                      sleep: Callable[[float], None] = time.sleep) -> 'DriverCore':
        """A core whose next samples are those of the core ``s`` was taken from, on its
        backend rebuilt and still closed (``open()`` it where it is used)."""
        backend = rebuild(s.backend) if isinstance(s.backend, BackendHandover) else s.backend
        core = cls(s.config, backend, clock, sleep)
        core.state = s.lifecycle
        core.latch.restore(core, s.fault_reason)
        core.n = DriverCounters(**dict(s.counters))
        if s.limiter is not None:
            core.limiter = OutputLimiter(s.config.limits, core.ts, initial_v=s.limiter[0])
            core.limiter.restore(s.limiter)
        core._command_v, core._last_command_s = s.command_v, s.last_command_s
        core._failed_in_row, core._bad_in_row = s.failed_in_row, s.bad_in_row
        return core

    # ------------------------------------------------------------ lifecycle
    @property
    def voltage_v(self) -> float:
        """Piezo voltage last written (what the DAC holds), or NaN before configure."""
        return self.limiter.last_v if self.limiter is not None else math.nan

    def configure(self) -> None:
        """Open the device and bring it to the safe voltage; raises BackendError on failure.

        The DAC may still hold a voltage from before a restart: it is read back and ramped
        down within the slew limit, never stepped. If the device cannot say what it holds,
        the safe voltage is written at once (nothing better is known).
        """
        self.backend.open()
        held_dac_v = self.backend.read_back_voltage()
        held_v = (held_dac_v * self.cfg.amplifier_gain
                  if held_dac_v is not None and math.isfinite(held_dac_v) else None)
        start = self.cfg.safe_voltage_v if held_v is None else held_v
        self.limiter = OutputLimiter(self.cfg.limits, self.ts, initial_v=start)
        self.ramp_to_safe()
        # Always one explicit write of the safe voltage: a read-back may be a cached value.
        if not self._write_limited(self.cfg.safe_voltage_v):
            raise BackendError('the safe voltage could not be written at configure')
        back = self.backend.read_back_voltage()
        lsb_v = self.backend.dac.lsb_v * self.cfg.amplifier_gain
        if back is not None and abs(back * self.cfg.amplifier_gain
                                    - self.cfg.safe_voltage_v) > lsb_v:
            raise BackendError(f'read-back {back * self.cfg.amplifier_gain:.4f} V after writing '
                               f'the safe voltage {self.cfg.safe_voltage_v:.4f} V')
        self._command_v = self._last_command_s = None
        self.state = INACTIVE

    def activate(self) -> None:
        """Start accepting commands. Until the first one arrives the output holds."""
        self._command_v = self._last_command_s = None
        self.state = ACTIVE

    def deactivate(self) -> None:
        """Stop accepting commands and ramp to the safe voltage (blocking, within slew)."""
        self.state = INACTIVE
        self._command_v = self._last_command_s = None
        self.ramp_to_safe()

    def cleanup(self) -> None:
        if self.limiter is not None:
            self.ramp_to_safe()
        self.backend.close()
        self.state = UNCONFIGURED

    def safe_exit(self) -> None:
        """Best effort at process exit (signals, errors): ramp to safe by direct backend
        calls, close. Never raises."""
        try:
            if self.limiter is not None:
                self.state = INACTIVE
                self.ramp_to_safe()
        except Exception:  # noqa: BLE001 - exit path: keep going to close()
            pass
        try:
            self.backend.close()
        except Exception:  # noqa: BLE001
            pass
        self.state = UNCONFIGURED

    # ------------------------------------------------------------ faults
    def latch_fault(self, reason: str) -> bool:
        """Safe voltage until ``reset_fault``; True if this latched a new fault (the first
        reason stays)."""
        return self.latch.latch(self, reason)

    def reset_fault(self) -> str:
        """Clear the latched fault (the stage's, for every part that shares it). The
        output stays where the safe ramp left it until a *new* command arrives: a command
        from before the fault is never replayed. Returns the reason as this core read it."""
        reason = self.fault_reason
        self.latch.reset()
        return reason

    def fault_latched(self) -> None:
        """The latch latched (this core or another part of the stage): counted here."""
        self.n.faults += 1

    def fault_cleared(self) -> None:
        self._command_v = self._last_command_s = None
        self._failed_in_row = self._bad_in_row = 0

    # ------------------------------------------------------------ per sample (hot path)
    def on_command(self, voltage_v: float, now_s: float) -> bool:
        if self.state != ACTIVE or self.latch.reason:
            self.n.ignored_commands += 1
            return False
        if not math.isfinite(voltage_v):
            self.n.rejected_commands += 1
            return False
        self._command_v = voltage_v
        self._last_command_s = now_s
        return True

    def tick(self, now_s: float) -> Sample | None:
        """One sample while active: read the ADC, check the watchdog, write the DAC.

        Returns the :class:`Sample` to publish, or None when the reading was rejected or the
        driver is not active (an inactive driver never writes the DAC).
        """
        if self.state != ACTIVE:
            return None
        sample = self._read()
        self.write_command(now_s)
        return sample

    def read_sample(self) -> Sample | None:
        """The ADC half of ``tick`` (the fast loop runs read -> control -> write in one
        tick): the sample, or None if it was rejected or the driver is not active."""
        return self._read() if self.state == ACTIVE else None

    def write_command(self, now_s: float) -> None:
        """The DAC half of ``tick``: watchdog, then the latest command (or hold, or the
        safe ramp) through the limiter."""
        if self.state != ACTIVE:
            return
        if (self._last_command_s is not None and not self.latch.reason
                and now_s - self._last_command_s > self.cfg.watchdog_timeout_s):
            self.n.watchdog_trips += 1
            self.latch_fault('command watchdog: no command_voltage for '
                             f'{self.cfg.watchdog_timeout_s:g} s')
        if self.latch.reason:
            target = self.cfg.safe_voltage_v
        elif self._command_v is None:
            target = self.voltage_v               # hold: armed by the first command
        else:
            target = self._command_v
        self._write_limited(target)

    def _read(self) -> Sample | None:
        s = self._sample
        try:
            adc_v, code = self.backend.read_voltage()
        except BackendError:
            adc_v = math.nan
            code = -1
        if not math.isfinite(adc_v):
            self.n.bad_reads += 1
            self._bad_in_row += 1
            if self._bad_in_row >= self.cfg.max_bad_reads:
                self.latch_fault(f'{self._bad_in_row} ADC readings in a row rejected')
            return None
        self._bad_in_row = 0
        self.n.samples += 1
        s.adc_v = adc_v
        s.code = code
        s.position_m = adc_v * self.cfg.sensor_gain_m_per_v
        s.saturated = self.backend.adc.saturated(code)
        if s.saturated:
            self.n.adc_saturated += 1
        return s

    def _write_limited(self, target_v: float) -> bool:
        lim = self.limiter
        assert lim is not None, 'configure() first'
        previous = lim.last_v
        v = lim.step(target_v)
        if lim.saturated_high or lim.saturated_low:
            self.n.limit_clamps += 1
        if lim.slew_limited:
            self.n.slew_limited += 1
        dac_v = v / self.cfg.amplifier_gain
        for _ in range(self.cfg.write_retries + 1):
            try:
                _, clamped = self.backend.write_voltage(dac_v)
            except NonFiniteVoltageError:      # unreachable behind the limiter; kept as a guard
                lim.last_v = previous
                self.latch_fault('non-finite voltage reached the DAC conversion')
                return False
            except BackendError:
                self.n.write_errors += 1
                continue
            self.n.writes += 1
            self.n.dac_clamps += clamped
            self._failed_in_row = 0
            return True
        # The DAC still holds the previous value: keep the limiter in step with it.
        lim.last_v = previous
        self.n.failed_writes += 1
        self._failed_in_row += 1
        if self._failed_in_row >= self.cfg.max_failed_writes:
            self.latch_fault(f'DAC write failed on {self._failed_in_row} samples in a row')
        return False

    def ramp_to_safe(self) -> bool:
        """Ramp to the safe voltage one slew-limited sample at a time, sleeping one period
        between writes. Gives up (fault latched) if writes keep failing."""
        safe = self.cfg.safe_voltage_v
        lim = self.limiter
        assert lim is not None, 'configure() first'
        steps = int(abs(lim.last_v - safe) / lim.max_step) + 2
        budget = steps + (self.cfg.write_retries + 1) * self.cfg.max_failed_writes
        for _ in range(budget):
            if lim.last_v == safe:
                return True
            self._write_limited(safe)
            if lim.last_v != safe:
                self.sleep(self.ts)
        ok = lim.last_v == safe
        if not ok:
            self.latch_fault(f'could not reach the safe voltage (holding {lim.last_v:.3f} V)')
        return ok
