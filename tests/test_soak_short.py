"""A 20-second soak (the `make soak` script, shortened): every injected fault detected and
recovered from, no invariant break on the emitted voltages or the fake DAC's write log, no
gap in the sample indices. Keeps the soak script from rotting; the long run is
`make soak SOAK_S=...`."""

import re
import subprocess
import sys

import pytest


def _soak(module, max_faults, fault_every_s, *extra):
    """The soak ``module`` until ``max_faults`` faults (150 s at most): its output and its
    summary line."""
    out = subprocess.run([sys.executable, '-u', '-m', f'piezo_bringup.{module}', '--duration-s',
                          '150', '--max-faults', str(max_faults), '--fault-every-s',
                          str(fault_every_s), '--report-every-s', '30', *extra],
                         capture_output=True, text=True, timeout=300)
    return out, out.stdout.strip().splitlines()[-1]


def test_short_soak_detects_and_recovers_every_fault():
    # six faults (one of each kind), however long this machine takes for them (a fixed 20 s
    # gave 4 on a loaded machine); 150 s at most
    out, summary = _soak('soak', 6, 1.5)
    m = re.search(r'faults injected (\d+) detected (\d+) recovered (\d+)\s+invariant breaks '
                  r'(\d+)\s+DAC writes checked (\d+) \(unchecked (\d+)\)\s+index gaps (\d+)',
                  summary)
    assert m, out.stdout + out.stderr[-2000:]
    injected, detected, recovered, breaks, checked, unchecked, gaps = map(int, m.groups())
    assert injected >= 6 and detected == injected and recovered == injected, out.stdout
    assert breaks == 0 and gaps == 0, summary
    assert checked > 5000 and unchecked == 0, summary     # ~1 kHz on the fake DAC
    assert out.returncode == 0


@pytest.mark.parametrize('runtime', ['loop_process', 'thread'])
def test_short_stage_soak_detects_and_recovers_a_fault_of_each_kind_on_each_axis(runtime):
    """The two-axis stage soak, 4 faults: each kind once, on x and y in turn (the two
    others' turns come in a longer soak: ``make soak``); on the hardware default (drivers,
    nodes, one loop process) and on the main job's wall-clock stage (a thread)."""
    out, summary = _soak('soak_stage', 4, 1.0, '--runtime', runtime)
    m = re.search(r'samples checked (\d+)\s+faults injected (\d+) detected (\d+) recovered '
                  r'(\d+)\s+invariant breaks (\d+)\s+index gaps (\d+)', summary)
    assert m, out.stdout + out.stderr[-2000:]
    samples, injected, detected, recovered, breaks, gaps = map(int, m.groups())
    assert injected == 4 and detected == injected and recovered == injected, out.stdout
    assert breaks == 0 and gaps == 0 and samples > 50_000, summary
    assert out.returncode == 0
