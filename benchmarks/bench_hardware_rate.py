"""Wall-clock rate of the hardware path: driver + compensation in one process (docs/design.md §4).

For each rate: the driver's fast loop (read -> ControlLoop.step -> write in the loop process,
or in a thread with ``-p fast_loop.process:=false``) on the
chosen backend, with ``record_bag`` in another process recording the three batch topics;
``--topic-loop`` measures the slow path instead (the compensation node stepping on each
``displacement`` message). One JSON object per rate and line with ``--json``:

    backend rate_hz achieved_hz missed_pct lateness_p50_us lateness_p99_us lateness_max_us
    commands_per_sample faults bursts recorded_samples_lost [io_us_per_sample (iio)]

``recorded_samples_lost``: samples missing from the recorded batch topics between the first
and the last recorded one, plus those the ring overwrote before they were published.
``iio`` runs against a fake sysfs tree on tmpfs (/dev/shm); ``io_us_per_sample`` is the cost
of one ADC read + one DAC write there.

    .venv/bin/python benchmarks/bench_hardware_rate.py --backend fake --rates 5000 10000 20000 \\
        --seconds 10 --json

``--axes 1 2 3``: the fast loop of a stage of that many axes instead (``stage_rate.py``: the
runtime's loop process carrying every axis, read, stepped and written in each tick, this
process draining every ring as a recorder),
each beside a bare loop's run of the same length; its lines carry ``axes``.
"""

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np
import rclpy
from piezo_common.ros.runner import spin_for
from rclpy.experimental import EventsExecutor

from piezo_bringup.discovery import default_discovery
from piezo_bringup.run_graph import ros_args
from piezo_bringup.run_hardware import activate, make_hardware_nodes
from piezo_compensation.tools.bag_io import read_batches, topic_counts

BATCH_TOPICS = ('displacement_batch', 'command_voltage_batch', 'controller_state_batch')
INDEX_FIELD = {'displacement_batch': 'position_m', 'command_voltage_batch': 'voltage_v',
               'controller_state_batch': 'voltage_v'}


def fake_iio_tree(root):
    """A 16-bit 0-10 V DAC/ADC pair in sysfs form (the iio backend's files)."""
    os.makedirs(root, exist_ok=True)
    for name, text in (('out_voltage0_raw', '0\n'), ('in_voltage0_raw', '1000\n'),
                       ('out_voltage0_scale', f'{10000 / 65536!r}\n'),
                       ('in_voltage_scale', f'{10000 / 65536!r}\n')):
        with open(os.path.join(root, name), 'w') as f:
            f.write(text)
    return root


def io_cost_us(backend, n=2000):
    t0 = time.perf_counter()
    for i in range(n):
        backend.read_voltage()
        backend.write_voltage(0.001 * (i % 100))
    return (time.perf_counter() - t0) / n * 1e6


def start_recorder(out_dir):
    exe = [sys.executable, '-m', 'piezo_bringup.record_bag', '--out', out_dir, *BATCH_TOPICS]
    return subprocess.Popen(exe, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def recorded_lost(bag, total_samples):
    """Samples the recording of the worst batch topic lacks, from the first one it holds to
    the loop's last (samples published before the recorder's subscription matched cannot
    reach it: the topics are volatile, as every topic here)."""
    worst = 0
    for t in BATCH_TOPICS:
        cols = read_batches(bag, t, ('sample_index', INDEX_FIELD[t]))
        k = np.unique(cols['sample_index'])
        if len(k) == 0:
            return total_samples
        worst = max(worst, total_samples - int(k[0]) - int(np.count_nonzero(k < total_samples)))
    return worst


def _teardown(ctx, ex, driver, comp):
    driver.core.safe_exit()
    for node in (driver, comp):
        ex.remove_node(node)
        node.destroy_node()
    ex.shutdown()
    rclpy.shutdown(context=ctx)


def run_at(backend, rate_hz, seconds, topic_loop, tmp, record=True, extra=()):
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    params = ['-p', f'rate_hz:={float(rate_hz)!r}', '-p', f'backend:={backend}',
              '-p', 'notch.enabled:=false', '-p', f'notch.f0_hz:={0.4 * rate_hz!r}',
              '-p', 'watchdog.timeout_s:=0.5',
              '-p', f'fast_loop.enabled:={"false" if topic_loop else "true"}']
    if backend == 'iio':
        params += ['-p', f'iio.device_path:={fake_iio_tree(os.path.join(tmp, "iio"))}']
    for p in extra:
        params += ['-p', p]
    driver, comp = make_hardware_nodes(ros_args(use_sim_time=False, extra=params), context=ctx)
    ex = EventsExecutor(context=ctx)
    ex.add_node(driver)
    ex.add_node(comp)
    bag = os.path.join(tmp, f'bag_{backend}_{int(rate_hz)}')
    rec = start_recorder(bag) if record and not topic_loop else None
    try:
        activate(driver)
    except RuntimeError:                          # the rate does not fit: the reason kept
        if rec is not None:
            rec.send_signal(signal.SIGINT)
            rec.wait(30)
        _teardown(ctx, ex, driver, comp)
        return dict(backend=backend, rate_hz=rate_hz, refused=driver.activation_error or True,
                    loop='topic' if topic_loop else 'fast')
    spin_for(ex, 2.0, 0.01)                       # the recorder matches, the loop settles
    n0, c0 = driver.core.n.samples, comp.loop.counters.samples
    m0 = driver.missed_ticks(time.monotonic())
    t0 = time.monotonic()
    spin_for(ex, seconds, 0.01)
    dt = time.monotonic() - t0
    n = driver.core.n.samples - n0
    missed = driver.missed_ticks(time.monotonic()) - m0
    sched = driver.schedule
    bursts = sched.bursts
    l50, l99, lmax = sched.lateness.percentiles()
    stepped = comp.loop.counters.samples - c0
    writes = driver.core.n.writes
    faults = driver.core.n.faults + comp.loop.counters.faults
    fast = driver.runtime.fast if driver.runtime is not None else None
    total = fast.k if fast is not None else 0
    load = fast.load_figures() if fast is not None else {}
    driver.stop_fast_loop()                       # the core is back in this process
    io_us = io_cost_us(driver.core.backend) if backend == 'iio' else None
    spin_for(ex, 1.0, 0.01)                       # the last batches reach the recorder
    _teardown(ctx, ex, driver, comp)
    out = dict(backend=backend, rate_hz=rate_hz, achieved_hz=n / dt,
               missed_pct=100 * missed / (rate_hz * dt), lateness_p50_us=l50 * 1e6,
               lateness_p99_us=l99 * 1e6, lateness_max_us=lmax * 1e6,
               commands_per_sample=stepped / max(n, 1), faults=faults, bursts=bursts,
               recorded_samples_lost=None, loop='topic' if topic_loop else 'fast')
    if rec is not None:
        rec.send_signal(signal.SIGINT)
        rec.wait(30)
        counts = topic_counts(bag)
        out['recorded_samples_lost'] = recorded_lost(bag, total)
        out['loop_samples'] = total
        out['recorded_messages'] = sum(counts.values())
    if io_us is not None:
        out['io_us_per_sample'] = io_us
    out['dac_writes'] = writes
    out.update(load)
    return out


def bare_loop(rate_hz, seconds, priority, cpu):
    """The machine's floor at this rate (benchmarks/bare_loop.py), in a process of its own."""
    exe = [sys.executable, os.path.join(os.path.dirname(__file__), 'bare_loop.py'),
           '--rate-hz', str(rate_hz), '--seconds', str(seconds), '--priority', str(priority),
           '--cpu', str(cpu)]
    return json.loads(subprocess.run(exe, capture_output=True, text=True, check=True).stdout)


def line(x, bare):
    if x.get('refused'):
        why = x['refused'] if isinstance(x['refused'], str) else 'see the log'
        text = f"{x['backend']:5s} {x['rate_hz']:8.0f} Hz: refused at activation: {why}"
        return text + ('' if bare is None else f" | bare loop: CPU {bare['cpu_pct']:.0f} %")
    text = (f"{x['backend']:5s} {x['loop']:5s} {x['rate_hz']:8.0f} Hz: missed "
            f"{x['missed_pct']:6.3f} %, late p99/max {x['lateness_p99_us']:.1f}/"
            f"{x['lateness_max_us']:.0f} us, cmd/sample {x['commands_per_sample']:.4f}, faults "
            f"{x['faults']}, recorded lost {x['recorded_samples_lost']}")
    if 'loop_cpu_pct' in x:
        text += (f", CPU {x['loop_cpu_pct']:.0f} % (max {x['loop_cpu_max_pct']:.0f} %), tick "
                 f"{x['tick_cost_mean_us']:.0f} us")
    if bare is not None:
        ratio = x['missed_pct'] / bare['missed_pct'] if bare['missed_pct'] > 0 else math.inf
        text += (f" | bare loop: missed {bare['missed_pct']:.3f} %, p99 "
                 f"{bare['lateness_p99_us']:.1f} us, CPU {bare['cpu_pct']:.0f} % (a sleep: "
                 f"{bare['sleep_cpu_us']:.0f} us CPU, {bare['sleep_late_us']:.0f} us late) -> "
                 f"missed x{ratio:.1f}, p99 "
                 f"{x['lateness_p99_us'] - bare['lateness_p99_us']:+.1f} us")
    return text


def stage_rates(a):
    """``--axes``: per rate and axis count the stage's loop, then a bare loop as long."""
    import stage_rate
    if a.backend == 'iio':
        raise SystemExit('--axes runs the fake or the sim backend')
    for r in a.rates:
        one = None
        for n in a.axes:
            x = stage_rate.run(n, r, a.seconds, a.backend, 80, a.cpu, a.stage_setpoints_hz)
            bare = None if a.no_bare else bare_loop(r, a.seconds, 80, a.cpu)
            if n == 1:
                one = x
            if bare is not None:
                x['bare'] = bare
            if one is not None and n > 1 and not x['refused'] and not one['refused']:
                x['tick_cost_per_added_axis_us'] = \
                    (x['tick_cost_mean_us'] - one['tick_cost_mean_us']) / (n - 1)
            print(json.dumps(x) if a.json else stage_line(x, bare), flush=True)


def stage_line(x, bare):
    if x['refused']:
        return (f"{x['backend']:5s} {x['axes']} axes {x['rate_hz']:8.0f} Hz: refused: "
                f"{x['refused']}")
    text = (f"{x['backend']:5s} {x['axes']} axes {x['rate_hz']:8.0f} Hz: missed "
            f"{x['missed_pct']:6.3f} %, late p99/max {x['lateness_p99_us']:.1f}/"
            f"{x['lateness_max_us']:.0f} us, tick {x['tick_cost_mean_us']:.1f} us"
            + (f" (+{x['tick_cost_per_added_axis_us']:.1f} us an added axis)"
               if 'tick_cost_per_added_axis_us' in x else '') +
            f", CPU {x['loop_cpu_pct']:.0f} %, recorded {x['recorded_samples']} lost "
            f"{x['recorded_samples_lost']}, faults {sum(bool(f) for f in x['faults'])}"
            + (f", stage setpoints {x['stage_setpoints_written']} written, "
               f"{x['torn_samples']} samples torn"
               if x['stage_setpoints_written'] else '')
            + (f", refused: {x['refused']}" if x['refused'] else ''))
    if bare is not None:
        ratio = x['missed_pct'] / bare['missed_pct'] if bare['missed_pct'] > 0 else math.inf
        text += f" | bare loop: missed {bare['missed_pct']:.3f} % -> missed x{ratio:.1f}"
    return text


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--backend', choices=('fake', 'sim', 'iio'), default='fake')
    ap.add_argument('--rates', type=float, nargs='+', default=[5000, 10000, 20000])
    ap.add_argument('--seconds', type=float, default=10.0)
    ap.add_argument('--topic-loop', action='store_true',
                    help='the slow path: compensation stepping on each displacement message')
    ap.add_argument('--no-record', action='store_true', help='no recorder process')
    ap.add_argument('-p', dest='params', action='append', default=[],
                    help='extra node parameter name:=value (e.g. fast_loop.priority:=0)')
    ap.add_argument('--json', action='store_true', help='one JSON object per rate and line')
    ap.add_argument('--cpu', type=int, default=-1,
                    help='fast_loop.cpu for the loop (and the bare loop): -1 no pinning')
    ap.add_argument('--no-bare', action='store_true', help='skip the bare loop')
    ap.add_argument('--axes', type=int, nargs='+', default=None,
                    help='stage loops of these axis counts (fake or sim backend), no nodes')
    ap.add_argument('--stage-setpoints-hz', type=float, default=0.0,
                    help='with --axes: stage setpoints alternating between two vectors at '
                         'this rate, every recorded sample checked to be one whole vector')
    a = ap.parse_args()
    if a.axes:
        return stage_rates(a)
    default_discovery()
    extra = [*a.params, f'fast_loop.cpu:={a.cpu}']
    with tempfile.TemporaryDirectory(dir='/dev/shm' if os.path.isdir('/dev/shm') else None) \
            as tmp:
        for r in a.rates:
            x = run_at(a.backend, r, a.seconds, a.topic_loop, tmp, not a.no_record, extra)
            bare = None if a.topic_loop or a.no_bare else bare_loop(r, a.seconds, 80, a.cpu)
            x['cpu'] = a.cpu
            if bare is not None:
                x['bare'] = bare
            print(json.dumps(x) if a.json else line(x, bare), flush=True)


if __name__ == '__main__':
    main()
