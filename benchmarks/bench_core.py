"""Per-sample cost of the hot path, and LSQ vs PSO identification (printed figures).

At 20 kHz a sample has 50 us; this prints what each block costs per call in this Python,
the memory the chain allocates while stepping (tracemalloc), and both identification
methods on the same 10^4-sample open-loop record.

    .venv/bin/python benchmarks/bench_core.py
"""

import time
import tracemalloc

import numpy as np
from piezo_common.limits import OutputLimiter, VoltageLimits

from piezo_compensation.core import trajectories
from piezo_compensation.core.chain import ChainConfig, CompensationChain
from piezo_compensation.core.control_loop import ControlLoop, TrajectorySpec
from piezo_compensation.core.feedforward import PreviewFir, design_inverse_fir
from piezo_compensation.core.hysteresis import (
    HysteresisParams,
    ModifiedPrandtlIshlinskii,
    dense_thresholds,
)
from piezo_compensation.core.identification import fit_inverse
from piezo_compensation.core.models import paper_model
from piezo_compensation.core.notch import NotchParams, biquad_coefficients
from piezo_compensation.core.parameters import (
    default_values,
    hysteresis_values,
    settings_from_values,
)
from piezo_compensation.core.pi_controller import PIController
from piezo_compensation.core.sections import Biquad
from piezo_compensation.core.stage_loop import StageLoop, StageRun
from piezo_sim.offline import run_closed_loop
from piezo_sim.plant import PiezoStagePlant, PlantParams
from piezo_stage_driver.backends.fake import FakeBackend
from piezo_stage_driver.driver_core import DriverConfig, DriverCore

RATE = 20000.0
N = 100_000


def per_call_us(fn, args_seq):
    t0 = time.perf_counter()
    for a in args_seq:
        fn(*a)
    return (time.perf_counter() - t0) / len(args_seq) * 1e6


def _generalised():
    """A generalised P-I inverse of the size identify_stage fits: 16 dense operators and
    an input map (the coefficients only set the cost's branches, not its size)."""
    n = len(dense_thresholds())
    return HysteresisParams(p1=-0.05, p2=1.1, weights=(0.0,) + (-0.02,) * (n - 1),
                            thresholds=tuple(dense_thresholds()), input_map=(-0.3, 0.12))


def _loop(two_dof, lead=False, lag=False, trim=False, generalised=False):
    """A control loop with the notch on (and the paper model's 2-DOF inverse, the lead
    section, the lag section, the gain trim, the generalised P-I inverse, if asked)."""
    values = default_values()
    if generalised:
        values.update(hysteresis_values(_generalised()))
    values.update({'notch.enabled': True, 'notch.f0_hz': 1878.0, 'pi.kp': 0.2, 'pi.ki': 1e3,
                   'lead.enabled': lead, 'lead.zero_hz': 1600.0, 'lead.pole_hz': 4800.0,
                   'lag.enabled': lag, 'lag.zero_hz': 30.0, 'lag.pole_hz': 1.0,
                   'gain_trim.enabled': trim})
    if two_dof:
        values.update({'two_dof.enabled': True,
                       'two_dof.fir_taps': list(design_inverse_fir(paper_model(), RATE,
                                                                   80).taps)})
    loop = ControlLoop(settings_from_values(values))
    loop.set_setpoint(30e-6)
    return loop


def stage_rows(pairs):
    """StageLoop.step of 1, 2 and 3 axes on 2-DOF runs (lag + PI + lead + notch each), and
    what each axis adds beyond one: the stage's own cost is one fault check a step."""
    rows = []
    one = None
    for n in (1, 2, 3):
        axes = ('x', 'y', 'z')[:n]
        loops = [_loop(True, lead=True, lag=True) for _ in axes]
        stage = StageLoop(axes, loops)
        stage.start(StageRun({a: np.array([r for r, _ in pairs]) for a in axes}))
        sats = [False] * n
        us = per_call_us(stage.step, [(k, [m] * n, sats) for k, (_, m) in enumerate(pairs)])
        one = one or us
        rows.append((f'StageLoop.step, {n} axes (2-DOF, lag + PI + lead + notch each)', us))
        if n > 1:
            rows.append((f'  per axis beyond the first ({n} axes)', (us - one) / (n - 1)))
    return rows


def main():
    rng = np.random.default_rng(0)
    ref = list(map(float, 30e-6 + 20e-6 * np.sin(np.arange(N) * 2 * np.pi * 50 / RATE)))
    meas = [r + float(e) for r, e in zip(ref, rng.normal(0, 1e-8, N))]
    pairs = list(zip(ref, meas))
    full = ChainConfig(rate_hz=RATE, feedforward_enabled=True, notch_enabled=True,
                       feedback_enabled=True)
    rows = []
    chain = CompensationChain(full)
    rows.append(('chain.step (inverse P-I + notch + PI + limiter)', per_call_us(chain.step,
                                                                               pairs)))
    rows.append(('ControlLoop.step on the setpoint (chain + supervision + counters)',
                 per_call_us(_loop(False).step, [(k, m) for k, (_, m) in enumerate(pairs)])))
    loop = _loop(True)
    loop.start_trajectory(TrajectorySpec('table', samples=tuple(ref)))
    rows.append(('ControlLoop.step on a 2-DOF trajectory run (exact preview)',
                 per_call_us(loop.step, [(k, m) for k, (_, m) in enumerate(pairs)])))
    loop = _loop(True, lead=True)
    loop.start_trajectory(TrajectorySpec('table', samples=tuple(ref)))
    rows.append(('ControlLoop.step on a 2-DOF trajectory run, PI + lead + notch',
                 per_call_us(loop.step, [(k, m) for k, (_, m) in enumerate(pairs)])))
    loop = _loop(True, lead=True, lag=True)
    loop.start_trajectory(TrajectorySpec('table', samples=tuple(ref)))
    rows.append(('ControlLoop.step on a 2-DOF run, lag + PI + lead + notch',
                 per_call_us(loop.step, [(k, m) for k, (_, m) in enumerate(pairs)])))
    loop = _loop(True, lead=True, lag=True, generalised=True)
    loop.start_trajectory(TrajectorySpec('table', samples=tuple(ref)))
    rows.append(('ControlLoop.step, the same, generalised P-I (16 operators)',
                 per_call_us(loop.step, [(k, m) for k, (_, m) in enumerate(pairs)])))
    loop = _loop(True, lead=True, lag=True, trim=True)
    loop.start_trajectory(TrajectorySpec('table', samples=tuple(ref)))
    rows.append(('ControlLoop.step on a 2-DOF run, the same + gain trim',
                 per_call_us(loop.step, [(k, m) for k, (_, m) in enumerate(pairs)])))
    loop = _loop(True)
    run = loop.start_trajectory(TrajectorySpec('sine', amplitude=20e-6, offset=30e-6,
                                               frequency_hz=50.0), learn=True, periods=1000)

    def learning_step(k, m):          # what the node does per sample on a learning run
        rec = loop.step(k, m)
        loop.service_learning()
        return rec
    rows.append(('ControlLoop.step + service_learning, learning run (incl. updates)',
                 per_call_us(learning_step, [(k, m) for k, (_, m) in enumerate(pairs)])))
    assert run.learner is not None and run.learner.period > 1
    ff = CompensationChain(full.with_(notch_enabled=False, feedback_enabled=False))
    rows.append(('chain.step feedforward only', per_call_us(ff.step, pairs)))
    chain2 = CompensationChain(full)
    rows.append(('chain.step with a 2-DOF feedforward sample',
                 per_call_us(chain2.step, [(r, m, r) for r, m in pairs])))
    fir = PreviewFir(design_inverse_fir(paper_model(), RATE, 80).taps, ref[0])
    rows.append(('2-DOF PreviewFir step (161 taps, streamed setpoints)',
                 per_call_us(fir.step, [(r,) for r in ref[:N // 4]])))
    inv = ModifiedPrandtlIshlinskii(HysteresisParams())
    rows.append(('inverse P-I step (10 operators)', per_call_us(inv.step, [(r,) for r in ref])))
    inv = ModifiedPrandtlIshlinskii(_generalised())
    rows.append(('generalised inverse P-I step (16 operators, input map)',
                 per_call_us(inv.step, [(r,) for r in ref])))
    bq = Biquad(biquad_coefficients(NotchParams(), RATE))
    rows.append(('notch biquad step', per_call_us(bq.step, [(r,) for r in ref])))
    pi = PIController(0.1, 1000.0, 1 / RATE)
    rows.append(('PI step', per_call_us(pi.step, [(r - m,) for r, m in pairs])))
    lim = OutputLimiter(VoltageLimits(), 1 / RATE)
    rows.append(('output limiter step', per_call_us(lim.step, [(r * 5e6,) for r in ref])))
    core = DriverCore(DriverConfig(rate_hz=RATE, watchdog_timeout_s=1e9), FakeBackend())
    core.configure()
    core.activate()
    core.on_command(10.0, 0.0)
    rows.append(('driver core tick (fake backend: read + write)',
                 per_call_us(core.tick, [(0.0,)] * (N // 10))))
    plant = PiezoStagePlant(PlantParams())
    rows.append(('sim plant step', per_call_us(plant.step, [(r * 2e6,) for r in ref[:N // 4]])))
    rows += stage_rows(pairs)

    print(f'per-sample cost at {RATE:g} Hz (budget 50 us), {N} calls each:')
    for name, us in rows:
        print(f'  {name:<64} {us:7.2f} us  ({us / 50 * 100:5.1f} % of 50 us)')

    chain = CompensationChain(full)
    for r, m in pairs[:1000]:
        chain.step(r, m)
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    for r, m in pairs[1000:11000]:
        chain.step(r, m)
    cur, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(f'chain.step memory over 10 000 steps: net {cur - base} B, peak {peak - base} B '
          '(Python floats are objects; no container grows)')
    loop = _loop(False)
    for k in range(1000):
        loop.step(k, meas[k])
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    for k in range(1000, 11000):
        loop.step(k, meas[k])
    cur, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(f'ControlLoop.step memory over 10 000 steps: net {cur - base} B, peak {peak - base} B')

    # identification: open-loop triangle on the simulated stage, 10^4 samples
    plant = PiezoStagePlant(PlantParams())
    v = trajectories.generate('multi_amplitude', RATE, duration_s=0.5, amplitude=70.0,
                              offset=75.0, frequency_hz=14.0)
    rec = run_closed_loop(plant, _loop(False), voltages_v=v)
    y, vv = rec.measured_m, rec.voltage_v
    print(f'identification on {len(y)} samples (open-loop multi-amplitude voltage record):')
    fits = {m: fit_inverse(y, vv, method=m, seed=1) for m in ('lsq', 'pso')}
    for method, fit in fits.items():
        print(f'  {method}: sigma_h {fit.sigma_h_pct:.3f} %, e_maxh {fit.e_maxh_pct:.3f} %, '
              f'{fit.fit_s * 1e3:.1f} ms')
    print(f"  PSO / LSQ wall time: {fits['pso'].fit_s / fits['lsq'].fit_s:.0f}x")


if __name__ == '__main__':
    main()
