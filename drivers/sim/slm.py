"""Simulated Meadowlark HSP1920 SLM: ``SLMBase`` with ``_send`` feeding the shared light path."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from benchctl.optics.units import Length_m
from drivers.protocols import DriverContext
from drivers.sim.faults import SLMFaultInjector, SLMFaults
from drivers.sim.light_path import LightPath
from drivers.slm_base import SLMBase, SLMSettings


class SimSLMSettings(SLMSettings):
    """HSP1920 geometry (1152 × 1920, 9.2 µm, 8-bit, 560 px pupil) at the simulation's 550 nm."""

    wavelength_m: Length_m = Field(550e-9, gt=0, description="wavelength the LUT is calibrated for, m")
    serial: str = Field("SIM-HSP1920", description="serial number the twin reports")
    faults: SLMFaults = Field(default_factory=SLMFaults, description="injected faults (all off by default)")


class SimSLM(SLMBase):
    summary = "simulated Meadowlark HSP1920 phase SLM (feeds the simulated light path)"
    Settings = SimSLMSettings

    def __init__(self, settings: SimSLMSettings, context: DriverContext):
        super().__init__(settings, context)
        self.light_path = LightPath.shared(context)
        self._faults = SLMFaultInjector(settings.faults, f"{type(self).__name__} {settings.serial}")

    @property
    def serial(self) -> str:
        return self.settings.serial

    def _open_device(self) -> None:
        self._faults.reset()
        self.light_path.attach_slm(self)

    def _close_device(self) -> None:
        """Nothing to release: the light path keeps showing the last frame, as a panel does."""

    def _send(self, levels: np.ndarray, wait: bool) -> None:
        self._faults.check_write()
        self.light_path.slm_written(levels)
