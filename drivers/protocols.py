"""Device protocols: what every SLM and camera driver, real or simulated, provides.

The conformance suite in ``tests/test_driver_conformance.py`` runs against every
registered driver, so a twin and its real driver are held to the same contract.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np


class DeviceError(RuntimeError):
    """A device failed; the message names the device and what to do."""


class DeviceTimeout(DeviceError):
    """A grab or write did not complete within its timeout."""


class DeviceDisconnected(DeviceError):
    """The device went away; it must be re-opened."""


@dataclass(frozen=True)
class Frame:
    """One camera frame.

    ``data`` is in the device's own dtype and shape (uint8 for Mono8, uint16 for Mono10/12/16
    LSB-aligned), ``frame_id`` the device counter (extended past its wrap where it wraps,
    as GigE Vision's 16-bit block id does), ``device_timestamp_ns`` the device clock
    (simulated clock for twins), ``host_timestamp_ns`` when the host received it,
    ``exposure_s`` the exposure it was taken with.
    """

    data: np.ndarray
    frame_id: int
    device_timestamp_ns: int
    host_timestamp_ns: int
    exposure_s: float
    pixel_format: str


@dataclass
class CameraStats:
    """Counters since ``open()``: frames delivered, frames the device dropped, grabs that timed out."""

    frames: int = 0
    drops: int = 0
    timeouts: int = 0


@runtime_checkable
class Camera(Protocol):
    kind: ClassVar[str]  # "camera"

    @property
    def shape(self) -> tuple[int, int]: ...  # (height, width) of delivered frames, px
    @property
    def pixel_format(self) -> str: ...  # "Mono8" | "Mono10" | "Mono12" | "Mono16"
    @property
    def exposure_s(self) -> float: ...
    @property
    def stats(self) -> CameraStats: ...
    @property
    def serial(self) -> str: ...
    @property
    def is_open(self) -> bool: ...
    def open(self) -> None: ...  # idempotent
    def close(self) -> None: ...  # idempotent, harmless before open()
    def __enter__(self) -> Camera: ...  # open(), returns self
    def __exit__(self, *exc: object) -> None: ...  # close()
    def grab(self, timeout_s: float = 1.0) -> Frame: ...
    def set_exposure(self, exposure_s: float) -> None: ...


@runtime_checkable
class SLM(Protocol):
    kind: ClassVar[str]  # "slm"

    @property
    def shape(self) -> tuple[int, int]: ...  # (height, width), px
    @property
    def pixel_pitch_m(self) -> float: ...
    @property
    def bit_depth(self) -> int: ...
    @property
    def lut(self) -> np.ndarray: ...  # (2**bit_depth,) phase in rad of each level
    @property
    def pupil_slices(self) -> tuple[slice, slice]: ...  # where the beam's pupil sits, (rows, cols)
    @property
    def serial(self) -> str: ...
    @property
    def is_open(self) -> bool: ...
    def open(self) -> None: ...  # idempotent
    def close(self) -> None: ...  # flat first; idempotent, harmless before open()
    def __enter__(self) -> SLM: ...  # open(), returns self
    def __exit__(self, *exc: object) -> None: ...  # close()
    def write(self, phase_rad: np.ndarray, wait: bool = True) -> None: ...
    def safe_state(self) -> None: ...  # flat


@dataclass
class DriverContext:
    """What a driver gets besides its own settings when the bench builds it.

    ``config_dir`` resolves relative paths in settings; ``shared`` lets the simulated
    twins find the one light path they share (created by the first twin that asks).
    """

    config_dir: str = "."
    simulation: dict = field(default_factory=dict)
    shared: dict = field(default_factory=dict)


@runtime_checkable
class PSFReference(Protocol):
    """A science camera that can give the diffraction-limited PSF on its own pixel grid and
    scale (noiseless, offset removed), so Strehl ratios can be computed from its images."""

    def psf_reference(self) -> np.ndarray: ...
