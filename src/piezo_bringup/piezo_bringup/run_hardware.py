"""In-process runner for hardware: driver + compensation on one EventsExecutor.

The same graph as ``launch/hardware.launch.py`` for machines without ``ros2 launch``: reads the
parameter YAML, brings the driver through configure -> activate, spins until SIGINT/SIGTERM or
``--duration-s``, then writes the safe voltage by a direct backend call and exits. The
compensation node steps once per displacement sample (the driver is the clock), so there is
one command per ADC sample and no beat between two timers.

    ros2 run piezo_bringup run_hardware --params-file config/hardware.yaml
    ros2 run piezo_bringup run_hardware --params-file config/hardware.yaml \\
        -p backend:=fake --duration-s 10      # dry run without hardware
"""

import argparse
import signal
import time

import rclpy
from rclpy.experimental import EventsExecutor
from rclpy.signals import SignalHandlerOptions

from piezo_compensation.compensation_node import CompensationNode
from piezo_compensation.ros_common import exit_on_invalid_parameters
from piezo_stage_driver.driver_node import DriverNode

from .run_graph import default_discovery, ros_args


def make_hardware_nodes(args, backend_factory=None, context=None):
    kw = {} if context is None else {'context': context}
    driver = DriverNode(backend_factory=backend_factory, cli_args=args, **kw)
    comp = CompensationNode(cli_args=args, **kw)
    return driver, comp


def activate(driver):
    """configure -> activate, as the launch file's lifecycle events do; raises on failure."""
    from rclpy.lifecycle import TransitionCallbackReturn
    if driver.trigger_configure() != TransitionCallbackReturn.SUCCESS:
        raise RuntimeError('driver configure failed (see the log above)')
    if driver.trigger_activate() != TransitionCallbackReturn.SUCCESS:
        raise RuntimeError('driver activate failed (see the log above)')


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--params-file', action='append', default=[])
    parser.add_argument('--namespace', default=None)
    parser.add_argument('--duration-s', type=float, default=0.0, help='0: until a signal')
    parser.add_argument('-p', dest='params', action='append', default=[],
                        help='extra parameter name:=value for every node (as ros2 run -p)')
    args = parser.parse_args(argv)
    default_discovery()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    stop = []
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda signum, _f: stop.append(signum))
    extra = []
    for p in args.params:
        extra += ['-p', p]
    try:
        driver, comp = make_hardware_nodes(ros_args(args.params_file, args.namespace,
                                                    use_sim_time=False, extra=extra))
    except ValueError as exc:
        exit_on_invalid_parameters('run_hardware', exc)
    ex = EventsExecutor()
    ex.add_node(driver)
    ex.add_node(comp)
    t_end = time.monotonic() + args.duration_s if args.duration_s > 0 else float('inf')
    try:
        activate(driver)
        while rclpy.ok() and not stop and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
    finally:
        if driver.core is not None:
            driver.core.safe_exit()
            driver.get_logger().info(f'safe voltage {driver.core.voltage_v:.3f} V written, '
                                     f'{driver.core.n.samples} samples, '
                                     f'{driver.core.n.faults} faults')
        ex.remove_node(driver)
        ex.remove_node(comp)
        ex.shutdown()
        driver.destroy_node()
        comp.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == '__main__':
    main()
