"""In-process runner: sim + compensation (and optional extra nodes) on one EventsExecutor.

Reads the same parameter YAML as the launch files (``--params-file``), applies a namespace
(``--namespace /x``; repeat it for several stages side by side in one process: each stage
gets its own sim, compensation, parameters and ``<ns>/clock``). One process is the fastest
graph here (~11 700 round trips/s on EventsExecutor, docs/measurements.md); messages still go
through the middleware, so every topic can be echoed and recorded from outside.

    ros2 run piezo_bringup run_graph --params-file config/sim.yaml
    ros2 run piezo_bringup run_graph --namespace /x --namespace /y --namespace /z
    ros2 run piezo_bringup run_graph --axes x,y       # one stage of two axes, /stage/...

``--axes``: one stage of several axes in one lockstep loop (``stage_sim_node`` and
``stage_node`` with its axis nodes) under ``--namespace`` (default ``/stage``), on the
installed ``config/xy_stage_sim.yaml`` and ``config/xy_stage.yaml`` for ``x,y`` (coupled as
that file says), or an uncoupled stage of the default plant for other axes, unless
``--params-file`` gives the stage.
"""

import argparse
import os
from collections.abc import Sequence
from typing import Any

from piezo_common.ros.runner import run_nodes
from rclpy.context import Context
from rclpy.node import Node

from piezo_compensation.compensation_node import CompensationNode
from piezo_sim.sim_node import SimNode

from .discovery import default_discovery


def ros_args(params_files: Sequence[str] = (), namespace: str | None = None,
             use_sim_time: bool = True, extra: Sequence[str] = ()) -> list[str]:
    args = ['--ros-args']
    for f in params_files:
        args += ['--params-file', f]
    if namespace:
        # /clock is absolute: each lockstep stage keeps its own clock under its namespace
        args += ['-r', f'__ns:={namespace}', '-r', f'/clock:={namespace.rstrip("/")}/clock']
    args += ['-p', f'use_sim_time:={"true" if use_sim_time else "false"}']
    return args + list(extra)


def installed_config(name: str) -> str:
    """``share/piezo_bringup/config/<name>`` of the installed package."""
    from ament_index_python.packages import get_package_share_directory
    return os.path.join(get_package_share_directory('piezo_bringup'), 'config', name)


def existing_params_files(files: list[str]) -> list[str]:
    """``files`` as given, or SystemExit with one line naming the missing one (rcl would say
    only "Couldn't parse params file") and where the installed files are."""
    for f in files:
        if not os.path.isfile(f):
            raise SystemExit(f'no parameter file {f!r} (from {os.getcwd()}); the installed '
                             f'ones are in {os.path.dirname(installed_config("sim.yaml"))}')
    return files


def make_nodes(context_args: list[str], context: Context | None = None
               ) -> tuple[SimNode, CompensationNode]:
    """Create sim and compensation nodes with the given --ros-args list."""
    kw: dict[str, Any] = {} if context is None else {'context': context}
    sim = SimNode(cli_args=context_args, **kw)
    comp = CompensationNode(cli_args=context_args, **kw)
    return sim, comp


def make_stages(namespaces: Sequence[str | None] | None, params_files: Sequence[str] = (),
                context: Context | None = None) -> list[Node]:
    """sim + compensation per namespace ([None] for one stage at the root)."""
    nodes: list[Node] = []
    for ns in namespaces or [None]:
        nodes += make_nodes(ros_args(params_files, ns), context)
    return nodes


def make_stage_of_axes(axes: Sequence[str], namespace: str | None,
                       params_files: Sequence[str] = ()) -> list[Node]:
    """The stage sim and the stage node with its axis nodes, for ``axes``."""
    from piezo_compensation.stage_node import make_stage_nodes
    from piezo_sim.stage_sim_node import StageSimNode
    files = list(params_files)
    if not files:
        files = [installed_config('xy_stage.yaml')]
        if list(axes) == ['x', 'y']:
            files.insert(0, installed_config('xy_stage_sim.yaml'))
    names = ','.join(f"'{a}'" for a in axes)     # quoted: YAML reads a bare y as a bool
    args = ros_args(files, namespace or '/stage', extra=['-p', f'axes:=[{names}]'])
    return [StageSimNode(cli_args=args), *make_stage_nodes(args)]


def parse_axes(text: str) -> list[str]:
    axes = [a.strip() for a in text.split(',') if a.strip()]
    if not axes:
        raise argparse.ArgumentTypeError('give axis names, e.g. x,y')
    return axes


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--params-file', action='append', default=[])
    parser.add_argument('--namespace', action='append', default=[],
                        help='stage namespace, e.g. /x; repeat for several stages')
    parser.add_argument('--axes', type=parse_axes, default=None,
                        help='one stage of these axes in one loop, e.g. x,y (namespace '
                             '/stage unless --namespace gives one)')
    args, rest = parser.parse_known_args(argv)
    default_discovery()
    existing_params_files(args.params_file)
    if args.axes is not None:
        if len(args.namespace) > 1:
            parser.error('--axes makes one stage: give at most one --namespace')
        ns = args.namespace[0] if args.namespace else '/stage'
        run_nodes(lambda: make_stage_of_axes(args.axes, ns, args.params_file), 'run_graph',
                  ['run_graph', *rest])
        return
    run_nodes(lambda: make_stages(args.namespace, args.params_file), 'run_graph',
              ['run_graph', *rest])


if __name__ == '__main__':
    main()
