"""The Emergent driver against a fake EVT_Py (the wrapper's API over a fake eSDK library with
real cffi structs): serial selection, wire formats, ROI, exposure, gain, 16-bit frame ids,
timestamps, timeouts and lost links."""

from __future__ import annotations

import numpy as np
import pytest
from _driver_fakes import FAKES, evt_world

from drivers.emergent.camera import EmergentCamera
from drivers.protocols import DeviceDisconnected, DeviceError, DeviceTimeout, DriverContext


@pytest.fixture
def world():
    world = evt_world()
    world.reset()
    yield world
    world.reset()


def camera(**settings) -> EmergentCamera:
    base = {"serial": "EMU-7", "evt_py_dir": str(FAKES / "evt")}
    return EmergentCamera(EmergentCamera.Settings.model_validate({**base, **settings}), DriverContext())


BITS = {"Mono8": 8, "Mono10": 10, "Mono10Packed": 10, "Mono12": 12, "Mono12Packed": 12}


@pytest.mark.parametrize("device_format", list(BITS))
def test_frames_arrive_as_the_camera_sent_them(device_format, world):
    world.add("EMU-7")
    world.add("EMU-8")
    rng = np.random.default_rng(11)
    sent = []

    def source(cam, rows, cols, bits):
        assert cam.serial == "EMU-7" and (rows, cols) == (40, 60)
        sent.append(rng.integers(0, 2**bits, (rows, cols)))
        return sent[-1]

    world.frame_source = source
    delivered = {8: "Mono8", 10: "Mono10", 12: "Mono12"}[BITS[device_format]]
    cam = camera(
        pixel_format=delivered,
        device_pixel_format=device_format,
        roi_shape_px=[40, 60],
        roi_offset_px=[100, 200],
        exposure_s="2ms",
        gain=300,
    )
    with cam:
        frames = [cam.grab(timeout_s=1.0) for _ in range(3)]
        fake = world.cameras["EMU-7"]
        assert fake.enums["PixelFormat"] == device_format
        assert (fake.params["Height"], fake.params["Width"], fake.params["OffsetY"], fake.params["OffsetX"]) == (
            40,
            60,
            100,
            200,
        )
        assert (fake.params["Exposure"], fake.params["Gain"]) == (2000, 300)
    for frame, image in zip(frames, sent, strict=True):
        assert frame.data.dtype == (np.uint8 if device_format == "Mono8" else np.uint16)
        assert np.array_equal(frame.data, image)
    # Device timestamps: the fake's clock advances by the exposure (2 ms) per frame.
    assert np.diff([f.device_timestamp_ns for f in frames]).tolist() == [2_000_000, 2_000_000]
    assert not world.cameras["EMU-7"].opened


def test_frame_ids_unwrap_and_count_drops_across_the_16_bit_wrap(world):
    world.add("EMU-7", first_frame_id=65533, drop_ids={65535, 2})
    with camera() as cam:
        ids = [cam.grab(timeout_s=1.0).frame_id for _ in range(4)]
        stats = cam.stats
    # raw 65533, 65534, (65535 lost), 1, (2 lost), 3: GVSP never sends block id 0
    assert ids == [65533, 65534, 65536, 65538]
    assert (stats.frames, stats.drops) == (4, 2)


def test_unknown_serial_lists_what_was_found(world):
    world.add("EMU-1")
    world.add("EMU-2")
    with pytest.raises(DeviceError) as err:
        camera().open()
    assert str(err.value) == (
        "EmergentCamera EMU-7: no Emergent camera with serial 'EMU-7' (found: EMU-1, EMU-2); "
        "fix the camera's serial setting or check its network link"
    )


def test_a_frame_wait_times_out_instead_of_blocking(world):
    world.add("EMU-7")
    with camera() as cam:
        cam.grab(timeout_s=1.0)
        world.cameras["EMU-7"].stalled = True
        with pytest.raises(DeviceTimeout, match="EmergentCamera EMU-7: no frame within 0.05 s; check") as err:
            cam.grab(timeout_s=0.05)
        assert "\n" not in str(err.value) and cam.stats.timeouts == 1
        assert world.cameras["EMU-7"].last_wait_ms == 50  # not EVT_INFINITE, as EVT_Py's get_frame() passes
        world.cameras["EMU-7"].stalled = False
        cam.grab(timeout_s=1.0)


def test_a_lost_link_raises_or_reconnects_when_configured(world):
    fake = world.add("EMU-7", link_drops=1)
    with camera() as cam:
        with pytest.raises(
            DeviceDisconnected, match="the camera or its link is lost; check power and cable, or set reconnect_attempts"
        ):
            cam.grab(timeout_s=1.0)
    fake.link_drops = 1
    with camera(reconnect_attempts=2) as cam:
        frame = cam.grab(timeout_s=1.0)
        assert frame.data.shape == cam.shape and cam.reconnects == 1
        fake.lost = True  # gone for good: the re-opens fail too
        with pytest.raises(DeviceDisconnected, match="2 reconnection\\(s\\) failed"):
            cam.grab(timeout_s=1.0)
    assert not fake.opened


def test_software_trigger_makes_one_frame_per_grab(world):
    fake = world.add("EMU-7")
    with camera(trigger="software") as cam:
        cam.grab(timeout_s=1.0)
        cam.grab(timeout_s=1.0)
        assert fake.enums["TriggerMode"] == "On" and fake.calls.count("TriggerSoftware") == 2
        assert fake.triggers == 0


@pytest.mark.parametrize(
    "setup, settings, words",
    [
        (dict(missing=("Gain",)), dict(gain=10), "set_param_uint32 'Gain' failed"),
        (
            dict(formats=("Mono8",)),
            dict(pixel_format="Mono12", device_pixel_format="Mono12Packed"),
            "set_enum_str 'PixelFormat' failed",
        ),
        ({}, dict(exposure_s="2s", exposure_max_s="3s"), "outside the camera's 5–1000000 µs"),
    ],
)
def test_settings_the_camera_refuses_name_the_parameter(setup, settings, words, world):
    fake = world.add("EMU-7", **setup)
    with pytest.raises(DeviceError) as err:
        camera(**settings).open()
    assert words in str(err.value) and "\n" not in str(err.value)
    assert not fake.opened  # released after the failed open


def test_evt_py_missing_names_the_setting(world, tmp_path):
    import sys

    saved = {k: sys.modules.pop(k) for k in list(sys.modules) if k.startswith("EVT_Py")}
    path = [p for p in sys.path if p == str(FAKES / "evt")]
    for p in path:
        sys.path.remove(p)
    try:
        with pytest.raises(
            DeviceError,
            match="EVT_Py .* cannot be imported from evt_py_dir .*; install the eSDK and set the camera's evt_py_dir",
        ):
            camera(evt_py_dir=str(tmp_path)).open()
    finally:
        sys.modules.update(saved)
        sys.path[:0] = path
