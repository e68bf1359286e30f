"""The one QoS factory of the stage graph (docs/guide.md "Topics and QoS").

Every topic is reliable, volatile and keep-last: reliable so that lockstep never loses a
sample; volatile and keep-last so that ``ros2 topic echo`` and ``ros2 bag record`` with
default settings match, and a slow subscriber cannot stall the loop. Only the depth differs
by what the topic is for; the exception is ``driver/fault`` (``FAULT_QOS``), a state.
"""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


def reliable(depth: int) -> QoSProfile:
    """Reliable, volatile, keep-last ``depth``."""
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)


# displacement, command_voltage: one message per sample, consumed at once.
DATA_QOS = reliable(100)
# controller_state may be recorded at the full loop rate: a deeper queue absorbs bursts.
STATE_QOS = reliable(1000)
# setpoint: the latest value wins, so the reader keeps one. A flood of setpoints then
# overwrites in the middleware instead of queueing callbacks in front of the loop.
SETPOINT_QOS = reliable(1)
# *_batch: every sample, ~100 messages a second: 10 s of them for a reader that falls behind
# (a recorder descheduled under load loses nothing that it would have with the per-sample
# topic's 1000 samples: 50 ms at 20 kHz).
BATCH_QOS = reliable(1000)
CLOCK_QOS = reliable(10)
DIAG_QOS = reliable(10)
# driver/fault: the driver's latched fault ('' when none), published when it changes. The one
# latched topic: a compensation node that starts (or restarts) after the fault learns it.
FAULT_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL,
                       history=HistoryPolicy.KEEP_LAST)
