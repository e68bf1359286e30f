"""The fast loop in a process of its own: its own GIL, no rclpy, the nodes at arm's length.

Why: in the driver's process the loop's thread shares the GIL with the executor; every
publish, callback and timer of the nodes then delays a tick (measured: 2-7 % of the ticks
missed at 10 kHz with a recorder running, against 0.05 % for the same loop alone in a
SCHED_FIFO process beside the same load). Here the loop owns a process: the driver node
hands it the configured :class:`DriverCore` and the compensation node's control loop as
snapshots (``DriverCore.snapshot``, ``ControlLoop.snapshot``: plain data, rebuilt there;
the backend as its class, construction arguments and state, the device opened there), and
gets both back the same way, in the state they reached, when the loop stops.
While it runs the nodes talk to it through:

- a shared memory mapping (``memfd``): the :class:`SampleRing` every sample goes into,
  a status block the loop refreshes every ``STATUS_EVERY`` ticks (counters, voltage,
  faults), and a doorbell count the node raises for every request it sends;
- the latest setpoint in shared memory (a flood of setpoints: the latest wins);
- a socket pair carrying requests (``call``: one of the types of ``loop_requests``, each
  carried out by its handler in the loop process's dispatch table, ``loop_server``) and
  events from the loop (faults latched, learning periods, warnings).

This module is the node's side (:class:`LoopProcess`); ``loop_server`` is the loop process,
``loop_shared`` the mapping's layout, ``loop_standins`` what the nodes hold meanwhile.

The loop process ignores SIGINT (Ctrl-C reaches the whole process group; the node stops it),
stops on SIGTERM and when its parent dies (``PR_SET_PDEATHSIG``), and in every case ramps
the DAC to the safe voltage before it closes the device and hands the state back.
"""

import math
import mmap
import os
import pickle
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from piezo_compensation.core.control_loop import ControlLoop
from piezo_stage_driver import backends
from piezo_stage_driver.driver_core import DriverCore

from .fast_loop import LATENESS_BIN_S
from .loop_load import load_figures
from .loop_requests import (
    Call,
    Failed,
    Handover,
    LearningPeriod,
    LoopEvent,
    LoopProcessError,
    Ready,
    Reply,
    Request,
    Stop,
    Stopped,
)
from .loop_shared import LOAD_STATUS, SLOT, LoopOptions, LoopStatus, Shared, read_status

__all__ = ['LoopOptions', 'LoopProcess', 'LoopProcessError']

SOCKET_BUFFER_BYTES = 4 << 20


class _Lateness:
    """``schedule.lateness`` of the loop process: p50, p99 and max of every tick's delay
    past its deadline since the start, from the shared histogram (p50 and p99 to the upper
    edge of their bin, ``LATENESS_BIN_S``; the max exact)."""

    def __init__(self, shared: Shared) -> None:
        self._shared = shared

    def percentiles(self) -> list[float]:
        counts = np.frombuffer(self._shared.lateness_hist, dtype=np.int64).copy()
        total = int(counts.sum())
        if total == 0:
            return [math.nan] * 3
        cum = np.cumsum(counts)
        edges = [(int(np.searchsorted(cum, q * total)) + 1) * LATENESS_BIN_S
                 for q in (0.5, 0.99)]
        return [*edges, self._shared.status[SLOT['lateness_max_s']]]


class _Schedule:
    """``FastLoop.schedule``'s read side for the loop process (missed, bursts, lateness).

    It holds the shared block, not the ``LoopProcess``: a reference back would make a cycle,
    and a cycle keeps the process's mapping (ring, histogram: ~5 MB at the default ring
    size, all pages touched) alive until a full garbage collection. In the hardware soak,
    whose ``loop_kill`` starts a new loop process every minute, that was 6 MB a minute of
    RSS growth."""

    def __init__(self, shared: Shared) -> None:
        self._shared = shared
        self.lateness = _Lateness(shared)

    def missed(self, now_s: float) -> int:
        return int(self._shared.status[SLOT['missed']])

    @property
    def bursts(self) -> int:
        return int(self._shared.status[SLOT['bursts']])


def reopen_in_node(core: DriverCore, died: bool) -> str:
    """A core back from the loop process (or our own copy of it, ``died``: the process
    ended without handing back): its device opened here again, and after a death its DAC
    read back, so the next ramp starts from what the DAC holds. '' or the fault it latched."""
    try:
        core.backend.open()
        if died:
            held = core.backend.read_back_voltage()
            if held is not None and held == held and core.limiter is not None:
                core.limiter.last_v = held * core.cfg.amplifier_gain
    except (backends.BackendError, OSError) as exc:
        core.latch_fault(f'device not reopened after the loop process: {exc}')
        return core.fault_reason
    return ''


class LoopProcess:
    """The node's handle on the loop process; what the driver node uses of a
    :class:`FastLoop` (``ring``, ``schedule``, ``k``, ``exceptions``, ``realtime_report``,
    ``learning_reports``, ``stop``) plus ``call`` into the core and the loop and
    ``set_setpoint``."""

    def __init__(self, core: DriverCore | Sequence[DriverCore],
                 loop: ControlLoop | Sequence[ControlLoop], opts: LoopOptions,
                 start_timeout_s: float = 30.0, axes: Sequence[str] = ()) -> None:
        """One axis: its core and control loop. A stage: one of each per axis, in the order
        of ``axes`` (the loop process then steps them all on one tick, ``FastLoop``)."""
        cores = list(core) if isinstance(core, Sequence) else [core]
        loops = list(loop) if isinstance(loop, Sequence) else [loop]
        n = len(cores)
        self.axes = tuple(axes) or tuple(f'axis{i}' for i in range(n))
        if not len(loops) == len(self.axes) == n >= 1:
            raise ValueError(f'{n} cores and {len(loops)} loops for axes {list(self.axes)}')
        try:                                     # first: a refusal leaves everything as it was
            core_states = [c.snapshot(whole_backend=n > 1) for c in cores]
        except ValueError as exc:
            raise RuntimeError(f'the loop process cannot take the device: {exc}') from None
        self.opts = opts
        self.period_s = 1.0 / opts.rate_hz
        self.learning_reports: deque[Any] = deque(maxlen=1000)   # axis 0's
        self.axis_learning_reports: list[deque[Any]] = \
            [self.learning_reports] + [deque(maxlen=1000) for _ in range(n - 1)]
        self.events: deque[LoopEvent] = deque(maxlen=1000)   # faults, warnings: for the node
        self.returned: tuple[DriverCore, ControlLoop] | None = None     # axis 0's
        self.returned_axes: list[tuple[DriverCore, ControlLoop]] | None = None
        self._stopped = False
        self._lock = threading.Lock()
        self._seq = 0
        size = Shared.nbytes(opts.ring_size, n)
        mem_fd = os.memfd_create('piezo-fast-loop')
        os.ftruncate(mem_fd, size)
        self._mem = mmap.mmap(mem_fd, size)
        self._shared = Shared(self._mem, opts.ring_size, n)
        self.ring = self._shared.ring
        self.rings = self._shared.rings
        self.schedule = _Schedule(self._shared)
        ours, theirs = socket.socketpair()
        for sock in (ours, theirs):   # room for large requests and bursts of events
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER_BYTES)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER_BYTES)
        self._conn = Connection(ours.detach())
        for c in cores:
            c.backend.close()                        # handed over: the loop process opens it
        try:
            self.proc = subprocess.Popen(
                [sys.executable, '-m', 'piezo_runtime.loop_server', str(theirs.fileno()),
                 str(mem_fd), str(os.getpid())], pass_fds=(theirs.fileno(), mem_fd))
        except OSError as exc:
            self._conn.close()
            raise RuntimeError(f'the loop process could not be started: {exc}') from None
        finally:
            theirs.close()
            os.close(mem_fd)
        try:
            self._conn.send(Handover(tuple(core_states), tuple(lp.snapshot() for lp in loops),
                                     opts, self.axes))
            reply = self._wait(lambda m: isinstance(m, (Ready, Failed)), start_timeout_s)
        except (OSError, EOFError, TimeoutError, pickle.PicklingError, AttributeError,
                TypeError) as exc:           # the last three: a state that does not pickle
            self._abandon()
            raise RuntimeError(f'the loop process did not start: {exc!r}') from None
        if isinstance(reply, Failed):
            self._abandon()
            raise RuntimeError(reply.reason)
        self.realtime_report: list[str] = list(reply.realtime_report)

    # ------------------------------------------------------------ reading
    def status(self, name: str, axis: int = 0) -> float:
        return self._shared.statuses[axis][SLOT[name]]

    def read_status(self, axis: int = 0) -> LoopStatus:
        """Axis ``axis``'s status block's own fields, typed (the counters:
        ``status('driver.<f>')``)."""
        return read_status(self._shared.statuses[axis])

    @property
    def k(self) -> int:
        return int(self.status('k'))

    @property
    def exceptions(self) -> int:
        return int(self.status('exceptions'))

    @property
    def running(self) -> bool:
        return not self._stopped and self.proc.poll() is None

    @property
    def stopped(self) -> bool:
        """``stop`` was called (the node ended it; an exit without it is unexpected)."""
        return self._stopped

    def missed(self, now_s: float) -> int:
        return self.schedule.missed(now_s)

    def load_figures(self) -> dict[str, float]:
        return dict(load_figures(*(self.status(name) for name in LOAD_STATUS)),
                    overruns=int(self.status('overruns')))

    def wait_quiet(self, budget_s: float) -> None:
        """Nothing to wait for: the loop has a GIL of its own."""

    def poll_events(self) -> list[LoopEvent]:
        """Events the loop process sent since the last call (learning reports go to
        ``learning_reports``); never blocks."""
        with self._lock:
            try:
                while self._conn.poll(0):
                    self._dispatch(self._conn.recv())
            except (OSError, EOFError):
                pass
        out = list(self.events)
        self.events.clear()
        return out

    # ------------------------------------------------------------ requests
    def call(self, request: Request, timeout_s: float = 2.0) -> Any:
        """Carry ``request`` out in the loop process, at a tick boundary, and return its
        answer (``loop_requests`` says what each type answers); its exception is raised
        here, and a type the loop process does not handle is refused (LoopProcessError)."""
        name = type(request).__name__
        with self._lock:
            try:
                seq = self._send_request(request)
                reply = self._wait(lambda m: isinstance(m, Reply) and m.seq == seq, timeout_s)
            except (OSError, EOFError, TimeoutError) as exc:
                raise LoopProcessError(f'{name}: {exc}') from None
        if not reply.ok:
            raise reply.value
        return reply.value

    def set_setpoint(self, position_m: float, age_s: float, axis: int = 0) -> None:
        """The latest setpoint of ``axis`` for the loop's next tick: a write to shared
        memory, never a message, so a flood of setpoints costs the loop one check a tick
        (latest wins)."""
        sp = self._shared.setpoints[axis]
        sp[1], sp[2] = position_m, age_s
        sp[0] = sp[0] + 1.0               # last: the loop reads the pair once it changes

    def set_stage_setpoint(self, positions_m: Sequence[float]) -> None:
        """Every axis' position for one tick (a stage: ``StageLoop.set_setpoint_vector``
        there; a refusal comes back as a ``LoopWarning``), through a seqlock: the loop never
        takes half of one vector and half of the next; the latest wins."""
        self._shared.stage_setpoint.write(positions_m)

    def stop(self, timeout_s: float = 10.0) -> tuple[DriverCore, ControlLoop] | None:
        """Stop the loop (it ramps to the safe voltage), wait for the state it hands back
        (core with the device closed, control loop); None if the process died without."""
        if self._stopped:
            return self.returned
        with self._lock:
            try:
                self._send_request(Stop())
            except OSError:
                pass                  # it ended already (SIGTERM): what it sent is buffered
            try:
                if self.returned is None:      # not already read by poll_events
                    msg = self._wait(lambda m: isinstance(m, Stopped), timeout_s)
                    self._take_back(msg)
            except (OSError, EOFError, TimeoutError):
                self.returned = None
            self._stopped = True
            self._abandon(timeout_s)
        return self.returned

    # ------------------------------------------------------------ plumbing
    def _send_request(self, request: Request) -> int:
        # pickled apart from its envelope: the loop process reads the sequence number even
        # when it cannot unpickle the request, and refuses it under that number
        self._seq += 1
        msg = Call(self._seq, pickle.dumps(request))
        # the doorbell first: a message larger than the socket buffer (a trajectory of
        # samples) is only sent while the loop process reads it
        self._shared.doorbell[0] += 1
        self._conn.send(msg)
        return self._seq

    def _wait(self, match: Any, timeout_s: float) -> Any:
        t_end = time.monotonic() + timeout_s
        while True:
            left = t_end - time.monotonic()
            if left <= 0 or not self._conn.poll(left):
                if self.proc.poll() is not None:
                    raise EOFError(f'the loop process exited ({self.proc.returncode})')
                raise TimeoutError(f'no answer from the loop process in {timeout_s:g} s')
            msg = self._conn.recv()
            if match(msg):
                return msg
            self._dispatch(msg)

    def _dispatch(self, msg: object) -> None:
        if isinstance(msg, LearningPeriod):
            self.axis_learning_reports[msg.axis].append(msg.report)
        elif isinstance(msg, LoopEvent):
            self.events.append(msg)
        elif isinstance(msg, Stopped):
            self._take_back(msg)

    def _take_back(self, msg: Stopped) -> None:
        """The core and the control loop rebuilt from the snapshots the loop process left
        (state as a value: the next samples are those it would have stepped; the device
        closed, for the node to open)."""
        self.returned_axes = [(DriverCore.from_snapshot(c), ControlLoop.from_snapshot(lp))
                              for c, lp in zip(msg.cores, msg.loops)]
        self.returned = self.returned_axes[0]

    def _abandon(self, timeout_s: float = 5.0) -> None:
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._conn.close()
