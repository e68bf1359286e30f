"""One way to run nodes, for every executable: init, our own signal handlers, spin, stop.

Why our own handlers: with rclpy's, SIGINT/SIGTERM shut the context down before user code
runs, under a running callback whose next publish then fails with a traceback, and the
driver could no longer write its safe voltage. Here a signal only sets a flag; the spin
loop returns between callbacks (it waits with a finite timeout, so Python gets to run the
handler) and the caller shuts down in order.

Why a ``spin_once`` loop on ``EventsExecutor``: in rclpy 7.1.6 its ``spin()`` never fired
timer callbacks and kept a core busy, and did not stop on signals; ``spin_once`` with a
timeout works (timers fire, idle CPU ~2 %).
"""

import ctypes
import os
import signal
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from typing import NoReturn, TypeVar

import rclpy
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

N = TypeVar('N', bound=Node)


class StopSignals:
    """``stopped()``: a stop signal came; ``signals``: their numbers, in order."""

    def __init__(self) -> None:
        self.signals: list[int] = []

    def __call__(self) -> bool:
        return bool(self.signals)


def init_with_stop_signals(args: Sequence[str] | None = None) -> StopSignals:
    """``rclpy.init(args)`` with SIGINT/SIGTERM handlers that only set a flag.

    Returns ``stopped``: ``stopped()`` once a signal came, ``stopped.signals`` their numbers.
    """
    rclpy.init(args=None if args is None else list(args),
               signal_handler_options=SignalHandlerOptions.NO)
    stopped = StopSignals()

    def on_signal(signum: int, _frame: object) -> None:
        stopped.signals.append(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    return stopped


def spin_until(executor: Executor, predicate: Callable[[], bool], timeout_s: float,
               step_s: float = 0.05) -> bool:
    """Spin ``executor`` until ``predicate()`` (True) or ``timeout_s`` passes (False)."""
    t_end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() >= t_end:
            return False
        executor.spin_once(timeout_sec=step_s)
    return True


def spin_for(executor: Executor, seconds: float, step_s: float = 0.05) -> None:
    """Spin ``executor`` for ``seconds`` of wall clock."""
    spin_until(executor, lambda: False, seconds, step_s)


def spin(nodes: Iterable[Node], until: Callable[[], bool] | None = None,
         timeout_s: float = 0.05) -> None:
    """Spin ``nodes`` on one EventsExecutor until ``until()`` or the context ends."""
    nodes = list(nodes)
    ex = EventsExecutor()
    for n in nodes:
        ex.add_node(n)
    try:
        while rclpy.ok() and (until is None or not until()):
            ex.spin_once(timeout_sec=timeout_s)
    except ExternalShutdownException:
        pass
    finally:
        for n in nodes:
            ex.remove_node(n)
        ex.shutdown()


PR_SET_PDEATHSIG = 1        # linux/prctl.h


def stop_with_parent() -> None:
    """Ask the kernel for a SIGTERM when the process that started this one ends.

    Why: ``ros2 run`` and ``ros2 launch`` start the executable as a child. Killed themselves
    (``kill`` on ``ros2 run``'s pid, ``ros2 launch`` ended by SIGTERM: measured, it dies at
    once without passing anything on), they left the stage running as an orphan: a driver
    still holding the DAC, a simulator a later run collided with. The SIGTERM goes through the
    ordinary stop (the driver ramps to and writes its safe voltage). Linux only; elsewhere a
    no-op.
    """
    if not sys.platform.startswith('linux'):
        return
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:          # it ended before the request took effect
        os.kill(os.getpid(), signal.SIGTERM)


def exit_on_invalid_parameters(logger_name: str, exc: Exception) -> NoReturn:
    """One FATAL line and exit code 2 for a start-up parameter set a node refused."""
    rclpy.logging.get_logger(logger_name).fatal(f'invalid parameters: {exc}')
    rclpy.try_shutdown()
    raise SystemExit(2) from None


def run_nodes(make: Callable[[], list[Node]], name: str, args: Sequence[str] | None = None,
              start: Callable[[list[Node]], None] | None = None,
              until: Callable[[], bool] | None = None,
              on_exit: Callable[[list[Node], StopSignals], None] | None = None) -> None:
    """``main()`` of every executable: init with stop signals, ``make()`` the nodes (an
    invalid start-up parameter set ends in one FATAL line and exit code 2, not a
    traceback), ``start`` them, spin until a signal, the end of the process that started
    this one (``stop_with_parent``) or ``until()``, then ``on_exit`` (the driver writes its
    safe voltage there, by a direct hardware call) and clean up."""
    stopped = init_with_stop_signals(args)
    stop_with_parent()
    try:
        nodes = make()
    except ValueError as exc:
        exit_on_invalid_parameters(name, exc)
    try:
        if start is not None:
            start(nodes)
        spin(nodes, until=lambda: stopped() or (until is not None and until()))
    finally:
        if on_exit is not None:
            on_exit(nodes, stopped)
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown()


def run_node(node_class: Callable[[], N], name: str,
             args: Sequence[str] | None = None) -> None:
    """``main()`` of a plain node."""
    run_nodes(lambda: [node_class()], name, args)
