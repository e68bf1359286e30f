"""What the node and the loop process share: the mapping's layout and the loop's options.

One shared memory mapping (``memfd``) between ``loop_process`` (the node's handle) and
``loop_server`` (the loop process): a doorbell count the node raises for every request it
sends, the latest setpoint (node -> loop, latest wins), the status block the loop refreshes
every ``STATUS_EVERY`` ticks (counters, voltage, faults), the lateness histogram, and the
:class:`~.fast_loop.SampleRing` every sample goes into. Both sides read the layout from here
and nowhere else; the counter names come from their owners (``LoopCounters``,
``DriverCounters``).
"""

from dataclasses import dataclass
from typing import Any

from piezo_compensation.core.control_loop import LoopCounters
from piezo_stage_driver.driver_core import DriverCounters

from .fast_loop import SampleRing

STATUS_EVERY = 32                 # ticks between status refreshes
LOOP_COUNTERS = LoopCounters.__slots__   # named once, in the control loop
DRIVER_COUNTERS = tuple(DriverCounters.__dataclass_fields__)
LATENESS_BINS = 10_000            # of LATENESS_BIN_S: 0..1 ms, the last bin is "beyond"
LOAD_STATUS = ('cpu_share', 'cpu_share_max', 'tick_cost_mean_s', 'tick_cost_max_s')
STATUS = ('k', 'missed', 'bursts', 'exceptions', 'voltage_v', 'driver_fault', 'loop_fault',
          'lateness_max_s', *LOAD_STATUS, 'overruns',
          *(f'driver.{f}' for f in DRIVER_COUNTERS), *(f'loop.{f}' for f in LOOP_COUNTERS),
          'gain_trim')
SLOT = {name: i for i, name in enumerate(STATUS)}


@dataclass(frozen=True)
class LoopOptions:
    rate_hz: float
    spin_s: float = 10e-6
    priority: int = 0
    lock_memory: bool = False
    ring_size: int = 1 << 16
    cpu: int = -1                    # the CPU the loop process runs on (-1: any)


class Shared:
    """The mapping's layout: doorbell and latest setpoint (node -> loop), status and the
    lateness histogram (loop -> node), the ring."""

    def __init__(self, buf: Any, ring_size: int) -> None:
        view = memoryview(buf)
        self.doorbell = view[:8].cast('q')
        # the latest setpoint: (count, position_m, age_s), the count written last
        self.setpoint = view[8:32].cast('d')
        a = 32 + 8 * len(STATUS)
        self.status = view[32:a].cast('d')
        b = a + 8 * LATENESS_BINS
        self.lateness_hist = view[a:b].cast('q')
        self.ring = SampleRing(ring_size, view[b:b + SampleRing.nbytes(ring_size)])

    @staticmethod
    def nbytes(ring_size: int) -> int:
        return 32 + 8 * len(STATUS) + 8 * LATENESS_BINS + SampleRing.nbytes(ring_size)
