"""The shipped GCViT as the sim bench's reconstructor: loaded through its entry point, refused
on other optics, closing the non-modulated loop, and re-estimating a recording in replay."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchctl.config import load_config
from benchctl.gcvit_reconstructor import packaged_model
from benchctl.optics.presets import get_preset
from benchctl.reconstructors import ReconstructorContext, ReconstructorError, make_reconstructor


def _context(config_name: str, calibrated: Path) -> ReconstructorContext:
    from calib.calibration_file import load_calibration

    loaded = load_config(config_name)
    cal = load_calibration(next((calibrated / "benchctl-data" / "calibrations").glob("*.npz")))
    return ReconstructorContext(
        calibration=cal,
        checkpoint=None,
        preset=get_preset(loaded.config.preset),
        simulated=True,
        truth=None,
        config=loaded.config,
    )


def _benchctl(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "benchctl", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def test_the_sim_bench_runs_the_shipped_gcvit(calibrated):
    path = packaged_model("compact", 0.0)
    assert path.stat().st_size <= 25 * 2**20
    rec = make_reconstructor("gcvit", _context(None, calibrated))
    assert rec.input_kind == "model_frame" and rec.n_modes == 209


def test_a_modulated_bench_refuses_the_non_modulated_model(calibrated):
    context = _context("sim-modulated", calibrated)
    context = ReconstructorContext(**{**context.__dict__, "checkpoint": packaged_model("compact", 0.0)})
    with pytest.raises(ReconstructorError, match=r"modulation_lambda_over_d 0.*modulation 3 λ/D"):
        make_reconstructor("gcvit", context)


def test_gcvit_corrects_frozen_turbulence_and_replay_reestimates(calibrated):
    # D/r0 = 25 (r0 = 6 cm) frozen, closed at frame 5, the default non-modulated twin. Side by
    # side on the same bench: the network must take the full-pupil residual well below the
    # open-loop level and below the linear non-modulated reconstructor's (which the paper and
    # this project find cannot hold this loop). The full criteria (within 30 % of the
    # fitting residual after 1000 frames) are measured by benchmarks/gcvit_closed_loop.py.
    runs = {}
    for name in ("gcvit", "linear"):
        done = _benchctl(
            "close-loop",
            "--r0",
            "6cm",
            "--wind",
            "0",
            "--frames",
            "60",
            "--close-at",
            "5",
            "--json",
            "--reconstructor",
            name,
            "--out",
            f"{name}.mcap",
            cwd=calibrated,
        )
        assert done.returncode == 0, done.stderr
        runs[name] = json.loads(done.stdout)
    gcvit, linear = runs["gcvit"], runs["linear"]
    assert gcvit["reconstructor"] == "gcvit" and gcvit["state"] == "completed"
    assert gcvit["residual_rms_nm_mean_closed"] < 0.5 * gcvit["open_loop_residual_nm"]
    assert gcvit["residual_rms_nm_mean_closed"] < 0.8 * linear["residual_rms_nm_mean_closed"]
    replay = _benchctl("replay", "gcvit.mcap", "--reconstructor", "gcvit", "--json", cwd=calibrated)
    assert replay.returncode == 0, replay.stderr
    reestimation = json.loads(replay.stdout)["reestimation"]
    # The same network on the same recorded frames: the estimates it gives offline are the ones
    # the loop applied.
    assert reestimation["frames"] >= 59
    assert reestimation["difference_nm_mean"] < 0.01
    assert reestimation["truth_error_nm_mean"] == pytest.approx(reestimation["recorded_truth_error_nm_mean"], rel=1e-4)
    # ... averaged over the symmetries the recording says the loop used (the sim config's two);
    # the network alone gives other estimates of the same frames.
    from sessions.reader import SessionReader

    with SessionReader(calibrated / "gcvit.mcap") as reader:
        assert reader.metadata["symmetry_average"] == 2
    with SessionReader(calibrated / "linear.mcap") as reader:
        assert reader.metadata["symmetry_average"] is None  # the setting is the network's
    assert gcvit["symmetry_average"] == 2 and linear["symmetry_average"] is None
    # how the network ran is in the recording's end state and both summaries (the loop's
    # backend on a CPU: ONNX Runtime, where its start-up check agreed with eager torch)
    with SessionReader(calibrated / "gcvit.mcap") as reader:
        assert reader.end_state["estimator_backend"] == "onnxruntime"
    assert gcvit["estimator_backend"] == "onnxruntime" and linear["estimator_backend"] is None
    assert json.loads(replay.stdout)["estimator_backend"] == "onnxruntime"
    assert json.loads(replay.stdout)["symmetry_average"] == 2
    assert reestimation["symmetry_average"] == 2
    alone = _benchctl(
        "replay", "gcvit.mcap", "--reconstructor", "gcvit", "--symmetry-average", "1", "--json", cwd=calibrated
    )
    assert alone.returncode == 0, alone.stderr
    alone = json.loads(alone.stdout)["reestimation"]
    assert alone["symmetry_average"] == 1 and alone["difference_nm_mean"] > 1.0
    # Open-loop frames of the linear run read again by the network: against the true residual
    # its estimates are far closer than the non-modulated linear ones. Held out (README Table 1,
    # D/r0 15-30, noiseless) the network's per-mode error is 15 ± 8 nm against the linear
    # reconstructor's 50 ± 21; these 8 frames are one frozen screen, so the bound allows the
    # network two standard deviations high: 31 / 50 ≈ 0.6.
    opened = _benchctl(
        "close-loop", "--r0", "6cm", "--wind", "0", "--frames", "8", "--close-at", "7", "--reconstructor", "linear",
        "--out", "open.mcap", "--no-plots", "--json", cwd=calibrated,
    )  # fmt: skip
    assert opened.returncode == 0, opened.stderr
    replay = _benchctl("replay", "open.mcap", "--reconstructor", "gcvit", "--json", cwd=calibrated)
    assert replay.returncode == 0, replay.stderr
    on_linear = json.loads(replay.stdout)["reestimation"]
    assert on_linear["truth_frames"] == 8
    assert on_linear["truth_error_nm_mean"] < 0.6 * on_linear["recorded_truth_error_nm_mean"]
