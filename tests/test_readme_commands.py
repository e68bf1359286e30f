"""The README's command blocks run as written, in order, on the installed workspace.

Every fenced block marked ``bash`` in README.md is one step of a session a user types: they
are run one after the other in one bash, in an empty folder, with ``set -e`` (a command
that fails fails the test). ``ros2 run <pkg> <exe>`` is what the ``ros2`` command line does:
the installed ``install/<pkg>/lib/<pkg>/<exe>``. A line that needs another ``ros2`` verb
(topic, param, launch, lifecycle: not on PyPI) is printed and skipped. So the README cannot
drift from the code: a renamed option, a bag that is not where the README says, a file the
user does not have, each fails here.
"""

import os
import re
import signal
import subprocess

from conftest import INSTALL, ROOT

ROS2_STAND_IN = f'''#!/bin/bash
# `ros2 run`: the installed executable, as the ros2 command line runs it
if [ "$1" = run ]; then
  pkg=$2 exe=$3; shift 3
  exec "{INSTALL}/$pkg/lib/$pkg/$exe" "$@"
fi
echo "[not run here: needs the ros2 command line] ros2 $*"
'''


def readme_blocks():
    text = open(os.path.join(ROOT, 'README.md')).read()
    return re.findall(r'^```bash\n(.*?)^```', text, re.M | re.S)


def test_the_readme_has_runnable_blocks_and_every_one_is_a_ros2_command():
    blocks = readme_blocks()
    assert len(blocks) >= 4
    for b in blocks:
        for line in b.splitlines():
            assert line.startswith(('ros2 ', 'pkill ', 'wait')), line


def test_every_readme_command_block_runs_as_written(tmp_path):
    bin_dir = tmp_path / 'bin'
    bin_dir.mkdir()
    (bin_dir / 'ros2').write_text(ROS2_STAND_IN)
    (bin_dir / 'ros2').chmod(0o755)
    work = tmp_path / 'work'
    work.mkdir()
    # a block that fails must not leave its background stage holding the output pipe open
    steps = [f'echo "## block {i + 1} at $SECONDS s"\n{b}' for i, b in enumerate(readme_blocks())]
    script = ("set -eu\ntrap 'kill $(jobs -p) 2>/dev/null || true' EXIT\n"
              + '\n'.join(steps) + '\necho "## done at $SECONDS s"')
    env = dict(os.environ, PATH=f'{bin_dir}:{os.environ["PATH"]}')
    # from a file: with `bash -c`, the README's `pkill -f` would match this shell's own
    # command line
    (tmp_path / 'readme.sh').write_text(script)
    p = subprocess.Popen(['bash', str(tmp_path / 'readme.sh')], cwd=work, env=env, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         start_new_session=True)
    try:
        out, _ = p.communicate(timeout=900)
    finally:
        try:                                  # whatever a failed block left running
            os.killpg(p.pid, signal.SIGINT)
        except ProcessLookupError:
            pass
    assert p.returncode == 0, out[-6000:]
    # what each block's commands print when they did their work
    for expected in ('wrote bag1: controller_state_batch',       # record_bag
                     's] loaded; 10 Hz sine',                    # identify, design, load
                     'e_rms first',                              # learn_scan
                     'run_hardware: parameters from',            # the installed hardware.yaml
                     'written directly to the device',           # run_hardware's exit
                     'attached to /stage/y/compensation',        # one axis of a stage
                     'raster on x, y: 8000 samples from',        # stage_scan
                     'axis y: e_rms',
                     'stage loop at 10000 Hz for axes x, y',     # run_hardware --axes
                     'raster on x, y: 4000 samples from'):
        assert expected in out, expected + '\n' + out[-6000:]
    for made in ('bag1', 'my_stage/stage.yaml', 'my_stage/learned.json', 'hysteresis.yaml',
                 'model.yaml', 'design.yaml', 'x_stage/stage.yaml', 'y_stage/stage.yaml',
                 'scan1', 'x_hw/stage.yaml', 'y_hw/stage.yaml', 'scan_hw'):
        assert (work / made).exists(), made
