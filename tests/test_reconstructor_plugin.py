"""Reconstructors are plugins: one from another distribution, registered only through its
``benchctl.reconstructors`` entry point, closes the loop in ``benchctl close-loop`` and
re-estimates the recorded frames in ``benchctl replay``; the registry's errors name what is
installed; ``truth`` is refused where there is no simulated ground truth."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from _plugin_install import benchctl, pip_install_target

from benchctl import reconstructors
from benchctl.reconstructors import ReconstructorContext, ReconstructorError, make_reconstructor

FIXTURE = Path(__file__).resolve().parent / "data" / "thirdparty_reconstructor"


@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory) -> Path:
    return pip_install_target(FIXTURE, tmp_path_factory.mktemp("reconstructor-plugin"))


def fake_context(n_modes=3, simulated=True, truth=None, checkpoint=None):
    calibration = SimpleNamespace(metadata={"n_modes": n_modes}, reconstructor=np.eye(n_modes, 5, dtype=np.float32))
    return ReconstructorContext(
        calibration=calibration, checkpoint=checkpoint, preset=None, simulated=simulated, truth=truth, config=None
    )


def test_the_built_in_reconstructors_are_entry_points():
    assert {"linear", "truth"} <= set(reconstructors.available())
    linear = make_reconstructor("linear", fake_context())
    assert isinstance(linear, reconstructors.Reconstructor)
    assert linear.input_kind == "signal" and linear.n_modes == 3
    np.testing.assert_array_equal(linear.estimate(np.arange(5, dtype=np.float32)), [0, 1, 2])


def test_an_unknown_name_lists_what_is_installed():
    with pytest.raises(
        ReconstructorError,
        match=r"no reconstructor named 'gcvit-typo' is installed "
        r"\(available: .*linear, truth\)",
    ):
        make_reconstructor("gcvit-typo", fake_context())


def test_truth_is_refused_without_a_simulated_ground_truth():
    with pytest.raises(ReconstructorError, match="a real bench .* does not have"):
        make_reconstructor("truth", fake_context(simulated=False))
    with pytest.raises(ReconstructorError, match="takes no checkpoint"):
        make_reconstructor("linear", fake_context(checkpoint=Path("x.safetensors")))


def test_a_third_party_reconstructor_closes_the_loop_and_replays(plugin_dir, calibrated):
    out = calibrated / "acme.mcap"
    done = benchctl(
        [
            "close-loop",
            "--r0",
            "50cm",
            "--wind",
            "0",
            "--frames",
            "60",
            "--close-at",
            "10",
            "--reconstructor",
            "acme-frame",
            "--out",
            str(out),
            "--json",
        ],
        calibrated,
        plugin_dir,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    live = json.loads(done.stdout)  # stdout is the one JSON object; the rest went to stderr
    assert live["reconstructor"] == "acme-frame" and live["state"] == "completed"
    assert live["recording"] == str(out)
    # The plugin's estimates drove the loop: D/r0 = 3 frozen, the residual falls well below
    # the uncorrected turbulence (the open-loop frames' own residual).
    assert live["residual_rms_nm_mean_closed"] < 0.4 * live["open_loop_residual_nm"]

    replay = benchctl(["replay", str(out), "--reconstructor", "acme-frame", "--json"], calibrated, plugin_dir)
    assert replay.returncode == 0, replay.stderr
    again = json.loads(replay.stdout)["reestimation"]
    # The recorded frames through the same estimator give the estimates the loop recorded.
    assert again["reconstructor"] == "acme-frame" and again["frames"] == 60
    assert again["difference_nm_mean"] < 1e-3

    replay = benchctl(["replay", str(out), "--reconstructor", "truth"], calibrated, plugin_dir)
    assert replay.returncode == 2 and replay.stderr.count("\n") == 1
    assert "truth reconstructor reads the simulated bench's ground truth" in replay.stderr

    done = benchctl(
        ["close-loop", "--r0", "50cm", "--frames", "5", "--close-at", "2", "--reconstructor", "acme-frame"], calibrated
    )
    assert done.returncode == 2 and "no reconstructor named 'acme-frame' is installed" in done.stderr
