"""The machine's floor for a fixed-rate loop: sleep, then spin to each deadline, no work.

Run beside (or instead of) the fast loop at the same rate, priority and CPU, it says what
the machine itself costs (timer wake-ups, other processes, the hypervisor), so the fast
loop's figures can be read as a ratio to it. Prints one JSON object.

    .venv/bin/python benchmarks/bare_loop.py --rate-hz 10000 --seconds 60 --priority 80
"""

import argparse
import json
import math
import os
import time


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
    # The wait of fast_loop.FastLoop.run_here written again on purpose: this loop must not
    # share the project's code it is the yardstick for.
    period = 1.0 / rate_hz
    clock, sleep = time.monotonic, time.sleep
    first = clock() + period
    deadline, ticks = first, 0
    late = []
    end = first + seconds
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
    expected = int(seconds * rate_hz)
    late.sort()
    return {'rate_hz': rate_hz, 'missed_pct': 100.0 * max(0, expected - ticks) / expected,
            'lateness_p99_us': late[int(0.99 * (len(late) - 1))] * 1e6,
            'lateness_max_us': late[-1] * 1e6, 'granted': ', '.join(granted)}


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
