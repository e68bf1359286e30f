"""The stage soak's hardware default: a two-axis stage as ``run_hardware --axes x,y`` runs it
with hardware.yaml, for ``soak_stage --runtime loop_process``.

What runs in this process: one lifecycle driver per axis on the channels of the simulated
coupled stage, the stage node and its axis nodes, spun on an executor in a thread of their
own, and the stage's one loop process (``piezo_runtime.stage_host``) stepping both axes on
one tick. The soak reaches it as it reaches the wall-clock stage (``ThreadStage``, in
``soak_stage``): the stage setpoint through the stage node's runner, faults injected in the
loop process between two ticks (``InjectBackendFaults`` of one axis), one reset through
the other axis' controller stand-in, the invariants read from the loop process' rings.
Its own DDS domain: the soak's nodes must not meet a stage running on this machine.
"""

import os
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, cast

import rclpy
from rclpy.executors import SingleThreadedExecutor

from piezo_compensation.core.stage_loop import StageRun, setpoint_vector
from piezo_runtime.loop_requests import BackendFaultsLeft, InjectBackendFaults

from .run_graph import installed_config, ros_args
from .run_hardware import SimStageBackends, activate_stage, make_stage_hardware_nodes

NAMESPACE = '/soakstage'
START_S = 20.0


class LoopProcessStage:
    """The soak's view of the hardware stage (module docstring); ``axes``, ``rate``,
    ``rings``, ``limits`` as ``ThreadStage`` has them."""

    def __init__(self, axes: tuple[str, ...] = ('x', 'y')) -> None:
        os.environ.setdefault('ROS_DOMAIN_ID', '79')   # soak.py has 78
        self.axes = axes
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        args = ros_args([installed_config('hardware.yaml')], NAMESPACE, use_sim_time=False,
                        extra=['-p', 'backend:=sim'])
        self.nodes = make_stage_hardware_nodes(list(axes), args, NAMESPACE,
                                               SimStageBackends(list(axes)), context=self.ctx)
        # the stage node and the drivers (make_stage_hardware_nodes: first and last)
        self.stage_node: Any = cast(Any, self.nodes[0])
        self.drivers: list[Any] = cast(list[Any], self.nodes[-len(axes):])
        activate_stage(self.drivers, self.nodes)
        self.host = self.stage_node.runner
        self.ex = SingleThreadedExecutor(context=self.ctx)
        for n in self.nodes:
            self.ex.add_node(n)
        self._stop = threading.Event()
        self._spin = threading.Thread(target=self._spin_nodes, daemon=True)
        self._spin.start()
        deadline = time.monotonic() + START_S
        while not self.host.running:
            if time.monotonic() > deadline:
                raise RuntimeError(f'the stage loop process did not start in {START_S:g} s')
            time.sleep(0.05)
        self.proc = self.host.proc
        if self.proc is None:
            raise RuntimeError('the stage loop runs in a thread: hardware.yaml asks for its '
                               'loop process (fast_loop.process)')
        self.rings = self.proc.rings
        self.rate = self.stage_node.rate_hz
        self.limits = self.stage_node.stage.loops[0].settings.chain.limits
        self._k0 = self.proc.k

    def _spin_nodes(self) -> None:
        while not self._stop.is_set():
            self.ex.spin_once(timeout_sec=0.05)

    # ------------------------------------------------------------ what the soak asks
    def set_setpoints(self, positions_m: Mapping[str, float]) -> str:
        vector, why = setpoint_vector(self.axes, positions_m)
        if not why:
            self.host.set_setpoint_vector(vector)
        return why

    def inject(self, i: int, **kind: Any) -> None:
        self.proc.call(InjectBackendFaults(**kind, axis=i))

    def injected_left(self, i: int) -> tuple[int, int]:
        return tuple(self.proc.call(BackendFaultsLeft(axis=i)))

    def faults(self) -> list[bool]:
        return [d.core.fault for d in self.drivers]

    def voltages(self) -> list[float]:
        return [d.core.voltage_v for d in self.drivers]

    def safe_voltages(self) -> list[float]:
        return [d.core.cfg.safe_voltage_v for d in self.drivers]

    def loop_fault(self, i: int) -> bool:
        return bool(self.stage_node.axis_nodes[i].loop.fault)

    def loop_fault_reason(self, i: int) -> str:
        return str(self.stage_node.axis_nodes[i].loop.fault_reason)

    def driver_fault_reason(self, i: int) -> str:
        return str(self.drivers[i].core.fault_reason)

    def reset_through(self, i: int) -> None:
        """Axis ``i``'s controller reset (any owner's reset is the stage's)."""
        self.stage_node.axis_nodes[i].loop.reset_fault()

    def run_stage(self, run: StageRun, wait: Callable[[Callable[[], bool], float], bool]
                  ) -> None:
        """``run`` prepared against the axis nodes' settings, started on every axis."""
        prepared, lead = self.stage_node.planner().prepare(run)
        first = self.host.start_prepared(run, prepared, lead)
        n = len(next(iter(run.tables.values())))
        wait(lambda: min(r.written for r in self.rings) > first + n, n / self.rate + 5.0)

    def timing(self) -> dict[str, float]:
        k, missed = self.proc.k - self._k0, self.proc.missed(0.0)
        return {'missed_pct': 100.0 * missed / max(1, k + missed)}

    def loop_rss_pid(self) -> int:
        return int(self.proc.proc.pid)

    def close(self) -> None:
        """Every driver deactivated (the loop process ramps every axis to its safe voltage
        and hands back), then the nodes and the context."""
        from piezo_stage_driver.driver_node import write_safe_voltage_at_exit
        self._stop.set()                     # the executor's thread first: one caller a time
        self._spin.join(5.0)
        try:
            for d in self.drivers:
                write_safe_voltage_at_exit(d, [])
        finally:
            for n in self.nodes:
                n.destroy_node()
            self.ex.shutdown()
            self.ctx.try_shutdown()
