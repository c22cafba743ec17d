"""The Aravis driver against Aravis' own fake camera (``Aravis.enable_interface("Fake")``:
device Fake_1, serial 1, no network needed); skipped, with the reason, where the Aravis
typelib or PyGObject is missing."""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import pytest
from _driver_fakes import require_aravis

from drivers.protocols import DeviceDisconnected, DeviceError, DeviceTimeout, DriverContext

require_aravis()

from drivers.aravis.camera import AravisCamera  # noqa: E402


def camera(**settings) -> AravisCamera:
    base = {
        "serial": "1",
        "fake_interface": True,
        "pixel_format": "Mono8",
        "roi_shape_px": [32, 48],
        "frame_rate_hz": 500,
    }
    return AravisCamera(AravisCamera.Settings.model_validate({**base, **settings}), DriverContext())


def test_roi_format_exposure_and_gain_reach_the_camera():
    with camera(pixel_format="Mono16", roi_shape_px=[40, 56], roi_offset_px=[6, 12], exposure_s="2ms", gain=3) as cam:
        frame = cam.grab(timeout_s=2.0)
        region = cam._camera.get_region()
        assert (region.x, region.y, region.width, region.height) == (12, 6, 56, 40)
        assert cam._camera.get_exposure_time() == pytest.approx(2000)
        assert cam._camera.get_gain() == pytest.approx(3)
        assert cam._camera.get_pixel_format_as_string() == "Mono16"
    assert frame.data.shape == (40, 56) and frame.data.dtype == np.uint16


def test_frame_ids_cross_the_16_bit_wrap_without_drops():
    with camera(frame_rate_hz=1000, num_buffers=64) as cam:
        first = cam.grab(timeout_s=2.0).frame_id
        assert first > 65000  # Aravis' fake starts its block ids near the wrap
        ids = [first] + [cam.grab(timeout_s=2.0).frame_id for _ in range(65535 - first + 5)]
        stats = cam.stats
    assert ids[-1] > 65535  # crossed it: 65535 → 1 became 65536
    assert stats.drops == sum(b - a - 1 for a, b in pairwise(ids))
    assert all(b > a for a, b in pairwise(ids))


def test_software_trigger_and_timeouts():
    with camera(trigger="software", frame_rate_hz=None) as cam:
        frames = [cam.grab(timeout_s=2.0) for _ in range(2)]
        assert frames[1].frame_id == frames[0].frame_id + 1
    with camera(frame_rate_hz=1) as cam:
        cam.grab(timeout_s=3.0)
        with pytest.raises(DeviceTimeout, match="AravisCamera 1: no frame within 0.2 s"):
            cam.grab(timeout_s=0.2)
        assert cam.stats.timeouts == 1


def test_a_lost_camera_raises_or_reconnects():
    with camera() as cam:
        cam.grab(timeout_s=2.0)
        cam._camera.get_device().emit("control-lost")  # what Aravis emits when the heartbeat fails
        with pytest.raises(DeviceDisconnected, match="stopped answering .*or set reconnect_attempts"):
            cam.grab(timeout_s=2.0)
    with camera(reconnect_attempts=1) as cam:
        cam.grab(timeout_s=2.0)
        cam._camera.get_device().emit("control-lost")
        assert cam.grab(timeout_s=2.0).data.shape == (32, 48) and cam.reconnects == 1


def test_errors_name_the_camera_and_the_fix():
    with pytest.raises(
        DeviceError, match="no GigE Vision camera with serial 'X9' \\(found: 1\\); fix the camera's serial"
    ):
        camera(serial="X9").open()
    with pytest.raises(DeviceError, match="setting PixelFormat to 'Mono12' failed"):
        camera(pixel_format="Mono12").open()
