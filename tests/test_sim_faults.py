"""Injected faults fire exactly at their count, and the stats say so."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest
from _drivers_fixtures import sim_bench, zernike_phase

from drivers.protocols import DeviceDisconnected, DeviceError, DeviceTimeout
from drivers.sim.faults import CameraFaults, SLMFaults

D_SLM = 560


def grab_outcomes(camera, n):
    """For grabs 1 … n: the frame, or the exception type it raised."""
    outcomes = []
    for _ in range(n):
        try:
            outcomes.append(camera.grab())
        except DeviceError as exc:
            outcomes.append(type(exc))
    return outcomes


def test_timeouts_fire_at_their_grabs_and_are_counted():
    bench = sim_bench(wfs={"faults": {"timeout_at_frames": [2, 4]}})
    with bench:
        outcomes = grab_outcomes(bench.wfs_camera, 5)
        stats = bench.wfs_camera.stats
    assert [o if isinstance(o, type) else "frame" for o in outcomes] == [
        "frame",
        DeviceTimeout,
        "frame",
        DeviceTimeout,
        "frame",
    ]
    assert [o.frame_id for o in outcomes if not isinstance(o, type)] == [1, 2, 3]  # a timeout uses no id
    assert (stats.frames, stats.timeouts, stats.drops) == (3, 2, 0)


def test_dropped_frames_skip_ids_and_are_counted():
    bench = sim_bench(science={"faults": {"drop_every": 3}})
    with bench:
        ids = [bench.science_camera.grab().frame_id for _ in range(6)]
        stats = bench.science_camera.stats
    assert ids == [1, 2, 4, 5, 7, 8]
    assert (stats.frames, stats.drops, stats.timeouts) == (6, 2, 0)


def test_stuck_frame_repeats_the_previous_data_with_a_new_id():
    bench = sim_bench(wfs={"faults": {"stuck_at_frames": [3]}})
    with bench:
        frames = []
        for k in range(4):
            bench.slm.write(zernike_phase(D_SLM, {2: 0.5 * k}))  # every state images differently
            frames.append(bench.wfs_camera.grab())
    assert [f.frame_id for f in frames] == [1, 2, 3, 4]
    assert not np.array_equal(frames[1].data, frames[0].data)
    assert np.array_equal(frames[2].data, frames[1].data)
    assert frames[2].data is not frames[1].data
    assert not np.array_equal(frames[3].data, frames[2].data)


def test_camera_disconnect_lasts_until_reopened():
    bench = sim_bench(wfs={"faults": {"disconnect_at_frame": 3}})
    camera = bench.wfs_camera
    with bench:
        outcomes = grab_outcomes(camera, 4)
        assert [o if isinstance(o, type) else "frame" for o in outcomes] == [
            "frame",
            "frame",
            DeviceDisconnected,
            DeviceDisconnected,
        ]
        camera.close()
        camera.open()
        assert camera.grab().frame_id == 1 and camera.stats.frames == 1


def test_slm_write_error_fires_once_and_the_panel_keeps_its_frame():
    tilt, coma = zernike_phase(D_SLM, {2: 1.0}), zernike_phase(D_SLM, {7: 1.0})
    bench = sim_bench(slm={"faults": {"write_error_at_writes": [2]}})
    with bench:
        light_path = bench.slm.light_path
        bench.slm.write(tilt)  # write 1 (open()'s flat frame is write 0)
        seen = light_path.model_field()
        with pytest.raises(DeviceError, match="write 2") as error:
            bench.slm.write(coma)
        assert not isinstance(error.value, DeviceDisconnected)
        assert light_path.model_field() is seen
        bench.slm.write(coma)  # write 3 goes through
        assert light_path.model_field() is not seen


def test_slm_disconnect_lasts_until_reopened_and_close_still_releases_it():
    bench = sim_bench(slm={"faults": {"disconnect_at_write": 2}})
    slm = bench.slm
    slm.open()
    slm.write(np.ones((D_SLM, D_SLM)))
    for _ in range(2):
        with pytest.raises(DeviceDisconnected):
            slm.write(np.ones((D_SLM, D_SLM)))
    with pytest.raises(DeviceDisconnected):
        slm.close()  # it could not go flat, and says so ...
    assert not slm.is_open  # ... but it is released
    slm.open()
    assert (slm.levels == slm.flat_level).all()
    slm.close()


@pytest.mark.parametrize(
    "model, settings, key",
    [
        (CameraFaults, {"stuck_at_frames": [1]}, "stuck_at_frames"),
        (CameraFaults, {"drop_every": 1}, "drop_every"),
        (CameraFaults, {"timeout_at_frames": [0]}, "timeout_at_frames"),
        (CameraFaults, {"timeout_at": [2]}, "timeout_at"),
        (SLMFaults, {"disconnect_at_write": 0}, "disconnect_at_write"),
    ],
)
def test_fault_settings_are_checked(model, settings, key):
    with pytest.raises(pydantic.ValidationError, match=key):
        model.model_validate(settings)
