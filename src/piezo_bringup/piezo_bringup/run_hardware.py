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
"""

import argparse
import sys
import time

from piezo_common.ros.runner import run_nodes, spin_until
from rclpy.experimental import EventsExecutor

from piezo_compensation.compensation_node import CompensationNode
from piezo_runtime.host import FastLoopHost
from piezo_stage_driver.driver_node import DriverNode, write_safe_voltage_at_exit

from .discovery import default_discovery
from .run_graph import existing_params_files, installed_config, ros_args


def make_hardware_nodes(args, backend_factory=None, context=None):
    """Driver + compensation; with ``fast_loop.enabled`` (both nodes) the driver's fast loop
    steps the compensation node's control loop directly, in this process."""
    kw = {} if context is None else {'context': context}
    driver = DriverNode(backend_factory=backend_factory, cli_args=args, **kw)
    comp = CompensationNode(cli_args=args, **kw)
    if driver.fast_mode != comp.external:
        raise RuntimeError('set fast_loop.enabled the same for the driver and the compensation '
                           f'node (driver {driver.fast_mode}, compensation {comp.external})')
    if driver.fast_mode:
        driver.attach_runtime(FastLoopHost(driver, comp.loop, comp.publish_learning_report,
                                           comp.use_loop, comp))
    return driver, comp


def activate(driver, comp=None, wait_s=5.0):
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
    try:
        run_nodes(lambda: list(make_hardware_nodes(node_args)), 'run_hardware', ['run_hardware'],
                  start=lambda nodes: activate(nodes[0], nodes[1]),
                  until=lambda: time.monotonic() >= t_end,
                  on_exit=lambda nodes, stopped: write_safe_voltage_at_exit(nodes[0],
                                                                           stopped.signals))
    except RuntimeError as exc:       # configure or activate refused: the log says why
        raise SystemExit(f'run_hardware: {exc}') from None


if __name__ == '__main__':
    main()
