"""The fast loop of a stage of N axes at one rate, with a recorder reading every sample: the
``--axes`` rows of ``bench_hardware_rate``.

The loop is the runtime's own: one loop process (``piezo_runtime.loop_process.LoopProcess``
over N ``DriverCore`` + ``ControlLoop`` pairs, the paper's chain at the rate's defaults, on
the fake backend or the channels of the simulated XY(Z) stage), as ``run_hardware --axes``
starts it with hardware.yaml (SCHED_FIFO where granted). This process reads every axis'
ring every ``READ_EVERY_S``, as the batch publisher does, counting what the ring overwrote
before it was read. With ``setpoints_hz``, it also writes stage setpoints at that rate,
alternating between two vectors (``LoopProcess.set_stage_setpoint``: the seqlock slot the
loop takes between ticks); every recorded sample's references are then checked to be one
whole vector (``torn_samples``). One dict per run: axes, rate_hz, missed_pct,
lateness_p99_us, tick_cost_mean_us, recorded_samples_lost, torn_samples, refused.

    .venv/bin/python benchmarks/stage_rate.py --axes 2 --rate-hz 10000 --seconds 15
"""

import argparse
import json
import signal
import time

from piezo_compensation.core.control_loop import ControlLoop
from piezo_compensation.core.parameters import default_values, settings_from_values
from piezo_runtime.fast_loop import request_realtime
from piezo_runtime.loop_process import LoopOptions, LoopProcess
from piezo_stage_driver.backends.fake import FakeBackend
from piezo_stage_driver.driver_core import DriverConfig, DriverCore

RING_SIZE = 1 << 16
READ_EVERY_S = 0.005
AXES = ('x', 'y', 'z')
VECTORS = ((20e-6, 40e-6, 30e-6), (30e-6, 25e-6, 45e-6))   # stage setpoints, alternated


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
    if n == 1:
        # one axis has no coupling: the single-axis simulated stage, which a loop process
        # can build again (a SimStageChannel shares its stage's model and goes only with it)
        from piezo_sim.driver_backend import SimBackend
        return [SimBackend(rate_hz)]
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


def run(n, rate_hz, seconds, backend='fake', priority=80, cpu=-1, setpoints_hz=0.0):
    """One run of an ``n``-axis loop process; the figures (module docstring)."""
    cores = []
    for b in _backends(n, backend, rate_hz):
        core = DriverCore(DriverConfig(rate_hz=rate_hz), b)
        core.configure()
        core.activate()
        cores.append(core)
    base = {'axes': n, 'backend': backend, 'rate_hz': rate_hz}
    try:
        proc = LoopProcess(cores, _controllers(n, rate_hz),
                           LoopOptions(rate_hz, priority=priority, ring_size=RING_SIZE, cpu=cpu),
                           axes=AXES[:n])
    except RuntimeError as exc:                 # the rate does not fit (loop_load)
        return dict(base, refused=str(exc))
    request_realtime(0, False)                  # 1 ns timer slack: paced writes
    vectors = [v[:n] for v in VECTORS]
    nxt = [r.written for r in proc.rings]
    lost = read = written = torn = 0
    k0, missed0 = proc.k, proc.missed(0.0)
    t0 = time.monotonic()
    next_read = t0
    end = t0 + seconds
    while True:
        now = time.monotonic()
        if setpoints_hz > 0 and (now - t0) * setpoints_hz > written:
            proc.set_stage_setpoint(vectors[written & 1])    # the latest wins
            written += 1
        if now >= next_read:
            next_read = now + READ_EVERY_S
            got = [ring.read(nxt[i], RING_SIZE) for i, ring in enumerate(proc.rings)]
            m = min(len(g[2]['t_s']) for g in got)      # the recorder's read side
            for i, (first, gone, _) in enumerate(got):
                lost += gone
                nxt[i] = first + m
                read += m
            if setpoints_hz > 0 and m and written > 1:
                torn += _torn([g[2]['reference_m'][:m] for g in got], vectors)
            if now > end:
                break
        time.sleep(READ_EVERY_S if setpoints_hz <= 0 else 0.5 / setpoints_hz)
    wall = time.monotonic() - t0
    ticks, missed = proc.k - k0, proc.missed(0.0) - missed0
    _, p99, late_max = proc.schedule.lateness.percentiles()
    load = proc.load_figures()
    faults = [proc.status('driver_fault', i) > 0 or proc.status('loop_fault', i) > 0
              for i in range(n)]
    granted = list(proc.realtime_report)
    proc.stop()
    out = dict(base, ticks=ticks, missed=missed, wall_s=wall, refused='',
               lateness_p99_us=p99 * 1e6, lateness_max_us=late_max * 1e6, granted=granted,
               faults=faults, recorded_samples=read, recorded_samples_lost=lost,
               stage_setpoints_written=written, torn_samples=torn,
               missed_pct=100.0 * missed / max(1, ticks + missed),
               achieved_hz=ticks / wall)
    out.update(load)
    return out


def _torn(references, vectors):
    """Samples whose references are no one of ``vectors`` (before the first setpoint the
    loop holds the first vector)."""
    refs = list(zip(*references))
    whole = {tuple(v) for v in vectors}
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
