"""The fast loop of a stage of several axes: one tick reads every ADC, steps every axis on
one sample index and writes every DAC; one fault for the stage (M1, M2, M6, M8 on the wall
clock); the wall-clock stage gives the lockstep run's figures."""

import contextlib
import math
import time

import numpy as np
import pytest

from driver_util import wait_for
from piezo_bringup.stage_wall_clock import WallClockStage
from piezo_compensation.core.control_loop import ControlLoop
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_compensation.core.scans import RasterScan
from piezo_compensation.core.stage_loop import StageLoop, StageRun
from piezo_runtime.fast_loop import FastLoop, SampleRing
from piezo_sim.offline import OfflineStageOfAxes
from piezo_sim.plant import PlantParams
from piezo_sim.stage_plant import StageParams, StagePlant
from piezo_stage_driver.backends.fake import FakeBackend
from piezo_stage_driver.driver_core import DriverConfig, DriverCore

RATE = 2000.0                  # the fake stage's loops (a thread of the test's process)
SIM_RATE = 5000.0              # the wall-clock stage's (the simulated plant in its tick)
AXES = ('x', 'y')




def _values(rate_hz, lockstep=False):
    v = default_values()
    v.update({'rate_hz': rate_hz, 'lockstep': lockstep, 'notch.f0_hz': 0.4 * rate_hz})
    return v


def _loops(lockstep=False, setpoints=(20e-6, 30e-6), rate_hz=RATE):
    loops = [ControlLoop(settings_from_values(_values(rate_hz, lockstep)), lockstep=lockstep)
             for _ in AXES]
    for loop, p in zip(loops, setpoints):
        loop.set_setpoint(p)
    return loops


class Recording:
    """A controller whose every step index is kept."""

    def __init__(self, loop):
        self.loop, self.ks = loop, []

    def step(self, k, y, sat=False):
        self.ks.append(k)
        return self.loop.step(k, y, sat)

    def __getattr__(self, name):
        return getattr(self.loop, name)


def _fake_stage():
    backends = [FakeBackend(log_limit=None) for _ in AXES]
    cores = []
    for b in backends:
        core = DriverCore(DriverConfig(rate_hz=RATE), b)
        core.configure()
        core.activate()
        cores.append(core)
    return backends, cores


def test_every_tick_reads_steps_and_writes_every_axis_on_one_sample_index():
    backends, cores = _fake_stage()
    ctls = [Recording(loop) for loop in _loops()]
    fl = FastLoop(cores, ctls, RATE, ring=[SampleRing(1 << 14) for _ in AXES], axes=AXES)
    writes0 = [len(b.log) for b in backends]
    fl.start()
    assert wait_for(lambda: fl.k > 3000), f'{fl.k} ticks in 30 s'
    fl.stop()
    n = fl.k
    assert ctls[0].ks == ctls[1].ks == list(range(n)), 'both axes stepped on every index'
    assert [len(b.log) - w for b, w in zip(backends, writes0)] == [n, n], 'a write per tick'
    for ring, target in zip(fl.rings, (20e-6, 30e-6)):
        first, lost, cols = ring.read(0, n)
        assert (first, lost, len(cols['t_s'])) == (0, 0, n)
        assert cols['position_m'][-1] == pytest.approx(target, rel=0.05)
    t = [np.asarray(r.read(0, n)[2]['t_s']) for r in fl.rings]
    np.testing.assert_array_equal(t[0], t[1]), 'one tick time for both axes'


@contextlib.contextmanager
def _moving_fake_stage():
    """The fake stage's loop started, every axis away from 0 V; stopped at the end."""
    backends, cores = _fake_stage()
    loops = _loops()
    fl = FastLoop(cores, loops, RATE, ring=[SampleRing(1 << 14) for _ in AXES], axes=AXES)
    fl.start()
    try:
        assert wait_for(lambda: min(c.voltage_v for c in cores) > 1.0)
        yield backends, cores, loops
    finally:
        fl.stop()


def test_m1_m2_a_fault_on_one_axis_takes_every_axis_to_safe_and_one_reset_clears_it():
    with _moving_fake_stage() as (backends, cores, loops):
        backends[1].adc_mode = 'nan'              # y's ADC gives NaN: y's driver faults
        assert wait_for(lambda: all(c.voltage_v == 0.0 for c in cores)), \
            [c.voltage_v for c in cores]
        assert 'ADC readings in a row rejected' in cores[1].fault_reason
        assert loops[1].fault          # its own supervisor or the driver's, the same tick
        for owner in (cores[0], loops[0]):         # x: the stage's fault, named by y
            assert owner.fault_reason.startswith('axis y: '), owner.fault_reason
        backends[1].adc_mode = 'normal'
        loops[0].reset_fault()                     # x's controller: the stage's reset
        assert wait_for(lambda: not any(c.fault for c in cores) and
                         not any(loop.fault for loop in loops))
        assert wait_for(lambda: min(c.voltage_v for c in cores) > 1.0), 'both resumed'


def test_m8_a_dac_that_fails_on_one_axis_takes_every_axis_to_safe():
    with _moving_fake_stage() as (backends, cores, loops):
        backends[0].write_failures = 10 ** 6       # x's DAC stops answering
        assert wait_for(lambda: cores[1].voltage_v == 0.0 and loops[1].fault)
        assert loops[1].fault_reason.startswith('axis x: driver: '), loops[1].fault_reason
        assert cores[0].fault and cores[0].n.failed_writes >= 1
        # y's DAC ramped to safe within its slew limit (the limiter's rule, every write)
        volts = np.asarray([w[1] for w in backends[1].log]) * 15.0
        step = np.abs(np.diff(volts)).max()
        assert step <= cores[1].cfg.limits.slew_rate_v_per_s / RATE * 1.001 + 15.0 * 10 / 65535


def _stage_params():
    plant = PlantParams(rate_hz=SIM_RATE)
    return StageParams(AXES, (plant, plant), ((0.0, 0.015), (0.022, 0.0)),
                       ((0.0, 0.0), (0.0, 0.0)))


def _raster():
    return RasterScan('x', 'y', 20e-6, 20e-6, 37.5e-6, 37.5e-6, 4, 50.0)


def _hold_and_scan(st, scan):
    tables = scan.generate(SIM_RATE)
    assert st.stage.set_setpoints({a: float(t[0]) for a, t in tables.items()}) == ''
    st.run(int(0.2 * SIM_RATE))
    return tables, st.run_stage(StageRun(tables, line_rate_hz=scan.line_rate_hz))


def test_m6_a_scan_starts_on_the_same_sample_on_every_axis_on_the_wall_clock():
    with WallClockStage(_stage_params(), StageLoop(AXES, _loops(rate_hz=SIM_RATE))) as st:
        tables, rec = _hold_and_scan(st, _raster())
        fast = st.fast
        np.testing.assert_array_equal(rec['x'].sample_index, rec['y'].sample_index)
        first = int(rec['x'].sample_index[0])
        for a in AXES:
            np.testing.assert_allclose(rec[a].reference_m, tables[a], atol=1e-12)
            assert not rec[a].fault.any()
        # the run's id changes on the same sample of both rings (the lead-in included)
        ids = [np.asarray(r.read(first - 200, 400)[2]['run_id']) for r in fast.rings]
        changes = [int(np.flatnonzero(np.diff(i))[0]) for i in ids]
        assert changes[0] == changes[1]
        assert st.timing()['exceptions'] == 0


def test_the_wall_clock_stage_gives_the_figures_of_the_lockstep_run():
    """The same scan on the wall clock and offline: the same e_rms within 2 % (measured
    0.05 / 0.15 %: the wall-clock stage holds its first point for its calibration window
    too, so its creep differs a little; a sample of misalignment costs ~20 %)."""
    scan = _raster()
    start = [float(t[0]) for t in scan.generate(SIM_RATE).values()]
    with WallClockStage(_stage_params(), StageLoop(AXES, _loops(
            setpoints=start, rate_hz=SIM_RATE))) as st:
        tables, wall = _hold_and_scan(st, scan)
    offline = OfflineStageOfAxes(StagePlant(_stage_params()), StageLoop(AXES, _loops(
        lockstep=True, setpoints=start, rate_hz=SIM_RATE)))
    _, lock = _hold_and_scan(offline, scan)
    for a in AXES:
        e_wall = np.sqrt(np.mean((wall[a].measured_m - tables[a]) ** 2))
        e_lock = np.sqrt(np.mean((lock[a].measured_m - tables[a]) ** 2))
        assert math.isfinite(e_wall) and e_wall == pytest.approx(e_lock, rel=0.02)
        # the image is read at the true positions: they follow the measured ones
        assert np.abs(wall[a].true_position_m - wall[a].measured_m).max() < 50e-9


def test_m4_a_stage_setpoint_from_another_process_is_never_taken_torn():
    """A process writes two alternating vectors at ~10 kHz (5 a tick of this 2 kHz loop)
    into a seqlock slot in shared memory; the fast loop takes the latest whole one between
    ticks: every sample's references are one of the two vectors, never x of one with y of
    the other."""
    import mmap
    import os

    from piezo_runtime.loop_shared import SeqlockVector
    vectors = ((20e-6, 40e-6), (30e-6, 25e-6))
    buf = mmap.mmap(-1, SeqlockVector.nbytes(2))
    pid = os.fork()
    if pid == 0:                                    # the writer: ~2 s of alternations
        try:
            slot = SeqlockVector(buf, 2)
            t_end = time.monotonic() + 2.0
            i = 0
            while time.monotonic() < t_end:
                slot.write(vectors[i & 1])
                i += 1
                time.sleep(50e-6)
        finally:
            os._exit(0)
    _, cores = _fake_stage()
    stage = StageLoop(AXES, _loops(setpoints=vectors[0]))
    slot = SeqlockVector(buf, 2)
    taken = [0]

    def idle(budget_s):
        if slot.take():
            taken[0] += 1
            assert stage.set_setpoint_vector(slot.out) == ''
    fl = FastLoop(cores, stage.loops, RATE, ring=[SampleRing(1 << 14) for _ in AXES],
                  axes=AXES)
    import threading
    t = threading.Thread(target=fl.run_here, kwargs={'on_idle': idle}, daemon=True)
    t.start()
    os.waitpid(pid, 0)
    fl.request_stop()
    t.join(5.0)
    n = fl.k
    refs = np.column_stack([np.asarray(r.read(0, n)[2]['reference_m']) for r in fl.rings])
    whole = np.zeros(n, bool)
    for v in vectors:
        whole |= np.all(refs == np.asarray(v), axis=1)
    # a tick that finds the writer mid-write skips; the next takes the latest
    assert n > 2000 and taken[0] > n / 4, (n, taken[0])
    assert whole.all(), f'{int((~whole).sum())} of {n} samples torn: {refs[~whole][:3]}'
    assert len({tuple(r) for r in refs}) == 2, 'both vectors were taken'
