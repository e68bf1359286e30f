"""The machine's floor for a fixed-rate loop: sleep, then spin to each deadline, no work.

Run beside (or instead of) the fast loop at the same rate, priority and CPU, it says what
the machine itself costs (timer wake-ups, other processes, the hypervisor), so the fast
loop's figures can be read as a ratio to it. Prints one JSON object.

    .venv/bin/python benchmarks/bare_loop.py --rate-hz 10000 --seconds 60 --priority 80
"""

import argparse
import ctypes
import ctypes.util
import json
import math
import os
import time

SLEEP_PROBES = 2000


def run(rate_hz, seconds, priority, cpu, spin_s=10e-6):
    granted = []
    if cpu >= 0:
        os.sched_setaffinity(0, {cpu})
        granted.append(f'CPU {cpu}')
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            granted.append(f'SCHED_FIFO {priority}')
        except OSError as exc:
            granted.append(f'SCHED_FIFO refused ({exc})')
    libc = ctypes.CDLL(ctypes.util.find_library('c'))
    if libc.prctl(29, 1, 0, 0, 0) == 0:          # PR_SET_TIMERSLACK 1 ns, as the fast loop
        granted.append('timer slack 1 ns')
    sleep_cpu_us, sleep_late_us = sleep_cost()
    # The wait of fast_loop.FastLoop.run_here written again on purpose: this loop must not
    # share the project's code it is the yardstick for.
    period = 1.0 / rate_hz
    clock, sleep = time.monotonic, time.sleep
    first = clock() + period
    deadline, ticks = first, 0
    late = []
    end = first + seconds
    cpu0 = time.thread_time()
    while True:
        wait = deadline - clock() - spin_s
        if wait > 0.0:
            sleep(wait)
        while clock() < deadline:
            pass
        now = clock()
        if now >= end:
            break
        late.append(now - deadline)
        ticks += 1
        deadline = first + (math.floor((now - first) / period + 0.5) + 1) * period
    cpu_pct = 100.0 * (time.thread_time() - cpu0) / (clock() - first)
    expected = int(seconds * rate_hz)
    late.sort()
    return {'rate_hz': rate_hz, 'missed_pct': 100.0 * max(0, expected - ticks) / expected,
            'lateness_p99_us': late[int(0.99 * (len(late) - 1))] * 1e6,
            'lateness_max_us': late[-1] * 1e6, 'cpu_pct': cpu_pct,
            'sleep_cpu_us': sleep_cpu_us, 'sleep_late_us': sleep_late_us,
            'granted': ', '.join(granted)}


def sleep_cost():
    """(CPU, lateness) of one 1 us timer sleep, median over ``SLEEP_PROBES``, in us.

    Why: a loop that sleeps every period pays this each tick. On bare metal it is about a
    microsecond; under a hypervisor whose timer traps it can exceed the tick itself (21 us
    of CPU on the development VM), which caps the rate a sleeping loop can hold."""
    cpu, late = [], []
    for _ in range(SLEEP_PROBES):
        c0, t0 = time.thread_time(), time.monotonic()
        time.sleep(1e-6)
        late.append(time.monotonic() - t0 - 1e-6)
        cpu.append(time.thread_time() - c0)
    cpu.sort()
    late.sort()
    return cpu[len(cpu) // 2] * 1e6, late[len(late) // 2] * 1e6


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rate-hz', type=float, required=True)
    ap.add_argument('--seconds', type=float, default=10.0)
    ap.add_argument('--priority', type=int, default=80)
    ap.add_argument('--cpu', type=int, default=-1)
    a = ap.parse_args()
    print(json.dumps(run(a.rate_hz, a.seconds, a.priority, a.cpu)), flush=True)


if __name__ == '__main__':
    main()
