"""Table 2 on the wall clock: the hardware default with the simulated stage in the loop.

The lockstep job shows what the controller gives when every sample is computed in turn; a
stage runs on the wall clock, at the rate of ``hardware.yaml``, with the fast loop in a
process of its own. This runs that path as a user would, each step its own process:

1. ``run_hardware -p backend:=sim`` (``hardware.yaml``) under namespace ``/wall_clock``;
2. ``identify_stage --feedback best --load --hysteresis-model modified_pi`` on it: the
   stage identified at its own rate, with the paper's model as Table 2's lockstep rows;
3. through a graph client recording the batch topic: each 60 um sine of Table 2 once with
   the 2-DOF feedforward (first sight, e_rms from 20 % of the run on, as in Table 2) and a
   learning run of it (e_rms of the last period), then the 50 Hz triangle the same way;
4. the stage stopped with SIGINT, as Ctrl-C would, and its own count of lost samples read
   from its last lines.

A fault, a refused rate or a lost sample ends the step with its reason (the report keeps
the lockstep figures and says why the wall-clock ones are missing).
"""

import json
import os
import re
import signal
import subprocess
import sys
import time
from typing import Any

import rclpy

from . import experiments
from .graph_client import GraphClient

NAMESPACE = '/wall_clock'
FREQUENCIES_HZ = (1, 10, 50, 100)
LEARNED_PERIODS = experiments.LEARNED_PERIODS    # as in the lockstep graph
STOP_TIMEOUT_S = 30.0


def _sine(f_hz: float, kind: str = 'sine') -> dict[str, Any]:
    return dict(kind=kind, amplitude=experiments.SINE_AMPLITUDE_M,
                offset=experiments.SINE_OFFSET_M, frequency_hz=float(f_hz))


def start_stage(log_path: str) -> subprocess.Popen[str]:
    """run_hardware on the installed hardware.yaml with the simulated plant."""
    log = open(log_path, 'w')
    return subprocess.Popen([sys.executable, '-m', 'piezo_bringup.run_hardware',
                             '--namespace', NAMESPACE, '-p', 'backend:=sim'],
                            stdout=log, stderr=subprocess.STDOUT, text=True)


def stop_stage(p: subprocess.Popen[str], log_path: str) -> dict[str, Any]:
    """SIGINT, as Ctrl-C; what the stage said of its samples at the end."""
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    try:
        rc = p.wait(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        p.kill()
        rc = p.wait()
    with open(log_path) as f:
        text = f.read()
    m = re.search(r'fast loop stopped: (\d+) samples, (\d+) published in batches, (\d+) lost',
                  text)
    out: dict[str, Any] = {'exit_code': rc}
    if m:
        out.update(samples=int(m.group(1)), published=int(m.group(2)), lost=int(m.group(3)))
    rate = re.search(r'active: fast loop at ([0-9.]+) Hz', text)
    if rate:
        out['rate_hz'] = float(rate.group(1))
    return out


def identify(folder: str) -> dict[str, Any]:
    """identify_stage --feedback best --load on the running stage; its summary."""
    r = subprocess.run([sys.executable, '-m', 'piezo_bringup.identify_stage', '--out', folder,
                        '--namespace', NAMESPACE, '--feedback', 'best', '--load',
                        # the paper's model, as the lockstep Table 2 rows it is set beside
                        '--hysteresis-model', 'modified_pi',
                        '--timeout-s', '60'], capture_output=True, text=True, timeout=1200)
    for line in r.stdout.splitlines():
        print(f'      {line}', flush=True)
    if r.returncode != 0:
        raise RuntimeError(f'identify_stage failed ({r.returncode}): '
                           f'{r.stderr.strip()[-2000:]}')
    with open(os.path.join(folder, 'identification.json')) as f:
        summary: dict[str, Any] = json.load(f)
    return summary


def tracking_runs(folder: str) -> dict[str, Any]:
    """First-sight and learned e_rms of every sine and the triangle, from the bags."""
    rclpy.init(args=[])
    client = GraphClient(folder, NAMESPACE, node_name='wall_clock', service_timeout_s=30.0)
    out: dict[str, Any] = {'sine': {}, 'triangle_50hz': {}}
    try:
        client.connect()
        out['rate_hz'] = client.rate_hz
        todo = [(str(f), out['sine'].setdefault(str(f), {}), _sine(f), LEARNED_PERIODS[f])
                for f in FREQUENCIES_HZ]
        todo.append(('triangle_50hz', out['triangle_50hz'], _sine(50, 'triangle'),
                     LEARNED_PERIODS['triangle']))
        for name, into, traj, periods in todo:
            f = traj['frequency_hz']
            dur = experiments.sine_duration_s(f, False)
            run = client.run(f'{name}_first_sight', {'two_dof.enabled': True}, 0.2 * dur,
                             duration_s=dur, **traj)
            into['best_first_sight_erms_pct'] = experiments.erms_pct(run, 0.2 * dur)
            run = client.run(f'{name}_learned', {'two_dof.enabled': True},
                             (periods - 1) / f, duration_s=periods / f, learn=True,
                             periods=periods, **traj)
            into['learned_erms_pct'] = experiments.erms_pct(run, (periods - 1) / f)
            into['learned_periods'] = periods
            print(f"      {name}: first sight {into['best_first_sight_erms_pct']:.4f} %, "
                  f"learned {into['learned_erms_pct']:.4f} % ({periods} periods)", flush=True)
        out['samples_recorded'] = client.total_steps
    finally:
        client.close()
        rclpy.shutdown()
    return out


def run(out_dir: str) -> dict[str, Any]:
    """The whole step; ``{'error': ...}`` with what is known if it could not finish."""
    folder = os.path.join(out_dir, 'wall_clock')
    os.makedirs(folder, exist_ok=True)
    log = os.path.join(folder, 'run_hardware.log')
    t0 = time.monotonic()
    result: dict[str, Any] = {'source': 'run_hardware (hardware.yaml, backend sim) + '
                              'identify_stage --feedback best --load, as separate processes'}
    stage = start_stage(log)
    try:
        ident = identify(folder)
        result['identification'] = {
            'rate_hz': ident['rate_hz'], 'sigma_h_pct': ident['hysteresis']['lsq']['sigma_h_pct'],
            'vibration_fit_error_pct': ident['vibration']['fit_error_pct'],
            'feedback': ident['notch'], 'design': ident['design']}
        result.update(tracking_runs(folder))
    except (RuntimeError, TimeoutError, subprocess.TimeoutExpired, OSError, KeyError) as exc:
        result['error'] = str(exc)
    finally:
        result['stage'] = stop_stage(stage, log)
        result['wall_s'] = time.monotonic() - t0
    if result['stage'].get('lost'):
        result.setdefault('error', f"the stage lost {result['stage']['lost']} samples")
    return result
