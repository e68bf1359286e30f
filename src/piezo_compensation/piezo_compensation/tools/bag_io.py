"""rosbag2 (MCAP) reading and the typestore for our messages, with ``rosbags`` (no rclpy).

The recorder (piezo_bringup) writes raw CDR from the middleware; readers here turn a bag
back into numpy columns. Message definitions come from the installed piezo_interfaces
share directory (found on AMENT_PREFIX_PATH), so bags carry them for `ros2 bag info`.
"""

import os
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

OUR_MESSAGES = ('Setpoint', 'CommandVoltage', 'Displacement', 'ControllerState',
                'LearningPeriod')


def _msg_dir():
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        d = os.path.join(prefix, 'share', 'piezo_interfaces', 'msg')
        if os.path.isdir(d):
            return d
    raise RuntimeError('piezo_interfaces not found on AMENT_PREFIX_PATH; '
                       'source install/setup.bash')


def typestore():
    """The Jazzy typestore plus piezo_interfaces messages."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    d = _msg_dir()
    for name in OUR_MESSAGES:
        with open(os.path.join(d, name + '.msg')) as f:
            types.update(get_types_from_msg(f.read(), f'piezo_interfaces/msg/{name}'))
    store.register(types)
    return store


def read_topic(bag_dir, topic_suffix, fields):
    """Columns of ``fields`` for every message on the topic ending with ``topic_suffix``."""
    cols = {f: [] for f in fields}
    with AnyReader([Path(bag_dir)], default_typestore=typestore()) as reader:
        conns = [c for c in reader.connections if c.topic.endswith(topic_suffix)]
        if not conns:
            raise ValueError(f'{bag_dir}: no topic ending in {topic_suffix!r} '
                             f'(has {sorted({c.topic for c in reader.connections})})')
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            for f in fields:
                cols[f].append(getattr(msg, f))
    return {f: np.asarray(v) for f, v in cols.items()}


def topic_counts(bag_dir):
    with AnyReader([Path(bag_dir)], default_typestore=typestore()) as reader:
        return {c.topic: c.msgcount for c in reader.connections}


STATE_FIELDS = ('sample_index', 'run_id', 'reference_m', 'measured_m', 'error_m',
                'learned_m', 'pi_output_m', 'notch_output_m', 'voltage_v', 'open_loop', 'fault')


def read_controller_state(bag_dir):
    return read_topic(bag_dir, 'controller_state', STATE_FIELDS)
