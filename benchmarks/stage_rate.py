"""The fast loop of a stage of N axes at one rate, with a recorder reading every sample: the
``--axes`` rows of ``bench_hardware_rate``.

The loop (``piezo_runtime.fast_loop.FastLoop`` over N ``DriverCore`` + ``ControlLoop`` pairs,
the paper's chain at the rate's defaults, on the fake backend or the channels of the
simulated XY(Z) stage) runs in a forked process of its own, as the loop process runs it
(SCHED_FIFO where granted, the loop in that process's main thread); its rings live in a
shared mapping that this process drains every ``READ_EVERY_S``, as the batch publisher does,
counting what the ring overwrote before it was read. With ``setpoints_hz``, this process
also writes stage setpoints at that rate, alternating between two vectors, into a seqlock
slot (``loop_shared.SeqlockVector``) the loop takes between ticks; every recorded sample's
references are then checked to be one whole vector (``torn_samples``). One dict per run:
axes, rate_hz, missed_pct, lateness_p99_us, tick_cost_mean_us, recorded_samples_lost,
torn_samples, refused.

    .venv/bin/python benchmarks/stage_rate.py --axes 2 --rate-hz 10000 --seconds 15
"""

import argparse
import gc
import json
import math
import mmap
import os
import pickle
import signal
import time

from piezo_compensation.core.control_loop import ControlLoop
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_compensation.core.stage_loop import StageLoop
from piezo_runtime.fast_loop import (
    LATENESS_BIN_S,
    FastLoop,
    SampleRing,
    pin_to_cpu,
    request_realtime,
)
from piezo_runtime.loop_shared import SeqlockVector
from piezo_stage_driver.backends.fake import FakeBackend
from piezo_stage_driver.driver_core import DriverConfig, DriverCore

RING_SIZE = 1 << 16
READ_EVERY_S = 0.005
AXES = ('x', 'y', 'z')
VECTORS = ((20e-6, 40e-6, 30e-6), (30e-6, 25e-6, 45e-6))   # stage setpoints, alternated
HIST_BINS = 10_000                 # lateness bins of LATENESS_BIN_S, the last one beyond


def _controllers(n, rate_hz):
    v = default_values()
    v.update({'rate_hz': rate_hz, 'lockstep': False})
    loops = [ControlLoop(settings_from_values(v), lockstep=False) for _ in range(n)]
    for i, loop in enumerate(loops):
        loop.set_setpoint(VECTORS[0][i])
    return loops


def _backends(n, backend, rate_hz):
    if backend == 'fake':
        return [FakeBackend() for _ in range(n)]
    import dataclasses

    from piezo_sim.plant import PlantParams
    from piezo_sim.stage_backend import SimStage
    from piezo_sim.stage_plant import StageParams
    c = [[0.0 if i == j else 0.02 for j in range(n)] for i in range(n)]
    p = StageParams(AXES[:n], tuple(dataclasses.replace(PlantParams(), rate_hz=rate_hz)
                                    for _ in range(n)), tuple(map(tuple, c)),
                    tuple(tuple(0.0 for _ in range(n)) for _ in range(n)))
    stage = SimStage(p)
    return [stage.channel(a) for a in AXES[:n]]


def _layout(buf, n):
    """The shared mapping: the stage setpoint slot, then one ring per axis."""
    a = SeqlockVector.nbytes(n)
    size = SampleRing.nbytes(RING_SIZE)
    view = memoryview(buf)
    return SeqlockVector(view[:a], n), [SampleRing(RING_SIZE, view[a + i * size:
                                                                  a + (i + 1) * size])
                                        for i in range(n)]


def _child(buf, n, rate_hz, seconds, backend, priority, cpu, report_fd):
    """The loop, in this process's main thread, until ``seconds`` have passed."""
    slot, rings = _layout(buf, n)
    loops = _controllers(n, rate_hz)
    stage = StageLoop(AXES[:n], loops)
    cores = []
    for b in _backends(n, backend, rate_hz):
        core = DriverCore(DriverConfig(rate_hz=rate_hz), b)
        core.configure()
        core.activate()
        cores.append(core)
    fast = FastLoop(cores, loops, rate_hz, ring=rings, axes=AXES[:n])
    granted = request_realtime(priority, False) + [pin_to_cpu(cpu)]
    hist = [0] * HIST_BINS
    end = time.monotonic() + seconds
    refusal = ['']

    taken = [0]

    def idle(budget_s):
        if slot.take():
            taken[0] += 1
            stage.set_setpoint_vector(slot.out)
        if fast.clock() > end:
            fast.request_stop()

    def calibrated(why):
        refusal[0] = why
    gc.collect()
    gc.freeze()
    t0 = time.monotonic()
    fast.run_here(on_idle=idle, lateness_hist=hist, on_calibrated=calibrated)
    wall = time.monotonic() - t0
    total = sum(hist)
    cum, p99 = 0, math.nan
    for i, c in enumerate(hist):
        cum += c
        if cum >= 0.99 * total:
            p99 = (i + 1) * LATENESS_BIN_S * 1e6
            break
    missed = fast.missed(fast.clock())
    out = {'ticks': fast.k, 'missed': missed, 'wall_s': wall, 'refused': refusal[0],
           'lateness_p99_us': p99, 'lateness_max_us': fast.lateness_max_s * 1e6,
           'granted': granted, 'faults': [c.fault_reason for c in cores],
           'stage_setpoints_taken': taken[0]}
    out.update(fast.load_figures())
    os.write(report_fd, pickle.dumps(out))
    os._exit(0)



def run(n, rate_hz, seconds, backend='fake', priority=80, cpu=-1, setpoints_hz=0.0):
    """One run of an ``n``-axis loop; the figures (module docstring)."""
    size = SeqlockVector.nbytes(n) + n * SampleRing.nbytes(RING_SIZE)
    buf = mmap.mmap(-1, size)                            # shared with the child
    r_fd, w_fd = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r_fd)
        try:
            _child(buf, n, rate_hz, seconds, backend, priority, cpu, w_fd)
        finally:
            os._exit(1)
    os.close(w_fd)
    request_realtime(0, False)                      # 1 ns timer slack: paced writes
    slot, rings = _layout(buf, n)
    vectors = [v[:n] for v in VECTORS]
    nxt, lost, read, written, torn = [0] * n, 0, 0, 0, 0
    t0 = time.monotonic()
    next_read = t0
    while True:
        now = time.monotonic()
        if setpoints_hz > 0 and (now - t0) * setpoints_hz > written:
            slot.write(vectors[written & 1])             # the latest wins
            written += 1
        if now >= next_read:
            next_read = now + READ_EVERY_S
            done, _ = os.waitpid(pid, os.WNOHANG)
            got = [ring.read(nxt[i], RING_SIZE) for i, ring in enumerate(rings)]
            m = min(len(g[2]['t_s']) for g in got)      # the recorder's read side
            for i, (first, gone, _) in enumerate(got):
                lost += gone
                nxt[i] = first + m
                read += m
            if setpoints_hz > 0 and m:
                torn += _torn([g[2]['reference_m'][:m] for g in got], vectors)
            if done:
                break
        time.sleep(READ_EVERY_S if setpoints_hz <= 0 else 0.5 / setpoints_hz)
    data = b''
    while chunk := os.read(r_fd, 1 << 16):
        data += chunk
    os.close(r_fd)
    if not data:
        raise RuntimeError(f'the {n}-axis loop process ended without figures')
    out = pickle.loads(data)
    expected = out['ticks'] + out['missed']
    out.update(axes=n, backend=backend, rate_hz=rate_hz, recorded_samples=read,
               recorded_samples_lost=lost, stage_setpoints_written=written, torn_samples=torn,
               missed_pct=100.0 * out['missed'] / max(1, expected),
               achieved_hz=out['ticks'] / out['wall_s'])
    return out


def _torn(references, vectors):
    """Samples whose references are no one of ``vectors`` (before the first setpoint the
    loop holds the first vector)."""
    refs = list(zip(*references))
    whole = set(vectors)
    return sum(1 for r in refs if r not in whole)


def main():
    signal.signal(signal.SIGINT, signal.default_int_handler)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--axes', type=int, default=2)
    ap.add_argument('--rate-hz', type=float, default=10000.0)
    ap.add_argument('--seconds', type=float, default=15.0)
    ap.add_argument('--backend', choices=('fake', 'sim'), default='fake')
    ap.add_argument('--priority', type=int, default=80)
    ap.add_argument('--cpu', type=int, default=-1)
    ap.add_argument('--setpoints-hz', type=float, default=0.0,
                    help='stage setpoints alternating between two vectors at this rate')
    a = ap.parse_args()
    print(json.dumps(run(a.axes, a.rate_hz, a.seconds, a.backend, a.priority, a.cpu,
                         a.setpoints_hz)))


if __name__ == '__main__':
    main()
