"""The main job (docs/design.md §7): the paper end to end, only through the running graph.

Starts sim + compensation in this process on one EventsExecutor, and an ``experimenter``
node that drives them by services and parameters and records ``controller_state`` of each
experiment to a bag. Identification and design run as the executables a user would run on
their own bags (``identify_hysteresis``, ``identify_vibration``, ``design_controller``), and
every figure of the report is computed from the bags.

    make demo              (python -m piezo_bringup.main_job --out results)
    ... --quick            shorter records, for the test suite
"""

import argparse
import json
import os
import time

import numpy as np
import rclpy

from piezo_compensation.compensation_node import CompensationNode
from piezo_compensation.core import metrics
from piezo_compensation.tools.bag_io import topic_counts
from piezo_compensation.tools.param_files import read_parameter_file
from piezo_sim.sim_node import SimNode

from . import report, stage_identification
from .graph_client import GraphClient

RATE = 20000.0
SINE_FREQS = (1, 10, 50, 100)


class Progress:
    def __init__(self, total_steps):
        self.t0 = time.monotonic()
        self.total = total_steps
        self.i = 0

    def step(self, what):
        self.i += 1
        print(f'[{self.i:2d}/{self.total}] {time.monotonic() - self.t0:6.1f} s  {what}',
              flush=True)


NOMINAL_STROKE_M = 75e-6        # data-sheet stroke at 150 V (docs/design.md §6)


def _window(d, t0):
    m = d['t'] >= t0
    return {k: v[m] for k, v in d.items()}


def hysteresis_voltage_table(quick):
    """Triangles of decreasing amplitude from 0 V (paper Fig. 6a), rate-independent plant."""
    return stage_identification.voltage_triangles(RATE, 20.0 if quick else 5.0,
                                                  (130.0, 100.0, 70.0, 40.0))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', default='results')
    ap.add_argument('--quick', action='store_true', help='short records (test suite)')
    a = ap.parse_args(argv)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    q = a.quick
    rclpy.init()
    args = ['--ros-args', '-p', 'use_sim_time:=true']
    e = GraphClient(a.out, local_nodes=(SimNode(cli_args=args), CompensationNode(cli_args=args)),
                    cli_args=args)
    sim, comp = e.local_nodes
    prog = Progress(8)
    R = {'source': 'ros_graph', 'sample_rate_hz': RATE}
    raw = {}
    t_start = time.monotonic()
    try:
        e.spin_until(lambda: sim.k > 10, 30)
        if e.connect() != RATE:
            raise RuntimeError(f'the compensation node runs at {e.rate_hz} Hz, not {RATE}')
        # 1. hysteresis identification, open-loop voltage triangles
        prog.step('hysteresis identification: open-loop triangular voltage (§3.2)')
        raw['hyst_id'], hj, hparams = stage_identification.identify_hysteresis(
            e, hysteresis_voltage_table(q))
        R['identification'] = {'hysteresis': {
            'method': 'lsq', 'n_operators': len(hparams['hysteresis.weights']),
            **hj['fits']['lsq'], 'pso': hj['fits']['pso']}}
        # 2. vibration identification on the hysteresis-compensated plant
        prog.step('vibration identification: band-limited white noise (§4.2)')
        raw['vib_id'], vj, myaml = stage_identification.identify_vibration(
            e, offset_m=30e-6, amplitude_m=1e-6, duration_s=0.5 if q else 3.0)
        R['identification']['vibration'] = vj
        # 3. design
        prog.step('design: notch (§4.1) and PI gains (§5.1)')
        dj, dyaml = stage_identification.design(e, myaml)
        dd = dj['discrete']
        R['design'] = {'notch': dj['notch'], 'gain_margin_db': dd['gain_margin_db'],
                       'without_notch': {k: dd['without_notch'][k] for k in
                                         ('kp', 'ki', 'gain_margin_db', 'phase_margin_deg',
                                          'bandwidth_hz', 'tracking_bandwidth_hz')},
                       'with_notch': {k: dd['with_notch'][k] for k in
                                      ('kp', 'ki', 'gain_margin_db', 'phase_margin_deg',
                                       'bandwidth_hz', 'tracking_bandwidth_hz')},
                       'continuous': dj['continuous']}
        # 4. load through the parameter services
        prog.step('loading the identified and designed coefficients (set_parameters_atomically)')
        notch = {f'notch.{k}': v for k, v in dj['notch'].items()}
        e.set_params(notch)
        e.set_params({'two_dof.fir_taps': read_parameter_file(dyaml)['two_dof.fir_taps']})
        R['design']['two_dof'] = dj['two_dof']
        nv = {'notch.enabled': False, 'feedback.enabled': True, 'feedforward.enabled': True,
              'pi.kp': dd['without_notch']['kp'], 'pi.ki': dd['without_notch']['ki']}
        vc = {'notch.enabled': True, 'feedback.enabled': True, 'feedforward.enabled': True,
              'pi.kp': dd['with_notch']['kp'], 'pi.ki': dd['with_notch']['ki']}
        tdof = dict(vc, **{'two_dof.enabled': True})
        vc = dict(vc, **{'two_dof.enabled': False})
        nv = dict(nv, **{'two_dof.enabled': False})
        # 5. experiments
        prog.step('Figs. 8, 7, 14: multi-amplitude open loop, feedforward, feedback')
        fm = 20.0 if q else 5.0
        ma = dict(kind='multi_amplitude', amplitude=25e-6, offset=30e-6, frequency_hz=fm,
                  duration_s=7 / fm)
        skip = 1 / fm
        # Open loop (Fig. 8) drives the stage through its nominal linear map, 150 V <-> the
        # 75 um stroke of the data sheet (docs/design.md §6); the best straight line through the
        # identification loop is reported beside it.
        hd = raw['hyst_id']
        yv, vv = hd['measured_m'][1:], hd['voltage_v'][:-1]
        lsq_volts_per_m = float(np.dot(vv, yv) / np.dot(yv, yv))
        volts_per_m = 150.0 / NOMINAL_STROKE_M
        hscale = {k: hparams[k] for k in ('hysteresis.position_scale_m',
                                          'hysteresis.voltage_scale_v')}
        raw['fig8'] = e.run('fig8_open_loop', {'feedforward.enabled': False,
                                               'feedback.enabled': False,
                                               'two_dof.enabled': False,
                                               'hysteresis.voltage_scale_v': 150.0,
                                               'hysteresis.position_scale_m':
                                                   150.0 / volts_per_m}, skip, **ma)
        raw['fig7'] = e.run('fig7_feedforward', dict(hscale, **{
            'feedforward.enabled': True, 'feedback.enabled': False,
            'two_dof.enabled': False}), skip, **ma)
        raw['fig14'] = e.run('fig14_feedback', vc, skip, **ma)
        hy = {}
        for key, fig in (('open_loop', 'fig8'), ('feedforward', 'fig7'), ('feedback', 'fig14')):
            w = _window(raw[fig], skip)
            hy[f'{key}_emhe_pct'] = metrics.e_mhe_pct(w['measured_m'], w['reference_m'])
            if key == 'feedback':
                hy['feedback_erms_pct'] = metrics.e_rms_pct(w['measured_m'], w['reference_m'])
        hy['open_loop_linear_map_um_per_150v'] = 150.0 / volts_per_m * 1e6
        hy['lsq_line_um_per_150v'] = 150.0 / lsq_volts_per_m * 1e6
        R['hysteresis'] = hy
        prog.step('Fig. 13: step-like trajectory')
        raw['fig13'] = e.run('fig13_step', vc, 0.0, kind='steps', levels=[10e-6, 30e-6, 50e-6,
                                                                            30e-6, 10e-6],
                             step_period_s=0.01, duration_s=0.05)
        d = raw['fig13']
        m = (d['t'] >= 0.01) & (d['t'] < 0.02)
        tt, yy = d['t'][m] - 0.01, d['measured_m'][m]
        R['step'] = {'rise_time_ms': 1e3 * metrics.rise_time_s(tt, yy, 10e-6, 30e-6),
                     'settling_time_ms': 1e3 * metrics.settling_time_s(tt, yy, 10e-6, 30e-6),
                     'steady_state_error_pct': metrics.steady_state_error_pct(
                         yy[-40:], 30e-6, 10e-6)}
        prog.step('Table 2 / Fig. 16: sines 1, 10, 50, 100 Hz over 60 um, without VC, with VC, '
                  '2-DOF')
        R['sine'] = {}
        for f in SINE_FREQS:
            dur = max(2.0 / f, 0.1) if not q else max(0.3 / f if f == 1 else 2.0 / f, 0.04)
            sk = 0.2 * dur
            row = {}
            for tag, params in (('without_vc', nv), ('with_vc', vc), ('two_dof', tdof)):
                name = f'sine_{f}hz_{tag}'
                raw[name] = e.run(name, params, sk, kind='sine', amplitude=30e-6,
                                  offset=37.5e-6, frequency_hz=float(f), duration_s=dur)
                w = _window(raw[name], sk)
                row[f'{tag}_erms_pct'] = metrics.e_rms_pct(w['measured_m'], w['reference_m'])
            R['sine'][str(f)] = row
        prog.step('Fig. 15: 50 Hz triangle without VC, with VC, 2-DOF')
        R['triangle_50hz'] = {}
        for tag, params in (('without_vc', nv), ('with_vc', vc), ('two_dof', tdof)):
            raw[f'fig15_{tag}'] = e.run(f'fig15_triangle_{tag}', params, 0.02,
                                        kind='triangle', amplitude=30e-6, offset=37.5e-6,
                                        frequency_hz=50.0, duration_s=0.1)
            w = _window(raw[f'fig15_{tag}'], 0.02)
            R['triangle_50hz'][f'{tag}_erms_pct'] = metrics.e_rms_pct(w['measured_m'],
                                                                      w['reference_m'])
        R['loop'] = {'steps': e.total_steps, 'wall_s': e.wall_in_loop,
                     'steps_per_s': e.total_steps / e.wall_in_loop,
                     'missed_steps': int(sim.missed_commands + comp.loop.counters.missed_samples)}
        R['experiments'] = e.experiments
        for x in e.experiments.values():
            x['bag_topics'] = topic_counts(os.path.join(a.out, x['bag']))
    finally:
        e.close()
        rclpy.shutdown()
    R['total_wall_s'] = time.monotonic() - t_start
    with open(os.path.join(a.out, 'report.json'), 'w') as f:
        json.dump(R, f, indent=2)
    report.write_all(a.out, R, raw, hparams)
    report.print_summary(R)


if __name__ == '__main__':
    main()
