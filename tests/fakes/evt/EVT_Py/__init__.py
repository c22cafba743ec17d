"""Fake of Emergent's EVT_Py (the eSDK's cffi wrapper): the same public classes and methods,
over the fake library of ``_eSDK_cffi._eSDK_cffi_wrapper`` (whose ``WORLD`` the tests control)."""

from enum import IntEnum

from ._eSDK_cffi._eSDK_cffi_wrapper import GVSP, EvtException, _EvtContext  # noqa: F401

EvtPixelFormat = IntEnum(
    "EvtPixelFormat",
    {"GVSP_PIX_UNKOWN": 0, **{f"GVSP_PIX_{k.upper().replace('PACKED', '_PACKED')}": v for k, v in GVSP.items()}},
)


class EvtFrame:
    def __init__(self, impl):
        self._impl = impl
        self.width, self.height, self.frame_id = impl.width, impl.height, impl.frame_id
        self.img_ptr, self.buffer_size = impl.img_ptr, impl.buffer_size
        self.pixel_type = EvtPixelFormat(impl.pixel_type)


class EvtCamera:
    def __init__(self, impl):
        self._impl, self.id = impl, impl.id

    def open_stream(self) -> None:
        self._impl.open_stream()

    def close_stream(self) -> None:
        self._impl.close_stream()

    def allocate_frame(self) -> EvtFrame:
        return EvtFrame(self._impl.allocate_frame())

    def release_frame(self, frame: EvtFrame) -> None:
        self._impl.release_frame(frame._impl)

    def queue_frame(self, frame: EvtFrame) -> None:
        self._impl.queue_frame(frame._impl)

    def get_frame(self) -> EvtFrame:  # blocks until a frame arrives, as the real one does
        return EvtFrame(self._impl.get_frame())

    def execute_command(self, command: str) -> None:
        self._impl.execute_command(command)

    def get_param_uint32(self, param: str) -> int:
        return self._impl.get_param_uint32(param)

    def set_param_uint32(self, param: str, val: int) -> None:
        self._impl.set_param_uint32(param, val)

    def get_max_param_uint32(self, param: str) -> int:
        return self._impl.get_max_param_uint32(param)

    def get_min_param_uint32(self, param: str) -> int:
        return self._impl.get_min_param_uint32(param)

    def get_enum_str(self, param: str) -> str:
        return self._impl.get_enum_str(param)

    def set_enum_str(self, param: str, enum_str: str) -> None:
        self._impl.set_enum_str(param, enum_str)

    def get_enum_int(self, param: str) -> int:
        return self._impl.get_enum_int(param)


class EvtDeviceInfo:
    def __init__(self, impl):
        self._impl, self.camera_id = impl, impl.camera_id


class EvtDeviceList:
    def __init__(self, impl):
        self._impl = impl
        self.dev_infos = [EvtDeviceInfo(x) for x in impl.dev_infos]


class EvtCameraOpenParams:
    def __init__(self, impl):
        self._impl = impl
        self.disable_heartbeat = impl.disable_heartbeat
        self.line_reorder_cpu_mask = impl.line_reorder_cpu_mask
        self.gpu_direct_device_id = impl.gpu_direct_device_id


class EvtContext:
    def __init__(self):
        self._impl = _EvtContext()

    def list_devices(self) -> EvtDeviceList:
        return EvtDeviceList(self._impl.list_devices())

    def create_open_camera_params(self) -> EvtCameraOpenParams:
        return EvtCameraOpenParams(self._impl.create_open_camera_params())

    def open_camera(self, dev_info: EvtDeviceInfo, open_params: EvtCameraOpenParams = None) -> EvtCamera:
        if open_params is None:
            open_params = self.create_open_camera_params()
        return EvtCamera(self._impl.open_camera(dev_info._impl, open_params._impl))

    def close_camera(self, cam: EvtCamera) -> None:
        self._impl.close_camera(cam._impl)
