"""summarize() on synthetic sessions whose answers are known independently of the recording.

Strehl: a defocus of rms sigma over the pupil. The expected SR is computed two ways, neither
through the recording: exactly, as |<exp(i phi)>_pupil|^2 (the on-axis value of the pixel
PSF), and by Marechal, exp(-sigma^2), which holds within 1 % for sigma <= 0.3 rad.
Residuals: frames of +a/-a on equal halves of the pupil, so their rms is exactly a rad.
Telemetry: host log times every 4 ms (250 Hz) and latencies k * 0.01 ms, k = 0..N-1
shuffled, whose linear-interpolation percentile p is (N-1) p/100 * 0.01 ms.
"""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

from benchctl.optics.psf import ImagingModel
from benchctl.optics.pupil import circular_pupil, pixel_coordinates
from sessions import schemas
from sessions.reader import SessionReader, SessionReadError
from sessions.series import INTEGRATION_FRAMES
from sessions.summary import summarize
from sessions.writer import SessionWriter

N_PUPIL = 32
WAVELENGTH_M = 550e-9
CLOSE_FRAME = 20
N_FRAMES = CLOSE_FRAME + INTEGRATION_FRAMES + 20  # open | integration window | after it
SIGMA_OPEN, SIGMA_WINDOW, SIGMA_LATE = 1.0, 0.2, 0.3  # defocus rms, rad
PEAK_COUNTS = 60000.0  # mono16 scale of the diffraction-limited peak
FRAME_NS = 4_000_000  # 250 Hz
T0_NS = 1_700_000_000_000_000_000
METADATA = {
    "config": {"preset": "compact"},
    "calibration_id": "cal-7",
    "reconstructor": "linear",
    "gain": 0.35,
    "r0_m": 0.08,
    "close_frame": CLOSE_FRAME,
    "wavelength_m": WAVELENGTH_M,
    "pupil_pixel_scale_m": 1.5 / N_PUPIL,
    "versions": {"benchctl": "0.1.0"},
}

PUPIL = circular_pupil(N_PUPIL)
MODEL = ImagingModel(PUPIL, 4)  # full 128 x 128 focal plane: no flux lost to a crop


def defocus(sigma_rad: float) -> np.ndarray:
    y, x = pixel_coordinates(N_PUPIL)
    z = x**2 + y**2
    z = z - z[PUPIL].mean()
    return (sigma_rad * z / z[PUPIL].std() * PUPIL).astype(np.float32)


def exact_strehl(phase: np.ndarray) -> float:
    return float(abs(np.exp(1j * phase.astype(np.float64))[PUPIL].mean()) ** 2)


def counts(psf: np.ndarray) -> np.ndarray:
    return np.round(psf * (PEAK_COUNTS / MODEL.reference.max())).astype(np.uint16)


DARK_PIXELS = 4  # pupil pixels that carry no light: their (huge) phase must not count


def residual_frame(rms_rad: float) -> np.ndarray:
    values = np.full(PUPIL.shape, np.nan, np.float32)
    inside = np.flatnonzero(PUPIL)[DARK_PIXELS:]  # an even count: half +a, half -a, mean 0, rms a
    values.flat[inside[: inside.size // 2]] = rms_rad
    values.flat[inside[inside.size // 2 :]] = -rms_rad
    values.flat[np.flatnonzero(PUPIL)[:DARK_PIXELS]] = 100.0
    return values


def weight_frame() -> np.ndarray:
    weights = PUPIL.astype(np.float32)
    weights.flat[np.flatnonzero(PUPIL)[:DARK_PIXELS]] = 0.0
    return weights


def residual_rms_rad(frame: int) -> float:
    return 2.0 if frame < CLOSE_FRAME else 0.1 + 0.001 * frame


def npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def latencies_ms() -> np.ndarray:
    return np.random.default_rng(3).permutation(N_FRAMES) * 0.01


def write_session(path, truth: bool = True, metadata: dict = METADATA) -> dict[float, np.ndarray]:
    images = {sigma: counts(MODEL.psf(defocus(sigma))) for sigma in (SIGMA_OPEN, SIGMA_WINDOW, SIGMA_LATE)}
    latency = latencies_ms()
    with SessionWriter(path, metadata, queue_size=4 * N_FRAMES, chunk_size_bytes=256 * 1024) as writer:
        writer.attach(schemas.PSF_REFERENCE, npy(counts(MODEL.reference)), "application/x-npy", T0_NS)
        for frame in range(N_FRAMES):
            sigma = (
                SIGMA_OPEN
                if frame < CLOSE_FRAME
                else SIGMA_WINDOW
                if frame < CLOSE_FRAME + INTEGRATION_FRAMES
                else SIGMA_LATE
            )
            t_ns = T0_NS + frame * FRAME_NS
            assert writer.write_image(schemas.SCIENCE_IMAGE, images[sigma], t_ns, frame)
            if truth:
                assert writer.write_image(schemas.TRUTH_RESIDUAL, residual_frame(residual_rms_rad(frame)), t_ns, frame)
                assert writer.write_image(schemas.TRUTH_WEIGHT, weight_frame(), t_ns, frame)
            assert writer.write_json(
                schemas.LOOP_TELEMETRY,
                {
                    "frame": frame,
                    "t_s": 123.0,  # a loop clock that must not be used for the rate
                    "loop_closed": frame >= CLOSE_FRAME,
                    "state": "closed",
                    "strehl": 0.0,
                    "residual_rms_nm": 0.0,
                    "timings_ms": {},
                    "latency_ms": float(latency[frame]),
                    "dropped_frames": frame // 100,
                    "command_norm_rad": 0.0,
                },
                t_ns,
            )
    return images


def test_summary_of_a_synthetic_session_matches_independent_values(tmp_path):
    path = tmp_path / "synthetic.mcap"
    images = write_session(path)
    with SessionReader(path) as reader:
        summary = summarize(reader)

    window, late = exact_strehl(defocus(SIGMA_WINDOW)), exact_strehl(defocus(SIGMA_LATE))
    n_closed = N_FRAMES - CLOSE_FRAME
    expected_mean = (INTEGRATION_FRAMES * window + (n_closed - INTEGRATION_FRAMES) * late) / n_closed
    marechal_mean = (
        INTEGRATION_FRAMES * math.exp(-(SIGMA_WINDOW**2)) + (n_closed - INTEGRATION_FRAMES) * math.exp(-(SIGMA_LATE**2))
    ) / n_closed
    # 16-bit rounding of the images moves SR by well under 0.2 %.
    assert summary["strehl_mean_closed"] == pytest.approx(expected_mean, rel=2e-3)
    assert summary["strehl_mean_closed"] == pytest.approx(marechal_mean, rel=1e-2)
    # The window holds only identical frames, so its sum has the single frame's SR.
    single = images[SIGMA_WINDOW].max() / counts(MODEL.reference).max()  # max PSF / max reference, same flux
    assert summary["strehl_integrated"] == pytest.approx(single, rel=1e-12)
    assert summary["strehl_integrated"] == pytest.approx(window, rel=2e-3)
    assert summary["strehl_integrated"] == pytest.approx(math.exp(-(SIGMA_WINDOW**2)), rel=1e-2)

    rms_rad = np.mean([residual_rms_rad(f) for f in range(CLOSE_FRAME, N_FRAMES)])
    assert summary["residual_rms_nm_mean_closed"] == pytest.approx(
        rms_rad * WAVELENGTH_M / (2 * math.pi) * 1e9, rel=1e-5
    )

    assert summary["loop_rate_hz"] == pytest.approx(250.0, rel=1e-12)
    assert summary["latency_ms_p50"] == pytest.approx((N_FRAMES - 1) * 0.50 * 0.01, rel=1e-12)
    assert summary["latency_ms_p99"] == pytest.approx((N_FRAMES - 1) * 0.99 * 0.01, rel=1e-12)
    assert {
        k: summary[k] for k in ("frames", "closed_at", "r0_m", "reconstructor", "gain", "dropped_frames", "truncated")
    } == {
        "frames": N_FRAMES,
        "closed_at": CLOSE_FRAME,
        "r0_m": 0.08,
        "reconstructor": "linear",
        "gain": 0.35,
        "dropped_frames": (N_FRAMES - 1) // 100,
        "truncated": False,
    }


def test_short_run_integrates_the_frames_it_has_and_real_bench_has_no_residual(tmp_path):
    # Closing at frame 230 leaves 10 closed frames (sigma 0.3), fewer than the window.
    path = tmp_path / "bench.mcap"
    images = write_session(path, truth=False, metadata={**METADATA, "close_frame": 230})
    with SessionReader(path) as reader:
        summary = summarize(reader)
    assert summary["residual_rms_nm_mean_closed"] is None
    assert summary["strehl_mean_closed"] == pytest.approx(exact_strehl(defocus(SIGMA_LATE)), rel=2e-3)
    reference = counts(MODEL.reference).astype(np.float64)
    single = images[SIGMA_LATE].max() / reference.max()
    assert summary["strehl_integrated"] == pytest.approx(single, rel=1e-12)


def test_open_loop_run_has_no_closed_loop_values(tmp_path):
    path = tmp_path / "open.mcap"
    write_session(path, metadata={**METADATA, "close_frame": None})
    with SessionReader(path) as reader:
        summary = summarize(reader)
    assert summary["closed_at"] is None and summary["frames"] == N_FRAMES
    assert (
        summary["strehl_mean_closed"] is summary["strehl_integrated"] is summary["residual_rms_nm_mean_closed"] is None
    )


def test_summary_of_a_cut_short_session_is_flagged(tmp_path):
    path = tmp_path / "full.mcap"
    write_session(path)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with SessionReader(cut) as reader:
        summary = summarize(reader)
    assert summary["truncated"] is True and 0 < summary["frames"] < N_FRAMES


def test_missing_reference_psf_is_an_error_naming_the_attachment(tmp_path):
    path = tmp_path / "noref.mcap"
    with SessionWriter(path, METADATA) as writer:
        writer.write_image(schemas.SCIENCE_IMAGE, np.ones((4, 4), np.uint16), CLOSE_FRAME, CLOSE_FRAME)
    with SessionReader(path) as reader, pytest.raises(SessionReadError, match="noref.mcap.*psf_reference.npy"):
        summarize(reader)
