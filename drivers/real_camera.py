"""What the real camera drivers (GenICam, Aravis, Emergent) share beyond ``CameraBase``:
device selection, ROI, wire format, gain, frame rate or software trigger, reconnection,
and the science camera's reference PSF.

A real driver implements ``_connect()`` (find, open and configure the device, start
streaming), ``_disconnect()`` and ``_fetch(timeout_s)``; ``_fetch`` raises DeviceTimeout or
DeviceDisconnected. With ``reconnect_attempts`` > 0 a grab that finds the device gone
closes it, opens it again (same settings) and grabs once more, up to that many times in a
row, before DeviceDisconnected reaches the caller.
"""

from __future__ import annotations

import abc
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from benchctl.optics.units import Frequency_hz
from drivers.camera_base import Acquisition, CameraBase, CameraSettings
from drivers.pixel_formats import check_device_format
from drivers.protocols import DeviceDisconnected, DeviceError, DriverContext


class RealCameraSettings(CameraSettings):
    """Settings every real camera driver takes (rows and cols in that order, px)."""

    serial: str | None = Field(None, min_length=1, description="the camera's serial number (DeviceSerialNumber)")
    user_id: str | None = Field(None, min_length=1, description="or its user-defined name (DeviceUserID)")
    device_pixel_format: str | None = Field(
        None, description="PixelFormat on the wire, e.g. Mono12Packed or Mono12p; default pixel_format"
    )
    sensor_shape_px: tuple[int, int] | None = Field(None, description="(rows, cols) of the sensor, checked at open")
    roi_shape_px: tuple[int, int] | None = Field(
        None, description="(rows, cols) read out; default the device's current"
    )
    roi_offset_px: tuple[int, int] = Field((0, 0), description="(row, col) of the ROI's corner on the sensor")
    gain: float | None = Field(None, ge=0, description="analogue gain in the device's unit; null: leave as is")
    frame_rate_hz: Frequency_hz | None = Field(None, gt=0, description="free-running frame rate; null: leave as is")
    trigger: Literal["free_run", "software"] = Field(
        "free_run", description="free_run, or software: one TriggerSoftware per grab (a frame exposed after the call)"
    )
    reconnect_attempts: int = Field(0, ge=0, le=10, description="times a grab re-opens a lost device before failing")
    psf_reference_file: Path | None = Field(
        None,
        description="science camera: .npy diffraction-limited PSF on this camera's pixels and exposure, "
        "offset removed (measured or modelled), for Strehl ratios",
    )

    @model_validator(mode="after")
    def _identity_and_format(self) -> RealCameraSettings:
        if (self.serial is None) == (self.user_id is None):
            raise ValueError("give exactly one of serial and user_id to say which camera this is")
        check_device_format(self.device_pixel_format or self.pixel_format, self.pixel_format)
        if self.sensor_shape_px and self.roi_shape_px:
            (h, w), (r, c), (sh, sw) = self.roi_shape_px, self.roi_offset_px, self.sensor_shape_px
            if not (h > 0 and w > 0 and r >= 0 and c >= 0 and r + h <= sh and c + w <= sw):
                raise ValueError(
                    f"an roi_shape_px {self.roi_shape_px} at roi_offset_px {self.roi_offset_px} does not "
                    f"fit sensor_shape_px {self.sensor_shape_px}"
                )
        if self.trigger == "software" and self.frame_rate_hz is not None:
            raise ValueError("frame_rate_hz applies to free_run; with trigger: software each grab makes one frame")
        return self


class RealCamera(CameraBase):
    """A camera behind a vendor interface; subclasses talk to it."""

    Settings = RealCameraSettings

    def __init__(self, settings: RealCameraSettings, context: DriverContext):
        super().__init__(settings, context)
        self._shape: tuple[int, int] | None = tuple(settings.roi_shape_px) if settings.roi_shape_px else None
        self.reconnects = 0

    # -- hooks ---------------------------------------------------------------------------
    @abc.abstractmethod
    def _connect(self) -> tuple[int, int]:
        """Find, open and configure the device and start streaming; the (rows, cols) it sends."""

    @abc.abstractmethod
    def _disconnect(self) -> None:
        """Stop streaming and release the device; must not raise for a device already gone."""

    @abc.abstractmethod
    def _fetch(self, timeout_s: float) -> Acquisition:
        """The next frame; DeviceTimeout, DeviceDisconnected or DeviceError."""

    # -- CameraBase hooks ----------------------------------------------------------------
    @property
    def serial(self) -> str:
        return self.settings.serial or self.settings.user_id

    @property
    def shape(self) -> tuple[int, int]:
        if self._shape is None:
            raise DeviceError(f"{self._name}: the frame shape is known once open (roi_shape_px is not set)")
        return self._shape

    @property
    def device_format(self) -> str:
        return self.settings.device_pixel_format or self.settings.pixel_format

    def _open_device(self) -> None:
        self._shape = tuple(self._connect())
        self.reconnects = 0

    def _close_device(self) -> None:
        self._disconnect()

    def _acquire(self, timeout_s: float) -> Acquisition:
        try:
            return self._fetch(timeout_s)
        except DeviceDisconnected as lost:
            if not self.settings.reconnect_attempts:
                raise
            first = lost
        failure: DeviceError = first
        for _ in range(self.settings.reconnect_attempts):
            self._disconnect()
            try:
                self._connect()
                self._set_device_exposure(self.exposure_s)
            except DeviceError as exc:
                failure = exc
                continue
            self.reconnects += 1
            try:
                return self._fetch(timeout_s)
            except DeviceDisconnected as exc:
                failure = exc
        raise DeviceDisconnected(
            f"{first}; {self.settings.reconnect_attempts} reconnection(s) failed, the last with: {failure}"
        )

    # -- science camera ------------------------------------------------------------------
    def psf_reference(self) -> np.ndarray:
        """The diffraction-limited PSF (shape, float) from ``psf_reference_file`` (``PSFReference``)."""
        path = self.settings.psf_reference_file
        if path is None:
            raise DeviceError(
                f"{self._name}: no psf_reference_file; set science_camera.settings.psf_reference_file "
                "to a .npy diffraction-limited PSF on this camera's pixels (measured or modelled)"
            )
        path = Path(path) if Path(path).is_absolute() else Path(self.context.config_dir) / path
        try:
            psf = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise DeviceError(
                f"{self._name}: psf_reference_file {str(path)!r} cannot be read ({exc}); fix the path or the file"
            ) from None
        if psf.shape != self.shape:
            raise DeviceError(
                f"{self._name}: psf_reference_file {str(path)!r} is {psf.shape}, frames are "
                f"{self.shape}; make it on this camera's ROI"
            )
        return psf.astype(np.float64)

    @property
    def _name(self) -> str:
        return f"{type(self).__name__} {self.serial}"
