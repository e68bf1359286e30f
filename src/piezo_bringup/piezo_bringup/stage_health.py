"""Whether a stage is faulted and why, as the tools see it from outside the stage's nodes.

Why: a tool that drives a faulted stage (identify_stage, learn_scan, the main job) measures a
stage ramped to its safe voltage and fails later with a misleading error ("the reference has
zero range", "SVD did not converge"), or prints twenty discarded periods. The tools watch
``/diagnostics`` of the stage's compensation node and driver (level ERROR, message = the
latched fault's reason) and the FAULT flag of the samples they record, and stop at the first
fault with its reason and the command that resets it.
"""

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from piezo_common.ros.qos import DIAG_QOS
from rclpy.node import Node


class StageFaultError(RuntimeError):
    """The stage latched a fault: the tool stops (the message says why and how to reset)."""


class FaultWatch:
    """The latest fault reported on ``/diagnostics`` by ``<namespace>/compensation`` and
    ``<namespace>/driver`` ('' while both report OK)."""

    def __init__(self, node: Node, namespace: str = '') -> None:
        ns = namespace.rstrip('/')
        self.namespace = ns
        self._names = {f'{ns}/compensation': 'compensation', f'{ns}/driver': 'driver'}
        self.reasons: dict[str, str] = {}
        self.reports = 0
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, DIAG_QOS)

    def _on_diag(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            who = self._names.get(st.name.split(':')[0])
            if who is None:
                continue
            self.reports += 1
            if st.level >= DiagnosticStatus.ERROR:
                self.reasons[who] = st.message
            else:
                self.reasons.pop(who, None)

    @property
    def faulted(self) -> bool:
        return bool(self.reasons)

    def reason(self) -> str:
        r = self.reasons
        return r.get('compensation') or r.get('driver') or ''

    def error(self, where: str = '') -> StageFaultError:
        """The exception a tool raises at a fault, with the reason and the reset command."""
        why = self.reason() or 'the samples carry the fault flag (no reason given)'
        comp = f'{self.namespace}/compensation'
        return StageFaultError(f'{where}the stage is faulted: {why}. Remove the cause, then '
                               f'reset: ros2 service call {comp}/reset_fault '
                               'std_srvs/srv/Trigger')
