"""Hardware runner: driver + compensation in one process, on one EventsExecutor.

What ``launch/hardware.launch.py`` starts (and what to run without ``ros2 launch``): reads
the parameter YAML, brings the driver through configure -> activate, spins until
SIGINT/SIGTERM or ``--duration-s``, then writes the safe voltage by a direct backend call and
exits. With ``fast_loop.enabled`` (``hardware.yaml``) the driver's fast loop reads the ADC,
steps the compensation node's control loop and writes the DAC, in a process of its own
(``fast_loop.process``), and the driver publishes every sample in batches; without it the
compensation node steps once per ``displacement`` message (the topic loop, the slow path:
~1 kHz here).

Without ``--params-file`` it reads the installed ``config/hardware.yaml``; ``--stage-file``
(``identify_stage``'s ``stage.yaml``) goes on top of the hardware file, as in the launch file.

    ros2 run piezo_bringup run_hardware                           # hardware.yaml, iio
    ros2 run piezo_bringup run_hardware -p backend:=fake --duration-s 10   # dry run
    ros2 run piezo_bringup run_hardware -p backend:=sim   # the simulated stage, wall clock
    ros2 run piezo_bringup run_hardware --axes x,y -p backend:=sim -p rate_hz:=5000

``--axes x,y``: one stage of these axes (namespace ``/stage``): one lifecycle driver per
axis (``/stage/<axis>/driver``, its own device channels: ``iio.*`` under
``/**/<axis>/driver`` in a parameter file), the stage node and its axis nodes
(``/stage/compensation``, ``/stage/<axis>/compensation``), and one fast loop stepping every
axis on one tick in a thread of this process (``piezo_runtime.stage_host``). With
``backend: sim`` the axes are the channels of one simulated coupled stage
(``config/xy_stage_sim.yaml`` for x,y; uncoupled default plants for other names).
"""

import argparse
import dataclasses
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

from piezo_common.ros.runner import StopSignals, run_nodes, spin_until
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.node import Node

from piezo_compensation.compensation_node import CompensationNode
from piezo_runtime.host import FastLoopHost
from piezo_stage_driver.driver_node import DriverNode, write_safe_voltage_at_exit

from .discovery import default_discovery
from .run_graph import existing_params_files, installed_config, parse_axes, ros_args


def make_hardware_nodes(args: list[str],
                        backend_factory: Callable[[dict[str, Any]], Any] | None = None,
                        context: Context | None = None) -> tuple[DriverNode, CompensationNode]:
    """Driver + compensation; with ``fast_loop.enabled`` (both nodes) the driver's fast loop
    steps the compensation node's control loop directly, in this process."""
    kw: dict[str, Any] = {} if context is None else {'context': context}
    driver = DriverNode(backend_factory=backend_factory, cli_args=args, **kw)
    comp = CompensationNode(cli_args=args, **kw)
    if driver.fast_mode != comp.external:
        raise RuntimeError('set fast_loop.enabled the same for the driver and the compensation '
                           f'node (driver {driver.fast_mode}, compensation {comp.external})')
    if driver.fast_mode:
        driver.attach_runtime(FastLoopHost(driver, comp.loop, comp.publish_learning_report,
                                           comp.use_loop, comp))
    return driver, comp


class SimStageBackends:
    """``backend: sim`` for the drivers of a stage: every axis a channel of one simulated
    coupled stage (``piezo_sim.stage_backend``), built at the first configure with the
    driver's rate and converters, as the one-axis sim backend is; another backend by name."""

    def __init__(self, axes: Sequence[str]) -> None:
        self.axes = list(axes)
        self.stage: Any = None                # a SimStage from the first configure
        self._rate_hz: float | None = None

    def __call__(self, axis: str, values: dict[str, Any]) -> Any:
        from piezo_stage_driver import backends
        if values['backend'] != 'sim':
            return backends.create(values['backend'], values)
        rate = float(values['rate_hz'])
        if self.stage is None or rate != self._rate_hz:
            from piezo_sim.stage_backend import SimStage
            self.stage, self._rate_hz = SimStage(self._params(values)), rate
        return self.stage.channel(axis)

    def _params(self, values: dict[str, Any]) -> Any:
        from piezo_compensation.tools.param_files import read_parameter_file
        from piezo_sim.driver_backend import plant_fields
        from piezo_sim.plant import PlantParams
        from piezo_sim.stage_plant import StageParams, stage_params_from_values

        from .stage_scans import default_stage_file
        n = len(self.axes)
        if self.axes == ['x', 'y']:
            params = stage_params_from_values(read_parameter_file(default_stage_file()))
        else:
            zero = tuple((0.0,) * n for _ in range(n))
            params = StageParams(tuple(self.axes), tuple(PlantParams(seed=i + 1)
                                                         for i in range(n)), zero, zero)
        return dataclasses.replace(params, plants=tuple(
            dataclasses.replace(p, **plant_fields(values)) for p in params.plants))


def _backend_of(factory: Any, axis: str) -> Callable[[dict[str, Any]], Any]:
    """The backend factory of one axis' driver."""
    return lambda values: factory(axis, values)


def make_stage_hardware_nodes(axes: Sequence[str], args: list[str], namespace: str = '/stage',
                              backend_factory: Any = None, context: Context | None = None
                              ) -> list[Node]:
    """A stage of ``axes`` on hardware: the stage node and its axis nodes, one driver per
    axis, one fast loop for all (``StageLoopHost``); the nodes, drivers last."""
    from piezo_compensation.stage_node import StageNode, axis_arguments
    from piezo_runtime.stage_host import StageLoopHost
    kw: dict[str, Any] = {} if context is None else {'context': context}
    names = ','.join(f"'{a}'" for a in axes)      # quoted: YAML reads a bare y as a bool
    args = [*args, '-p', f'axes:=[{names}]']
    stage = StageNode(axis_args=args, cli_args=args, **kw)
    if not stage.external:
        raise RuntimeError('a stage on hardware runs on the fast loop: fast_loop.enabled true '
                           '(hardware.yaml) for the driver and the compensation nodes')
    factory = backend_factory or SimStageBackends(axes)
    ns = stage.get_namespace().rstrip('/')
    axis_args = axis_arguments(args)
    drivers = [DriverNode(backend_factory=_backend_of(factory, a), namespace=f'{ns}/{a}',
                          cli_args=axis_args, use_global_arguments=False, **kw) for a in axes]
    for d in drivers:
        if not d.fast_mode:
            raise RuntimeError('set fast_loop.enabled the same for the drivers and the '
                               'compensation nodes of a stage')
    StageLoopHost(stage, drivers)
    return [stage, *stage.axis_nodes, *drivers]


def activate_stage(drivers: Sequence[DriverNode], nodes: Sequence[Node], wait_s: float = 5.0
                   ) -> None:
    """configure -> activate every axis' driver (the loop starts with the last one), after
    each has read its axis node's rate_hz; raises on the first failure."""
    from rclpy.lifecycle import TransitionCallbackReturn
    for d in drivers:
        if d.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            raise RuntimeError(f'{d.get_namespace()}/driver configure failed (see the log '
                               'above)')
    ex = EventsExecutor(context=drivers[0].context)
    for n in nodes:
        ex.add_node(n)
    spin_until(ex, lambda: all(d.rate_check.rate_hz is not None for d in drivers), wait_s,
               0.01)
    for n in nodes:
        ex.remove_node(n)
    ex.shutdown()
    for d in drivers:
        if d.trigger_activate() != TransitionCallbackReturn.SUCCESS:
            raise RuntimeError(f'{d.get_namespace()}/driver activate failed: '
                               f"{d.activation_error or 'see the log above'}")


def activate(driver: DriverNode, comp: CompensationNode | None = None, wait_s: float = 5.0
             ) -> None:
    """configure -> activate, as the launch file's lifecycle events do; raises on failure.

    With ``comp`` (nodes not yet spun by an executor) the two are spun until the driver has
    read the compensation node's rate_hz, so a rate mismatch refuses the activation.
    """
    from rclpy.lifecycle import TransitionCallbackReturn
    if driver.trigger_configure() != TransitionCallbackReturn.SUCCESS:
        raise RuntimeError('driver configure failed (see the log above)')
    if comp is not None:
        ex = EventsExecutor(context=driver.context)
        for n in (driver, comp):
            ex.add_node(n)
        spin_until(ex, lambda: driver.rate_check.rate_hz is not None,
                   wait_s, 0.01)
        for n in (driver, comp):
            ex.remove_node(n)
        ex.shutdown()
    if driver.trigger_activate() != TransitionCallbackReturn.SUCCESS:
        raise RuntimeError('driver activate failed: '
                           f"{driver.activation_error or 'see the log above'}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--params-file', action='append', default=[],
                        help='parameter YAML (repeat: later ones override); default: the '
                             'installed config/hardware.yaml')
    parser.add_argument('--stage-file', default=None,
                        help="identified coefficients on top (identify_stage's stage.yaml)")
    parser.add_argument('--namespace', default=None)
    parser.add_argument('--axes', type=parse_axes, default=None,
                        help='one stage of these axes, e.g. x,y: a driver per axis, one fast '
                             'loop (namespace /stage unless --namespace gives one)')
    parser.add_argument('--duration-s', type=float, default=0.0, help='0: until a signal')
    parser.add_argument('-p', dest='params', action='append', default=[],
                        help='extra parameter name:=value for every node (as ros2 run -p)')
    argv = sys.argv[1:] if argv is None else list(argv)
    # what a launch file's Node action appends (--ros-args -r __node:=... etc.) goes to the
    # nodes as it is
    cut = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    args = parser.parse_args(argv[:cut])
    default_discovery()
    files = existing_params_files((args.params_file or [installed_config('hardware.yaml')])
                                  + ([args.stage_file] if args.stage_file else []))
    print(f'run_hardware: parameters from {", ".join(files)}', flush=True)
    extra = argv[cut:]
    for p in args.params:
        extra += ['-p', p]
    node_args = ros_args(files, args.namespace, use_sim_time=False, extra=extra)
    t_end = time.monotonic() + args.duration_s if args.duration_s > 0 else float('inf')
    # rclpy.init gets no command line of ours: `-p backend:=fake` outside --ros-args would
    # be read by rcl as a (deprecated) global remap rule.
    if args.axes is not None:
        _run_stage(args.axes, files, args.namespace or '/stage', extra, t_end)
        return
    made: list[tuple[DriverNode, CompensationNode]] = []

    def make() -> list[Node]:
        made.append(make_hardware_nodes(node_args))
        return list(made[0])
    try:
        run_nodes(make, 'run_hardware', ['run_hardware'],
                  start=lambda _nodes: activate(*made[0]),
                  until=lambda: time.monotonic() >= t_end,
                  on_exit=lambda _nodes, stopped: write_safe_voltage_at_exit(made[0][0],
                                                                            stopped.signals))
    except RuntimeError as exc:       # configure or activate refused: the log says why
        raise SystemExit(f'run_hardware: {exc}') from None


def _run_stage(axes: Sequence[str], files: list[str], namespace: str, extra: list[str],
               t_end: float) -> None:
    node_args = ros_args(files, namespace, use_sim_time=False, extra=extra)
    n = len(axes)

    def drivers(nodes: list[Node]) -> list[DriverNode]:
        found = [d for d in nodes[-n:] if isinstance(d, DriverNode)]
        assert len(found) == n, 'make_stage_hardware_nodes puts the drivers last'
        return found

    def at_exit(nodes: list[Node], stopped: StopSignals) -> None:
        for d in drivers(nodes):
            write_safe_voltage_at_exit(d, stopped.signals)
    try:
        run_nodes(lambda: make_stage_hardware_nodes(axes, node_args, namespace), 'run_hardware',
                  ['run_hardware'], start=lambda nodes: activate_stage(drivers(nodes), nodes),
                  until=lambda: time.monotonic() >= t_end, on_exit=at_exit)
    except RuntimeError as exc:       # configure or activate refused: the log says why
        raise SystemExit(f'run_hardware: {exc}') from None


if __name__ == '__main__':
    main()
