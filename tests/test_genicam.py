"""The GenICam driver against the real GenTL producer of the genicam wheel (viky.cti: three
simulated cameras, serials 0, 1, 2; Mono8/RGBa8; no exposure, gain, offset or trigger nodes)."""

from __future__ import annotations

import time
from itertools import pairwise

import numpy as np
import pytest
from _driver_fakes import viky_cti

from drivers.genicam.camera import GenICamCamera
from drivers.protocols import DeviceDisconnected, DeviceError, DeviceTimeout, DriverContext


def camera(**settings) -> GenICamCamera:
    base = {
        "cti_file": str(viky_cti()),
        "serial": "1",
        "pixel_format": "Mono8",
        "roi_shape_px": [100, 120],
        "exposure_control": False,
    }
    return GenICamCamera(GenICamCamera.Settings.model_validate({**base, **settings}), DriverContext())


def test_by_serial_roi_frame_rate_and_colour_to_mono():
    cam = camera(device_pixel_format="RGBa8", roi_shape_px=[110, 130], frame_rate_hz=50)
    with cam:
        frame = cam.grab(timeout_s=2.0)
        nodes = cam._nodes
        assert (nodes.Width.value, nodes.Height.value, nodes.PixelFormat.value) == (130, 110, "RGBa8")
        assert nodes.AcquisitionFrameRate.value == pytest.approx(50)
        assert cam._ia.device.module.serial_number == "1"
    assert frame.data.shape == (110, 130) and frame.data.dtype == np.uint8 and frame.pixel_format == "Mono8"
    assert frame.data.std() > 0  # an image, not a constant
    assert cam.timestamp_source == "host"  # viky has no device timestamps


def test_a_user_id_the_producer_cannot_report_matches_nothing():
    # Harvesters' own search would skip the devices that cannot report it and pick one anyway.
    with pytest.raises(DeviceError) as err:
        GenICamCamera(
            GenICamCamera.Settings.model_validate(
                {"cti_file": str(viky_cti()), "user_id": "wfs", "exposure_control": False}
            ),
            DriverContext(),
        ).open()
    message = str(err.value)
    assert "no camera with user_defined_name 'wfs'" in message and "found: 0 (VikyTL_DEV_red), 1" in message
    assert "fix the camera's user_id setting" in message and "\n" not in message
    with pytest.raises(DeviceError, match="no camera with serial_number '7'"):
        camera(serial="7").open()


@pytest.mark.parametrize(
    "settings, node, setting",
    [
        (dict(gain=2.0), "Gain node (nor GainRaw)", "which gain needs"),
        (dict(trigger="software"), "TriggerMode node", "which trigger: software needs"),
        (
            dict(exposure_control=True),
            "ExposureTime node (nor ExposureTimeAbs)",
            "which exposure_s (or set exposure_control: false) needs",
        ),
        (dict(roi_offset_px=[4, 8]), "OffsetY node", "which roi_offset_px needs"),
    ],
)
def test_a_missing_node_is_named(settings, node, setting):
    with pytest.raises(DeviceError) as err:
        camera(**settings).open()
    assert str(err.value).startswith(f"GenICamCamera 1: the camera has no {node}, {setting}; ")
    assert "\n" not in str(err.value)
    with camera() as cam:  # the failed open released the camera
        cam.grab(timeout_s=2.0)


def test_a_value_out_of_range_names_the_node():
    with pytest.raises(DeviceError, match="setting Width to 801 failed .*Max = 800.*; choose a value"):
        camera(roi_shape_px=[100, 801]).open()


def test_timeouts_and_drops_from_the_producer():
    with camera(frame_rate_hz=1) as cam:
        with pytest.raises(DeviceTimeout, match="GenICamCamera 1: no frame within 0.2 s"):
            cam.grab(timeout_s=0.2)
        assert cam.stats.timeouts == 1
    with camera(frame_rate_hz=100, num_buffers=2) as cam:
        ids = [cam.grab(timeout_s=2.0).frame_id]
        time.sleep(0.3)  # ~30 frames for 2 buffers: the producer drops the rest
        ids += [cam.grab(timeout_s=2.0).frame_id for _ in range(3)]
        stats = cam.stats
    assert stats.drops == sum(b - a - 1 for a, b in pairwise(ids)) > 0


def lose_stream(cam):
    """What a vanished device does to the producer: its data stream handle is gone."""
    cam._ia._data_streams[0].module.close()


def test_a_lost_device_raises_or_reconnects():
    with camera() as cam:
        cam.grab(timeout_s=2.0)
        lose_stream(cam)
        with pytest.raises(
            DeviceDisconnected,
            match="the frame wait failed .*: the camera or its stream is gone; "
            "check power and cable, or set reconnect_attempts",
        ):
            cam.grab(timeout_s=2.0)
    with camera(reconnect_attempts=1) as cam:
        cam.grab(timeout_s=2.0)
        lose_stream(cam)
        frame = cam.grab(timeout_s=2.0)
        assert cam.reconnects == 1 and frame.data.shape == (100, 120)


def test_a_missing_producer_names_the_setting(tmp_path):
    with pytest.raises(DeviceError, match="cti_file '.*nope.cti' does not exist; set the camera's cti_file"):
        camera(cti_file=str(tmp_path / "nope.cti")).open()


def test_16_bit_frame_ids_wrap():
    cam = camera(frame_id_bits=16)
    assert (cam.frame_id_modulus, cam.frame_id_skips_zero) == (65536, True)
    assert (camera().frame_id_modulus) is None
