"""Deterministic fault injection for the simulated devices (the ``faults:`` settings section).

Faults fire by count, never by chance or time, so a test can say exactly which call fails.
Counts restart at every ``open()``:

- camera grabs are numbered 1, 2, 3 … over ``grab()`` calls (timeouts included);
- SLM writes are numbered over frames sent to the panel: the flat frame ``open()`` sends is
  write 0, then every ``write()`` and ``safe_state()`` is the next one.

All faults are off by default.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, PositiveInt

from drivers.protocols import DeviceDisconnected, DeviceError, DeviceTimeout


class CameraFaults(BaseModel):
    """Camera faults, by grab number since ``open()``."""

    model_config = ConfigDict(extra="forbid")

    timeout_at_frames: list[PositiveInt] = Field(
        default_factory=list, description="grabs that raise DeviceTimeout (counted in stats.timeouts)"
    )
    drop_every: int | None = Field(
        None, ge=2, description="the device skips every n-th frame id (stats.drops counts each)"
    )
    stuck_at_frames: list[Annotated[int, Field(ge=2)]] = Field(
        default_factory=list,
        description="grabs (≥ 2: grab 1 has nothing to repeat) that return the previous frame's data with a new id",
    )
    disconnect_at_frame: PositiveInt | None = Field(
        None, description="from this grab on, DeviceDisconnected until re-opened"
    )


class SLMFaults(BaseModel):
    """SLM faults, by write number since ``open()`` (write 0 is open()'s flat frame)."""

    model_config = ConfigDict(extra="forbid")

    write_error_at_writes: list[PositiveInt] = Field(
        default_factory=list, description="writes that raise DeviceError (the panel keeps its previous frame)"
    )
    disconnect_at_write: PositiveInt | None = Field(
        None, description="from this write on, DeviceDisconnected until re-opened"
    )


class CameraFaultInjector:
    """Counts grabs and device frame ids for one simulated camera; ``device`` names it in errors."""

    def __init__(self, faults: CameraFaults, device: str):
        self.faults, self.device = faults, device
        self.reset()

    def reset(self) -> None:
        self._grabs = 0
        self._frame_id = 0
        self._disconnected = False

    def start_grab(self) -> bool:
        """Count a grab; raise its fault if it has one. True if it must repeat the previous data."""
        self._grabs += 1
        n, f = self._grabs, self.faults
        if self._disconnected or (f.disconnect_at_frame is not None and n >= f.disconnect_at_frame):
            self._disconnected = True
            raise DeviceDisconnected(
                f"{self.device}: disconnected (simulated fault at grab "
                f"{f.disconnect_at_frame}); close() and open() it again"
            )
        if n in f.timeout_at_frames:
            raise DeviceTimeout(
                f"{self.device}: no frame within the timeout (simulated fault at grab {n}); retry the grab"
            )
        return n in f.stuck_at_frames

    def next_frame_id(self) -> int:
        """The device counter of the frame being delivered, skipping every ``drop_every``-th id."""
        self._frame_id += 1
        if self.faults.drop_every and self._frame_id % self.faults.drop_every == 0:
            self._frame_id += 1
        return self._frame_id


class SLMFaultInjector:
    """Counts frames sent to one simulated SLM; ``device`` names it in errors."""

    def __init__(self, faults: SLMFaults, device: str):
        self.faults, self.device = faults, device
        self.reset()

    def reset(self) -> None:
        self._writes = -1  # open()'s flat frame becomes write 0
        self._disconnected = False

    def check_write(self) -> None:
        """Count a write; raise its fault if it has one."""
        self._writes += 1
        n, f = self._writes, self.faults
        if self._disconnected or (f.disconnect_at_write is not None and n >= f.disconnect_at_write):
            self._disconnected = True
            raise DeviceDisconnected(
                f"{self.device}: disconnected (simulated fault at write "
                f"{f.disconnect_at_write}); close() and open() it again"
            )
        if n in f.write_error_at_writes:
            raise DeviceError(
                f"{self.device}: write {n} failed (simulated fault); the panel keeps its previous frame, write again"
            )
