"""The main job: the paper end to end, only through the running graph (docs/design.md §7).

Starts sim + compensation in this process on one EventsExecutor, and a client node that
drives them by services and parameters and records ``controller_state`` of each run to a
bag. Identification and design run as the executables a user would run on their own bags
(``identify_hysteresis``, ``identify_vibration``, ``design_controller``); the experiments are
the table of ``experiments.py``; every figure of the report is computed from the bags.

    make demo              (python -m piezo_bringup.paper_demo --out results)
    ... --quick            shorter records, for the test suite (no wall-clock part)

Beside the graph, offline in processes of their own: the two-axis stage (``stage_scans``,
unless --no-stage) and first-sight scans of 5-60 um anywhere in the stroke
(``scans_anywhere``). Then (``wall_clock.py``, unless --no-wall-clock) Table 2's sines once
more on the hardware path as a user runs it: run_hardware with the simulated stage at the
rate of hardware.yaml, identify_stage on it, first-sight and learned runs.
"""

import argparse
import datetime
import json
import os
import subprocess
import sys
import threading
import time
from typing import Any

import rclpy

from piezo_compensation.compensation_node import CompensationNode
from piezo_compensation.tools.bag_io import topic_counts
from piezo_compensation.tools.param_files import read_parameter_file
from piezo_sim.sim_node import SimNode

from . import experiments, readme_figures, report, stage_identification, wall_clock
from .discovery import default_discovery
from .graph_client import GraphClient

RATE_HZ = 20000.0
OPERATOR_COUNTS = (10, 15, 20, 30)      # the paper's 10 first
POSITION_MAX_M = 75e-6                  # limits.position_max_m of the compensation node


class Progress:
    """``[i/n] elapsed  what`` lines, so a long run shows where it is."""

    def __init__(self, total_steps: int) -> None:
        self.t0 = time.monotonic()
        self.total = total_steps
        self.i = 0

    def step(self, what: str) -> None:
        self.i += 1
        print(f'[{self.i:2d}/{self.total}] {time.monotonic() - self.t0:6.1f} s  {what}',
              flush=True)


class MainJob:
    """The steps of docs/design.md §7 on one graph client; ``run()`` returns the report."""

    def __init__(self, client: GraphClient, quick: bool) -> None:
        self.client = client
        self.quick = quick
        self.table = experiments.paper_experiments(quick)
        self.progress = Progress(4 + len({x.group for x in self.table}))
        self.report: dict[str, Any] = {'source': 'ros_graph', 'sample_rate_hz': RATE_HZ}
        self.runs: dict[str, Any] = {}
        self.hysteresis_params: dict[str, Any] = {}
        self.model_path = ''

    def identify(self) -> None:
        """Inverse hysteresis from open-loop triangles, then the vibration model."""
        c = self.client
        self.progress.step('hysteresis identification: open-loop triangular voltage (§3.2)')
        volts = stage_identification.voltage_triangles(RATE_HZ, 20.0 if self.quick else 5.0,
                                                       stage_identification.HYSTERESIS_PEAKS_V)
        self.runs['hyst_id'], hj, self.hysteresis_params = \
            stage_identification.identify_hysteresis(c, volts)
        self.report['identification'] = {'hysteresis': {
            'method': 'lsq', 'n_operators': len(self.hysteresis_params['hysteresis.weights']),
            **hj['fits']['lsq'], 'pso': hj['fits']['pso']}}
        self.choose_operator_count(hj)
        self.progress.step('vibration identification: band-limited white noise (§4.2)')
        self.runs['vib_id'], vj, self.model_path = stage_identification.identify_vibration(
            c, offset_m=30e-6, amplitude_m=1e-6, duration_s=0.5 if self.quick else 3.0)
        self.report['identification']['vibration'] = vj

    def choose_operator_count(self, first: dict[str, Any]) -> None:
        """σ_h and e_maxh for each operator count, and each inverse validated on a record
        the fits did not see (``stage_identification.validate_inverse``); the one of lowest
        validation error that stays increasing over the stroke is loaded for everything
        after (the n = 10 row stays the paper's)."""
        ih = self.report['identification']['hysteresis']
        sweep = stage_identification.operator_sweep(self.client, OPERATOR_COUNTS[1:])
        lim = first['monotonic_limit_m']
        sweep = {OPERATOR_COUNTS[0]: {'sigma_h_pct': ih['sigma_h_pct'],
                                      'e_maxh_pct': ih['e_maxh_pct'],
                                      'monotonic_limit_um': None if lim is None else lim * 1e6,
                                      'path': ''}, **sweep}
        fits = {n: self.hysteresis_params if not r['path'] else read_parameter_file(r['path'])
                for n, r in sweep.items()}
        freq = 20.0 if self.quick else stage_identification.VALIDATION_HZ
        for n, r in sweep.items():
            r['validation_erms_pct'] = stage_identification.validate_inverse(
                self.client, f'hysteresis_validation_n{n}', fits[n], freq)
        best = stage_identification.best_operator_count(sweep, POSITION_MAX_M) \
            or OPERATOR_COUNTS[0]
        ih['by_operators'] = {str(n): {k: v for k, v in r.items() if k != 'path'}
                              for n, r in sweep.items()}
        ih['tracking_operators'] = best
        self.hysteresis_params = fits[best]
        self.client.set_params(self.hysteresis_params)

    def design_and_load(self) -> dict[str, Any]:
        """Notch and PI for the loop rate; loaded through the parameter services. Returns
        the gain sets the experiments name."""
        self.progress.step('design: notch (§4.1) and PI gains (§5.1)')
        dj, dyaml = stage_identification.design(self.client, self.model_path)
        dd = dj['discrete']
        keep = ('kp', 'ki', 'gain_margin_db', 'phase_margin_deg', 'bandwidth_hz',
                'tracking_bandwidth_hz')
        self.report['design'] = {
            'notch': dj['notch'], 'gain_margin_db': dd['gain_margin_db'],
            'without_notch': {k: dd['without_notch'][k] for k in keep},
            'with_notch': {k: dd['with_notch'][k] for k in keep},
            'best': dd['best'],
            'continuous': dj['continuous'], 'two_dof': dj['two_dof'],
            'learning': dj['learning'],
            'vc_sweep': dj['vc_sweep']}
        self.progress.step('loading the identified and designed coefficients '
                           '(set_parameters_atomically)')
        self.client.set_params({f'notch.{k}': v for k, v in dj['notch'].items()})
        designed = read_parameter_file(dyaml)
        self.client.set_params({k: designed[k] for k in ('two_dof.fir_taps',
                                                         'learning.cutoff_hz',
                                                         'learning.plant_taps')})
        scale = {k: self.hysteresis_params[k] for k in ('hysteresis.position_scale_m',
                                                        'hysteresis.voltage_scale_v')}
        return experiments.gain_sets(dd, scale)

    def run_experiments(self, gains: dict[str, Any]) -> None:
        group = None
        for x in self.table:
            if x.group != group:
                group = x.group
                self.progress.step(f'experiments: {group} '
                                   f'({sum(y.group == group for y in self.table)} runs)')
            self.runs[x.name] = self.client.run(x.name, gains[x.gains], x.window_s,
                                                **x.trajectory)

    def run(self, sim: SimNode, comp: CompensationNode, out_dir: str) -> dict[str, Any]:
        self.client.spin_until(lambda: sim.k > 10, 30)
        if self.client.connect() != RATE_HZ:
            raise RuntimeError(f'the compensation node runs at {self.client.rate_hz} Hz, '
                               f'not {RATE_HZ}')
        self.identify()
        self.run_experiments(self.design_and_load())
        self.report.update(experiments.evaluate(self.table, self.runs,
                                                self.runs['hyst_id']).as_json())
        c = self.client
        self.report['loop'] = loop_throughput(c, sim, comp)
        self.report['experiments'] = c.experiments
        for x in c.experiments.values():
            x['bag_topics'] = topic_counts(os.path.join(out_dir, x['bag']))
        return self.report


def loop_throughput(client: GraphClient, sim: SimNode, comp: CompensationNode) -> dict[str, Any]:
    """Lockstep throughput of the whole job and the samples lost on either side."""
    return {'steps': client.total_steps, 'wall_s': client.wall_in_loop,
            'steps_per_s': client.total_steps / client.wall_in_loop,
            'missed_steps': int(sim.missed_commands + comp.loop.counters.missed_samples)}


class After:
    """A part's process, started once ``ready`` is set (a core became free)."""

    def __init__(self, ready: threading.Event, argv: list[str]) -> None:
        self._argv, self._ready = argv, ready
        self._proc: subprocess.Popen[bytes] | None = None
        self._cancelled = False
        self._thread = threading.Thread(target=self._start, daemon=True)
        self._thread.start()

    def _start(self) -> None:
        self._ready.wait()
        if not self._cancelled:
            self._proc = subprocess.Popen(self._argv)

    def cancel(self) -> None:
        self._cancelled = True
        self._ready.set()
        if self._proc is not None:
            self._proc.terminate()

    def wait(self) -> int:
        self._thread.join()
        return -1 if self._proc is None else self._proc.wait()


def set_when_ended(proc: subprocess.Popen[bytes] | None, event: threading.Event) -> None:
    """Set ``event`` once ``proc`` ended (at once without one): its core is free."""
    if proc is None:
        event.set()
        return

    def wait_then_set() -> None:
        proc.wait()
        event.set()

    threading.Thread(target=wait_then_set, daemon=True).start()


def part_result(proc: 'After | subprocess.Popen[bytes]', out: str, name: str) -> dict[str, Any]:
    """The report section a part wrote to ``<name>.json``, once its process ended."""
    code = proc.wait()
    path = os.path.join(out, f'{name}.json')
    if code != 0 or not os.path.exists(path):
        return {'error': f'{name} exited with {code}'}
    with open(path) as f:
        section: dict[str, Any] = json.load(f)
    return section


def stage_results(proc: subprocess.Popen[bytes], out: str) -> dict[str, Any]:
    """The two-axis part's report sections, once its process ended (``stage_scans``)."""
    print(f'[stage] waiting for the two-axis runs (pid {proc.pid})', flush=True)
    code = proc.wait()
    path = os.path.join(out, 'stage_scans.json')
    if code != 0 or not os.path.exists(path):
        return {'stage': {'error': f'stage_scans exited with {code}'}}
    with open(path) as f:
        r = json.load(f)
    return {'raster': r.pop('raster'), 'lissajous': r.pop('lissajous'),
            'coupling': r.pop('coupling'), 'stage': r}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', default='results')
    ap.add_argument('--quick', action='store_true', help='short records (test suite)')
    ap.add_argument('--no-wall-clock', action='store_true',
                    help='skip Table 2 on the wall clock (run_hardware with the simulated '
                         'stage at the rate of hardware.yaml; about 2 minutes)')
    ap.add_argument('--no-stage', action='store_true',
                    help='skip the two-axis stage (rasters, Lissajous, coupling: offline, '
                         'beside the lockstep graph, about a minute of the other core)')
    a = ap.parse_args(argv)
    default_discovery()
    # the two-axis part runs offline in a process of its own beside the lockstep graph
    # (which uses one core), and ends before the wall-clock part starts
    # at the ordinary CPU priority: at nice 19 it starved beside two busy loops (the quick
    # job's test waited for it past its 10-minute limit); beside the graph alone it costs
    # the graph ~20 s of its pace
    stage = None if a.no_stage else subprocess.Popen(
        [sys.executable, '-u', '-m', 'piezo_bringup.stage_scans', '--out', a.out]
        + (['--quick'] if a.quick else []))
    # first-sight scans of every size anywhere in the stroke (offline, then on the wall
    # clock; ~45 s) on the first core that frees up: when the lockstep job or the two-axis
    # part ends, whichever is first (three processes on two cores slowed the lockstep graph;
    # waiting for the two-axis part alone left the graph's core idle for ~30 s)
    core_free = threading.Event()
    set_when_ended(stage, core_free)
    anywhere = After(core_free, [sys.executable, '-u', '-m', 'piezo_bringup.scans_anywhere',
                                 '--out', a.out] + (['--quick'] if a.quick else []))
    rclpy.init(args=[])
    args = ['--ros-args', '-p', 'use_sim_time:=true']
    sim, comp = SimNode(cli_args=args), CompensationNode(cli_args=args)
    client = GraphClient(a.out, local_nodes=(sim, comp), cli_args=args)
    t_start = time.monotonic()
    job = MainJob(client, a.quick)
    try:
        result = job.run(sim, comp, a.out)
        core_free.set()
    finally:
        client.close()
        rclpy.shutdown()
        if sys.exc_info()[0] is not None:
            anywhere.cancel()
            if stage is not None:
                stage.terminate()
    if stage is not None:
        result.update(stage_results(stage, a.out))
    result['scans_anywhere'] = part_result(anywhere, a.out, 'scans_anywhere')
    if not (a.quick or a.no_wall_clock):
        print(f'[wall clock] {time.monotonic() - t_start:6.1f} s  Table 2 on the hardware path: '
              'run_hardware (backend sim) + identify_stage --feedback best --load', flush=True)
        result['wall_clock'] = wall_clock.run(a.out)
        if 'error' in result['wall_clock']:
            print(f"[wall clock] not complete: {result['wall_clock']['error']}", flush=True)
    result['total_wall_s'] = time.monotonic() - t_start
    with open(os.path.join(a.out, 'report.json'), 'w') as f:
        json.dump(result, f, indent=2)
    report.write_all(a.out, result, job.runs, job.hysteresis_params, job.table)
    report.print_summary(result)
    figures = os.path.join(a.out, 'readme_figures.md')
    with open(figures, 'w') as f:
        f.write(readme_figures.block(result, datetime.date.today().isoformat()) + '\n')
    print(f"README figures: {figures} ('make readme' writes them into README.md)")


if __name__ == '__main__':
    main()
