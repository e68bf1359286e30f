"""One validated parameter set of a :class:`~.control_loop.ControlLoop`.

Frozen: the node builds a new one from its parameters (``parameters.settings_from_values``)
and hands it to the loop, which takes it at a sample boundary (``ControlLoop.request``).
"""

from dataclasses import dataclass, field

from .chain import ChainConfig
from .learning import LearningSettings
from .supervision import SupervisorLimits


@dataclass(frozen=True)
class LoopSettings:
    """One validated parameter set of the loop (``parameters.settings_from_values``)."""

    chain: ChainConfig
    supervision: SupervisorLimits
    two_dof_enabled: bool = False
    two_dof_taps: tuple[float, ...] = (1.0,)
    stream_preview: bool = False
    setpoint_max_age_s: float = 1.0
    learning: LearningSettings = field(default_factory=LearningSettings)

    @property
    def preview_active(self) -> bool:
        """Streamed setpoints go through the preview FIR (they are delayed by P samples)."""
        return self.two_dof_enabled and self.stream_preview and len(self.two_dof_taps) > 1
