"""What the node and the loop process share: the mapping's layout and the loop's options.

One shared memory mapping (``memfd``) between ``loop_process`` (the node's handle) and
``loop_server`` (the loop process): a doorbell count the node raises for every request it
sends, the latest setpoint (node -> loop, latest wins), the status block the loop refreshes
every ``STATUS_EVERY`` ticks (counters, voltage, faults), the lateness histogram, and the
:class:`~.fast_loop.SampleRing` every sample goes into. Both sides read the layout from here
and nowhere else; the counter names come from their owners (``LoopCounters``,
``DriverCounters``).
"""

import math
from dataclasses import dataclass, fields
from typing import Any

from piezo_compensation.core.control_loop import LoopCounters
from piezo_stage_driver.driver_core import DriverCounters

from .fast_loop import SampleRing

STATUS_EVERY = 32                 # ticks between status refreshes
LOOP_COUNTERS = LoopCounters.__slots__   # named once, in the control loop
DRIVER_COUNTERS = tuple(DriverCounters.__dataclass_fields__)
LATENESS_BINS = 10_000            # of LATENESS_BIN_S: 0..1 ms, the last bin is "beyond"
LOAD_STATUS = ('cpu_share', 'cpu_share_max', 'tick_cost_mean_s', 'tick_cost_max_s')


@dataclass(frozen=True)
class LoopStatus:
    """The status block's own fields (the one list: the block's slots are generated from
    these, then the driver's and the loop's counters as ``driver.<f>`` / ``loop.<f>``).
    Every value is stored as a float64; the loop process refreshes them every
    ``STATUS_EVERY`` ticks (``loop_server.write_status``), the node reads them by name
    (``LoopProcess.status``) or whole (``read_status``)."""

    k: int = 0                        # samples stepped
    missed: int = 0                   # grid points missed (``PeriodicSchedule``)
    bursts: int = 0
    exceptions: int = 0               # exceptions caught at the tick boundary
    voltage_v: float = math.nan       # what the DAC holds [piezo V]
    driver_fault: bool = False
    loop_fault: bool = False
    lateness_max_s: float = 0.0
    cpu_share: float = math.nan       # the four of LOAD_STATUS: the loop's CPU share and
    cpu_share_max: float = math.nan   # tick cost over its last window (``loop_load``)
    tick_cost_mean_s: float = math.nan
    tick_cost_max_s: float = math.nan
    overruns: int = 0
    gain_trim: float = 1.0


STATUS_FIELDS = tuple(f.name for f in fields(LoopStatus))
STATUS = (*STATUS_FIELDS, *(f'driver.{f}' for f in DRIVER_COUNTERS),
          *(f'loop.{f}' for f in LOOP_COUNTERS))
SLOT = {name: i for i, name in enumerate(STATUS)}
_STATUS_TYPES = {f.name: f.type for f in fields(LoopStatus)}


def read_status(block: Any) -> LoopStatus:
    """The block's own fields as a :class:`LoopStatus` (ints and bools as such)."""
    def typed(name: str) -> Any:
        v = block[SLOT[name]]
        t = _STATUS_TYPES[name]
        return int(v) if t in (int, 'int') else v > 0.0 if t in (bool, 'bool') else v
    return LoopStatus(**{name: typed(name) for name in STATUS_FIELDS})


@dataclass(frozen=True)
class LoopOptions:
    rate_hz: float
    spin_s: float = 10e-6
    priority: int = 0
    lock_memory: bool = False
    ring_size: int = 1 << 16
    cpu: int = -1                    # the CPU the loop process runs on (-1: any)


class SeqlockVector:
    """N floats that one writer updates and one reader takes whole, never torn, across a
    process boundary (a stage setpoint: one position per axis, taken in one tick).

    Layout: ``seq`` (int64), then the N values. The writer makes ``seq`` odd, writes the
    values, makes it even again; the reader reads ``seq``, the values, ``seq`` again, and
    keeps the values only if both reads were the same even number (else the writer was in
    the middle: it tries again at its next tick, and the latest vector wins). Like the
    ring, it relies on x86-64 keeping stores (and loads) in program order.
    """

    def __init__(self, buf: Any, n: int) -> None:
        view = memoryview(buf)
        self.n = n
        self._seq = view[:8].cast('q')
        self._values = view[8:8 + 8 * n].cast('d')
        self.taken = 0                      # the reader's: the last sequence number taken
        self.out = [0.0] * n                # the reader's copy, filled in place

    @staticmethod
    def nbytes(n: int) -> int:
        return 8 + 8 * n

    def write(self, values: Any) -> None:
        """The writer's side: every value, then visible at once."""
        seq = self._seq
        seq[0] = seq[0] + 1                 # odd: being written
        v = self._values
        for i in range(self.n):
            v[i] = values[i]
        seq[0] = seq[0] + 1                 # even: complete

    def take(self) -> bool:
        """The reader's side: True if a new, whole vector is in ``out``."""
        seq = self._seq
        s1 = seq[0]
        if s1 == self.taken or s1 & 1:
            return False
        v, out = self._values, self.out
        for i in range(self.n):
            out[i] = v[i]
        if seq[0] != s1:
            return False                    # written meanwhile: the next tick takes it
        self.taken = s1
        return True


class Shared:
    """The mapping's layout for ``n_axes`` axes: the doorbell, per axis its latest setpoint
    (node -> loop), per axis its status block (loop -> node), the lateness histogram, the
    stage setpoint (``SeqlockVector``, one position per axis), per axis its ring. ``setpoint``,
    ``status`` and ``ring`` are axis 0's (the whole loop of one axis)."""

    def __init__(self, buf: Any, ring_size: int, n_axes: int = 1) -> None:
        view = memoryview(buf)
        self.n_axes = n_axes
        self.doorbell = view[:8].cast('q')
        at = 8
        # per axis the latest setpoint: (count, position_m, age_s), the count written last
        self.setpoints = []
        for _ in range(n_axes):
            self.setpoints.append(view[at:at + 24].cast('d'))
            at += 24
        self.statuses = []
        for _ in range(n_axes):
            self.statuses.append(view[at:at + 8 * len(STATUS)].cast('d'))
            at += 8 * len(STATUS)
        self.lateness_hist = view[at:at + 8 * LATENESS_BINS].cast('q')
        at += 8 * LATENESS_BINS
        self.stage_setpoint = SeqlockVector(view[at:at + SeqlockVector.nbytes(n_axes)], n_axes)
        at += SeqlockVector.nbytes(n_axes)
        ring_bytes = SampleRing.nbytes(ring_size)
        self.rings = []
        for _ in range(n_axes):
            self.rings.append(SampleRing(ring_size, view[at:at + ring_bytes]))
            at += ring_bytes
        self.setpoint, self.status, self.ring = self.setpoints[0], self.statuses[0], self.rings[0]

    @staticmethod
    def nbytes(ring_size: int, n_axes: int = 1) -> int:
        return (8 + n_axes * (24 + 8 * len(STATUS) + SampleRing.nbytes(ring_size))
                + 8 * LATENESS_BINS + SeqlockVector.nbytes(n_axes))
