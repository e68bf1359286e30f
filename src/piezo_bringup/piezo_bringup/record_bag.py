"""record_bag: record topics of the running graph (custom messages included) to MCAP.

    ros2 run piezo_bringup record_bag --out DIR controller_state displacement command_voltage

Stops on Ctrl-C or after --duration-s seconds (wall clock); prints the message counts.
"""

import argparse
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor

from piezo_compensation.ros.qos import STATE_QOS
from piezo_interfaces import msg as pm

from .recorder import BagRecorder

KNOWN = {'setpoint': (pm.Setpoint, 'piezo_interfaces/msg/Setpoint'),
         'command_voltage': (pm.CommandVoltage, 'piezo_interfaces/msg/CommandVoltage'),
         'displacement': (pm.Displacement, 'piezo_interfaces/msg/Displacement'),
         'controller_state': (pm.ControllerState, 'piezo_interfaces/msg/ControllerState')}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', required=True, help='bag directory to create')
    ap.add_argument('--duration-s', type=float, default=0.0, help='0: until Ctrl-C')
    ap.add_argument('topics', nargs='+', choices=sorted(KNOWN))
    a, rest = ap.parse_known_args(argv)
    rclpy.init(args=rest)
    node = rclpy.create_node('record_bag')
    rec = BagRecorder(node, [(t, *KNOWN[t]) for t in a.topics], STATE_QOS)
    rec.start(a.out)
    ex = EventsExecutor()
    ex.add_node(node)
    t0 = time.monotonic()
    try:
        while rclpy.ok() and (a.duration_s <= 0 or time.monotonic() - t0 < a.duration_s):
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        counts = rec.stop()
        print(f'wrote {a.out}: ' + ', '.join(f'{t} {n}' for t, n in counts.items()))
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == '__main__':
    main()
