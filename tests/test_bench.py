"""Bench: built from the registry by role, opened together, and always left flat and closed."""

from __future__ import annotations

import numpy as np
import pytest
from _drivers_fixtures import sim_bench, zernike_phase

from drivers.bench import Bench, build_bench
from drivers.protocols import DeviceError, DriverContext


class FailingCamera:
    """Stands in for a camera whose open() or close() raises."""

    kind = "camera"

    def __init__(self, fail_on: str):
        self.fail_on, self.closed = fail_on, False

    def open(self):
        if self.fail_on == "open":
            raise DeviceError("FailingCamera: open failed")

    def close(self):
        self.closed = True
        if self.fail_on == "close":
            raise DeviceError("FailingCamera: close failed")


def assert_flat(bench: Bench):
    assert (bench.slm.levels == bench.slm.flat_level).all()
    np.testing.assert_allclose(bench.slm.light_path.model_field(), bench.slm.light_path.flat_field(), atol=1e-6)
    assert np.abs(np.angle(bench.slm.light_path.model_field())).max() < 1e-6


def test_exception_inside_with_leaves_the_slm_flat_and_everything_closed():
    bench = sim_bench()
    with pytest.raises(ZeroDivisionError), bench:
        bench.slm.write(zernike_phase(560, {4: 3.0}))
        bench.wfs_camera.grab()
        1 / 0  # noqa: B018  (an exception raised inside the with block)
    assert_flat(bench)
    assert not any(device.is_open for device in bench.devices.values())


def test_close_closes_every_device_even_when_one_fails():
    sim = sim_bench()
    bench = Bench(sim.slm, sim.wfs_camera, FailingCamera("close"))
    bench.open()
    bench.slm.write(zernike_phase(560, {4: 3.0}))
    with pytest.raises(DeviceError, match="science_camera.close"):
        bench.close()
    assert not bench.slm.is_open and not bench.wfs_camera.is_open and bench.science_camera.closed
    assert_flat(sim)


def test_failing_cleanup_after_an_exception_keeps_the_original_exception():
    sim = sim_bench()
    bench = Bench(sim.slm, sim.wfs_camera, FailingCamera("close"))
    with pytest.warns(RuntimeWarning, match="science_camera.close"), pytest.raises(KeyError), bench:
        raise KeyError("the loop's own error")
    assert not bench.slm.is_open


def test_failed_open_closes_what_was_opened():
    sim = sim_bench()
    bench = Bench(sim.slm, sim.wfs_camera, FailingCamera("open"))
    with pytest.raises(DeviceError, match="open failed"):
        bench.open()
    assert not bench.slm.is_open and not bench.wfs_camera.is_open


def test_slm_disconnect_inside_with_still_closes_the_cameras():
    bench = sim_bench(slm={"faults": {"disconnect_at_write": 1}})
    with pytest.warns(RuntimeWarning, match="slm.safe_state"), pytest.raises(DeviceError, match="disconnected"):
        with bench:
            bench.slm.write(np.zeros((560, 560)))
    assert not any(device.is_open for device in bench.devices.values())


def test_build_bench_checks_roles_and_kinds():
    context = DriverContext()
    good = {"slm": ("sim-slm", {}), "wfs_camera": ("sim-wfs-camera", {}), "science_camera": ("sim-science-camera", {})}
    bench = build_bench(good, context)
    assert bench.slm.kind == "slm" and bench.wfs_camera.kind == bench.science_camera.kind == "camera"
    with pytest.raises(ValueError, match="'slm' uses driver 'sim-wfs-camera'"):
        build_bench({**good, "slm": ("sim-wfs-camera", {})}, DriverContext())
    with pytest.raises(ValueError, match="missing \\['science_camera'\\]"):
        build_bench({k: v for k, v in good.items() if k != "science_camera"}, DriverContext())
    with pytest.raises(ValueError, match="unknown \\['dm'\\]"):
        build_bench({**good, "dm": ("sim-slm", {})}, DriverContext())


def test_twins_of_one_bench_share_one_light_path():
    bench = sim_bench()
    assert bench.slm.light_path is bench.wfs_camera.light_path is bench.science_camera.light_path
    assert sim_bench().slm.light_path is not bench.slm.light_path


def test_a_second_slm_on_one_light_path_is_refused():
    bench = sim_bench()
    intruder = build_bench(
        {
            "slm": ("sim-slm", {"serial": "SIM-2"}),
            "wfs_camera": ("sim-wfs-camera", {}),
            "science_camera": ("sim-science-camera", {}),
        },
        bench.slm.context,
    ).slm
    with bench:
        with pytest.raises(DeviceError, match="already has an SLM"):
            intruder.open()
        assert not intruder.is_open
