"""``benchctl drivers check`` on the real bench config with every device on its fake, and
every failure mode the fakes can produce: one line naming the device and the fix, the other
devices still checked, the SLM left flat and the SDK released."""

from __future__ import annotations

import json

import pytest
from _driver_fakes import pulpos_on_fakes, viky_cti

from benchctl.cli import main

WFS, SCI = "WFS-SERIAL", "SCIENCE-SERIAL"


@pytest.fixture
def bench(tmp_path, fake_blink, monkeypatch):
    """``bench(edit=None) -> (config path, fake Blink, fake EVT world)``; cleaned up after."""
    monkeypatch.chdir(tmp_path)
    lights = []

    def make(edit=None, variant="pcie-legacy-8-8"):
        blink = fake_blink(variant)
        config, world, light = pulpos_on_fakes(tmp_path, blink, edit, light_preset="compact")
        lights.append((light, world))
        return config, blink, world

    yield make
    for light, world in lights:
        light.close()
        world.reset()


def check(config, capsys, *extra):
    status = main(["drivers", "check", "--config", str(config), "--frames", "6", "--timeout", "200ms", *extra])
    out, err = capsys.readouterr()
    return status, out, err.splitlines()


def assert_flat_and_released(blink, world):
    assert not blink.created and blink.log()[-1] == "Delete_SDK()"
    assert (blink.image() == 0).all()  # flat: level 0 shows phase 0
    assert not any(camera.opened for camera in world.cameras.values())


def test_every_device_passes_and_the_slm_drives_the_wfs(bench, capsys):
    config, blink, world = bench()
    status, out, err = check(config, capsys, "--json")
    report = json.loads(out)
    assert status == 0 and err == [] and report["ok"] and report["slm_left"] == "flat"
    slm, wfs, sci = report["devices"]
    assert (slm["driver"], slm["serial"], slm["variant"], slm["temperature_c"]) == (
        "meadowlark-slm",
        "5758",
        "pcie-legacy-8-8",
        31.5,
    )  # the fake board's serial and temperature
    for row, serial in ((wfs, WFS), (sci, SCI)):
        assert row["ok"] and row["serial"] == serial and row["shape"] == [620, 620]
        assert (row["frames"], row["drops"], row["timeouts"]) == (6, 0, 0)
        # The fake camera's clock advances 2 ms per frame (it runs at 500 frames/s; the exposure is 1 ms).
        assert row["device_frame_rate_hz"] == pytest.approx(500) and row["device_timestamps_increase"]
    assert report["slm_response"]["ok"] and report["slm_response"]["tilt_change_rel"] > 0.1
    assert_flat_and_released(blink, world)


def test_the_table(bench, capsys):
    config, _, _ = bench()
    status, out, _ = check(config, capsys)
    lines = out.splitlines()
    assert status == 0 and lines[0].split()[:4] == ["ROLE", "DRIVER", "SERIAL", "STATUS"]
    assert lines[1].split()[:4] == ["slm", "meadowlark-slm", "5758", "ok"]
    assert lines[2].split()[:4] == ["wfs_camera", "emergent-camera", WFS, "ok"]
    assert lines[-1] == "all devices ok; the SLM is flat"


def _set(role, **settings):
    def edit(config):
        config[role]["settings"].update(settings)

    return edit


def _viky_science_with_gain(config):
    config["science_camera"] = {
        "driver": "genicam-camera",
        "settings": {
            "cti_file": str(viky_cti()),
            "serial": "2",
            "pixel_format": "Mono8",
            "exposure_control": False,
            "gain": 2,
        },
    }


FAILURES = {
    "library missing": (
        lambda tmp: _set("slm", sdk_path=str(tmp / "no-sdk")),
        None,
        "slm (meadowlark-slm)",
        "Blink SDK C wrapper not found",
        "set slm.settings.sdk_path to the Blink SDK folder",
    ),
    "wrong SDK variant": (
        lambda tmp: _set("slm", sdk_variant="pcie-plus-2-6"),
        None,
        "slm (meadowlark-slm)",
        "declares the pcie-legacy-8-8 interface but sdk_variant is 'pcie-plus-2-6'",
        "remove sdk_variant or point header_file at the header of this library",
    ),
    "write timeout": (
        lambda tmp: None,
        lambda blink, world: blink.fail("ImageWriteComplete", 2),
        "slm (meadowlark-slm)",
        "the image write did not complete within write_timeout_s 1 s",
        "raise slm.settings.write_timeout_s; the SLM was set flat",
    ),
    "camera timeout": (
        lambda tmp: None,
        lambda blink, world: setattr(world.cameras[WFS], "stalled", True),
        "wfs_camera (emergent-camera)",
        f"EmergentCamera {WFS}: no frame within 0.2 s",
        "check the trigger/frame rate",
    ),
    "device lost": (
        lambda tmp: None,
        lambda blink, world: setattr(world.cameras[SCI], "link_drops", 10**6),
        "science_camera (emergent-camera)",
        "the camera or its link is lost",
        "1 reconnection(s) failed",
    ),
    "missing node": (
        lambda tmp: _viky_science_with_gain,
        None,
        "science_camera (genicam-camera)",
        "GenICamCamera 2: the camera has no Gain node (nor GainRaw), which gain needs",
        "remove gain from the camera's settings",
    ),
}


@pytest.mark.parametrize("failure", FAILURES)
def test_each_failure_is_one_line_naming_the_device_and_the_fix(failure, bench, capsys, tmp_path):
    edit, fault, device, problem, fix = FAILURES[failure]
    config, blink, world = bench(edit(tmp_path))
    if fault is not None:
        fault(blink, world)
    status, out, err = check(config, capsys)
    assert status == 1
    assert len(err) == 1 and err[0].startswith(f"benchctl: error: {device}: ")
    assert problem in err[0] and fix in err[0]
    assert out.splitlines()[-1] in ("some checks FAILED; the SLM is flat", "some checks FAILED; the SLM was not opened")
    if blink.log():  # the SLM was opened: it was left flat and its SDK deleted
        assert_flat_and_released(blink, world)
    else:
        assert not blink.created and not any(camera.opened for camera in world.cameras.values())


def test_a_failure_during_calibration_is_one_line_and_leaves_the_slm_flat(bench, capsys):
    config, blink, world = bench()
    world.cameras[WFS].stalled = True
    status = main(["calibrate", "--config", str(config), "--no-plots"])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 1 and len(err) == 1
    assert (
        err[0].startswith(f"benchctl: error: EmergentCamera {WFS}: no frame within") and "check the trigger" in err[0]
    )
    assert_flat_and_released(blink, world)


def test_drivers_list_shows_the_real_drivers(capsys):
    assert main(["drivers", "list"]) == 0
    rows = {line.split()[0]: line.split()[1] for line in capsys.readouterr().out.splitlines()[1:]}
    assert {
        name: rows.get(name) for name in ("meadowlark-slm", "genicam-camera", "aravis-camera", "emergent-camera")
    } == {"meadowlark-slm": "slm", "genicam-camera": "camera", "aravis-camera": "camera", "emergent-camera": "camera"}
