"""A stage of several axes on the wall-clock fast loop, with the simulated stage as its
hardware: the runner of the main job's ``wall_clock`` raster and Lissajous rows.

What runs: one :class:`~piezo_runtime.fast_loop.FastLoop` for every axis, in a thread of
this process, on the grid of the axes' rate: each tick reads every axis' ADC, steps every
axis' ``ControlLoop`` (the ``StageLoop``'s) on one sample index and writes every DAC, through
one ``DriverCore`` per axis (limits, slew, watchdog, the fault) on the channels of one
``SimStage`` (the coupled plant). A run is prepared in the caller's thread
(``StageLoop.prepare``) and queued between two ticks, so every axis starts on the same
sample; the samples are read from the loop's rings afterwards, as a recorder would.

Not the ROS hardware graph (``run_hardware`` drives one axis per stage today): no nodes, no
loop process; the loop, the limits and the timing are the hardware path's. The simulated
stage advances one sample per tick, as the single-axis ``sim`` backend does, so a tick the
loop misses delays the scan but does not change its samples; the missed ticks are counted
and reported beside the figures.

Same interface as ``piezo_sim.offline.OfflineStageOfAxes`` (``stage``, ``run``,
``run_stage``, ``learning_reports``), so ``stage_scans`` runs its experiments on either.
"""

import time
from array import array
from collections.abc import Callable
from typing import Any

import numpy as np
from piezo_common.flags import FAULT

from piezo_compensation.core.stage_loop import StageLoop, StageRun
from piezo_runtime.fast_loop import FastLoop, SampleRing
from piezo_runtime.loop_thread import LoopThread, LoopThreadError
from piezo_sim.offline import OfflineRecord
from piezo_sim.stage_backend import SimStage
from piezo_sim.stage_plant import StageParams
from piezo_stage_driver.driver_core import DriverConfig, DriverCore

RING_SIZE = 1 << 18               # samples per axis kept: 26 s at 10 kHz, a whole run
WAIT_SLACK_S = 5.0                # a run may take this much longer than its samples


# The first load window of a stage started for one run (the runtime's is 300 ms, waited for by
# the constructor): the main job starts dozens, and 300 ms each made its wall-clock parts
# 18 s (scans anywhere) and ~7 s (the two-axis stage) longer. The rate is not refused here
# (``enforce_fit`` off), so the window only sets when the load figures start.
PER_RUN_CALIBRATION_S = 0.02


class WallClockError(RuntimeError):
    """The loop refused its rate, stopped, or a run lost samples or did not finish."""


class WallClockStage:
    """``stage`` (a ``StageLoop``) driving a simulated ``params`` stage on the wall clock."""

    def __init__(self, params: StageParams, stage: StageLoop, spin_s: float = 10e-6,
                 priority: int = 0, calibration_s: float | None = None) -> None:
        """``calibration_s``: the loop's first load window (None: the runtime's), which
        the constructor waits for; shorter for a stage started for every scan."""
        if params.axes != stage.axes:
            raise ValueError(f'plant axes {params.axes} != controller axes {stage.axes}')
        self.sim = SimStage(params)
        self.plant = self.sim.plant
        self.stage = stage
        self.axes = stage.axes
        # SCHED_OTHER by default: this loop carries the simulated stage in its tick (two
        # axes: ~70 us of a 10 kHz period here), beyond what a SCHED_FIFO thread may use
        # without the kernel's throttling; so its rate is not refused (``enforce_fit``), its
        # missed ticks are counted, and they delay a scan without changing its samples
        self.priority = priority
        rate = stage.rate_hz
        self.channels = [self.sim.channel(a) for a in self.axes]
        self.cores = []
        for ch, loop in zip(self.channels, stage.loops):
            p = self.plant.p.plants[ch.index]
            core = DriverCore(DriverConfig(rate_hz=rate, amplifier_gain=p.amplifier_gain,
                                           sensor_gain_m_per_v=p.sensor_gain_m_per_v,
                                           limits=loop.settings.chain.limits), ch)
            core.configure()
            core.activate()
            self.cores.append(core)
        self.true_m = [array('d', bytes(8 * RING_SIZE)) for _ in self.axes]
        for ch, log in zip(self.channels, self.true_m):
            ch.on_read = _true_position_logger(self.plant.plants[ch.index], log)
        self.fast = FastLoop(self.cores, stage.loops, rate,
                             ring=[SampleRing(RING_SIZE) for _ in self.axes], spin_s=spin_s,
                             axes=self.axes)
        self.fast.enforce_fit = priority > 0
        if calibration_s is not None:
            self.fast.calibration_s = calibration_s
        self.learning_reports: dict[str, list[Any]] = {a: [] for a in self.axes}
        self.run_ticks = self.run_missed = 0     # over the runs (``run_stage``) only
        try:
            self.thread = LoopThread(self.fast, priority)
        except LoopThreadError as exc:
            for core in self.cores:
                core.safe_exit()
            raise WallClockError(str(exc)) from None

    def call(self, fn: Callable[[], Any]) -> Any:
        """``fn()`` in the loop's thread, between two ticks; its value (or its exception)."""
        try:
            return self.thread.call(fn)
        except LoopThreadError as exc:
            raise WallClockError(f'the stage loop: {exc}') from None

    # ------------------------------------------------------------ runs
    def run(self, n: int) -> dict[str, OfflineRecord]:
        """The next ``n`` samples of every axis (what the loop does meanwhile: its
        setpoint, or a run already queued)."""
        first = self.call(lambda: self.fast.k)
        return self._records(first, n)

    def run_stage(self, run: StageRun) -> dict[str, OfflineRecord]:
        """``run`` prepared here, started on every axis between two ticks; the records of
        its samples (the lead-in left out)."""
        prepared, lead = self.stage.prepare(run)
        f = self.fast
        missed0 = f.missed(f.clock())
        first = self.call(lambda: self.stage.start_prepared(run, prepared, lead))
        n = len(next(iter(run.tables.values())))
        recs = self._records(first, n)
        self.run_ticks += f.k - first + lead
        self.run_missed += f.missed(f.clock()) - missed0
        self._wait(lambda: self.fast.k > first + n + 1, 1.0)
        for a, reports in zip(self.axes, self.fast.axis_learning_reports):
            while reports:
                self.learning_reports[a].append(reports.popleft())
        return recs

    def run_one_axis(self, axis: str, spec: Any) -> dict[str, OfflineRecord]:
        """One axis' trajectory ``spec`` (``ControlLoop.start_trajectory``: its own waveform
        and 2-DOF preview, as a one-axis run), prepared here, started between two ticks; the
        records of its samples, every axis'."""
        from piezo_compensation.core.control_loop import prepare_run
        loop = self.stage.loop(axis)
        prepared = prepare_run(loop.latest_settings, spec)
        run = self.call(lambda: loop.start_prepared(prepared))
        return self._records(run.start_k, run.n_samples)

    def _wait(self, condition: Callable[[], bool], timeout_s: float) -> None:
        """Until ``condition``; WallClockError if the loop stops, or makes no tick for
        ``timeout_s``. Why a stall and not a total time: on a loaded machine the loop skips
        grid points it missed, so a run of n samples may take well over n / rate (a run
        beside the graph and the scans' own loop once took more than n / rate + 5 s while
        the loop kept ticking)."""
        k = self.fast.k
        deadline = time.monotonic() + timeout_s
        while not condition():
            if not self.thread.alive:
                raise WallClockError('the stage loop stopped: ' + (
                    self.fast.refusal or self.fast.overloaded or 'see its fault'))
            now = time.monotonic()
            if self.fast.k != k:
                k, deadline = self.fast.k, now + timeout_s
            elif now > deadline:
                raise WallClockError(f'the stage loop made no tick for {timeout_s:.1f} s'
                                     f' (at sample {k})')
            time.sleep(0.01)

    def _records(self, first: int, n: int) -> dict[str, OfflineRecord]:
        self._wait(lambda: all(r.written >= first + n for r in self.fast.rings),
                   n / self.stage.rate_hz + WAIT_SLACK_S)
        out = {}
        for a, ring, true in zip(self.axes, self.fast.rings, self.true_m):
            got, lost, c = ring.read(first, n)
            if lost or got != first or len(c['t_s']) != n:
                raise WallClockError(f'axis {a}: {lost} samples lost from the ring at {first}')
            idx = np.arange(first, first + n)
            out[a] = OfflineRecord(idx, np.asarray(c['reference_m']),
                                   np.asarray(c['position_m']), np.asarray(c['voltage_v']),
                                   np.asarray(true)[idx % RING_SIZE],
                                   (np.asarray(c['flags']) & FAULT) != 0)
        return out

    # ------------------------------------------------------------ figures and the end
    def timing(self) -> dict[str, float]:
        """Ticks, missed grid points and the loop's load so far."""
        f = self.fast
        figures: dict[str, Any] = {'run_ticks': self.run_ticks, 'run_missed': self.run_missed,
                   'ticks': f.k, 'missed': f.missed(f.clock()),
                   'missed_pct': 100.0 * f.missed(f.clock()) / max(1, f.k + f.missed(
                       f.clock())), 'overruns': f.overruns, 'exceptions': f.exceptions}
        figures.update(f.load_figures())
        figures['overloaded'] = f.overloaded
        return figures

    def close(self) -> None:
        """Stop the loop after its tick, then ramp every DAC to its safe voltage."""
        self.thread.stop()
        for core in self.cores:
            core.safe_exit()

    def __enter__(self) -> 'WallClockStage':
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _true_position_logger(plant: Any, log: 'array[float]') -> Callable[[int], None]:
    """What the channel calls at its read ``i``: the plant's true position at that reading
    (the image is read at the true positions), kept at ``i`` modulo the ring."""
    size = len(log)

    def on_read(i: int) -> None:
        log[i % size] = plant.true_position_m
    return on_read

