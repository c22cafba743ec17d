"""The figures of a session: close-loop draws them beside its recording, replay --plots draws
them from the same series, and the series hold the numbers the loop itself computed.

Series are checked against independent values: the per-frame Strehl and residual the loop
computed as it ran (its telemetry, from the live images before they were recorded), a
synthetic session whose residual phases are known Zernike combinations (the modal variance
is then the variance of the drawn coefficients), a rim-only residual (zero inside r < 0.9 R),
and the reference PSF's own peak.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from benchctl.cli import main
from benchctl.optics.pupil import circular_pupil, pixel_coordinates
from benchctl.optics.zernike import zernike_basis
from sessions import schemas
from sessions.plots import SERIES, plots_dir_for
from sessions.reader import SessionReader
from sessions.series import SETTLE_FRAMES, horizontal_profiles, inner_weight, read_series
from sessions.writer import SessionWriter

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ("strehl_residual.png", "integrated_psf.png", "modal_variance.png", "stage_timings.png")


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_close_loop_plots_and_replay_plots_come_from_the_same_numbers(calibrated_workdir, capsys):
    workdir = calibrated_workdir
    recording = workdir / "run.mcap"
    status = main(
        ["close-loop", "--r0", "10cm", "--frames", "40", "--close-at", "10", "--out", str(recording), "--json"]
    )
    assert status == 0
    run_dir = plots_dir_for(recording)
    assert json.loads(capsys.readouterr().out)["plots"] == str(run_dir)
    for name in FIGURES:
        width, height = _png_size(run_dir / name)
        assert width > 400 and height > 300, name

    replay_dir = workdir / "replayed"
    assert main(["replay", str(recording), "--plots", str(replay_dir)]) == 0
    for name in FIGURES:
        assert _png_size(replay_dir / name) == _png_size(run_dir / name), name
    ran, replayed = np.load(run_dir / SERIES), np.load(replay_dir / SERIES)
    assert sorted(ran.files) == sorted(replayed.files)
    for key in ran.files:
        np.testing.assert_array_equal(ran[key], replayed[key], err_msg=key)

    # The series recomputed from the recording are the loop's own per-frame values.
    with SessionReader(recording) as reader:
        telemetry = [m.data for m in reader.messages([schemas.LOOP_TELEMETRY])]
    np.testing.assert_array_equal(ran["strehl_frames"], np.arange(40))
    np.testing.assert_allclose(ran["strehl"], [t["strehl"] for t in telemetry], rtol=1e-12)
    np.testing.assert_allclose(ran["residual_full_nm"], [t["residual_rms_nm"] for t in telemetry], rtol=1e-5)
    assert ran["residual_inner_nm"].shape == ran["residual_full_nm"].shape
    assert ran["closed_at"] == 10 and ran["integrated_frames"] == 30
    assert ran["modal_variance_true_nm2"].shape == ran["modal_variance_estimate_nm2"].shape == (209,)
    np.testing.assert_array_equal(ran["noll_j"], np.arange(2, 211))
    for stage in ("grab", "preprocess", "estimate", "slm_write", "science"):
        np.testing.assert_allclose(ran[f"timings_ms.{stage}"], [t["timings_ms"][stage] for t in telemetry])

    quiet = workdir / "quiet.mcap"  # the same bench, calibrated above
    assert (
        main(
            [
                "close-loop",
                "--r0",
                "10cm",
                "--frames",
                "12",
                "--close-at",
                "4",
                "--out",
                str(quiet),
                "--no-plots",
                "--record-every",
                "/wfs/image=4",
                "--record-every",
                "/loop/estimate=3",
            ]
        )
        == 0
    )
    assert quiet.is_file() and not plots_dir_for(quiet).exists()
    counts = _topic_counts(quiet)
    assert counts["/wfs/image"] == 3 and counts["/loop/estimate"] == 4  # frames 0, 4, 8 and 0, 3, 6, 9
    assert counts["/science/image"] == counts["/loop/telemetry"] == counts["/loop/command"] == 12
    assert counts["/slm/phase"] == 2  # the config's every 10: frames 0 and 10

    blind = workdir / "blind.mcap"
    assert (
        main(["close-loop", "--r0", "10cm", "--frames", "12", "--close-at", "4", "--out", str(blind), "--no-images"])
        == 0
    )
    counts = _topic_counts(blind)
    assert set(counts) == {"/loop/estimate", "/loop/command", "/loop/telemetry"}
    blind_series = np.load(plots_dir_for(blind) / SERIES)  # Strehl and residual from the loop's telemetry
    with SessionReader(blind) as reader:
        telemetry = [m.data for m in reader.messages([schemas.LOOP_TELEMETRY])]
    np.testing.assert_array_equal(blind_series["strehl"], [t["strehl"] for t in telemetry])
    np.testing.assert_array_equal(blind_series["residual_full_nm"], [t["residual_rms_nm"] for t in telemetry])


def _topic_counts(path: Path) -> dict[str, int]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}


def test_recording_decimation_is_checked_in_the_config(tmp_path):
    import yaml

    from benchctl.config import ConfigError, load_config

    config = yaml.safe_load((Path(__file__).resolve().parents[1] / "benchctl/configs/sim.yaml").read_text())
    config["recording"] = {"every_frames": {"/loop/telemetry": 2}}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(config))
    with pytest.raises(ConfigError, match="/loop/telemetry' cannot be decimated"):
        load_config(path)
    config["recording"] = {"every_frames": {"/sim/truth/residual": 2}, "images": False}
    path.write_text(yaml.safe_dump(config))
    with pytest.raises(ConfigError, match="must be decimated alike"):
        load_config(path)
    config["recording"] = {"every_frames": {"/sim/truth/residual": 2, "/sim/truth/weight": 2}, "images": False}
    path.write_text(yaml.safe_dump(config))
    plan = load_config(path).config.recording.plan()
    assert not plan.wants("/wfs/image", 0) and plan.wants("/loop/command", 1) and plan.wants("/slm/phase", 0) is False


# -- synthetic sessions: series against values known without the recording ------------------------

N_PUPIL = 24
WAVELENGTH_M = 600e-9
NM_PER_RAD = WAVELENGTH_M / (2 * math.pi) * 1e9
CLOSE, FRAMES = 5, 605
SIGMA_RAD = {2: 0.05, 5: 0.02, 30: 0.01}  # std of the coefficient drawn per closed frame, Noll j -> rad


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def _write_modal_session(path: Path) -> np.ndarray:
    """Closed-loop residuals that are random Zernike combinations; returns the drawn
    coefficients (closed frames × modes)."""
    basis = zernike_basis(N_PUPIL)
    pupil = basis.pupil
    rng = np.random.default_rng(11)
    drawn = np.zeros((FRAMES - CLOSE, basis.n_modes))
    for j, sigma in SIGMA_RAD.items():
        drawn[:, j - 2] = rng.normal(0.0, sigma, FRAMES - CLOSE)
    metadata = {"close_frame": CLOSE, "wavelength_m": WAVELENGTH_M, "r0_m": 0.1, "reconstructor": "linear", "gain": 0.5}
    reference = np.zeros((16, 16), np.uint16)
    reference[8, 8], reference[8, 7], reference[8, 9] = 1000, 400, 300
    # The ring holds every record (5 a frame): a writer process slowed by a loaded machine must
    # not drop any, or the variances below are over other frames than the drawn ones.
    with SessionWriter(path, metadata, queue_size=6 * FRAMES) as writer:
        writer.attach(schemas.PSF_REFERENCE, _npy(reference), "application/x-npy", 0)
        for k in range(FRAMES):
            coefficients = drawn[k - CLOSE] if k >= CLOSE else np.zeros(basis.n_modes)
            phase = np.where(pupil, basis.reconstruct(coefficients) + 3.0, np.nan).astype(np.float32)  # + piston
            assert writer.write_image(schemas.TRUTH_RESIDUAL, phase, k, k)
            assert writer.write_image(schemas.TRUTH_WEIGHT, pupil.astype(np.float32), k, k)
            assert writer.write_image(schemas.SCIENCE_IMAGE, (reference // 2).astype(np.uint16), k, k)
            assert writer.write_json(schemas.LOOP_ESTIMATE, {"frame": k, "modes_rad": coefficients * 0.5}, k)
            assert writer.write_json(
                schemas.LOOP_TELEMETRY,
                {
                    "frame": k,
                    "t_s": 0.0,
                    "loop_closed": k >= CLOSE,
                    "state": "closed",
                    "latency_ms": 1.0,
                    "dropped_frames": 0,
                    "timings_ms": {"grab": 0.5},
                },
                k,
            )
    return drawn


def test_modal_variance_is_the_mean_square_of_the_drawn_coefficients(tmp_path):
    path = tmp_path / "modal.mcap"
    drawn = _write_modal_session(path)
    with SessionReader(path) as reader:
        series = read_series(reader)
    settled = drawn[SETTLE_FRAMES:]  # closed-loop frames from CLOSE + SETTLE_FRAMES
    expected_nm2 = np.mean(settled**2, axis=0) * NM_PER_RAD**2
    # float32 phases: the projection recovers each coefficient to ~1e-7 rad.
    np.testing.assert_allclose(series.modal_variance_true_nm2, expected_nm2, rtol=1e-4, atol=1e-6)
    for j, sigma in SIGMA_RAD.items():  # and the drawn variances are the ones asked for
        assert series.modal_variance_true_nm2[j - 2] == pytest.approx((sigma * NM_PER_RAD) ** 2, rel=0.15)
    np.testing.assert_allclose(series.modal_variance_estimate_nm2, expected_nm2 / 4, rtol=1e-9, atol=1e-9)
    # Unit-rms orthonormal modes: their shares add up to the residual's variance, computed
    # pixel by pixel without any projection.
    late = series.residual_frames >= CLOSE + SETTLE_FRAMES
    assert series.modal_variance_true_nm2.sum() == pytest.approx(np.mean(series.residual_full_nm[late] ** 2), rel=1e-3)
    np.testing.assert_array_equal(series.noll_j, np.arange(2, 211))
    # Strehl: every science image is half the reference, so SR 0.5 (integer halving: 1000 -> 500).
    np.testing.assert_allclose(series.strehl, 0.5)
    x, row, ref_row = horizontal_profiles(series)
    assert ref_row.max() == 1.0 and row.max() == pytest.approx(0.5)
    np.testing.assert_array_equal(x[[7, 8, 9]], [-1, 0, 1])  # px from the reference peak (no sampling given)
    np.testing.assert_allclose(ref_row[[7, 9]], [0.4, 0.3])


def test_inner_pupil_excludes_the_rim_ring():
    n = 40
    y, x = pixel_coordinates(n)
    r = np.hypot(x, y)
    pupil = circular_pupil(n)
    weight = pupil.astype(np.float32)
    inner = inner_weight(weight)
    assert np.all(inner[r >= 0.9] == 0) and np.array_equal(inner[r < 0.9] > 0, pupil[r < 0.9])
