"""A fast loop in a thread of this process, and work done between two of its ticks.

Why: a stage's scan must be queued on every axis between the same two ticks (so every axis
starts on one sample index), and a stage setpoint set on every axis between two ticks (so no
tick sees half of it). The loop process does this at its tick boundary for the requests of
its node (``loop_server``); this is the same for a loop in a thread of the caller's process
(``stage_host``, ``piezo_bringup.stage_wall_clock``):

- ``call(fn)`` runs ``fn`` in the loop's thread once a tick leaves ``CALL_BUDGET_S`` to
  spare, and returns its value (or raises its exception) in the caller's thread;
- ``post(fn)`` leaves ``fn`` for the next such boundary and returns at once; a post not yet
  run is replaced by the next one (a flood of setpoints: the latest wins, as a topic of
  depth 1), and what it raised is kept in ``post_error``, never raised in the loop.
"""

import sys
import threading
from collections import deque
from collections.abc import Callable
from typing import Any

from .fast_loop import FastLoop, request_realtime

CALL_BUDGET_S = 25e-6             # a call runs only with this much left in a period
CALL_TIMEOUT_S = 10.0
CALIBRATION_TIMEOUT_S = 5.0


class LoopThreadError(RuntimeError):
    """The loop refused its rate, is not running, or did not take a call in time."""


class LoopThread:
    """``fast`` run in a thread named ``name`` from construction until ``stop``; raises
    :class:`LoopThreadError` if the loop refuses its rate (``FastLoop.enforce_fit``)."""

    def __init__(self, fast: FastLoop, priority: int = 0, lock_memory: bool = False,
                 name: str = 'piezo-stage-loop') -> None:
        self.fast = fast
        self.priority, self.lock_memory = priority, lock_memory
        self.post_error = ''              # the last exception a posted function raised
        self._calls: deque[tuple[Callable[[], Any], threading.Event, list[Any]]] = deque()
        self._posted: Callable[[], Any] | None = None
        self._ready = threading.Event()
        self._refusal = ''
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        # the GIL back from this thread within tens of microseconds (as FastLoop.start)
        self._old_switch = sys.getswitchinterval()
        sys.setswitchinterval(fast.gil_switch_interval_s)
        self._thread.start()
        if not self._ready.wait(CALIBRATION_TIMEOUT_S) or self._refusal:
            self.stop()
            raise LoopThreadError(self._refusal or 'the loop did not calibrate in '
                                  f'{CALIBRATION_TIMEOUT_S:g} s')

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # ------------------------------------------------------------ the loop's thread
    def _run(self) -> None:
        def calibrated(refusal: str) -> None:
            self._refusal = refusal
            self._ready.set()
        # 1 ns timer slack (the default 50 us makes every sleep overshoot), SCHED_FIFO and
        # locked memory where asked and granted: what was granted is in realtime_report
        self.fast.realtime_report = request_realtime(self.priority, self.lock_memory)
        self.fast.run_here(on_idle=self._idle, on_calibrated=calibrated)

    def _idle(self, budget_s: float) -> None:
        if budget_s <= CALL_BUDGET_S:
            return
        posted = self._posted
        if posted is not None:
            self._posted = None
            try:
                posted()
            except Exception as exc:  # noqa: BLE001 - kept for the poster, the loop goes on
                self.post_error = repr(exc)
        elif self._calls:
            fn, done, box = self._calls.popleft()
            try:
                box.append((True, fn()))
            except Exception as exc:  # noqa: BLE001 - handed to the caller, re-raised
                box.append((False, exc))
            done.set()

    # ------------------------------------------------------------ the caller's thread
    def call(self, fn: Callable[[], Any], timeout_s: float = CALL_TIMEOUT_S) -> Any:
        """``fn()`` in the loop's thread, between two ticks; its value (or its exception)."""
        if not self.alive:
            raise LoopThreadError('the loop is not running')
        done = threading.Event()
        box: list[tuple[bool, Any]] = []
        self._calls.append((fn, done, box))
        if not done.wait(timeout_s):
            raise LoopThreadError(f'the loop did not take a call in {timeout_s:g} s')
        ok, value = box[0]
        if not ok:
            raise value
        return value

    def post(self, fn: Callable[[], Any]) -> None:
        """``fn()`` at the next tick boundary, not waited for (latest wins)."""
        self._posted = fn

    def stop(self, timeout_s: float = 5.0) -> None:
        """End the loop after its tick in progress (the caller ramps the DACs after)."""
        self.fast.request_stop()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)
        sys.setswitchinterval(self._old_switch)
        while self._calls:                 # calls that will never run: not left waiting
            _, done, box = self._calls.popleft()
            box.append((False, LoopThreadError('the loop stopped')))
            done.set()
