"""Learning at every loop rate: identify, design and learn on the offline plant (figures).

Why offline: the learning's convergence is a property of the loop model and the update, not
of the middleware; the offline stage steps the same ControlLoop and plant as the graph, in
the graph's order, so a rate can be studied in seconds without a wall clock.

For each rate: open-loop triangles -> fit_inverse (the identified hysteresis), white noise
on the compensated plant -> identify_vibration (the identified model, its delay with it),
design_controller for that rate (PI + lead, the best feedback, or the paper's PI + notch),
then learning runs of 60 um sines (1, 10, 50, 100 Hz), the 50 Hz triangle and a raster line
of one's own (a table: 80 % ramp, 20 % cosine fly-back, 25 Hz). Prints, per run, the error
of the first learned-from period (the 2-DOF loop alone), of the last period, the periods
run, the periods left to settle after each update and the harmonics learned.

    .venv/bin/python benchmarks/bench_learning_rates.py [--rates 5000 10000 20000]
                                                       [--feedback best|paper] [--json]
"""

import argparse
import json
import sys
import tempfile
import time

import numpy as np

from piezo_bringup.offline_identification import identify_axis, offline_stage
from piezo_compensation.core import learning_design
from piezo_compensation.core.control_loop import TrajectorySpec
from piezo_sim.offline import OfflineStage
from piezo_sim.plant import PlantParams

AMPLITUDE_M, OFFSET_M = 30e-6, 37.5e-6          # the paper's 60 um sines (main job)
PERIODS = {1.0: 8, 10.0: 20, 50.0: 20, 100.0: 20}
RASTER_HZ = 25.0


def raster_line(rate_hz: float) -> tuple[float, ...]:
    """One period of a raster scan line: a ramp over 80 % of it, a cosine fly-back."""
    n = int(round(rate_hz / RASTER_HZ))
    ph = np.arange(n) / n
    lo, hi = OFFSET_M - AMPLITUDE_M, OFFSET_M + AMPLITUDE_M
    up = lo + (hi - lo) * ph / 0.8
    back = lo + (hi - lo) * 0.5 * (1 + np.cos(np.pi * (ph - 0.8) / 0.2))
    return tuple(float(x) for x in np.where(ph < 0.8, up, back))


def stage(values: dict, rate_hz: float) -> OfflineStage:
    return offline_stage(values, PlantParams(rate_hz=rate_hz))


def identify(rate_hz: float, folder: str, feedback: str) -> tuple[dict, dict]:
    """(parameter values to run with, design JSON) for ``rate_hz``, as identify_stage would
    find them through the graph."""
    return identify_axis(PlantParams(rate_hz=rate_hz), folder, feedback)


def learn(values: dict, rate_hz: float, spec: TrajectorySpec, periods: int) -> dict:
    st = stage(values, rate_hz)
    t0 = time.monotonic()
    run = st.loop.start_trajectory(spec, learn=True, periods=periods)
    lr = run.learner
    n = lr.n
    ld = learning_design.learning_design(st.loop.settings.chain,
                                         st.loop.settings.two_dof_taps, True, n,
                                         st.loop.settings.learning)
    rec = st.run(run.n_samples)
    st.loop.service_learning()
    e = [r.erms_pct for r in st.learning_reports]
    return {'first_pct': e[1], 'last_pct': e[-1], 'best_pct': min(e[1:]),
            'periods': len(e), 'settle_periods': lr.settle_periods,
            'transient_samples': ld.transient_samples, 'learned_to_hz': ld.cutoff_hz,
            'frozen': next((r.state for r in st.learning_reports
                        if r.state.startswith('frozen')), ''),
            'discarded': sum(r.state.startswith('discarded') for r in st.learning_reports),
            'fault': bool(rec.fault.any()), 'wall_s': time.monotonic() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rates', type=float, nargs='+', default=[5000.0, 10000.0, 20000.0])
    ap.add_argument('--feedback', choices=('best', 'paper'), default='best')
    ap.add_argument('--json', action='store_true')
    a = ap.parse_args()
    results = {}
    with tempfile.TemporaryDirectory() as folder:
        for rate in a.rates:
            values, dj = identify(rate, folder, a.feedback)
            d = dj['discrete']['best' if a.feedback == 'best' else 'with_notch']
            print(f"--- {rate:g} Hz: sigma_h {dj['sigma_h_pct']:.3f} %, vibration fit error "
                  f"{dj['vibration_fit_error_pct']:.2f} %; {a.feedback} feedback kp "
                  f"{d['kp']:.3f} ki {d['ki']:.1f} (learning runs play these)"
                  + (f", with the lag kp {d['lag']['kp']:.3f} ki {d['lag']['ki']:.1f}"
                     if d.get('lag') else '') + ", |S| < -3 dB to "
                  f"{d['tracking_bandwidth_hz']:.0f} Hz; learning.cutoff_hz "
                  f"{dj['learning']['cutoff_hz']:.0f} ({dj['learning']['limited_by']})",
                  flush=True)
            print(f"{'trajectory':16s} {'first %':>9s} {'last %':>9s} {'best %':>9s} "
                  f"{'periods':>7s} {'settle':>6s} {'to Hz':>6s}  note", flush=True)
            runs = {}
            specs = [(f'sine {f:g} Hz', TrajectorySpec('sine', amplitude=AMPLITUDE_M,
                                                       offset=OFFSET_M, frequency_hz=f), p)
                     for f, p in PERIODS.items()]
            specs += [('triangle 50 Hz', TrajectorySpec('triangle', amplitude=AMPLITUDE_M,
                                                        offset=OFFSET_M, frequency_hz=50.0),
                       20),
                      ('raster table', TrajectorySpec('table', samples=raster_line(rate)), 20)]
            for name, spec, periods in specs:
                r = learn(values, rate, spec, periods)
                runs[name] = r
                note = '; '.join(x for x in (r['frozen'],
                                             f"{r['discarded']} discarded" * bool(r['discarded']),
                                             'FAULT' * r['fault']) if x)
                print(f"{name:16s} {r['first_pct']:9.4f} {r['last_pct']:9.4f} "
                      f"{r['best_pct']:9.4f} {r['periods']:7d} {r['settle_periods']:6d} "
                      f"{r['learned_to_hz']:6.0f}  {note}", flush=True)
            results[str(rate)] = {'design': {'kp': d['kp'], 'ki': d['ki'],
                                             'learning': dj['learning']}, 'runs': runs}
    if a.json:
        json.dump(results, sys.stdout)
        print()


if __name__ == '__main__':
    main()
