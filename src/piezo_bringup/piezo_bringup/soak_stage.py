"""The stage soak: a two-axis simulated stage on the wall-clock fast loop of both axes at
hardware.yaml's rate, a fault on one axis every few seconds, x and y in turn.

What runs: ``stage_wall_clock.WallClockStage`` (one tick reads both ADCs, steps both axes'
``ControlLoop`` on one sample index, writes both DACs, through one ``DriverCore`` per axis on
the channels of the coupled simulated stage), the stage holding a setpoint or scanning a
short raster between faults. Each fault is played by one axis' backend (``InjectedFaults``):
DAC writes that fail, ADC readings NaN, pinned at the top rail or frozen. For each:

- detected: the stage's one fault latched on every axis within 2 s, the other axis' reason
  naming the faulty one ("axis y: ..."), and every DAC at its safe voltage;
- recovered: once the injected readings or writes have run out, one reset (of the other
  axis' controller: any owner's reset is the stage's) and both axes back within 1 % of their
  setpoints within 5 s.

Meanwhile every recorded sample of both axes is checked (``StageInvariants``): the DAC voltage
finite, within the limits and within the slew limit of the sample before, the sample indices
without a gap. A summary line every ``--report-every-s`` and at the end (``SOAK SUMMARY
(stage)``), with the figures of the other soaks' bookkeeping (``soak.run_schedule``).

    python -m piezo_bringup.soak_stage --duration-s 300
"""

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from piezo_compensation.core.control_loop import ControlLoop
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_compensation.core.scans import RasterScan
from piezo_compensation.core.stage_loop import StageLoop, StageRun
from piezo_compensation.tools.param_files import read_parameter_file
from piezo_sim.stage_plant import stage_params_from_values

from .soak import SoakReports, rss_mb, run_schedule, schedule_arguments
from .soak_stage_hardware import LoopProcessStage
from .stage_scans import WALL_CLOCK_RATE_HZ, default_stage_file
from .stage_wall_clock import WallClockStage

FAULTS = ('dac_errors', 'adc_nan', 'adc_pinned', 'adc_frozen')
HOLD_M = {'x': 30e-6, 'y': 40e-6}
DETECT_S, RECOVER_S = 2.0, 5.0
CHECK_EVERY_S = 0.5                # the rings hold 26 s at 10 kHz


class StageInvariants:
    """Every recorded sample of every axis, read from the loop's rings as they fill."""

    def __init__(self, st: 'ThreadStage | LoopProcessStage') -> None:
        self.st = st
        self.next = [r.written for r in st.rings]
        self.prev_v = [math.nan] * len(st.axes)
        lim = st.limits
        self.v_min, self.v_max = lim.voltage_min_v, lim.voltage_max_v
        self.max_step = lim.slew_rate_v_per_s / st.rate * (1 + 1e-9) + 1e-9
        self.samples = self.breaks = self.index_gaps = 0
        self.notes: list[str] = []

    def check(self) -> None:
        for i, ring in enumerate(self.st.rings):
            first, lost, cols = ring.read(self.next[i], ring.size)
            if lost:
                self.index_gaps += 1
                self.notes.append(f'axis {self.st.axes[i]}: {lost} samples lost at {first}')
                self.prev_v[i] = math.nan      # no slew to judge across unseen samples
            v = np.asarray(cols['voltage_v'])
            if len(v) == 0:
                continue
            steps = np.abs(np.diff(np.concatenate([[self.prev_v[i]], v])))
            bad = ~np.isfinite(v) | (v < self.v_min) | (v > self.v_max) | \
                (np.nan_to_num(steps, nan=0.0) > self.max_step)
            if bad.any():
                self.breaks += int(bad.sum())
                self.notes.append(f'axis {self.st.axes[i]}: {int(bad.sum())} samples break '
                                  f'the voltage invariants from {first + int(np.argmax(bad))}')
            self.samples += len(v)
            self.prev_v[i] = float(v[-1])
            self.next[i] = first + len(v)


class ThreadStage:
    """The wall-clock stage (``WallClockStage``: the loop in a thread of this process, its
    cores and loops here) as the soak reaches it; ``LoopProcessStage`` is the other."""

    def __init__(self) -> None:
        params = stage_params_from_values(read_parameter_file(default_stage_file()))
        self.rate = WALL_CLOCK_RATE_HZ
        params = dataclasses.replace(params, plants=tuple(
            dataclasses.replace(p, rate_hz=self.rate) for p in params.plants))
        v = default_values()
        v.update({'rate_hz': self.rate, 'lockstep': False})
        loops = [ControlLoop(settings_from_values(v), lockstep=False) for _ in params.axes]
        self.st = WallClockStage(params, StageLoop(params.axes, loops))
        self.axes = self.st.axes
        self.rings = self.st.fast.rings
        self.limits = loops[0].settings.chain.limits

    def set_setpoints(self, positions_m: dict[str, float]) -> str:
        return str(self.st.call(lambda: self.st.stage.set_setpoints(positions_m)))

    def inject(self, i: int, **kind: Any) -> None:
        ch = self.st.channels[i]
        self.st.call(lambda: ch.inject(**kind))

    def injected_left(self, i: int) -> tuple[int, int]:
        return self.st.channels[i].injected_left()

    def faults(self) -> list[bool]:
        return [c.fault for c in self.st.cores]

    def voltages(self) -> list[float]:
        return [c.voltage_v for c in self.st.cores]

    def safe_voltages(self) -> list[float]:
        return [c.cfg.safe_voltage_v for c in self.st.cores]

    def loop_fault(self, i: int) -> bool:
        return bool(self.st.stage.loops[i].fault)

    def loop_fault_reason(self, i: int) -> str:
        return self.st.stage.loops[i].fault_reason

    def driver_fault_reason(self, i: int) -> str:
        return self.st.cores[i].fault_reason

    def reset_through(self, i: int) -> None:
        self.st.call(lambda: self.st.stage.loops[i].reset_fault())

    def run_stage(self, run: StageRun, wait: Callable[[Callable[[], bool], float], bool]
                  ) -> None:
        self.st.run_stage(run)

    def timing(self) -> dict[str, float]:
        return self.st.timing()

    def close(self) -> None:
        self.st.close()


RUNTIMES = {'thread': ThreadStage, 'loop_process': LoopProcessStage}


class StageSoak:
    def __init__(self, runtime: str = 'thread') -> None:
        self.runtime = runtime
        self.st = RUNTIMES[runtime]()
        self.rate = self.st.rate
        self.axes = self.st.axes
        self.mon = StageInvariants(self.st)
        self.injected = self.detected = self.recovered = 0
        self.failures: list[str] = []
        self._next_check = 0.0
        self._hold()

    def _hold(self) -> None:
        why = self.st.set_setpoints(HOLD_M)
        if why:
            raise RuntimeError(why)

    def _wait(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        """Poll ``condition`` every 10 ms (the rings checked every ``CHECK_EVERY_S``: each
        check holds the GIL the loop's thread needs)."""
        t_end = time.monotonic() + timeout_s
        while not condition():
            now = time.monotonic()
            if now > t_end:
                return False
            if now >= self._next_check:
                self._next_check = now + CHECK_EVERY_S
                self.mon.check()
            time.sleep(0.01)
        return True

    def tracking(self) -> bool:
        st = self.st
        ok = not any(st.faults()) and not any(st.loop_fault(i) for i in range(len(self.axes)))
        for a, ring in zip(self.axes, st.rings):
            if ring.written == 0:
                return False
            y = ring.cols['position_m'][(ring.written - 1) % ring.size]
            ok = ok and abs(y - HOLD_M[a]) < 0.01 * HOLD_M[a]
        return ok

    def spin(self, timeout_s: float, condition: Callable[[], bool] | None = None) -> bool:
        return self._wait(condition or (lambda: False), timeout_s)

    def inject(self, i: int, faults: tuple[str, ...]) -> None:
        """Fault ``i``: its kind in turn, on x and y in turn."""
        name = faults[i % len(faults)]
        axis = self.axes[(i // len(faults) + i) % len(self.axes)]
        other = next(a for a in self.axes if a != axis)
        self.injected += 1
        if i % 3 == 2:                          # a short raster scanning meanwhile
            self._scan()
        ax = self.axes.index(axis)
        kinds: dict[str, dict[str, Any]] = {
            'dac_errors': dict(write_failures=20),
            'adc_nan': dict(adc_mode='nan', adc_samples=200),
            'adc_pinned': dict(adc_mode='pinned_high', adc_samples=200),
            'adc_frozen': dict(adc_mode='frozen', adc_samples=int(0.2 * self.rate))}
        kind = kinds[name]
        st = self.st
        st.inject(ax, **kind)
        other_i = self.axes.index(other)
        breaks = self.mon.breaks
        if name == 'adc_frozen':
            # a reading stuck at its last value (0.2 s): no detector of its own, as on one
            # axis (the loop holds the stage where the reading says); detected = no
            # invariant break while it lasts and the stage tracks again afterwards
            ok = self._wait(lambda: st.injected_left(ax) == (0, 0), 5.0)
            if ok:
                self.mon.check()
                ok = self.mon.breaks == breaks
        else:
            ok = self._wait(lambda: all(st.faults()) and
                            st.voltages() == st.safe_voltages(), DETECT_S) and \
                st.loop_fault_reason(other_i).startswith(f'axis {axis}: ')
        if ok:
            self.detected += 1
        else:
            self.failures.append(f'{name} on {axis}: not detected within {DETECT_S:g} s '
                                 f'({self._state()})')
        self._wait(lambda: st.injected_left(ax) == (0, 0), 5.0)
        st.reset_through(other_i)
        self._hold()
        if self._wait(self.tracking, RECOVER_S):
            self.recovered += 1
        else:
            self.failures.append(f'{name} on {axis}: not recovered within {RECOVER_S:g} s of '
                                 f'the reset ({self._state()})')

    def _scan(self) -> None:
        scan = RasterScan('x', 'y', 10e-6, 10e-6, 35e-6, 35e-6, 4, 20.0)
        tables = scan.generate(self.rate)
        self.st.set_setpoints({a: float(t[0]) for a, t in tables.items()})
        self.st.run_stage(StageRun(tables, line_rate_hz=scan.line_rate_hz), self._wait)
        self._hold()

    def _state(self) -> str:
        st = self.st
        return '; '.join(f'{a}: DAC {v:.2f} V, driver {st.driver_fault_reason(i)!r}, '
                         f'controller {st.loop_fault_reason(i)!r}'
                         for i, (a, v) in enumerate(zip(self.axes, st.voltages())))

    def line(self, elapsed: float, rss0: float) -> str:
        m = self.mon
        t = self.st.timing()
        return (f'{elapsed:7.0f} s  samples checked {m.samples}  faults injected '
                f'{self.injected} detected {self.detected} recovered {self.recovered}  '
                f'invariant breaks {m.breaks}  index gaps {m.index_gaps}  missed ticks '
                f"{t['missed_pct']:.2f} %  RSS {rss0:.1f} -> {rss_mb():.1f} MB")

    def close(self) -> None:
        self.mon.check()
        self.st.close()


def main(argv: list[str] | None = None) -> int:
    parser = schedule_arguments(__doc__.splitlines()[0], FAULTS)
    parser.add_argument('--runtime', choices=tuple(RUNTIMES), default='thread',
                        help='thread: the wall-clock stage in a thread of this process; '
                        'loop_process: the hardware default (run_hardware --axes x,y with '
                        'hardware.yaml: lifecycle drivers, nodes, one loop process)')
    a = parser.parse_args(argv)
    soak = StageSoak(a.runtime)
    reports = SoakReports(soak.line, a.python_heap)
    where = ('on the wall-clock fast loop in a thread' if a.runtime == 'thread' else
             "on the hardware default's loop process (drivers and nodes in this process)")
    print(f'soak_stage: {a.duration_s:g} s, axes {", ".join(soak.axes)} at {soak.rate:g} Hz '
          f'{where}, a fault every {a.fault_every_s:g} s on one axis '
          f'({", ".join(a.faults)})', flush=True)
    t0 = run_schedule(a, lambda i: soak.inject(i, tuple(a.faults)), soak.tracking, soak.spin,
                      reports, soak.close, lambda: False)
    for f in soak.failures + soak.mon.notes[:20] + reports.growth.top():
        print('  ' + f)
    print(f'SOAK SUMMARY (stage, {a.runtime}) {reports.summary(time.monotonic() - t0)}',
          flush=True)
    m = soak.mon
    ok = (m.breaks == 0 and m.index_gaps == 0 and not soak.failures and m.samples > 0
          and soak.injected == soak.detected == soak.recovered)
    return 0 if ok else 1


if __name__ == '__main__':
    raise SystemExit(main())
