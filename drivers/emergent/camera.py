"""Emergent camera through EVT_Py: opened by serial, PixelFormat (Mono8/10/12, packed or not),
exposure, gain, ROI, free run at a frame rate or one software trigger per grab.

EVT_Py's public ``EvtCamera.get_frame()`` waits forever (it passes ``EVT_INFINITE``) and its
``EvtFrame`` carries no timestamp, so grabs call ``EVT_CameraGetFrame(camera, frame,
timeout_ms)`` through the wrapper's own cffi library (``_eSDK_cffi._eSDK_cffi_wrapper``:
``_g_lib``, ``_g_ffi``) and read ``frame_id`` (16-bit GVSP block id: it wraps 65535 → 1, which
the drop count follows) and ``timestamp`` from the eSDK's ``EmergentFrame``. A wrapper without
those internals is refused with a message saying so.

Error codes: ``EVT_ERROR_TIMEDOUT`` is 138 (emergenterrors.h numbers errors as Windows'
errno.h does, on every platform, as far as public wrappers show); 110 (Linux ETIMEDOUT) is
taken as a timeout too. Any other failure of a frame wait means the stream is broken: the
camera is reported lost (DeviceDisconnected), which ``reconnect_attempts`` recovers from.
"""

from __future__ import annotations

import importlib
import os
import re
import sys
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from drivers.camera_base import Acquisition
from drivers.pixel_formats import to_mono
from drivers.protocols import DeviceDisconnected, DeviceError, DeviceTimeout, DriverContext
from drivers.real_camera import RealCamera, RealCameraSettings

GVSP_PIXEL_TYPES = {
    "Mono8": 17301505,
    "Mono10": 17825795,
    "Mono10Packed": 17563652,
    "Mono12": 17825797,
    "Mono12Packed": 17563654,
}
TIMEOUT_CODES = (138, 110)
_CODE = re.compile(r"returned (-?\d+)")


class EmergentCameraSettings(RealCameraSettings):
    """Where EVT_Py is and how to run the camera (besides the common camera settings)."""

    device_pixel_format: Literal["Mono8", "Mono10", "Mono10Packed", "Mono12", "Mono12Packed"] | None = Field(
        None, description="PixelFormat on the wire; default pixel_format"
    )
    evt_py_dir: Path | None = Field(
        None, description="folder holding the EVT_Py package; default: EVT_Py installed in this Python"
    )
    emergent_dir: Path | None = Field(
        None,
        description="the eSDK's install folder (EMERGENT_DIR, e.g. /opt/EVT), "
        "where EVT_Py finds libEmergentCameraC.so; default the "
        "EMERGENT_DIR environment variable",
    )
    buffers: int = Field(4, ge=1, le=64, description="frame buffers queued to the eSDK")
    timestamp_tick_ns: float = Field(1.0, gt=0, description="ns per tick of the frame timestamp")

    @model_validator(mode="after")
    def _by_serial(self) -> EmergentCameraSettings:
        if self.serial is None:
            raise ValueError("the eSDK lists Emergent cameras by serial number: give serial, not user_id")
        return self


class EmergentCamera(RealCamera):
    summary = "Emergent Vision camera (eSDK through EVT_Py, cffi)"
    Settings = EmergentCameraSettings
    frame_id_modulus = 65536
    frame_id_skips_zero = True

    def __init__(self, settings: EmergentCameraSettings, context: DriverContext):
        super().__init__(settings, context)
        self._evt = self._wrapper = self._context = self._camera = None
        self._frames: list = []
        self._exposure_limits_us: tuple[int, int] | None = None

    # -- EVT_Py ---------------------------------------------------------------------------
    def _load(self) -> None:
        if self._evt is not None:
            return
        s = self.settings
        if s.evt_py_dir is not None and str(s.evt_py_dir) not in sys.path:
            sys.path.insert(0, str(s.evt_py_dir))
        if s.emergent_dir is not None:
            os.environ["EMERGENT_DIR"] = str(s.emergent_dir)
        where = f"evt_py_dir {str(s.evt_py_dir)!r}" if s.evt_py_dir else "this Python"
        try:
            evt = importlib.import_module("EVT_Py")
            wrapper = importlib.import_module("EVT_Py._eSDK_cffi._eSDK_cffi_wrapper")
        except ImportError as exc:
            raise DeviceError(
                f"{self._name}: EVT_Py (Emergent's eSDK Python wrapper) cannot be imported from "
                f"{where} ({exc}); install the eSDK and set the camera's evt_py_dir to the folder "
                "holding EVT_Py"
            ) from None
        self._evt, self._wrapper = evt, wrapper

    def _ffi(self):
        ffi, lib = getattr(self._wrapper, "_g_ffi", None), getattr(self._wrapper, "_g_lib", None)
        if ffi is None or lib is None:
            raise DeviceError(
                f"{self._name}: this EVT_Py has no _eSDK_cffi_wrapper._g_ffi/_g_lib, which grabs with "
                "a timeout need; use the EVT_Py of eSDK 2024 or later"
            )
        return ffi, lib

    def _call(self, what: str, *args):
        """``camera.<what>(*args)``, an EvtException turned into DeviceError naming the parameter."""
        try:
            return getattr(self._camera, what)(*args)
        except self._evt.EvtException as exc:
            code = _CODE.search(str(exc))
            lost = code is not None and int(code.group(1)) == 19  # ENODEV
            cls = DeviceDisconnected if lost else DeviceError
            target = f" {args[0]!r}" if args else ""
            raise cls(
                f"{self._name}: {what}{target} failed ({exc}); "
                + (
                    "check the camera's power and network link"
                    if lost
                    else "check the camera has that parameter and the value is in its range (eCapture shows both)"
                )
            ) from None

    # -- RealCamera hooks -------------------------------------------------------------------
    def _connect(self) -> tuple[int, int]:
        self._load()
        s = self.settings
        try:
            if self._context is None:
                self._context = self._evt.EvtContext()
            infos = self._context.list_devices().dev_infos
        except (self._evt.EvtException, OSError, KeyError) as exc:
            raise DeviceError(
                f"{self._name}: the eSDK cannot list cameras ({type(exc).__name__}: {exc}); check "
                "EMERGENT_DIR (or emergent_dir) points at the eSDK and its NIC driver is started"
            ) from None
        match = [info for info in infos if info.camera_id == s.serial]
        if not match:
            found = ", ".join(info.camera_id for info in infos) or "none"
            raise DeviceError(
                f"{self._name}: no Emergent camera with serial {s.serial!r} (found: {found}); fix the "
                "camera's serial setting or check its network link"
            )
        try:
            self._camera = self._context.open_camera(match[0])
        except self._evt.EvtException as exc:
            raise DeviceError(
                f"{self._name}: the camera cannot be opened ({exc}); close other programs using it "
                "(eCapture) and check its link"
            ) from None
        try:
            return self._configure()
        except BaseException:
            self._disconnect()
            raise

    def _configure(self) -> tuple[int, int]:
        s = self.settings
        self._ffi()
        self._call("set_enum_str", "PixelFormat", self.device_format)
        if s.roi_shape_px:
            # Offsets to 0 first, so that the maxima are the sensor's and any size within it is accepted.
            for name in ("OffsetY", "OffsetX"):
                self._call("set_param_uint32", name, 0)
        if s.sensor_shape_px and s.roi_shape_px:
            sensor = (self._call("get_max_param_uint32", "Height"), self._call("get_max_param_uint32", "Width"))
            if sensor != tuple(s.sensor_shape_px):
                raise DeviceError(
                    f"{self._name}: the sensor is {sensor[0]} × {sensor[1]} px, sensor_shape_px says "
                    f"{tuple(s.sensor_shape_px)}; set sensor_shape_px to [{sensor[0]}, {sensor[1]}]"
                )
        if s.roi_shape_px:
            (rows, cols), (r0, c0) = s.roi_shape_px, s.roi_offset_px
            for name, value in (("Height", rows), ("Width", cols), ("OffsetY", r0), ("OffsetX", c0)):
                self._call("set_param_uint32", name, int(value))
        if s.gain is not None:
            self._call("set_param_uint32", "Gain", round(s.gain))
        if s.trigger == "software":
            self._call("set_enum_str", "TriggerMode", "On")
            self._call("set_enum_str", "TriggerSource", "Software")
        else:
            self._call("set_enum_str", "TriggerMode", "Off")
            if s.frame_rate_hz is not None:
                self._call("set_param_uint32", "FrameRate", round(s.frame_rate_hz))
        self._exposure_limits_us = (
            self._call("get_min_param_uint32", "Exposure"),
            self._call("get_max_param_uint32", "Exposure"),
        )
        shape = (self._call("get_param_uint32", "Height"), self._call("get_param_uint32", "Width"))
        self._call("open_stream")
        self._frames = [self._call("allocate_frame") for _ in range(s.buffers)]
        for frame in self._frames:
            self._call("queue_frame", frame)
        self._call("execute_command", "AcquisitionStart")
        return shape

    def _disconnect(self) -> None:
        camera, self._camera = self._camera, None
        if camera is None:
            return
        # Each step on its own: a camera that is gone fails them all, and the handle must still be closed.
        for step in (
            lambda: camera.execute_command("AcquisitionStop"),
            camera.close_stream,
            *[(lambda f=f: camera.release_frame(f)) for f in self._frames],
            lambda: self._context.close_camera(camera),
        ):
            try:
                step()
            except self._evt.EvtException:
                pass
        self._frames = []

    def _set_device_exposure(self, exposure_s: float) -> None:
        lo, hi = self._exposure_limits_us
        us = round(exposure_s * 1e6)
        if not lo <= us <= hi:
            raise DeviceError(
                f"{self._name}: exposure {exposure_s:g} s is outside the camera's {lo}–{hi} µs; "
                "set exposure_s (and exposure_min_s/max_s) within it"
            )
        self._call("set_param_uint32", "Exposure", us)

    def _fetch(self, timeout_s: float) -> Acquisition:
        ffi, lib = self._ffi()
        handle = self._camera._impl._handle
        if self.settings.trigger == "software":
            self._call("execute_command", "TriggerSoftware")
        frame = ffi.new("EmergentFrame*")
        code = lib.EVT_CameraGetFrame(handle, frame, max(1, round(timeout_s * 1000)))
        if code in TIMEOUT_CODES:
            raise DeviceTimeout(
                f"{self._name}: no frame within {timeout_s:g} s; check the trigger/frame rate and "
                "that exposure_s is shorter than the wait"
            )
        if code != 0:
            raise DeviceDisconnected(
                f"{self._name}: the frame wait failed (EVT_CameraGetFrame returned {code}): "
                "the camera or its link is lost; check power and cable, or set "
                "reconnect_attempts"
            )
        try:
            if frame.pixel_type != GVSP_PIXEL_TYPES[self.device_format]:
                raise DeviceError(
                    f"{self._name}: frame pixel type {frame.pixel_type} is not "
                    f"{self.device_format}; another program changed PixelFormat: re-open the camera"
                )
            data = to_mono(ffi.buffer(frame.imagePtr, frame.bufferSize), self.device_format, frame.size_y, frame.size_x)
            return Acquisition(data, int(frame.timestamp * self.settings.timestamp_tick_ns), int(frame.frame_id))
        finally:
            lib.EVT_CameraQueueFrame(handle, frame)  # the buffer goes back to the eSDK whatever happened
