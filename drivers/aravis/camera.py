"""GigE Vision (and USB3 Vision) camera through Aravis, via PyGObject.

For GigE Vision cameras whose vendor publishes no GenTL producer. Aravis finds cameras by
device id (``<vendor>-<model>-<serial>``) or address, not by bare serial, so the driver lists
the devices and opens the one whose serial number is ``serial`` (or the one at ``address``).
Exposure, gain, frame rate, ROI, pixel format and software trigger go through
``ArvCamera``, which maps them onto whichever feature names the camera has (ExposureTime or
ExposureTimeAbs, Gain or GainRaw); one the camera lacks fails at open with its name.

Frames carry the GVSP block id (16 bits on GigE Vision 1.x: 65535 → 1, which the drop
count follows; an incomplete frame is given back and counted as a drop) and the camera's
timestamp in ns. A wait with no frame raises DeviceTimeout; Aravis' ``control-lost`` signal
(the camera stopped answering its heartbeat) raises DeviceDisconnected, which
``reconnect_attempts`` recovers from. ``fake_interface: true`` adds Aravis' built-in fake
camera (device ``Fake_1``, serial ``1``) for trying the driver without hardware.
"""

from __future__ import annotations

import threading
import time
from typing import Literal

from pydantic import Field, model_validator

from drivers.camera_base import Acquisition
from drivers.pixel_formats import to_mono
from drivers.protocols import DeviceDisconnected, DeviceError, DeviceTimeout, DriverContext
from drivers.real_camera import RealCamera, RealCameraSettings


class AravisCameraSettings(RealCameraSettings):
    """How Aravis finds and runs the camera (besides the common camera settings)."""

    address: str | None = Field(None, description="the camera's IP address; default: found by serial")
    fake_interface: bool = Field(False, description="also list Aravis' built-in fake camera (serial '1'), for tests")
    num_buffers: int = Field(8, ge=1, le=256, description="buffers queued to the stream")
    exposure_control: bool = Field(True, description="program the exposure; false: run at the device's own")
    frame_id_bits: Literal[16, 64] = Field(16, description="GVSP block id width: 16 (GigE Vision 1.x) or 64")

    @model_validator(mode="after")
    def _found_by_serial(self) -> AravisCameraSettings:
        if self.user_id is not None:
            raise ValueError(
                "Aravis lists cameras by serial number or address: give serial (and address if "
                "discovery is blocked), not user_id"
            )
        return self


def _aravis():
    import gi

    gi.require_version("Aravis", "0.8")
    from gi.repository import Aravis, GLib

    return Aravis, GLib


class AravisCamera(RealCamera):
    summary = "GigE Vision camera through Aravis (PyGObject)"
    Settings = AravisCameraSettings

    def __init__(self, settings: AravisCameraSettings, context: DriverContext):
        super().__init__(settings, context)
        self.frame_id_modulus = 65536 if settings.frame_id_bits == 16 else None
        self.frame_id_skips_zero = settings.frame_id_bits == 16
        self._camera = self._stream = self._signal = None
        self._lost = threading.Event()  # set from Aravis' heartbeat thread

    def _gerror(self, what: str, exc) -> DeviceError:
        return DeviceError(
            f"{self._name}: {what} failed ({exc.message if hasattr(exc, 'message') else exc}); "
            "choose a value or feature the camera has (arv-tool-0.8 control lists them)"
        )

    # -- RealCamera hooks ------------------------------------------------------------------
    def _connect(self) -> tuple[int, int]:
        try:
            Aravis, GLib = _aravis()
        except (ImportError, ValueError) as exc:
            raise DeviceError(
                f"{self._name}: Aravis is not available ({exc}); install the typelib "
                "(apt install gir1.2-aravis-0.8) and PyGObject (pip install 'benchctl[aravis]')"
            ) from None
        s = self.settings
        if s.fake_interface:
            Aravis.enable_interface("Fake")
        device_id = s.address
        if device_id is None:
            Aravis.update_device_list()
            found = {Aravis.get_device_serial_nbr(i): Aravis.get_device_id(i) for i in range(Aravis.get_n_devices())}
            if s.serial not in found:
                raise DeviceError(
                    f"{self._name}: no GigE Vision camera with serial {s.serial!r} (found: "
                    f"{', '.join(found) or 'none'}); fix the camera's serial setting or check its "
                    "network (arv-tool-0.8 lists cameras)"
                )
            device_id = found[s.serial]
        try:
            self._camera = Aravis.Camera.new(device_id)
        except GLib.Error as exc:
            raise DeviceError(
                f"{self._name}: Aravis cannot open {device_id!r} ({exc.message}); check the camera's "
                "address and that no other program controls it"
            ) from None
        self._lost.clear()
        self._signal = self._camera.get_device().connect("control-lost", lambda device: self._lost.set())
        try:
            shape = self._configure(GLib)
            self._stream = self._camera.create_stream(None, None)
            payload = self._camera.get_payload()
            for _ in range(s.num_buffers):
                self._stream.push_buffer(Aravis.Buffer.new_allocate(payload))
            self._camera.start_acquisition()
            return shape
        except GLib.Error as exc:
            self._disconnect()
            raise self._gerror("starting the stream", exc) from None
        except BaseException:
            self._disconnect()
            raise

    def _configure(self, GLib) -> tuple[int, int]:
        s, cam = self.settings, self._camera

        def need(available: bool, feature: str, setting: str) -> None:
            if not available:
                raise DeviceError(
                    f"{self._name}: the camera has no {feature} feature, which {setting} needs; remove "
                    f"{setting} from the camera's settings or use a camera that has it"
                )

        try:
            cam.set_pixel_format_from_string(self.device_format)
        except GLib.Error as exc:
            raise self._gerror(f"setting PixelFormat to {self.device_format!r}", exc) from None
        if s.roi_shape_px:
            (rows, cols), (r0, c0) = s.roi_shape_px, s.roi_offset_px
            if (r0, c0) != (0, 0):
                need(cam.is_region_offset_available(), "OffsetX/OffsetY", "roi_offset_px")
            if s.sensor_shape_px and tuple(reversed(cam.get_sensor_size())) != tuple(s.sensor_shape_px):
                w, h = cam.get_sensor_size()
                raise DeviceError(
                    f"{self._name}: the sensor is {h} × {w} px, sensor_shape_px says "
                    f"{tuple(s.sensor_shape_px)}; fix sensor_shape_px"
                )
            try:
                cam.set_region(int(c0), int(r0), int(cols), int(rows))
            except GLib.Error as exc:
                raise self._gerror(f"setting the ROI {rows} × {cols} at ({r0}, {c0})", exc) from None
        try:
            if s.gain is not None:
                need(cam.is_gain_available(), "Gain (nor GainRaw)", "gain")
                cam.set_gain(s.gain)
            if s.trigger == "software":
                need(cam.is_software_trigger_supported(), "TriggerSoftware", "trigger: software")
                cam.set_trigger("Software")
            else:
                cam.clear_triggers()
                if s.frame_rate_hz is not None:
                    need(cam.is_frame_rate_available(), "AcquisitionFrameRate", "frame_rate_hz")
                    cam.set_frame_rate(float(s.frame_rate_hz))
            if s.exposure_control:
                need(
                    cam.is_exposure_time_available(),
                    "ExposureTime (nor ExposureTimeAbs)",
                    "exposure_s (or set exposure_control: false)",
                )
        except GLib.Error as exc:
            raise self._gerror("configuring the camera", exc) from None
        region = cam.get_region()
        return int(region.height), int(region.width)

    def _disconnect(self) -> None:
        camera, self._camera, stream, self._stream = self._camera, None, self._stream, None
        if camera is None:
            return
        try:
            camera.stop_acquisition()
        except Exception:  # a camera that is gone fails to stop; it is released all the same
            pass
        if self._signal is not None:
            camera.get_device().disconnect(self._signal)
            self._signal = None
        del stream, camera  # GObject references: the device closes when they go

    def _set_device_exposure(self, exposure_s: float) -> None:
        if not self.settings.exposure_control:
            return
        _, GLib = _aravis()
        lo, hi = self._camera.get_exposure_time_bounds()
        us = exposure_s * 1e6
        if not lo <= us <= hi:
            raise DeviceError(
                f"{self._name}: exposure {exposure_s:g} s is outside the camera's {lo:g}–{hi:g} µs; "
                "set exposure_s (and exposure_min_s/max_s) within it"
            )
        try:
            self._camera.set_exposure_time(us)
        except GLib.Error as exc:
            raise self._gerror("setting the exposure", exc) from None

    def _fetch(self, timeout_s: float) -> Acquisition:
        Aravis, _ = _aravis()
        if self._camera is None or self._lost.is_set():
            raise DeviceDisconnected(
                f"{self._name}: the camera stopped answering (Aravis control-lost); check power "
                "and cable, or set reconnect_attempts"
            )
        if self.settings.trigger == "software":
            self._camera.software_trigger()
        deadline = time.monotonic() + timeout_s
        while True:
            left_us = int((deadline - time.monotonic()) * 1e6)
            buffer = self._stream.timeout_pop_buffer(max(1, left_us)) if left_us > 0 else None
            if buffer is None:
                if self._lost.is_set():
                    return self._fetch(timeout_s)  # reports the loss
                raise DeviceTimeout(
                    f"{self._name}: no frame within {timeout_s:g} s; check the trigger/frame rate "
                    "and that exposure_s is shorter than the wait"
                )
            try:
                if buffer.get_status() != Aravis.BufferStatus.SUCCESS:
                    continue  # incomplete frame: its id is missing from the sequence, a drop
                data = to_mono(
                    buffer.get_data(), self.device_format, buffer.get_image_height(), buffer.get_image_width()
                )
                return Acquisition(data, int(buffer.get_timestamp()), int(buffer.get_frame_id()))
            finally:
                self._stream.push_buffer(buffer)
