"""rosbag2 (MCAP) reading and the typestore for our messages, with ``rosbags`` (no rclpy).

The recorder (piezo_bringup) writes raw CDR from the middleware; readers here turn a bag
back into numpy columns. Message definitions come from the installed piezo_interfaces
share directory (found on AMENT_PREFIX_PATH), so bags carry them for `ros2 bag info`.
"""

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from piezo_common.flags import FLAG_BITS  # ControllerStateBatch.flags, one bit a boolean
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

OUR_MESSAGES = ('Setpoint', 'CommandVoltage', 'Displacement', 'ControllerState',
                'LearningPeriod', 'DisplacementBatch', 'CommandVoltageBatch',
                'ControllerStateBatch', 'StageSetpoint', 'StageStateBatch')


def _msg_dir() -> str:
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        d = os.path.join(prefix, 'share', 'piezo_interfaces', 'msg')
        if os.path.isdir(d):
            return d
    raise RuntimeError('piezo_interfaces not found on AMENT_PREFIX_PATH; '
                       'source install/setup.bash')


def typestore() -> Any:
    """The Jazzy typestore plus piezo_interfaces messages."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    d = _msg_dir()
    for name in OUR_MESSAGES:
        with open(os.path.join(d, name + '.msg')) as f:
            types.update(get_types_from_msg(f.read(), f'piezo_interfaces/msg/{name}'))
    store.register(types)
    return store


def read_topic(bag_dir: str | Path, topic_suffix: str, fields: Sequence[str]
               ) -> dict[str, np.ndarray]:
    """Columns of ``fields`` for every message on the topic ending with ``topic_suffix``."""
    cols: dict[str, list[Any]] = {f: [] for f in fields}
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


def topic_counts(bag_dir: str | Path) -> dict[str, int]:
    with AnyReader([Path(bag_dir)], default_typestore=typestore()) as reader:
        return {c.topic: c.msgcount for c in reader.connections}


STATE_FIELDS = ('sample_index', 'run_id', 'reference_m', 'measured_m', 'error_m',
                'learned_m', 'pi_output_m', 'notch_output_m', 'voltage_v', 'open_loop', 'fault')




def read_batches(bag_dir: str | Path, topic_suffix: str, fields: Sequence[str]
                 ) -> dict[str, np.ndarray]:
    """Per-sample columns of a batch topic (``<Type>Batch``: arrays of consecutive samples
    from ``first_sample_index``), with ``sample_index`` rebuilt, in recording order."""
    cols: dict[str, list[Any]] = {f: [] for f in fields}
    with AnyReader([Path(bag_dir)], default_typestore=typestore()) as reader:
        conns = [c for c in reader.connections if c.topic.endswith(topic_suffix)]
        if not conns:
            raise ValueError(f'{bag_dir}: no topic ending in {topic_suffix!r}')
        for conn, _, raw in reader.messages(connections=conns):
            msg: Any = reader.deserialize(raw, conn.msgtype)
            n = len(msg.voltage_v if hasattr(msg, 'voltage_v') else msg.position_m)
            for f in fields:
                if f == 'sample_index':
                    cols[f].append(msg.first_sample_index + np.arange(n, dtype=np.int64))
                elif f in FLAG_BITS and hasattr(msg, 'flags'):
                    cols[f].append((np.asarray(msg.flags) & FLAG_BITS[f]) != 0)
                else:
                    cols[f].append(np.asarray(getattr(msg, f)))
    return {f: np.concatenate(v) if v else np.array([]) for f, v in cols.items()}


def has_topic(bag_dir: str | Path, topic_suffix: str) -> bool:
    """The bag holds messages (not just a connection) on a topic ending in the suffix."""
    return any(t.endswith(topic_suffix) and n > 0 for t, n in topic_counts(bag_dir).items())


def read_controller_state(bag_dir: str | Path) -> dict[str, np.ndarray]:
    """controller_state columns; from ``controller_state_batch`` when the bag has it (the
    fast loop: every sample), else from the per-sample topic."""
    if has_topic(bag_dir, 'controller_state_batch'):
        return read_batches(bag_dir, 'controller_state_batch', STATE_FIELDS)
    return read_topic(bag_dir, 'controller_state', STATE_FIELDS)
