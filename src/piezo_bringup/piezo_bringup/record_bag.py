"""record_bag: record topics of the running graph (custom messages included) to MCAP.

    ros2 run piezo_bringup record_bag --out DIR controller_state displacement command_voltage

Prints a line when the first message of each topic arrives (so a user, or a script, knows
the recording has data), the counts so far every --progress-s seconds, stops on Ctrl-C,
SIGTERM or after --duration-s seconds (wall clock) and prints the message counts.
"""

import argparse
import time
from typing import Any

import rclpy
from piezo_common.ros.qos import STATE_QOS
from piezo_common.ros.runner import run_nodes

from piezo_interfaces import msg as pm

from .recorder import BagRecorder

KNOWN = {'setpoint': (pm.Setpoint, 'piezo_interfaces/msg/Setpoint'),
         'command_voltage': (pm.CommandVoltage, 'piezo_interfaces/msg/CommandVoltage'),
         'displacement': (pm.Displacement, 'piezo_interfaces/msg/Displacement'),
         'controller_state': (pm.ControllerState, 'piezo_interfaces/msg/ControllerState'),
         # the fast loop's batches: every sample, a few hundred messages a second
         'displacement_batch': (pm.DisplacementBatch, 'piezo_interfaces/msg/DisplacementBatch'),
         'command_voltage_batch': (pm.CommandVoltageBatch,
                                   'piezo_interfaces/msg/CommandVoltageBatch'),
         'controller_state_batch': (pm.ControllerStateBatch,
                                    'piezo_interfaces/msg/ControllerStateBatch'),
         # a stage of several axes (stage_node): every axis' samples on one index
         'state_batch': (pm.StageStateBatch, 'piezo_interfaces/msg/StageStateBatch')}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', required=True, help='bag directory to create')
    ap.add_argument('--duration-s', type=float, default=0.0, help='0: until Ctrl-C')
    ap.add_argument('--progress-s', type=float, default=10.0,
                    help='print the counts so far this often (wall clock); 0: never')
    ap.add_argument('topics', nargs='+', choices=sorted(KNOWN))
    a, rest = ap.parse_known_args(argv)
    recorder = []
    first_seen: set[str] = set()

    def announce_first(topic: str, _raw: bytes) -> None:
        if topic not in first_seen:
            first_seen.add(topic)
            print(f'recording {topic}: first message received', flush=True)

    def make() -> list[Any]:
        node = rclpy.create_node('record_bag')
        recorder.append(BagRecorder(node, [(t, *KNOWN[t]) for t in a.topics], STATE_QOS,
                                    peek=announce_first))
        recorder[0].start(a.out)
        if a.progress_s > 0:
            node.create_timer(a.progress_s, lambda: print(
                'recorded ' + _counts_text(recorder[0].counts), flush=True))
        return [node]

    def close(_nodes: list[Any], _stopped: object) -> None:
        # SIGINT and SIGTERM alike end here, so the MCAP file is always closed whole.
        if recorder:
            counts = recorder[0].stop()
            print(f'wrote {a.out}: ' + _counts_text(counts), flush=True)

    t_end = time.monotonic() + a.duration_s if a.duration_s > 0 else float('inf')
    run_nodes(make, 'record_bag', ['record_bag', *rest],
              until=lambda: time.monotonic() >= t_end, on_exit=close)


def _counts_text(counts: dict[str, int]) -> str:
    """'topic n, topic n': the form of the progress and the final line."""
    return ', '.join(f'{t} {n}' for t, n in counts.items())


if __name__ == '__main__':
    main()
