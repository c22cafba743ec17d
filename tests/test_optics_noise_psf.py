"""Photon/read noise and the paper's SNR; science PSF and Strehl ratio (checks.md "Strehl").

Statistical tolerances are from the number of pixels or draws, stated at each assertion.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchctl.optics.noise import (
    add_noise,
    flux_scale_for_snr,
    magnitude_for_flux_scale,
    photons,
    snr,
)
from benchctl.optics.psf import ImagingModel, marechal_strehl, peak_strehl, strehl_ratio
from benchctl.optics.pupil import circular_pupil
from benchctl.optics.pywfs import PyramidWFS
from benchctl.optics.zernike import zernike_basis

# -- noise ------------------------------------------------------------------------------------


def test_snr_is_the_ratio_of_signal_and_noise_standard_deviations():
    # The paper's definition, SNR = σ(I_ref) / σ(I_ref − I_noisy), on exact patterns.
    reference = np.tile(np.array([0.0, 2.0]), 500)  # σ = 1
    noise = np.tile(np.array([0.25, -0.25, -0.25, 0.25]), 250)  # σ = 0.25
    assert snr(reference, reference + noise) == pytest.approx(4.0)
    assert snr(reference, reference - 2 * noise) == pytest.approx(2.0)
    # A constant offset is not noise (standard deviations, not rms).
    assert snr(reference, reference + noise + 10.0) == pytest.approx(4.0)


def test_photons_and_magnitude_are_inverse():
    image = np.array([0.25, 0.75])
    expected = photons(image, magnitude=5.0, exposure_s=2e-3, zero_point_photons_per_s=1e10)
    assert np.allclose(expected, image * 1e10 * 0.01 * 2e-3)  # 10^(−0.4·5) = 0.01
    assert magnitude_for_flux_scale(1e10 * 0.01 * 2e-3, 2e-3, 1e10) == pytest.approx(5.0)


def test_poisson_noise_mean_and_variance():
    rng = np.random.default_rng(0)
    expected = np.full(200_000, 50.0)
    draw = add_noise(expected, rng)
    assert draw.dtype == np.float32
    # 2e5 samples of mean 50: standard error of the mean 0.016 (3e-4 relative), of the
    # variance √(2/n)·(1 + small kurtosis) ≈ 0.32 % relative. Asserted at ~4σ.
    assert draw.mean() == pytest.approx(50.0, rel=1.5e-3)
    assert draw.var() == pytest.approx(50.0, rel=0.015)
    assert np.all(draw == np.round(draw)) and draw.min() >= 0


def test_unlit_pixels_stay_dark_and_the_lit_ones_get_numpys_poisson_draw():
    expected = np.zeros((64, 48))
    expected[10:30, 5:40] = np.random.default_rng(1).random((20, 35)) * 50
    draw = add_noise(expected, np.random.default_rng(7))
    np.testing.assert_array_equal(draw, np.random.default_rng(7).poisson(expected))  # the same stream, whole frame
    assert draw.dtype == np.float32 and np.all(draw[expected == 0] == 0)
    with pytest.raises(ValueError):
        add_noise(-expected, np.random.default_rng(7))  # a negative expectation is an error, not a dark pixel


def test_read_noise_and_dark_add_their_variance_and_dark_is_subtracted():
    rng = np.random.default_rng(1)
    expected = np.full(200_000, 20.0)
    draw = add_noise(expected, rng, read_noise_e=3.0, dark_e=5.0)
    # Mean stays the signal (dark subtracted); variance 20 + 5 (dark shot noise) + 9.
    assert draw.mean() == pytest.approx(20.0, abs=0.05)  # standard error 0.013
    assert draw.var() == pytest.approx(34.0, rel=0.015)  # standard error 0.32 %


@pytest.mark.parametrize("target, read_noise", [(9.04, 0.0), (1.41, 0.0), (0.57, 0.0), (1.41, 2.0), (0.57, 5.0)])
def test_flux_scale_gives_the_requested_snr_on_average(target, read_noise):
    # On a real PyWFS frame (the paper's SNRs 9.04, 1.41, 0.57). Each draw's SNR estimate uses
    # 4096 pixels: relative scatter ≈ 1/√(2·4096) = 1.1 %, so the mean of 100 draws is good to
    # 0.1 %; the scale solves the expected noise variance exactly, the ratio of standard
    # deviations adds an O(1/n_pixels) bias. Asserted: 1 %.
    frame = PyramidWFS(32, 128).forward(np.zeros((32, 32), np.float32)).astype(np.float64)
    k = flux_scale_for_snr(frame, target, read_noise_e=read_noise)
    rng = np.random.default_rng(2)
    reference = k * frame
    measured = [snr(reference, add_noise(reference, rng, read_noise_e=read_noise)) for _ in range(100)]
    assert np.mean(measured) == pytest.approx(target, rel=0.01)
    if read_noise:
        # Read noise costs photons: the same SNR needs a larger scale.
        assert k > flux_scale_for_snr(frame, target)


def test_flux_scale_of_a_uniform_image_is_refused():
    with pytest.raises(ValueError):
        flux_scale_for_snr(np.ones((8, 8)), 1.0)


# -- PSF and Strehl ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def imaging():
    basis = zernike_basis(64, 15)
    return basis, ImagingModel(basis.pupil, pad_factor=4)


def test_diffraction_limited_psf_is_centred_and_normalised(imaging):
    _, model = imaging
    ref = model.reference
    assert ref.shape == (256, 256) and ref.dtype == np.float32
    assert np.unravel_index(ref.argmax(), ref.shape) == (128, 128)
    assert ref.sum() == pytest.approx(1.0, rel=1e-6)  # unit flux over the full focal plane
    # Point-symmetric about (128, 128): I[128 + a, 128 + b] = I[128 − a, 128 − b].
    assert np.allclose(ref, np.roll(ref[::-1, ::-1], 1, axis=(0, 1)), atol=1e-7)


def test_flat_piston_and_sampled_tilt_have_strehl_one(imaging):
    _basis, model = imaging
    assert strehl_ratio(model.psf(np.zeros((64, 64))), model.reference) == pytest.approx(1.0, abs=1e-6)
    assert strehl_ratio(model.psf(np.full((64, 64), 1.3)), model.reference) == pytest.approx(1.0, abs=1e-5)
    # A tilt of 1/4 λ/D moves the PSF by exactly one focal pixel (4 px per λ/D): same peak.
    x = (np.arange(64) - 31.5)[None, :] * np.ones((64, 1))
    tilt = 2 * np.pi * 0.25 * x / 64
    assert strehl_ratio(model.psf(tilt), model.reference) == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("sigma", [0.1, 0.2, 0.3])
def test_small_aberrations_follow_marechal(imaging, sigma):
    # Mixtures of 3 modes among j = 4…15 (no tilt, which only moves the peak), 10 draws per σ.
    # SR = |⟨e^{iφ}⟩|² = exp(−σ²)·(1 + O(σ⁴·(kurtosis − 3))): measured within 0.3 % at
    # σ = 0.3 rad for 12-mode mixtures, a little more for 3 modes. Asserted: 2 %; and the
    # peak-based SR equals the on-axis value to 0.1 % (the peak stays at the centre pixel).
    basis, model = imaging
    rng = np.random.default_rng(3)
    for _ in range(10):
        c = np.zeros(basis.n_modes)
        picks = rng.choice(np.arange(2, basis.n_modes), size=3, replace=False)
        c[picks] = rng.standard_normal(3)
        c *= sigma / np.linalg.norm(c)
        phase = basis.reconstruct(c)
        sr = strehl_ratio(model.psf(phase), model.reference)
        assert sr == pytest.approx(marechal_strehl(sigma), rel=0.02)
        on_axis = np.abs(np.exp(1j * phase[basis.pupil]).mean()) ** 2
        assert sr == pytest.approx(on_axis, rel=1e-3)
    assert marechal_strehl(sigma) == pytest.approx(np.exp(-(sigma**2)))


def test_strehl_is_at_equal_flux(imaging):
    basis, model = imaging
    c = np.zeros(basis.n_modes)
    c[2], c[5] = 0.3, -0.2
    image = model.psf(basis.reconstruct(c))
    sr = strehl_ratio(image, model.reference)
    assert sr < 0.95
    # Scaling the image (exposure, source flux) does not change SR, nor scaling the reference.
    assert strehl_ratio(1e4 * image, model.reference) == pytest.approx(sr, rel=1e-6)
    assert strehl_ratio(image, 7.0 * model.reference) == pytest.approx(sr, rel=1e-6)
    # A uniform background given to the function is removed before normalising.
    assert strehl_ratio(1e4 * image + 3.0, model.reference, background=3.0) == pytest.approx(sr, rel=1e-4)
    assert strehl_ratio(np.zeros_like(image), model.reference) == 0.0


def test_peak_strehl_stays_right_when_the_psf_spills_out_of_the_crop():
    """A seeing-limited PSF wider than the camera crop: the crop-normalised ratio is inflated
    (the flux that left the crop is missing from its denominator), the peak ratio at the
    reference's flux is the Strehl of the full focal plane."""
    n = 64
    full = ImagingModel(circular_pupil(n), pad_factor=4)  # whole focal plane
    cropped = ImagingModel(circular_pupil(n), pad_factor=4, crop_px=32)  # ±4 λ/D
    rng = np.random.default_rng(3)
    y, x = np.mgrid[:n, :n] / n
    phase = sum(
        rng.normal(0, 2.0 / (k + 1)) * np.cos(2 * np.pi * (k * x + (k % 5) * y) + rng.uniform(0, 6.3))
        for k in range(1, 15)
    )
    truth = strehl_ratio(full.psf(phase), full.reference)  # full plane: flux normalisation is exact
    assert peak_strehl(cropped.psf(phase), cropped.reference) == pytest.approx(truth, rel=1e-4)
    assert strehl_ratio(cropped.psf(phase), cropped.reference) > 1.3 * truth
    # Frames summed: the same SR per frame, and the background subtracted from each.
    two = 2 * cropped.psf(phase) + 5.0
    assert peak_strehl(two, cropped.reference, frames=2, background=2.5) == pytest.approx(truth, rel=1e-4)
