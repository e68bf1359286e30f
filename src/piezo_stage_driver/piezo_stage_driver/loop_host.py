"""What the driver node asks of the fast loop it is given: start, stop, figures.

Why a ``Protocol`` and not an import: the fast loop (``piezo_runtime``) composes this
driver with a controller, so it stands above both packages. The driver node only hosts it:
it starts the loop when activated in place of its sample timer, stops it before any ramp
(one writer to the DAC at a time) and reports its figures. Whoever starts the driver and
the controller in one process attaches the loop (``DriverNode.attach_runtime``;
``piezo_bringup.run_hardware`` does); a driver started alone runs the topic loop.
"""

from typing import Any, Protocol


class LoopHost(Protocol):
    @property
    def running(self) -> bool:
        """A loop was started and not stopped: it commands the DAC, topics do not."""

    @property
    def schedule(self) -> Any:
        """The running loop's ``PeriodicSchedule`` (None when stopped)."""

    def start(self, values: dict[str, Any]) -> str:
        """Start on the node's active core with its parameter ``values``: '' or why not."""

    def stop(self, exiting: bool = False) -> None:
        """Stop the loop; ``exiting``: the process ends (shutdown, error, a signal), so
        no axis is coming back and nothing should say it waits for one."""

    def diagnostics(self) -> dict[str, Any]:
        """What ``/diagnostics`` adds while a loop runs (empty when stopped)."""
