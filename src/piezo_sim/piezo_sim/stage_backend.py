"""A simulated stage of several axes as one driver backend per axis: the channels of one
:class:`~.stage_plant.StagePlant`, for the fast loop of a stage (``FastLoop`` with one
``DriverCore`` per axis).

Why channels of one object and not one ``SimBackend`` per axis: the axes of a flexure stage
are one mechanism, coupled (``stage_plant``); N independent plants would drop the coupling
that the decoupling feedforward is there for.

Timing, as the single-axis ``SimBackend``: the stage advances one sample per tick of the
loop, in the graph's order. The fast loop reads every axis' ADC, steps every controller and
writes every DAC in one tick; the stage moves once every channel has been written since
its last move (the tick's last write), and the reads of the next tick see that move. A
channel written twice before the others (a ramp at configure) keeps its latest command.
"""

from collections.abc import Callable
from typing import Any

from piezo_stage_driver.backends.base import BackendError, FullScaleBackend

from .injected_faults import InjectedFaults
from .plant import PlantOutput
from .stage_plant import StageParams, StagePlant


class SimStage:
    """The shared plant: every axis' latest command, the stage moved when all have one."""

    def __init__(self, params: StageParams) -> None:
        self.plant = StagePlant(params)
        n = len(params.axes)
        self.commands_v = [0.0] * n               # piezo volts, what each DAC holds
        self._pending = n                         # channels still to write before a move
        self._written = [False] * n
        self.outputs: list[PlantOutput] = self.plant.step(self.commands_v)
        self.moves = 0

    def channel(self, axis: str) -> 'SimStageChannel':
        """The backend of ``axis``' DAC and ADC."""
        return SimStageChannel(self, self.plant.axes.index(axis))

    def write(self, i: int, piezo_v: float) -> None:
        self.commands_v[i] = piezo_v
        if not self._written[i]:
            self._written[i] = True
            self._pending -= 1
        if self._pending == 0:
            self.outputs = self.plant.step(self.commands_v)
            self.moves += 1
            w = self._written
            for j in range(len(w)):
                w[j] = False
            self._pending = len(w)


class SimStageChannel(FullScaleBackend):
    """One axis of a :class:`SimStage`: its DAC (piezo volts / amplifier gain) and its
    strain gauge's ADC, quantised as the axis' plant parameters say."""

    paced_by_writes = True          # the stage moves when every channel has written

    def __init__(self, stage: SimStage, index: int) -> None:
        p = stage.plant.p.plants[index]
        super().__init__(p.dac_bits, p.dac_full_scale_v, p.adc_bits, p.adc_full_scale_v)
        self.stage, self.index = stage, index
        self._gain = p.amplifier_gain
        self.held_dac_v = 0.0
        self.reads = 0
        self.faults = InjectedFaults()         # the soak's test hook (``inject``)
        # called with the read's count at every read (a runner logs the true position)
        self.on_read: Callable[[int], None] | None = None

    def write_voltage(self, dac_v: float) -> tuple[int, bool]:
        code, clamped = self._code(dac_v)
        try:
            self.faults.check_write()
        except BackendError:          # the DAC keeps what it held; the stage moves on
            self.stage.write(self.index, self.held_dac_v * self._gain)
            raise
        self.held_dac_v = self.dac.volts(code)
        self.stage.write(self.index, self.held_dac_v * self._gain)
        return code, clamped

    def read_voltage(self) -> tuple[float, int]:
        if not self.is_open:
            raise BackendError('read on a closed device')
        code, _ = self.adc.code(self.stage.outputs[self.index].sensor_voltage_v)
        if self.on_read is not None:
            self.on_read(self.reads)
        self.reads += 1
        return self.faults.reading(self.adc, (self.adc.volts(code), code))

    def inject(self, write_failures: int = 0, adc_mode: str = 'normal',
               adc_samples: int = 0) -> str:
        """Test hook (the stage soak): ``InjectedFaults.set`` on this axis."""
        return self.faults.set(write_failures, adc_mode, adc_samples)

    def injected_left(self) -> tuple[int, int]:
        return self.faults.left()

    def read_back_voltage(self) -> float:
        return self.held_dac_v

    def construction_args(self) -> dict[str, Any] | None:
        """None: the channels share one plant in this process; they are not handed to a
        loop process one by one."""
        return None
