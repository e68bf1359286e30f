"""ROS 2 parameter files (``ros2 param load`` / ``--params-file``) read and written as flat
name -> value mappings.

Every number is written as a double with a decimal point or an exponent that YAML reads back
as a float: rclpy's own ``ros2 param dump`` writes 3e-05 as the string '3e-05' (a float
without a dot is a string in YAML 1.1), which ``ros2 param load`` then refuses.
"""

from collections.abc import Iterator, Mapping
from typing import Any

import yaml


def write_parameter_file(path: str, values: Mapping[str, Any], comment: str,
                         node_name: str = 'compensation') -> None:
    """A ROS 2 parameter file (``ros2 param load`` / ``--params-file``), with a header."""
    doc = {node_name: {'ros__parameters': {k: _plain(v) for k, v in values.items()}}}
    with open(path, 'w') as f:
        for line in comment.strip().splitlines():
            f.write(f'# {line}\n')
        yaml.safe_dump(doc, f, sort_keys=False, default_flow_style=None)


def read_parameter_file(path: str, node_name: str | None = None) -> dict[str, Any]:
    """Flat name -> value of the first (or named) node in a ROS 2 parameter file."""
    with open(path) as f:
        doc = yaml.safe_load(f) or {}
    for name, body in doc.items():
        if node_name in (None, name, name.lstrip('/')) or name in ('/**', '**'):
            return dict(_flatten(body.get('ros__parameters', {})))
    raise ValueError(f'{path}: no parameters for node {node_name!r}')


def _flatten(d: Mapping[str, Any], prefix: str = '') -> Iterator[tuple[str, Any]]:
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flatten(v, f'{prefix}{k}.')
        else:
            yield f'{prefix}{k}', v


def _plain(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, bool):
        return v
    if isinstance(v, (int, float)):
        return float(v)     # every numeric parameter is a double: 100 must load as 100.0
    return v
