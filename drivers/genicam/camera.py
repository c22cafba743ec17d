"""GenICam camera through a GenTL producer (``cti_file``) and Harvesters.

The device is chosen by ``serial`` (DeviceSerialNumber) or ``user_id`` (DeviceUserID), matched
exactly against the producer's device list: Harvesters' own search skips devices whose
producer cannot report the key, so with one camera any user id would match it. Nodes are
the SFNC ones (PixelFormat, Width/Height/OffsetX/OffsetY, ExposureTime (µs), Gain,
AcquisitionFrameRate, TriggerSelector/Mode/Source/Software), with the older ``*Abs``/``*Raw``
names as fallbacks; a setting whose node the camera lacks fails at open with the node's name.
``exposure_control: false`` runs at the device's own exposure (a simulator without an
ExposureTime node), frames then carry the configured ``exposure_s``.

Frames carry the GenTL frame id (``frame_id_bits: 16`` where the producer passes GigE Vision's
16-bit block id, which wraps) and the device timestamp in ns, or the host clock where the
producer has none (``timestamp_source`` says which). A frame wait that times out raises
DeviceTimeout; any other GenTL failure of the wait means the device or its stream is gone
(DeviceDisconnected), which ``reconnect_attempts`` recovers from.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from drivers.camera_base import Acquisition
from drivers.pixel_formats import to_mono
from drivers.protocols import DeviceDisconnected, DeviceError, DeviceTimeout, DriverContext
from drivers.real_camera import RealCamera, RealCameraSettings


class GenICamCameraSettings(RealCameraSettings):
    """Where the GenTL producer is and how to run the camera (besides the common camera settings)."""

    cti_file: Path = Field(description="the GenTL producer (.cti) of the camera's vendor")
    num_buffers: int = Field(8, ge=1, le=256, description="buffers the producer fills ahead of grabs")
    exposure_control: bool = Field(True, description="program ExposureTime; false: run at the device's own exposure")
    frame_id_bits: Literal[16, 64] = Field(
        64, description="width of the producer's frame id: 16 where it passes GigE Vision's block id (wraps 65535 → 1)"
    )


class _Producers:
    """One Harvester per producer file per process: a producer is loaded once, and
    ``Harvester.update()`` would invalidate the acquirers of cameras already open on it."""

    def __init__(self):
        self._open: dict[str, list] = {}  # cti → [harvester, users]

    def acquire(self, cti: Path, refresh: bool):
        from harvesters.core import Harvester

        key = str(cti.resolve())
        if key not in self._open:
            harvester = Harvester()
            harvester.add_file(key, check_existence=True, check_validity=True)
            harvester.update()
            self._open[key] = [harvester, 0]
        elif refresh and self._open[key][1] == 0:
            self._open[key][0].update()
        self._open[key][1] += 1
        return self._open[key][0]

    def release(self, cti: Path) -> None:
        key = str(cti.resolve())
        entry = self._open.get(key)
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] <= 0:
            del self._open[key]
            entry[0].reset()


PRODUCERS = _Producers()


class GenICamCamera(RealCamera):
    summary = "GenICam camera through its vendor's GenTL producer (Harvesters)"
    Settings = GenICamCameraSettings

    def __init__(self, settings: GenICamCameraSettings, context: DriverContext):
        super().__init__(settings, context)
        self.frame_id_modulus = 65536 if settings.frame_id_bits == 16 else None
        self.frame_id_skips_zero = settings.frame_id_bits == 16
        self._harvester = self._ia = self._nodes = None
        self._exposure_node = None
        self.timestamp_source = "device"

    # -- nodes -----------------------------------------------------------------------------
    def _node(self, *names: str):
        for name in names:
            node = getattr(self._nodes, name, None)
            if node is not None:
                return node
        return None

    def _required(self, setting: str, *names: str):
        node = self._node(*names)
        if node is None:
            alt = f" (nor {', '.join(names[1:])})" if len(names) > 1 else ""
            raise DeviceError(
                f"{self._name}: the camera has no {names[0]} node{alt}, which {setting} needs; remove "
                f"{setting} from the camera's settings or use a camera/producer that has it"
            )
        return node

    def _set(self, node, value, what: str) -> None:
        from genicam.genapi import GenericException as GenApiError

        try:
            node.value = value
        except (GenApiError, AttributeError, ValueError) as exc:
            detail = " ".join(str(exc).split()) or type(exc).__name__
            raise DeviceError(
                f"{self._name}: setting {what} to {value!r} failed ({detail}); choose a value the camera accepts"
            ) from None

    # -- RealCamera hooks ------------------------------------------------------------------
    def _connect(self) -> tuple[int, int]:
        s = self.settings
        try:
            import genicam.gentl  # noqa: F401  (Harvesters' GenTL binding)
            from harvesters.core import Harvester  # noqa: F401
        except ImportError as exc:
            raise DeviceError(
                f"{self._name}: Harvesters is not installed ({exc}); pip install 'benchctl[genicam]'"
            ) from None
        cti = Path(s.cti_file)
        if not cti.is_file():
            raise DeviceError(
                f"{self._name}: cti_file {str(cti)!r} does not exist; set the camera's cti_file to the "
                "vendor's GenTL producer (.cti)"
            )
        try:
            self._harvester = PRODUCERS.acquire(cti, refresh=True)
        except Exception as exc:  # the producer's own exception types
            raise DeviceError(
                f"{self._name}: the GenTL producer {str(cti)!r} cannot be loaded ({exc}); check it is "
                "the vendor's 64-bit .cti for this system"
            ) from None
        try:
            self._ia = self._harvester.create(self._device_index())
            self._ia.num_buffers = s.num_buffers
            self._nodes = self._ia.remote_device.node_map
            shape = self._configure()
            self._ia.start()
            return shape
        except BaseException:
            self._disconnect()
            raise

    def _device_index(self) -> int:
        s = self.settings
        key, want = ("serial_number", s.serial) if s.serial else ("user_defined_name", s.user_id)
        infos = [info.property_dict for info in self._harvester.device_info_list]
        matches = [i for i, info in enumerate(infos) if info.get(key) == want]
        if len(matches) != 1:
            found = (
                ", ".join(
                    f"{info.get('serial_number')} ({info.get('user_defined_name') or info.get('id_')})"
                    for info in infos
                )
                or "none"
            )
            problem = "no camera" if not matches else f"{len(matches)} cameras"
            raise DeviceError(
                f"{self._name}: {problem} with {key} {want!r} on producer {str(s.cti_file)!r} "
                f"(found: {found}); fix the camera's {'serial' if s.serial else 'user_id'} setting"
            )
        return matches[0]

    def _configure(self) -> tuple[int, int]:
        s = self.settings
        self._set(self._required("device_pixel_format", "PixelFormat"), self.device_format, "PixelFormat")
        offsets = [self._node("OffsetY"), self._node("OffsetX")]
        if s.roi_shape_px:
            for node in offsets:
                if node is not None:
                    self._set(node, 0, "the ROI offset")
            if s.sensor_shape_px:
                sensor = (self._node("HeightMax", "SensorHeight"), self._node("WidthMax", "SensorWidth"))
                if all(n is not None for n in sensor) and tuple(n.value for n in sensor) != tuple(s.sensor_shape_px):
                    raise DeviceError(
                        f"{self._name}: the sensor is {sensor[0].value} × {sensor[1].value} px, "
                        f"sensor_shape_px says {tuple(s.sensor_shape_px)}; fix sensor_shape_px"
                    )
            (rows, cols), (r0, c0) = s.roi_shape_px, s.roi_offset_px
            self._set(self._required("roi_shape_px", "Height"), int(rows), "Height")
            self._set(self._required("roi_shape_px", "Width"), int(cols), "Width")
            if (r0, c0) != (0, 0):
                self._set(self._required("roi_offset_px", "OffsetY"), int(r0), "OffsetY")
                self._set(self._required("roi_offset_px", "OffsetX"), int(c0), "OffsetX")
        if s.gain is not None:
            self._set(self._required("gain", "Gain", "GainRaw"), s.gain, "Gain")
        if s.trigger == "software":
            selector = self._node("TriggerSelector")
            if selector is not None:
                self._set(selector, "FrameStart", "TriggerSelector")
            self._set(self._required("trigger: software", "TriggerMode"), "On", "TriggerMode")
            self._set(self._required("trigger: software", "TriggerSource"), "Software", "TriggerSource")
            self._required("trigger: software", "TriggerSoftware")
        else:
            mode = self._node("TriggerMode")
            if mode is not None:
                self._set(mode, "Off", "TriggerMode")
            if s.frame_rate_hz is not None:
                enable = self._node("AcquisitionFrameRateEnable")
                if enable is not None:
                    self._set(enable, True, "AcquisitionFrameRateEnable")
                self._set(
                    self._required("frame_rate_hz", "AcquisitionFrameRate", "AcquisitionFrameRateAbs"),
                    float(s.frame_rate_hz),
                    "AcquisitionFrameRate",
                )
        self._exposure_node = None
        if s.exposure_control:
            auto = self._node("ExposureAuto")
            if auto is not None:
                self._set(auto, "Off", "ExposureAuto")
            self._exposure_node = self._required(
                "exposure_s (or set exposure_control: false)", "ExposureTime", "ExposureTimeAbs"
            )
        return int(self._required("the frame size", "Height").value), int(
            self._required("the frame size", "Width").value
        )

    def _disconnect(self) -> None:
        ia, self._ia, self._nodes = self._ia, None, None
        if ia is not None:
            for step in (ia.stop, ia.destroy):
                try:
                    step()
                except Exception:  # a device already gone fails to stop; it must still be released
                    pass
        if self._harvester is not None:
            self._harvester = None
            PRODUCERS.release(Path(self.settings.cti_file))

    def _set_device_exposure(self, exposure_s: float) -> None:
        node = self._exposure_node
        if node is None:
            return
        us = exposure_s * 1e6
        lo, hi = float(node.min), float(node.max)
        if not lo <= us <= hi:
            raise DeviceError(
                f"{self._name}: exposure {exposure_s:g} s is outside the camera's {lo:g}–{hi:g} µs; "
                "set exposure_s (and exposure_min_s/max_s) within it"
            )
        self._set(node, us, "ExposureTime")

    def _fetch(self, timeout_s: float) -> Acquisition:
        from genicam.gentl import GenericException, TimeoutException

        if self._ia is None:
            raise DeviceDisconnected(f"{self._name}: the camera is not connected; re-open it")
        try:
            if self.settings.trigger == "software":
                self._nodes.TriggerSoftware.execute()
            buffer = self._ia.fetch(timeout=timeout_s)
        except TimeoutException:
            raise DeviceTimeout(
                f"{self._name}: no frame within {timeout_s:g} s; check the trigger/frame rate and "
                "that exposure_s is shorter than the wait"
            ) from None
        except GenericException as exc:
            raise DeviceDisconnected(
                f"{self._name}: the frame wait failed ({' '.join(str(exc).split())}): the camera "
                "or its stream is gone; check power and cable, or set reconnect_attempts"
            ) from None
        try:
            component = buffer.payload.components[0]
            data = self._mono(component)
            return Acquisition(data, self._timestamp_ns(buffer), int(buffer.frame_id))
        finally:
            buffer.queue()

    def _mono(self, component) -> np.ndarray:
        rows, cols = int(component.height), int(component.width)
        data = np.asarray(component.data)
        channels = int(component.num_components_per_pixel)
        if data.size == rows * cols * channels and channels == 1:
            # Harvesters hands 10/12/16-bit formats, packed ones included, as uint16 already.
            return data.reshape(rows, cols).astype(self.dtype, copy=True)
        return to_mono(data.tobytes(), self.device_format, rows, cols)

    def _timestamp_ns(self, buffer) -> int:
        """The device clock in ns, or the host's where the producer has none."""
        from genicam.gentl import GenericException

        try:
            return int(buffer.timestamp_ns)
        except (GenericException, AttributeError):
            pass
        try:
            ticks, hz = buffer.timestamp, buffer.timestamp_frequency
            if ticks and hz:
                return int(ticks * 1e9 / hz)
        except (GenericException, AttributeError):
            pass
        self.timestamp_source = "host"
        return time.monotonic_ns()
