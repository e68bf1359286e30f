"""In-process runner: sim + compensation (and optional extra nodes) on one EventsExecutor.

Reads the same parameter YAML as the launch files (``--params-file``), applies a namespace
(``--namespace /x``; repeat it for several stages side by side in one process: each stage
gets its own sim, compensation, parameters and ``<ns>/clock``). One process is the fastest
graph here (~11 700 round trips/s on EventsExecutor, README "Benchmarks"); messages still go
through the middleware, so every topic can be echoed and recorded from outside.

    ros2 run piezo_bringup run_graph --params-file config/sim.yaml
    ros2 run piezo_bringup run_graph --namespace /x --namespace /y --namespace /z
"""

import argparse
import os

from piezo_common.ros.runner import run_nodes

from piezo_compensation.compensation_node import CompensationNode
from piezo_sim.sim_node import SimNode

from .discovery import default_discovery


def ros_args(params_files=(), namespace=None, use_sim_time=True, extra=()):
    args = ['--ros-args']
    for f in params_files:
        args += ['--params-file', f]
    if namespace:
        # /clock is absolute: each lockstep stage keeps its own clock under its namespace
        args += ['-r', f'__ns:={namespace}', '-r', f'/clock:={namespace.rstrip("/")}/clock']
    args += ['-p', f'use_sim_time:={"true" if use_sim_time else "false"}']
    return args + list(extra)


def installed_config(name):
    """``share/piezo_bringup/config/<name>`` of the installed package."""
    from ament_index_python.packages import get_package_share_directory
    return os.path.join(get_package_share_directory('piezo_bringup'), 'config', name)


def existing_params_files(files):
    """``files`` as given, or SystemExit with one line naming the missing one (rcl would say
    only "Couldn't parse params file") and where the installed files are."""
    for f in files:
        if not os.path.isfile(f):
            raise SystemExit(f'no parameter file {f!r} (from {os.getcwd()}); the installed '
                             f'ones are in {os.path.dirname(installed_config("sim.yaml"))}')
    return files


def make_nodes(context_args, context=None):
    """Create sim and compensation nodes with the given --ros-args list."""
    kw = {} if context is None else {'context': context}
    sim = SimNode(cli_args=context_args, **kw)
    comp = CompensationNode(cli_args=context_args, **kw)
    return sim, comp


def make_stages(namespaces, params_files=(), context=None):
    """sim + compensation per namespace ([None] for one stage at the root)."""
    nodes = []
    for ns in namespaces or [None]:
        nodes += make_nodes(ros_args(params_files, ns), context)
    return nodes


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--params-file', action='append', default=[])
    parser.add_argument('--namespace', action='append', default=[],
                        help='stage namespace, e.g. /x; repeat for several stages')
    args, rest = parser.parse_known_args(argv)
    default_discovery()
    existing_params_files(args.params_file)
    run_nodes(lambda: make_stages(args.namespace, args.params_file), 'run_graph',
              ['run_graph', *rest])


if __name__ == '__main__':
    main()
