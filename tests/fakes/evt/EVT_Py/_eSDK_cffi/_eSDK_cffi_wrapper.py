"""Fake of EVT_Py's private layer: the cffi FFI (``_g_ffi``, the eSDK C structs), the loaded C
library (``_g_lib``, here ``FakeEmergentLibrary``: the eSDK C functions in Python, on real cffi
structs) and the ``_Evt*`` classes the public API wraps.

``WORLD`` is the fake's test control: the cameras it pretends are on the network, what
their frames show (``frame_source``), and faults (``stall``: no frames, GetFrame times out;
``lose``: the camera is gone, every call fails).
"""

from __future__ import annotations

import errno
import time
from dataclasses import dataclass, field

import numpy as np
from cffi import FFI
from fakes.pixels import pack_fast

EVT_SUCCESS = 0
EVT_ERROR_ENODEV = 19
EVT_ERROR_INVAL = 22
EVT_ERROR_TIMEDOUT = 138  # emergenterrors.h numbers errors as Windows' errno.h does
EVT_INFINITE = -1
_ENUM_STR_MAX_SIZE = 256

_g_ffi = FFI()
_g_ffi.cdef("""
    typedef void* Camera_Handle;
    typedef struct { char currentIp[16]; char macAddress[18]; char serialNumber[16]; } LabviewDeviceInfo;
    typedef struct { int countDevice; uint64_t privateData; } LabviewDeviceSet;
    typedef struct {
        bool disableHeartbeat; unsigned long long lineReorderCPUMask; int gpuDirectDeviceId;
    } CameraOpenParams;
    typedef struct EmergentFrame {
        int pixel_type; unsigned int size_x; unsigned int size_y; int stride;
        unsigned int offset_x; unsigned int offset_y; unsigned int padding_x; unsigned int padding_y;
        unsigned int trailer_size_y; unsigned short frame_id; unsigned char* imagePtr; unsigned int bufferSize;
        unsigned long long timestamp; unsigned long long nsecs; int convertColor; int convertBitDepth;
        unsigned char privateData[256];
    } EmergentFrame;
""")

GVSP = {"Mono8": 17301505, "Mono10": 17825795, "Mono10Packed": 17563652, "Mono12": 17825797, "Mono12Packed": 17563654}
BYTES_PER_PIXEL = {"Mono8": 1.0, "Mono10": 2.0, "Mono12": 2.0, "Mono10Packed": 1.5, "Mono12Packed": 1.5}
BITS = {"Mono8": 8, "Mono10": 10, "Mono12": 12, "Mono10Packed": 10, "Mono12Packed": 12}


@dataclass
class FakeCamera:
    serial: str
    sensor: tuple[int, int] = (620, 812)  # (rows, cols)
    formats: tuple[str, ...] = tuple(GVSP)
    first_frame_id: int = 1
    frame_interval_ns: int = 2_000_000
    params: dict = field(default_factory=dict)
    enums: dict = field(default_factory=dict)
    stalled: bool = False
    lost: bool = False
    link_drops: int = 0  # frame waits that fail as a lost link would, then the camera answers again
    drop_ids: set = field(default_factory=set)  # block ids the camera skips (frames lost on the wire)
    missing: tuple = ()  # parameters this model does not have
    opened: bool = False
    streaming: bool = False
    acquiring: bool = False
    triggers: int = 0
    last_wait_ms: int | None = None  # the timeout of the last EVT_CameraGetFrame (EVT_INFINITE = -1)
    calls: list = field(default_factory=list)

    def __post_init__(self):
        rows, cols = self.sensor
        self.params = {
            "Width": cols,
            "Height": rows,
            "OffsetX": 0,
            "OffsetY": 0,
            "Exposure": 1000,
            "Gain": 256,
            "FrameRate": 100,
            **self.params,
        }
        for name in self.missing:
            self.params.pop(name, None)
        self.limits = {
            "Width": (4, cols),
            "Height": (2, rows),
            "OffsetX": (0, cols - 4),
            "OffsetY": (0, rows - 2),
            "Exposure": (5, 1_000_000),
            "Gain": (0, 4095),
            "FrameRate": (1, 500),
        }
        self.enums = {"PixelFormat": "Mono8", "TriggerMode": "Off", "TriggerSource": "Software", **self.enums}
        self.next_id = self.first_frame_id
        self.clock_ns = 0
        self.queue: list = []


def default_frame_source(camera: FakeCamera, rows: int, cols: int, bits: int) -> np.ndarray:
    """A gradient that moves one pixel per frame, within the bit depth."""
    y, x = np.mgrid[:rows, :cols]
    return ((x + y + camera.clock_ns // camera.frame_interval_ns) % 2**bits).astype(np.uint16)


class World:
    def __init__(self):
        self.reset()

    def reset(self, *serials: str) -> None:
        self.cameras = {s: FakeCamera(s) for s in serials}
        self.frame_source = default_frame_source

    def add(self, serial: str, **kwargs) -> FakeCamera:
        self.cameras[serial] = FakeCamera(serial, **kwargs)
        return self.cameras[serial]


WORLD = World()


class FakeEmergentLibrary:
    """The eSDK C functions, as ``ffi.dlopen(libEmergentCameraC.so)`` would give them."""

    def __init__(self):
        self._handles: dict[int, FakeCamera] = {}
        self._buffers: dict[int, object] = {}  # address → cffi buffer kept alive

    def _camera(self, handle) -> FakeCamera | None:
        return self._handles.get(int(_g_ffi.cast("uintptr_t", handle)))

    # system
    def EVT_ListDevices(self, device_set):
        device_set.countDevice = len(WORLD.cameras)
        return EVT_SUCCESS

    def EVT_GetDeviceInfo(self, device_set, info, index):
        info.serialNumber = list(WORLD.cameras)[index].encode()
        return EVT_SUCCESS

    def EVT_DeviceInfoSetCleanup(self, device_set):
        return None

    def EVT_CameraOpenParams_Init(self, params):
        params.disableHeartbeat, params.lineReorderCPUMask, params.gpuDirectDeviceId = False, 0xF, -1
        return None

    def EVT_CameraOpen_Ex(self, handle_out, device_set, index, params):
        camera = list(WORLD.cameras.values())[index]
        if camera.lost:
            return EVT_ERROR_ENODEV
        if camera.opened:
            return errno.EBUSY
        camera.opened = True
        key = id(camera)
        self._handles[key] = camera
        handle_out[0] = _g_ffi.cast("void*", key)
        return EVT_SUCCESS

    def EVT_CameraClose(self, handle):
        camera = self._camera(handle)
        if camera is None:
            return EVT_ERROR_INVAL
        camera.opened = camera.streaming = camera.acquiring = False
        camera.queue.clear()
        return EVT_SUCCESS

    # streaming
    def EVT_CameraOpenStream(self, handle):
        camera = self._camera(handle)
        if camera is None or camera.lost:
            return EVT_ERROR_ENODEV
        camera.streaming = True
        return EVT_SUCCESS

    def EVT_CameraCloseStream(self, handle):
        camera = self._camera(handle)
        if camera is None:
            return EVT_ERROR_INVAL
        camera.streaming = camera.acquiring = False
        camera.queue.clear()
        return EVT_SUCCESS

    def EVT_AllocateFrameBuffer(self, handle, frame, buffer_type):
        fmt = next(k for k, v in GVSP.items() if v == frame.pixel_type)
        size = int(frame.size_x * frame.size_y * BYTES_PER_PIXEL[fmt])
        buf = _g_ffi.new("unsigned char[]", size)
        frame.imagePtr, frame.bufferSize = buf, size
        self._buffers[int(_g_ffi.cast("uintptr_t", buf))] = buf
        return EVT_SUCCESS

    def EVT_ReleaseFrameBuffer(self, handle, frame):
        self._buffers.pop(int(_g_ffi.cast("uintptr_t", frame.imagePtr)), None)
        return EVT_SUCCESS

    def EVT_CameraQueueFrame(self, handle, frame):
        camera = self._camera(handle)
        if camera is None or camera.lost:
            return EVT_ERROR_ENODEV
        camera.queue.append((frame.imagePtr, frame.bufferSize, frame.size_x, frame.size_y, frame.pixel_type))
        return EVT_SUCCESS

    def EVT_CameraGetFrame(self, handle, frame, timeout_ms):
        camera = self._camera(handle)
        if camera is not None:
            camera.last_wait_ms = timeout_ms
        if camera is None or camera.lost:
            return EVT_ERROR_ENODEV
        if camera.link_drops:
            camera.link_drops -= 1
            return EVT_ERROR_ENODEV
        waiting = (
            camera.stalled
            or not camera.acquiring
            or not camera.queue
            or (camera.enums["TriggerMode"] == "On" and camera.triggers == 0)
        )
        if waiting:
            if timeout_ms < 0:
                raise RuntimeError("EVT_CameraGetFrame(EVT_INFINITE) with no frame coming would block forever")
            time.sleep(timeout_ms / 1000)
            return EVT_ERROR_TIMEDOUT
        camera.triggers = max(0, camera.triggers - 1)
        ptr, size, cols, rows, pixel_type = camera.queue.pop(0)
        fmt = next(k for k, v in GVSP.items() if v == pixel_type)
        camera.clock_ns += max(camera.frame_interval_ns, camera.params["Exposure"] * 1000)
        image = WORLD.frame_source(camera, rows, cols, BITS[fmt])
        raw = pack_fast(image, {"Mono10": "Mono10", "Mono12": "Mono12"}.get(fmt, fmt))
        _g_ffi.memmove(ptr, raw, len(raw))
        frame.imagePtr, frame.bufferSize, frame.size_x, frame.size_y, frame.pixel_type = (
            ptr,
            size,
            cols,
            rows,
            pixel_type,
        )
        while camera.next_id in camera.drop_ids:
            camera.drop_ids.discard(camera.next_id)
            camera.next_id = camera.next_id % 65535 + 1
        frame.frame_id = camera.next_id
        camera.next_id = camera.next_id % 65535 + 1  # GVSP block ids: 65535 → 1, 0 is never sent
        frame.timestamp = camera.clock_ns
        return EVT_SUCCESS

    # parameters
    def _param(self, handle, name):
        camera = self._camera(handle)
        name = _g_ffi.string(name).decode()
        camera.calls.append(name)
        return camera, name

    def EVT_CameraGetUInt32Param(self, handle, name, out):
        camera, name = self._param(handle, name)
        if camera.lost:
            return EVT_ERROR_ENODEV
        if name not in camera.params:
            return EVT_ERROR_INVAL
        out[0] = camera.params[name]
        return EVT_SUCCESS

    def EVT_CameraSetUInt32Param(self, handle, name, value):
        camera, name = self._param(handle, name)
        if camera.lost:
            return EVT_ERROR_ENODEV
        if name not in camera.params:
            return EVT_ERROR_INVAL
        lo, hi = camera.limits[name]
        if not lo <= value <= hi or (name in ("Width", "Height", "OffsetX", "OffsetY") and camera.streaming):
            return EVT_ERROR_INVAL
        camera.params[name] = value
        return EVT_SUCCESS

    def EVT_CameraGetUInt32ParamMax(self, handle, name, out):
        camera, name = self._param(handle, name)
        if name not in camera.limits:
            return EVT_ERROR_INVAL
        out[0] = camera.limits[name][1]
        return EVT_SUCCESS

    def EVT_CameraGetUInt32ParamMin(self, handle, name, out):
        camera, name = self._param(handle, name)
        if name not in camera.limits:
            return EVT_ERROR_INVAL
        out[0] = camera.limits[name][0]
        return EVT_SUCCESS

    def EVT_CameraGetStringEnumParam(self, handle, name, buffer, size, value_size):
        camera, name = self._param(handle, name)
        if name not in camera.enums:
            return EVT_ERROR_INVAL
        value = camera.enums[name].encode()
        _g_ffi.memmove(buffer, value + b"\0", len(value) + 1)
        return EVT_SUCCESS

    def EVT_CameraSetEnumParam(self, handle, name, value):
        camera, name = self._param(handle, name)
        value = _g_ffi.string(value).decode()
        allowed = {
            "PixelFormat": camera.formats,
            "TriggerMode": ("On", "Off"),
            "TriggerSource": ("Software", "Hardware"),
        }
        if camera.lost:
            return EVT_ERROR_ENODEV
        if name not in allowed or value not in allowed[name] or (name == "PixelFormat" and camera.streaming):
            return EVT_ERROR_INVAL
        camera.enums[name] = value
        return EVT_SUCCESS

    def EVT_CameraGetValueEnumParam(self, handle, name, out):
        camera, name = self._param(handle, name)
        if name != "PixelFormat":
            return EVT_ERROR_INVAL
        out[0] = GVSP[camera.enums["PixelFormat"]]
        return EVT_SUCCESS

    def EVT_CameraExecuteCommand(self, handle, name):
        camera, name = self._param(handle, name)
        if camera.lost:
            return EVT_ERROR_ENODEV
        if name == "AcquisitionStart":
            camera.acquiring = True
        elif name == "AcquisitionStop":
            camera.acquiring = False
        elif name == "TriggerSoftware":
            camera.triggers += 1
        else:
            return EVT_ERROR_INVAL
        return EVT_SUCCESS


_g_lib = None


class EvtException(Exception):
    pass


def _call_evt_ffi(func_name: str, *args):
    result = getattr(_g_lib, func_name)(*args)
    if result is not None and result != 0:
        raise EvtException(f"[ERROR] {func_name} returned {result}")


class _EvtFrame:
    def __init__(self, frame_ffi):
        self._frame_ffi = frame_ffi
        self.update(frame_ffi)

    def update(self, frame_ffi):
        self.width, self.height, self.frame_id = frame_ffi.size_x, frame_ffi.size_y, frame_ffi.frame_id
        self.img_ptr = int(_g_ffi.cast("unsigned long long", frame_ffi.imagePtr))
        self.buffer_size, self.pixel_type = frame_ffi.bufferSize, frame_ffi.pixel_type


class _EvtCamera:
    def __init__(self, handle, camera_id: str):
        self._handle, self.id = handle, camera_id

    def open_stream(self):
        _call_evt_ffi("EVT_CameraOpenStream", self._handle)

    def close_stream(self):
        _call_evt_ffi("EVT_CameraCloseStream", self._handle)

    def allocate_frame(self):
        frame = _g_ffi.new("EmergentFrame*")
        frame.size_x, frame.size_y = self.get_param_uint32("Width"), self.get_param_uint32("Height")
        frame.pixel_type = self.get_enum_int("PixelFormat")
        _call_evt_ffi("EVT_AllocateFrameBuffer", self._handle, frame, 1)
        return _EvtFrame(frame)

    def release_frame(self, frame):
        _call_evt_ffi("EVT_ReleaseFrameBuffer", self._handle, frame._frame_ffi)

    def queue_frame(self, frame):
        _call_evt_ffi("EVT_CameraQueueFrame", self._handle, frame._frame_ffi)

    def get_frame(self):
        frame = _g_ffi.new("EmergentFrame*")
        _call_evt_ffi("EVT_CameraGetFrame", self._handle, frame, EVT_INFINITE)
        return _EvtFrame(frame)

    def execute_command(self, command):
        _call_evt_ffi("EVT_CameraExecuteCommand", self._handle, _g_ffi.new("char[]", command.encode()))

    def get_param_uint32(self, param):
        out = _g_ffi.new("unsigned int*")
        _call_evt_ffi("EVT_CameraGetUInt32Param", self._handle, _g_ffi.new("char[]", param.encode()), out)
        return out[0]

    def set_param_uint32(self, param, value):
        _call_evt_ffi("EVT_CameraSetUInt32Param", self._handle, _g_ffi.new("char[]", param.encode()), value)

    def get_max_param_uint32(self, param):
        out = _g_ffi.new("unsigned int*")
        _call_evt_ffi("EVT_CameraGetUInt32ParamMax", self._handle, _g_ffi.new("char[]", param.encode()), out)
        return out[0]

    def get_min_param_uint32(self, param):
        out = _g_ffi.new("unsigned int*")
        _call_evt_ffi("EVT_CameraGetUInt32ParamMin", self._handle, _g_ffi.new("char[]", param.encode()), out)
        return out[0]

    def get_enum_str(self, param):
        out = _g_ffi.new("char[]", _ENUM_STR_MAX_SIZE)
        _call_evt_ffi(
            "EVT_CameraGetStringEnumParam",
            self._handle,
            _g_ffi.new("char[]", param.encode()),
            out,
            _ENUM_STR_MAX_SIZE,
            _g_ffi.NULL,
        )
        return _g_ffi.string(out).decode()

    def set_enum_str(self, param, value):
        _call_evt_ffi(
            "EVT_CameraSetEnumParam",
            self._handle,
            _g_ffi.new("char[]", param.encode()),
            _g_ffi.new("char[]", value.encode()),
        )

    def get_enum_int(self, param):
        out = _g_ffi.new("unsigned int*")
        _call_evt_ffi("EVT_CameraGetValueEnumParam", self._handle, _g_ffi.new("char[]", param.encode()), out)
        return out[0]


class _EvtDeviceInfo:
    def __init__(self, camera_id, index, device_set):
        self.camera_id, self.dev_idx, self.device_set = camera_id, index, device_set


class _EvtDeviceList:
    def __init__(self, dev_infos):
        self.dev_infos = dev_infos


class _EvtCameraOpenParams:
    def __init__(self, params_ffi):
        self.open_params_ffi = params_ffi
        self.disable_heartbeat = params_ffi.disableHeartbeat
        self.line_reorder_cpu_mask = params_ffi.lineReorderCPUMask
        self.gpu_direct_device_id = params_ffi.gpuDirectDeviceId


class _EvtContext:
    def __init__(self):
        global _g_lib
        _g_lib = _g_lib or FakeEmergentLibrary()  # the real one dlopens $EMERGENT_DIR/eSDK/lib/libEmergentCameraC.so
        self._open_cameras = set()

    def list_devices(self):
        device_set = _g_ffi.new("LabviewDeviceSet*")
        _call_evt_ffi("EVT_ListDevices", device_set)
        infos = []
        for index in range(device_set.countDevice):
            info = _g_ffi.new("LabviewDeviceInfo*")
            _call_evt_ffi("EVT_GetDeviceInfo", device_set, info, index)
            infos.append(_EvtDeviceInfo(_g_ffi.string(info.serialNumber).decode(), index, device_set))
        return _EvtDeviceList(infos)

    def create_open_camera_params(self):
        params = _g_ffi.new("CameraOpenParams*")
        _call_evt_ffi("EVT_CameraOpenParams_Init", params)
        return _EvtCameraOpenParams(params)

    def open_camera(self, dev_info, params):
        handle = _g_ffi.new("Camera_Handle*")
        _call_evt_ffi("EVT_CameraOpen_Ex", handle, dev_info.device_set, dev_info.dev_idx, params.open_params_ffi)
        camera = _EvtCamera(handle[0], dev_info.camera_id)
        self._open_cameras.add(camera)
        return camera

    def close_camera(self, camera):
        _call_evt_ffi("EVT_CameraClose", camera._handle)
        self._open_cameras.discard(camera)
