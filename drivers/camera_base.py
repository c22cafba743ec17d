"""What every camera driver shares: exposure and its bounds, pixel format, frame ids, stats.

A real driver and its simulated twin both derive from ``CameraBase`` and implement only the
methods that talk to the device (``_open_device``, ``_close_device``, ``_set_device_exposure``,
``_acquire``), so frame bookkeeping, drop and timeout counting and the state checks are one
piece of code, held to the same contract for every driver.
"""

from __future__ import annotations

import abc
import dataclasses
import math
import time
from typing import ClassVar, Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from benchctl.optics.units import Time_s
from drivers.protocols import CameraStats, DeviceError, DeviceTimeout, DriverContext, Frame

PixelFormat = Literal["Mono8", "Mono10", "Mono12", "Mono16"]
BITS: dict[str, int] = {"Mono8": 8, "Mono10": 10, "Mono12": 12, "Mono16": 16}


class CameraSettings(BaseModel):
    """Exposure and pixel format common to cameras (the YAML ``settings:`` of a camera)."""

    model_config = ConfigDict(extra="forbid")

    exposure_s: Time_s = Field(1e-3, gt=0, description="exposure at open(), s (accepts '1ms')")
    exposure_min_s: Time_s = Field(10e-6, gt=0, description="shortest exposure the device accepts, s")
    exposure_max_s: Time_s = Field(1.0, gt=0, description="longest exposure the device accepts, s")
    pixel_format: PixelFormat = Field("Mono8", description="Mono8 → uint8; Mono10/Mono12/Mono16 → uint16, LSB-aligned")

    @model_validator(mode="after")
    def _exposure_in_bounds(self) -> CameraSettings:
        if not self.exposure_min_s <= self.exposure_s <= self.exposure_max_s:
            raise ValueError(
                f"exposure_s {self.exposure_s} s is outside [exposure_min_s {self.exposure_min_s}, "
                f"exposure_max_s {self.exposure_max_s}] s"
            )
        return self


class Acquisition(NamedTuple):
    """What ``_acquire`` returns (or a plain ``(data, device_timestamp_ns)`` tuple): ``data``
    (shape, device dtype), the device clock in ns, and the device's frame counter if it has
    one (gaps in it are counted as drops, across its wrap where the driver sets
    ``frame_id_modulus``); with ``None`` the base numbers frames 1, 2, 3 …"""

    data: np.ndarray
    device_timestamp_ns: int
    device_frame_id: int | None = None


class CameraBase(abc.ABC):
    """Mono camera. ``grab(timeout_s)`` returns a ``Frame`` in the device dtype (uint8 for
    Mono8, uint16 LSB-aligned for Mono12/Mono16) and shape ``shape``; ``stats`` count frames,
    drops and timeouts since ``open()``. Subclasses implement ``shape``, ``serial`` and the
    hardware hooks."""

    kind: ClassVar[str] = "camera"
    summary: ClassVar[str] = "mono camera"
    Settings: ClassVar[type[CameraSettings]] = CameraSettings
    # A device counter that wraps (GigE Vision's 16-bit block id): ids are taken modulo this,
    # and with ``frame_id_skips_zero`` the counter goes 65535 → 1 (GVSP reserves block id 0).
    frame_id_modulus: int | None = None
    frame_id_skips_zero: bool = False

    def __init__(self, settings: CameraSettings, context: DriverContext):
        self.settings = settings
        self.context = context
        self._exposure_s = float(settings.exposure_s)
        self._is_open = False
        self._stats = CameraStats()
        self._last_frame_id: int | None = None
        self._last_raw_id: int | None = None

    # -- hardware hooks -------------------------------------------------------------------
    @property
    @abc.abstractmethod
    def shape(self) -> tuple[int, int]:
        """(height, width) of delivered frames, px."""

    @property
    @abc.abstractmethod
    def serial(self) -> str: ...

    @abc.abstractmethod
    def _open_device(self) -> None:
        """Connect and start acquiring in ``pixel_format`` and ``shape``."""

    @abc.abstractmethod
    def _close_device(self) -> None:
        """Stop and release the device; called once per successful ``_open_device``."""

    @abc.abstractmethod
    def _set_device_exposure(self, exposure_s: float) -> None:
        """Apply a (bounds-checked) exposure; called only while open."""

    @abc.abstractmethod
    def _acquire(self, timeout_s: float) -> Acquisition:
        """The next frame; raise DeviceTimeout if none arrives within ``timeout_s``."""

    # -- Camera protocol ------------------------------------------------------------------
    @property
    def pixel_format(self) -> str:
        return self.settings.pixel_format

    @property
    def dtype(self) -> type[np.unsignedinteger]:
        return np.uint8 if self.pixel_format == "Mono8" else np.uint16

    @property
    def max_adu(self) -> int:
        """Largest pixel value of the pixel format (saturation)."""
        return 2 ** BITS[self.pixel_format] - 1

    @property
    def exposure_s(self) -> float:
        return self._exposure_s

    @property
    def exposure_range_s(self) -> tuple[float, float]:
        return (self.settings.exposure_min_s, self.settings.exposure_max_s)

    @property
    def stats(self) -> CameraStats:
        """A snapshot of the counters since ``open()``."""
        return dataclasses.replace(self._stats)

    @property
    def is_open(self) -> bool:
        return self._is_open

    def open(self) -> None:
        """Connect, reset the counters and apply ``exposure_s``; does nothing if already open."""
        if self._is_open:
            return
        self._open_device()
        try:
            self._set_device_exposure(self._exposure_s)
        except BaseException:
            self._close_device()
            raise
        self._stats = CameraStats()
        self._last_frame_id = self._last_raw_id = None
        self._is_open = True

    def close(self) -> None:
        """Release the device; does nothing if not open."""
        if not self._is_open:
            return
        self._is_open = False
        self._close_device()

    def __enter__(self) -> CameraBase:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def set_exposure(self, exposure_s: float) -> None:
        """Set the exposure in s, within ``exposure_range_s``; kept across close/open."""
        lo, hi = self.exposure_range_s
        exposure_s = float(exposure_s)
        if not (math.isfinite(exposure_s) and lo <= exposure_s <= hi):
            raise ValueError(
                f"{self._name}: exposure {exposure_s} s is outside [{lo}, {hi}] s; "
                f"choose one within (settings exposure_min_s/exposure_max_s)"
            )
        if self._is_open:
            self._set_device_exposure(exposure_s)
        self._exposure_s = exposure_s

    def grab(self, timeout_s: float = 1.0) -> Frame:
        """The next frame. Raises DeviceTimeout (counted in ``stats.timeouts``) when none
        arrives within ``timeout_s``, DeviceDisconnected when the device went away, and
        DeviceError when not open."""
        if not self._is_open:
            raise DeviceError(f"{self._name}: not open; call open() (or use 'with') before grab()")
        if not timeout_s > 0:
            raise ValueError(f"{self._name}: timeout_s must be > 0 s, got {timeout_s}")
        try:
            data, device_ns, device_id = Acquisition(*self._acquire(timeout_s))  # a plain 2-tuple too
        except DeviceTimeout:
            self._stats.timeouts += 1
            raise
        if data.shape != self.shape or data.dtype != self.dtype:
            raise DeviceError(
                f"{self._name}: device delivered {data.shape} {data.dtype}, expected {self.shape} "
                f"{np.dtype(self.dtype)} for {self.pixel_format}; check the driver's ROI/pixel format"
            )
        if device_id is None:
            device_id = (self._last_frame_id or 0) + 1
        else:
            device_id = self._unwrapped(int(device_id))
            if self._last_frame_id is not None and device_id > self._last_frame_id + 1:
                self._stats.drops += device_id - self._last_frame_id - 1
        self._last_frame_id = device_id
        self._stats.frames += 1
        return Frame(
            data=data,
            frame_id=device_id,
            device_timestamp_ns=int(device_ns),
            host_timestamp_ns=time.time_ns(),
            exposure_s=self._exposure_s,
            pixel_format=self.pixel_format,
        )

    def _unwrapped(self, raw: int) -> int:
        """The device counter extended past its wrap (monotonic while no more than a whole
        wrap of frames is lost between two grabs); unchanged where the counter does not wrap."""
        modulus, last_raw = self.frame_id_modulus, self._last_raw_id
        self._last_raw_id = raw
        if modulus is None or last_raw is None or self._last_frame_id is None:
            return raw
        step = (raw - last_raw) % modulus
        if self.frame_id_skips_zero and raw < last_raw:
            step -= 1  # 65535 → 1 is one frame when id 0 is never sent
        return self._last_frame_id + step

    @property
    def _name(self) -> str:
        return f"{type(self).__name__} {self.serial}"
