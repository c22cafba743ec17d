"""The real bench config end to end on fakes: ``benchctl calibrate``, a 200-frame ``benchctl
close-loop`` and ``benchctl replay`` on ``pulpos.yaml`` with the Meadowlark driver on the
compiled fake Blink library and the Emergent driver on the fake EVT_Py, the fake cameras'
frames coming from the simulated light path that the fake panel's images drive
(``tests/fakes/bench_light.py``). Only the config's path settings and nothing else change:
where the SDKs are, and the PSF reference file.
"""

from __future__ import annotations

import json

import pytest
from _driver_fakes import pulpos_on_fakes

from benchctl.cli import main


@pytest.fixture
def bench_on_fakes(tmp_path, fake_blink, monkeypatch):
    monkeypatch.chdir(tmp_path)
    blink = fake_blink("pcie-legacy-8-8")
    config, world, light = pulpos_on_fakes(tmp_path, blink)
    yield config, blink, world
    light.close()
    world.reset()


# About 45 s of CPU on 2 cores (a 209-mode calibration at the paper preset, then 200 frames);
# the timeout is for a machine shared with other jobs, where that takes many times longer.
@pytest.mark.timeout(2400)
def test_calibrate_close_loop_and_replay_on_the_real_bench_config(bench_on_fakes, capsys):
    config, blink, world = bench_on_fakes
    assert main(["calibrate", "--config", str(config), "--averages", "1", "--no-plots"]) == 0
    out = capsys.readouterr().out
    calibration = next(line.split(" to ", 1)[1] for line in out.splitlines() if "calibration written to" in line)
    assert blink.log()[-1] == "Delete_SDK()"  # the bench was closed, the SDK released
    assert all(not camera.opened for camera in world.cameras.values())

    record = config.parent / "run.mcap"
    status = main(
        [
            "close-loop",
            "--config",
            str(config),
            "--r0",
            "20cm",
            "--frames",
            "200",
            "--close-at",
            "20",
            "--wind",
            "0",
            "--calibration",
            calibration,
            "--out",
            str(record),
            "--json",
        ]
    )
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert any(line.startswith("{") for line in lines), captured.err[-3000:]
    summary = json.loads(next(line for line in lines if line.startswith("{")))
    assert status == 0, lines
    assert summary["frames"] == 200 and summary["closed_at"] == 20 and summary["dropped_frames"] == 0
    # The correction works on the fakes' light: at D/r0 ≈ 6 (r0 = 20 cm at 550 nm, 24 cm at 635 nm) the
    # uncorrected phase variance is ≈ 20 rad², so without correction the Strehl ratio would be ≈ 0.
    assert summary["strehl_mean_closed"] > 0.5
    assert (blink.image() == 0).all() and blink.log()[-1] == "Delete_SDK()"  # left flat, SDK released

    assert main(["replay", str(record), "--json"]) == 0
    replayed = json.loads(capsys.readouterr().out)
    assert replayed["frames"] == 200 and replayed["closed_at"] == 20
    assert replayed["strehl_mean_closed"] == pytest.approx(summary["strehl_mean_closed"], rel=1e-6)
