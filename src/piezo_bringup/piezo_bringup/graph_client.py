"""A client of a running stage graph: parameters, trajectory runs, a bag per run, the tools.

Used by the main job (which also hosts the sim and compensation nodes in its own executor)
and by ``identify_stage`` (which attaches to whatever graph is running: a simulated stage, or
a driver on real hardware, under any namespace). Everything goes through the compensation
node's standard parameter services and its ``~/start_trajectory`` service, as a user's script
would do it; ``controller_state`` of each run is recorded to rosbag2/MCAP and read back.
"""

import contextlib
import importlib
import io
import json
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import rclpy
from piezo_common.flags import FAULT
from piezo_common.ros.qos import BATCH_QOS
from piezo_common.ros.runner import spin_until
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParametersAtomically
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.serialization import deserialize_message

from piezo_compensation.tools.bag_io import read_controller_state
from piezo_interfaces.msg import ControllerStateBatch
from piezo_interfaces.srv import StartTrajectory

from .recorder import BagRecorder
from .stage_health import FaultWatch, StageFaultError

RETRY_EVERY_S = 2.0       # an idempotent request unanswered this long is sent again


def parameter_value(v: Any) -> ParameterValue:
    """A Python value (bool, float, int, list of floats) as an rcl_interfaces ParameterValue."""
    if isinstance(v, bool):
        return ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=v)
    if isinstance(v, (list, tuple)):
        return ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                              double_array_value=[float(x) for x in v])
    return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(v))


def python_value(pv: ParameterValue) -> Any:
    """The inverse of ``parameter_value`` for the types the compensation node declares."""
    t = pv.type
    if t == ParameterType.PARAMETER_BOOL:
        return pv.bool_value
    if t == ParameterType.PARAMETER_DOUBLE:
        return pv.double_value
    if t == ParameterType.PARAMETER_INTEGER:
        return pv.integer_value
    if t == ParameterType.PARAMETER_DOUBLE_ARRAY:
        return list(pv.double_array_value)
    if t == ParameterType.PARAMETER_STRING:
        return pv.string_value
    raise ValueError(f'parameter type {t} is not used by the compensation node')


class GraphClient:
    """Drives ``<namespace>/compensation`` and records its ``controller_state`` per run.

    ``local_nodes`` are spun by this client's executor too (the main job's in-process graph);
    without them the client only talks to nodes elsewhere on the graph.
    """

    def __init__(self, out_dir: str, namespace: str = '', node_name: str = 'experimenter',
                 local_nodes: Sequence[Node] = (), cli_args: list[str] | None = None,
                 service_timeout_s: float = 20.0,
                 stopped: Callable[[], bool] | None = None) -> None:
        self.out = out_dir
        # ``stopped()`` (a signal flag) ends a wait with KeyboardInterrupt, once, between two
        # spins: raised by the signal handler itself it could land inside rclpy's C code
        # while that calls back into Python (a message's __init__ during deserialisation),
        # which turns it into a TypeError and loses the clean stop.
        self._stopped = stopped
        self._interrupt_raised = False
        os.makedirs(os.path.join(out_dir, 'bags'), exist_ok=True)
        os.makedirs(os.path.join(out_dir, 'params'), exist_ok=True)
        ns = namespace.rstrip('/')
        if ns and not ns.startswith('/'):
            ns = '/' + ns
        self.namespace = ns
        self.node = rclpy.create_node(node_name, namespace=ns or None, cli_args=cli_args)
        self.local_nodes = list(local_nodes)
        self.ex = EventsExecutor()
        for n in self.local_nodes + [self.node]:
            self.ex.add_node(n)
        self.service_timeout_s = service_timeout_s
        # Every message's (sample_index, run_id) tells when a run's last sample has gone by
        # (a count alone cannot: on another process the answer of start_trajectory can arrive
        # after hundreds of the run's samples).
        self._last_k_of_run: dict[int, int] = {}
        # the first sample of a run that carried the fault flag (run_id -> sample index), and
        # the flag of the latest sample seen: a tool stops at a fault, with its reason
        self._fault_k_of_run: dict[int, int] = {}
        self.latest_faulted = False
        self.faults = FaultWatch(self.node, ns)
        # controller_state in batches: every sample, ~100 messages a second whether the
        # compensation node steps on messages (it publishes them) or a driver's fast loop
        # steps it (the driver does). The per-sample topic's 1000-sample history lost samples
        # to a recorder descheduled for 50 ms; 1000 batches last 10 s.
        self.rec = BagRecorder(self.node, [
            ('controller_state_batch', ControllerStateBatch,
             'piezo_interfaces/msg/ControllerStateBatch')], BATCH_QOS, peek=self._track)
        comp = f'{ns}/compensation'
        self.start_cli = self.node.create_client(StartTrajectory, f'{comp}/start_trajectory')
        self.param_cli = self.node.create_client(SetParametersAtomically,
                                                 f'{comp}/set_parameters_atomically')
        self.get_cli = self.node.create_client(GetParameters, f'{comp}/get_parameters')
        self.experiments: dict[str, dict[str, Any]] = {}
        self.total_steps = 0
        self.wall_in_loop = 0.0
        self.rate_hz: float | None = None          # the compensation's (connect)

    def _track(self, topic: str, raw: bytes) -> None:
        b = deserialize_message(raw, ControllerStateBatch)     # ~100 a second: affordable
        last = self._last_k_of_run
        for j, run_id in enumerate(b.run_id):
            last[run_id] = b.first_sample_index + j
        flags = b.flags
        if len(flags):
            self.latest_faulted = bool(flags[-1] & FAULT)
            if any(f & FAULT for f in flags):
                for j, (run_id, f) in enumerate(zip(b.run_id, flags)):
                    if f & FAULT:
                        self._fault_k_of_run.setdefault(run_id, b.first_sample_index + j)

    def _stage_fault(self, where: str) -> StageFaultError:
        """The fault as an exception, once its reason is on /diagnostics (1 Hz) or 3 s."""
        self._spin(lambda: self.faults.faulted, 3.0)
        return self.faults.error(where)

    def check_healthy(self) -> None:
        """Raise StageFaultError if the stage reports a latched fault."""
        self._spin(lambda: self.faults.reports > 0, 1.5)
        if self.faults.faulted:
            raise self.faults.error()

    def spin_until(self, pred: Callable[[], bool], timeout_s: float = 60.0,
                   what: str = 'the graph did not answer in time') -> None:
        if not self._spin(pred, timeout_s):
            raise TimeoutError(what)

    def _spin(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        return spin_until(self.ex, lambda: self._check_stop() or pred(), timeout_s)

    def _check_stop(self) -> bool:
        if self._stopped is not None and not self._interrupt_raised and self._stopped():
            self._interrupt_raised = True      # the clean-up after it spins on
            raise KeyboardInterrupt('stop signal')
        return False

    def call(self, cli: Any, req: Any, idempotent: bool = False) -> Any:
        """``req`` on ``cli``, its answer. ``idempotent``: sent again every
        ``RETRY_EVERY_S`` until answered. Why: a client made just now can see the service
        before the server has matched its reply reader (a DDS race on a loaded machine), and
        that first answer is lost; the clean-up after a signal makes its stop client then."""
        self.spin_until(cli.service_is_ready, self.service_timeout_s,
                        f'service {cli.srv_name} not available: is the compensation node '
                        f'running under namespace {self.namespace or "/"}?')
        t_end = time.monotonic() + self.service_timeout_s
        while True:
            fut = cli.call_async(req)
            left = t_end - time.monotonic()
            wait = min(RETRY_EVERY_S, left) if idempotent else left
            if self._spin(fut.done, max(wait, 0.0)):
                return fut.result()
            cli.remove_pending_request(fut)
            if time.monotonic() >= t_end:
                raise TimeoutError(f'no answer from {cli.srv_name}')

    def get_params(self, names: Sequence[str]) -> dict[str, Any]:
        """Current values of the compensation node's parameters, by name."""
        res = self.call(self.get_cli, GetParameters.Request(names=list(names)))
        out = {}
        for name, pv in zip(names, res.values):
            if pv.type == ParameterType.PARAMETER_NOT_SET:
                raise KeyError(f'the compensation node has no parameter {name!r}')
            out[name] = python_value(pv)
        return out

    def connect(self) -> float:
        """Wait for the compensation node and read the rate it runs at."""
        rate = self.rate_hz = float(self.get_params(['rate_hz'])['rate_hz'])
        return rate

    def set_params(self, values: Mapping[str, Any]) -> None:
        """All of ``values`` in one atomic update; raises with the node's reason if refused.
        Sent again if unanswered (setting the same values twice is the same)."""
        ps = [Parameter(name=k, value=parameter_value(v)) for k, v in values.items()]
        res = self.call(self.param_cli, SetParametersAtomically.Request(parameters=ps),
                        idempotent=True).result
        if not res.successful:
            raise RuntimeError(f'parameter update refused: {res.reason}')

    def run(self, name: str, params: Mapping[str, Any], n_skip_s: float = 0.0,
            **traj: Any) -> dict[str, np.ndarray]:
        """Run one trajectory with ``params`` set, recording it to bags/<name>.

        Returns the run's columns of ``controller_state`` with ``t`` [s] from the run start
        (from its batches).
        Raises if the bag holds fewer samples of the run than it has (nothing lost silently).
        """
        rate = self.rate_hz if self.rate_hz is not None else self.connect()
        if params:
            self.set_params(params)
        bag = os.path.join(self.out, 'bags', name)
        if os.path.exists(bag):
            shutil.rmtree(bag)
        self.check_healthy()
        self.rec.start(bag)
        self._last_k_of_run.clear()
        self._fault_k_of_run.clear()
        t0 = time.monotonic()
        resp = self.call(self.start_cli, StartTrajectory.Request(**traj))
        if not resp.success:
            self.rec.stop()
            raise RuntimeError(f'{name}: {resp.message}')
        n = int(resp.n_samples)
        last_k = resp.start_sample_index + n - 1
        run_id = resp.run_id
        self.spin_until(lambda: self._last_k_of_run.get(run_id, -1) >= last_k
                        or run_id in self._fault_k_of_run,
                        600.0 + 3.0 * n / rate, f'{name}: controller_state stopped arriving')
        if run_id in self._fault_k_of_run:
            self.rec.stop()
            k = self._fault_k_of_run[run_id] - resp.start_sample_index
            raise self._stage_fault(f'{name}: at {k / rate:.3f} s into the run, ')
        self.wall_in_loop += time.monotonic() - t0
        counts = self.rec.stop()
        self.total_steps += n
        s = read_controller_state(bag)
        sel = s['run_id'] == resp.run_id
        if int(sel.sum()) < n:
            raise RuntimeError(f"{name}: the bag holds {int(sel.sum())} of the run's {n} "
                               f'samples (controller_state lost on the way)')
        data = {k: v[sel] for k, v in s.items()}
        data['t'] = (data['sample_index'] - resp.start_sample_index) / rate
        self.experiments[name] = {'bag': f'bags/{name}', 'window_s': [n_skip_s, n / rate],
                                  'run_id': int(resp.run_id),
                                  'messages': {t: n for t, n in counts.items() if n},
                                  'samples_in_run': int(sel.sum())}
        return data

    def tool(self, exe: str, *args: str) -> Any:
        """Run one of piezo_compensation's tools on the command line a user would give it
        (its ``main(argv)``, what ``python -m piezo_compensation.tools.<exe>`` runs) and
        parse its --json. In this process, not a child: a child paid 2-4 s importing
        python-control (and matplotlib with it) on every call, six calls of an
        identification; the tools keep no state between calls and read and write files."""
        module = importlib.import_module(f'piezo_compensation.tools.{exe}')
        out, err = io.StringIO(), io.StringIO()
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                module.main([*args, '--json'])
        except SystemExit as exc:           # argparse and the tools' sys.exit(reason)
            if exc.code not in (None, 0):
                reason = exc.code if isinstance(exc.code, str) else \
                    err.getvalue().strip() or out.getvalue().strip()
                raise RuntimeError(f'{exe} failed: {reason}') from None
        return json.loads(out.getvalue())

    def close(self) -> None:
        self.rec.stop()
        for n in self.local_nodes + [self.node]:
            self.ex.remove_node(n)
            n.destroy_node()
