"""Calibration on the simulated bench, built through the driver registry like any bench:
registration against an injected misregistration, push-pull recovery of modes, refusal of a
calibration that does not fit the bench, and the calibration file's own checks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _drivers_fixtures import sim_bench

from benchctl.optics.presets import get_preset
from calib.calibration_file import (
    CalibrationError,
    DriftTolerance,
    check_compatible,
    check_registration,
    load_calibration,
)
from calib.frames import average_frames
from calib.procedure import CalibrationPlan, bench_geometry, calibrate, current_registration, measure_modes, register

PRESET = get_preset("compact")
CAMERA_SUBPUPIL_PX = 110  # the WFS twin's default sub-pupil diameter on the camera
ROI = (620, 620)
# Push-pull amplitude of the recovery tests. The odd part of the non-modulated response still
# has a cubic term: calibrated at 0.1 rad and probed at 0.05 rad, astigmatism (Noll 5) reads
# 1.0 % high (measured), the sensor's own non-linearity, not the pipeline's. At 0.05 rad that
# term is 4x smaller.
CAL_AMPLITUDE_RAD = 0.05


def plan(**changes) -> CalibrationPlan:
    return dataclasses.replace(CalibrationPlan(preset=PRESET, wavelength_m=550e-9, reference_frames=2), **changes)


def push_pull_measure(bench, cal, coeffs):
    """Odd part of the reconstructed response, (m(+c) − m(−c))/2: what an interaction matrix describes."""
    return (measure_modes(bench, cal, coeffs) - measure_modes(bench, cal, -coeffs)) / 2


@pytest.fixture(scope="module")
def fine_slm_calibration():
    """A calibrated non-modulated bench whose SLM has 12-bit levels, so that the pipeline
    (registration, resampling, push-pull, inversion) is tested apart from the 8-bit panel's
    quantisation (0.025 rad steps), which the next test measures on its own."""
    bench = sim_bench(slm={"bit_depth": 12, "wavelength_m": 550e-9})
    bench.open()
    cal = calibrate(bench, plan(amplitude_rad=CAL_AMPLITUDE_RAD), log=lambda *a: None)
    yield bench, cal
    bench.close()


def expected_centres(shift_xy, rotation_deg, magnification=1.0):
    """Sub-pupil centres (4, 2) on the camera, computed from the twin's nominal geometry:
    pupils of 110 px whose centres sit ±55 px from the ROI centre along the rotated axes."""
    c = np.array([(ROI[1] - 1) / 2 + shift_xy[0], (ROI[0] - 1) / 2 + shift_xy[1]])
    t = np.deg2rad(rotation_deg)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    half = CAMERA_SUBPUPIL_PX / 2 * magnification * PRESET.separation_px / PRESET.subpupil_px
    offsets = np.array([[-half, -half], [half, -half], [-half, half], [half, half]])  # (x, y): TL, TR, BL, BR
    return c + offsets @ rot.T


@pytest.mark.parametrize("shift_xy,rotation_deg,magnification", [((1.5, -1.0), 0.5, 1.0), ((-2.3, 0.7), -0.8, 1.02)])
def test_registration_recovers_an_injected_misregistration(shift_xy, rotation_deg, magnification):
    bench = sim_bench(
        {"misregistration": {"shift_px": shift_xy, "rotation_deg": rotation_deg, "magnification": magnification}}
    )
    with bench:
        reference = average_frames(bench.wfs_camera, 1)
        reg = register(bench, plan(), reference)
    centres = np.array(reg.subpupil_centres_xy)
    # Required: 0.25 px and 0.1 deg (issue 3). A noiseless twin should do far better.
    assert np.abs(centres - expected_centres(shift_xy, rotation_deg, magnification)).max() < 0.25
    assert reg.rotation_deg == pytest.approx(rotation_deg, abs=0.1)
    assert reg.radius_px == pytest.approx(CAMERA_SUBPUPIL_PX / 2 * magnification, rel=5e-3)


def test_registration_needs_light():
    from calib.registration import RegistrationError

    with pytest.raises(RegistrationError, match="no light"):
        register(None, plan(), np.zeros(ROI))


def test_push_pull_recovers_single_modes_and_mixtures(fine_slm_calibration):
    bench, cal = fine_slm_calibration
    rng = np.random.default_rng(4)
    # Linear regime of the non-modulated PyWFS, probed at an amplitude other than the
    # calibration's so that a single mode is not R·D = I again.
    for j in (0, 1, 3, 10, 40, 120, 208):
        c = np.zeros(PRESET.n_modes)
        c[j] = 0.03
        m = push_pull_measure(bench, cal, c)
        assert np.linalg.norm(m - c) / 0.03 < 0.01, f"Noll j = {j + 2}"
    for _ in range(3):
        c = rng.standard_normal(PRESET.n_modes)
        c *= 0.05 / np.linalg.norm(c)
        m = push_pull_measure(bench, cal, c)
        assert np.linalg.norm(m - c) / np.linalg.norm(c) < 0.01


def noisy_recovery_error(magnitude: float) -> float:
    """Relative error of one push-pull recovery of a 0.05 rad mixture, calibration and
    measurement both under photon noise (one frame per sign). The camera gain follows the
    flux, 2 ADU/e⁻ at magnitude 0, so every level fills the 12-bit range alike (peak ≈ 2300
    ADU) and the ADC neither saturates nor quantises coarser than the photon noise."""
    gain = 2.0 * 10 ** (0.4 * magnitude)
    bench = sim_bench({"source": {"magnitude": magnitude}}, slm={"bit_depth": 12}, wfs={"gain_adu_per_e": gain})
    with bench:
        cal = calibrate(bench, plan(amplitude_rad=CAL_AMPLITUDE_RAD), log=lambda *a: None)
        c = np.random.default_rng(7).standard_normal(PRESET.n_modes)
        c *= 0.05 / np.linalg.norm(c)
        errors = [np.linalg.norm(push_pull_measure(bench, cal, c) - c) / 0.05 for _ in range(3)]
    return float(np.sqrt(np.mean(np.square(errors))))


def test_recovery_under_photon_noise_is_photon_limited_and_within_one_percent_when_bright():
    """The level stated: 1e10 photo-electrons per WFS frame (magnitude −7.5; the default
    magnitude 0 gives ≈ 9e6, at which the same recovery is ≈ 20 % off, photon-limited).

    Physics asserted independently of the pipeline: with photon noise only, the error of a
    linear estimator scales as N_ph^(−1/2), so 10× the photons (magnitude 0 → −2.5) gives
    √10 × less error (±20 %: three draws of a 209-mode error norm, each ≈ 7 % uncertain;
    measured 3.4). Both levels are far above the noise-free error (0.3 %), which would
    otherwise shrink the ratio. And at the bright level the < 1 % of the noise-free test
    holds (measured 0.8 %)."""
    assert noisy_recovery_error(0.0) / noisy_recovery_error(-2.5) == pytest.approx(np.sqrt(10), rel=0.2)
    assert noisy_recovery_error(-7.5) < 0.01


def test_calibration_carries_its_geometry_and_round_trips(fine_slm_calibration, tmp_path):
    bench, cal = fine_slm_calibration
    path = cal.save(tmp_path / "cal.npz")
    loaded = load_calibration(path)
    np.testing.assert_array_equal(loaded.reconstructor, cal.reconstructor)
    meta = loaded.metadata
    for key in (
        "preset",
        "frame_px",
        "camera_shape",
        "slm_shape",
        "wavelength_m",
        "n_modes",
        "registration",
        "serials",
        "amplitude_rad",
        "averages",
        "method",
        "condition_number",
        "date",
        "software_version",
    ):
        assert key in meta
    assert meta["serials"]["slm"] == bench.slm.serial
    assert loaded.reconstructor.shape == (PRESET.n_modes, int(loaded.valid_mask.sum()))
    # R·D = I on the modes kept (all of them at this condition number).
    np.testing.assert_allclose(loaded.reconstructor @ loaded.interaction_matrix, np.eye(PRESET.n_modes), atol=1e-3)
    # The twin's measured IM against its model (calib/im_check.py): the twin is built as the
    # model is oriented, so no orientation error, and every mode correlates (measured: median
    # 0.98, lowest 0.97 on the default bench; the camera resampling and the finer SLM grid are
    # what keeps it below 1).
    check = meta["im_check"]
    assert check["orientation_error"] is None and check["best_orientation"] == "as modelled"
    assert check["median_correlation"] > 0.95 and min(check["correlation"]) > 0.9


def test_a_calibration_from_another_preset_is_refused(fine_slm_calibration):
    bench, cal = fine_slm_calibration
    paper = CalibrationPlan(preset=get_preset("paper"), wavelength_m=550e-9)
    problems = check_compatible(cal, bench_geometry(bench, paper))
    assert any(p.startswith("preset: calibration compact, bench paper") for p in problems)
    assert any(p.startswith("frame_px:") for p in problems)
    other_wavelength = bench_geometry(bench, plan(wavelength_m=635e-9))
    assert check_compatible(cal, other_wavelength) == ["wavelength: calibration 550.0 nm, bench 635.0 nm"]


def test_a_calibration_of_a_misregistered_bench_is_refused(fine_slm_calibration):
    _, cal = fine_slm_calibration
    moved = sim_bench({"misregistration": {"shift_px": (1.5, 0.0), "rotation_deg": 0.5}}, slm={"bit_depth": 12})
    with moved:
        drift, problems = check_registration(cal, current_registration(moved, plan()))
    assert drift["shift_px"] > 1.0
    assert any("moved" in p and "tolerance 0.5 px" in p for p in problems)
    # The drift is the injected 0.5 deg to 0.01 deg (found: 0.503 with two BLAS threads, 0.506
    # with one), and the message gives what was found, rounded, and the tolerance. (The text
    # "+0.50" itself held with two threads and read "+0.51" with one.)
    assert drift["rotation_deg"] == pytest.approx(0.5, abs=0.01)
    assert f"pupil rotation changed {drift['rotation_deg']:+.2f} deg (tolerance 0.2 deg)" in problems
    # Small drift inside the tolerance is accepted and reported.
    nudged = sim_bench({"misregistration": {"shift_px": (0.2, 0.0)}}, slm={"bit_depth": 12})
    with nudged:
        drift, problems = check_registration(cal, current_registration(nudged, plan()), DriftTolerance())
    assert problems == [] and drift["shift_px"] == pytest.approx(0.2, abs=0.05)


@pytest.mark.parametrize("damage", ["truncate", "not_zip", "drop_array", "bad_shape", "nan"])
def test_a_damaged_calibration_file_is_refused_in_one_line(fine_slm_calibration, tmp_path, damage):
    _, cal = fine_slm_calibration
    path = cal.save(tmp_path / "cal.npz")
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[:2000])
    elif damage == "not_zip":
        path.write_text("hello")
    else:
        with np.load(path) as data:
            contents = {k: data[k] for k in data.files}
        if damage == "drop_array":
            del contents["reconstructor"]
        elif damage == "bad_shape":
            contents["interaction_matrix"] = contents["interaction_matrix"][:-1]
        else:
            contents["reconstructor"] = contents["reconstructor"].copy()
            contents["reconstructor"][0, 0] = np.nan
        np.savez(path, **contents)
    with pytest.raises(CalibrationError) as err:
        load_calibration(path)
    message = str(err.value)
    assert "\n" not in message and str(path) in message and "recalibrate" in message


def test_modulated_bench_calibrates_with_a_better_condition_number(fine_slm_calibration):
    _, flat_cal = fine_slm_calibration
    bench = sim_bench({"modulation_lambda_over_d": 3.0}, slm={"bit_depth": 12})
    with bench:
        cal = calibrate(bench, plan(template_modulation_lambda_over_d=3.0), log=lambda *a: None)
    assert np.isfinite(cal.metadata["condition_number"])
    # Modulation trades sensitivity for range: the modulated IM is weaker (smaller largest
    # singular value) than the non-modulated one.
    assert cal.singular_values[0] < flat_cal.singular_values[0]
