"""Pyramid WFS forward model (checks.md: flat wavefront, tip response, optical gain, push-pull).

The forward model evaluates IFFT2(mask·FFT2(E)) as two small matrix products (the mask is
separable); ``_reference_forward`` below is the plain zero-padded FFT version written out
independently, in float64, and every geometry option is checked against it. Physics values
are then measured on the model and compared with checks.md and with the analytic limits;
the comparison with an independent code (HCIPy) is in test_hcipy_crosscheck.py.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from scipy.special import gammaln

from benchctl.optics.presets import PRESETS
from benchctl.optics.pupil import circular_pupil, pixel_coordinates
from benchctl.optics.pywfs import PyramidWFS, modulation_points
from benchctl.optics.signals import normalized_frame, slopes
from benchctl.optics.zernike import noll_to_nm, zernike_basis

COMPACT = PRESETS["compact"]  # N = 40, M = 160: 4 px per λ/D, field ±20 λ/D
N, M = COMPACT.subpupil_px, COMPACT.fft_px


@cache
def sensor(modulation: float = 0.0, n: int = N, m: int = M, centring: bool = True) -> PyramidWFS:
    return PyramidWFS(n, m, modulation_lambda_over_d=modulation, half_pixel_centring=centring)


def _reference_forward(
    phase: np.ndarray,
    n: int,
    m: int,
    separation: int,
    modulation: float = 0.0,
    k: int = 1,
    binning: int = 1,
    obstruction: float = 0.0,
    centring: bool = True,
) -> np.ndarray:
    """DESIGN.md's PyWFS written out directly: E = A·exp(iφ) zero-padded to M (centred),
    half-pixel phasor, K modulation tilts, mask exp(i 2π s (|u|+|v|)/M) with u counted from
    the apex on the M samples symmetric about it, |IFFT2(mask·FFT2(E))|², crop, bin."""
    nb, mb, sb = n * binning, m * binning, separation * binning
    amplitude = circular_pupil(nb, obstruction) / np.sqrt(circular_pupil(nb, obstruction).sum())
    lo = mb // 2 - nb // 2
    idx = np.arange(mb)
    shift = 0.5 if centring else 0.0
    field = np.zeros((mb, mb), complex)
    field[lo : lo + nb, lo : lo + nb] = amplitude * np.exp(1j * phase)
    field *= np.exp(2j * np.pi * shift * (idx[:, None] + idx[None, :]) / mb)
    u = idx - shift
    u = np.where(u >= mb / 2, u - mb, u)  # samples ordered from the apex: symmetric set
    mask = np.exp(2j * np.pi * (sb / 2) * (np.abs(u)[:, None] + np.abs(u)[None, :]) / mb)
    radius = modulation * mb / nb
    frame = (separation + n) * binning
    c0 = mb // 2 - frame // 2
    out = np.zeros((frame, frame))
    for a in 2 * np.pi * np.arange(k) / k:
        tilt = np.exp(2j * np.pi * radius * (np.cos(a) * idx[None, :] + np.sin(a) * idx[:, None]) / mb)
        det = np.fft.ifft2(mask * np.fft.fft2(field * (tilt if modulation else 1.0)))
        out += np.abs(det[c0 : c0 + frame, c0 : c0 + frame]) ** 2 / k
    return out.reshape(frame // binning, binning, frame // binning, binning).sum(axis=(1, 3))


# -- forward model vs the direct FFT computation ------------------------------------------------


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(n=32, m=128, separation=32),
        dict(n=32, m=128, separation=32, modulation=3.0),
        dict(n=32, m=96, separation=40, obstruction=0.2),
        dict(n=16, m=64, separation=16, binning=2),
        dict(n=32, m=128, separation=32, centring=False),
    ],
)
def test_forward_matches_the_direct_fft_model(kwargs):
    kw = dict(kwargs)
    n, m, sep = kw.pop("n"), kw.pop("m"), kw.pop("separation")
    wfs = PyramidWFS(
        n,
        m,
        separation_px=sep,
        modulation_lambda_over_d=kw.get("modulation", 0.0),
        binning=kw.get("binning", 1),
        obstruction=kw.get("obstruction", 0.0),
        half_pixel_centring=kw.get("centring", True),
    )
    phase = np.random.default_rng(5).standard_normal(wfs.pupil.shape) * 0.7
    reference = _reference_forward(phase, n, m, sep, k=wfs.modulation_points, **kw)
    frame = wfs.forward(phase.astype(np.float32))
    assert frame.shape == reference.shape == wfs.frame_shape and frame.dtype == np.float32
    # float32 model vs float64 reference: rounding ~1e-7 of the peak (measured 2-5e-7).
    assert np.abs(frame - reference).max() < 3e-6 * reference.max()


def test_torch_matches_numpy_and_batches_match_loops():
    import torch

    wfs = sensor(3.0)
    phase = (np.random.default_rng(6).standard_normal((2, 3, N, N)) * 0.5).astype(np.float32)
    frames = wfs.forward(phase)
    assert frames.shape == (2, 3, *wfs.frame_shape)
    looped = np.stack([[wfs.forward(p) for p in row] for row in phase])
    # Same arithmetic, other BLAS blocking: float32 rounding, measured < 3e-7 of the peak.
    assert np.abs(frames - looped).max() < 1e-6 * frames.max()
    t = wfs.forward(torch.from_numpy(phase))
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
    assert np.abs(t.numpy() - frames).max() < 2e-6 * frames.max()
    t64 = wfs.forward(torch.from_numpy(phase).double())
    assert t64.dtype == torch.float64 and np.abs(t64.numpy() - frames).max() < 2e-6 * frames.max()
    # A complex field (amplitude < 1 from an SLM, say) is the same path.
    field = 0.8 * np.exp(1j * phase[0, 0])
    assert np.allclose(wfs.forward_field(field), 0.64 * frames[0, 0], rtol=0, atol=1e-6 * frames.max())


def test_chunked_batches_match_single_frames():
    wfs = PyramidWFS(N, M, chunk_elements=1)  # one frame per chunk
    phase = (np.random.default_rng(7).standard_normal((5, N, N))).astype(np.float32)
    assert np.abs(wfs.forward(phase) - sensor().forward(phase)).max() < 1e-6 * sensor().forward(phase).max()


# -- geometry ---------------------------------------------------------------------------------


def test_geometry_and_argument_checks():
    wfs = sensor()
    assert wfs.frame_shape == (2 * N, 2 * N) and COMPACT.frame_px == 2 * N
    mask = wfs.subpupil_mask()
    assert mask.sum() == 4 * circular_pupil(N).sum()
    for (rows, cols), centre in zip(wfs.subpupil_slices(), wfs.subpupil_centres(), strict=True):
        assert np.allclose([(rows.start + rows.stop - 1) / 2, (cols.start + cols.stop - 1) / 2], centre)
    with pytest.raises(ValueError):
        PyramidWFS(32, 127)
    with pytest.raises(ValueError):
        PyramidWFS(32, 48)
    with pytest.raises(ValueError):
        PyramidWFS(32, 128, modulation_lambda_over_d=3, n_modulation_points=18)


@pytest.mark.parametrize("radius", [0.5, 1.0, 3.0, 5.0, 12.0])
def test_modulation_points_are_a_multiple_of_four_covering_the_circle(radius):
    k = modulation_points(radius)
    assert k % 4 == 0 and k >= 2 * np.pi * radius and k - 4 < 2 * np.pi * radius
    assert sensor(radius).modulation_points == k
    assert modulation_points(0.0) == 1 and modulation_points(radius, 48) == 48


def test_binning_sums_the_fine_model_and_approximates_the_coarse_one():
    fine, binned = PyramidWFS(32, 128), PyramidWFS(16, 64, binning=2)
    coarse = PyramidWFS(16, 64)
    zf, zc = zernike_basis(32, 11), zernike_basis(16, 11)
    c = np.array([0.3, -0.2, 0.4, 0.1, 0.2, -0.1, 0.15, 0.05, 0.1, -0.2])
    pf, pc = zf.reconstruct(c).astype(np.float32), zc.reconstruct(c).astype(np.float32)
    frame = binned.forward(pf)
    assert frame.shape == coarse.frame_shape == (32, 32)
    # Exactly the fine sensor (N·b, M·b) summed over b × b pixels.
    assert np.allclose(frame, fine.forward(pf).reshape(32, 2, 32, 2).sum(axis=(1, 3)), rtol=0, atol=1e-6 * frame.max())
    # And close to the sensor modelled at N directly: the flux in the frame agrees to 1 %
    # (measured 0.4 %, flat 0.5 %), the shape to a correlation > 0.98 (measured 0.984; the
    # coarse model's pupil edge and its pixel-scale diffraction ripples differ: flat 0.976).
    reference = coarse.forward(pc)
    assert frame.sum() == pytest.approx(reference.sum(), rel=0.01)
    assert np.corrcoef(frame.ravel(), reference.ravel())[0, 1] > 0.98
    flat_b, flat_c = binned.forward(np.zeros((32, 32), np.float32)), coarse.forward(np.zeros((16, 16), np.float32))
    assert flat_b.sum() == pytest.approx(flat_c.sum(), rel=0.01)
    assert np.corrcoef(flat_b.ravel(), flat_c.ravel())[0, 1] > 0.97


# -- flat wavefront --------------------------------------------------------------------------


def _fluxes(frame: np.ndarray, wfs: PyramidWFS):
    disc = circular_pupil(wfs.n_pupil)
    quadrant = np.array([frame[r, c].sum() for r, c in wfs.subpupil_slices()], np.float64)
    inside = np.array([frame[r, c][disc].sum() for r, c in wfs.subpupil_slices()], np.float64)
    return quadrant, inside


@pytest.mark.parametrize("preset", ["compact", "paper"])
def test_flat_wavefront_puts_equal_flux_in_the_four_subpupils(preset):
    p = PRESETS[preset]
    wfs = sensor(0.0, p.subpupil_px, p.fft_px)
    frame = wfs.forward(np.zeros(wfs.pupil.shape, np.float32))
    quadrant, inside = _fluxes(frame, wfs)
    # Equal by the four-fold symmetry of pupil, phasor and mask about the apex: float32
    # rounding only (measured 5e-8 compact, 2e-7 paper). Asserted to 1e-4 as asked.
    assert np.ptp(quadrant) / quadrant.mean() < 1e-4 and np.ptp(inside) / inside.mean() < 1e-4
    # Values (fractions of the light entering the pupil): compact 0.2343 per quadrant and
    # 0.1565 inside each geometric disc (paper: 0.2349, 0.1540); the frame holds 0.937. The
    # non-modulated sub-pupil images are far from uniform discs (diffraction spreads 1/3 of the
    # frame's light outside the discs), hence 0.156, not checks.md's "≈ 0.22" inside the pupil
    # masks; HCIPy gives the same (0.2333 and 0.1555, test_hcipy_crosscheck.py).
    assert quadrant.mean() == pytest.approx(0.234, abs=0.002)
    assert inside.mean() == pytest.approx(0.1565 if preset == "compact" else 0.154, abs=0.002)
    assert frame.sum() == pytest.approx(0.937, abs=0.004)


def test_what_half_pixel_centring_changes():
    # With the apex on a pixel (no phasor) the grid is still symmetric about it, so the four
    # quadrants stay equal (measured to 5e-8): the "visibly unequal" of checks.md does not
    # happen in this model. What does change: the focal row and column through the apex get no
    # deflection along one axis (|u| = 0 there) and they hold the PSF core (38 % of the
    # light at 4 px per λ/D), so the pyramid's edges scatter light out of the four-pupil
    # frame: the light lost from the frame doubles, 6.3 % → 12.4 %, and the geometric discs
    # receive 7 % less. (Tip sensitivity moves too: +4.7 %.)
    centred, on_pixel = sensor(0.0), sensor(0.0, centring=False)
    a = centred.forward(np.zeros((N, N), np.float32))
    b = on_pixel.forward(np.zeros((N, N), np.float32))
    _qa, da = _fluxes(a, centred)
    qb, db = _fluxes(b, on_pixel)
    assert np.ptp(qb) / qb.mean() < 1e-4
    assert 1 - a.sum() == pytest.approx(0.063, abs=0.004)
    assert 1 - b.sum() == pytest.approx(0.124, abs=0.004)
    assert db.sum() / da.sum() == pytest.approx(0.93, abs=0.01)
    # And the centred frame is point-symmetric about the apex (the detector image of a
    # symmetric pupil through a symmetric pyramid); float32 rounding only.
    assert np.abs(a - a[::-1, ::-1]).max() < 1e-5 * a.max()


# -- tip response ------------------------------------------------------------------------------


def _tip_sensitivity(wfs: PyramidWFS, tilt_lambda_over_d: float) -> float:
    """d⟨Sx⟩/d(tilt) by a ± difference; tilt in λ/D is a phase π·a·x (x in pupil radii)."""
    _, x = pixel_coordinates(wfs.pupil.shape[0])
    frames = wfs.forward(
        np.stack([np.pi * a * x for a in (tilt_lambda_over_d, -tilt_lambda_over_d)]).astype(np.float32)
    )
    sx = slopes(frames, wfs.subpupil_slices(), circular_pupil(wfs.n_pupil))[:, 0].mean(axis=-1)
    return float((sx[0] - sx[1]) / (2 * tilt_lambda_over_d))


def test_modulated_tip_sensitivity_is_two_over_pi_r():
    # Geometric optics: Sx = (2/π) arcsin(a/r) → 2/(π r) = 0.212 at r = 3 (checks.md: 0.21-0.23).
    # Measured with diffraction (pupil-mean Sx over the geometric discs, normalised by the mean
    # disc flux): 0.2369 at r = 3 and 0.1423 at r = 5, i.e. 1.117 × 2/(π r) at both radii
    # (HCIPy gives the same, test_hcipy_crosscheck.py): the 1/r law holds to 0.2 %, the
    # prefactor is 12 % above the geometric one because the diffracted light outside the discs
    # does not count in this normalisation. Asserted: 1/r law to 2 %, prefactor 1.0-1.15.
    s3, s5 = _tip_sensitivity(sensor(3.0), 0.01), _tip_sensitivity(sensor(5.0), 0.01)
    assert s3 / s5 == pytest.approx(5 / 3, rel=0.02)
    for r, s in ((3, s3), (5, s5)):
        assert 1.0 < s * np.pi * r / 2 < 1.15
    # Linear up to a good fraction of r: 1 λ/D of tilt loses < 5 % (measured 4.3 %).
    assert _tip_sensitivity(sensor(3.0), 1.0) > 0.95 * s3


def test_non_modulated_tip_is_ten_times_more_sensitive_and_soon_nonlinear():
    s0 = _tip_sensitivity(sensor(0.0), 0.001)
    s3 = _tip_sensitivity(sensor(3.0), 0.01)
    # Measured 2.740 per λ/D: 11.6 × the 3 λ/D value.
    assert 8 < s0 / s3 < 15
    # Tilt a λ/D is π a / 2 rad rms. Linear within 1 % at 0.08 rad rms (a = 0.05), 8 % down at
    # 0.31 rad (a = 0.2), 36 % down at 0.79 rad (a = 0.5): "linear only far below 1 rad".
    ratios = [_tip_sensitivity(sensor(0.0), a) / s0 for a in (0.05, 0.2, 0.5, 1.0)]
    assert ratios[0] > 0.99
    assert 0.88 < ratios[1] < 0.96 and 0.55 < ratios[2] < 0.75 and ratios[3] < 0.45
    assert np.all(np.diff(ratios) < 0)


# -- push-pull calibration in the linear regime -----------------------------------------------


def _noll_spectrum(basis) -> np.ndarray:
    """Kolmogorov variance per Noll mode (Noll 1976): ∝ (n+1) Γ(n − 5/6) / Γ(n + 23/6),
    normalised to sum 1 (diagonal only, tip/tilt dominate)."""
    n = np.array([noll_to_nm(j)[0] for j in basis.j])
    v = np.exp(np.log(n + 1) + gammaln(n - 5 / 6) - gammaln(n + 23 / 6))
    return v / v.sum()


@cache
def _calibration(modulation: float, amplitude_rad: float = 0.01):
    """Push-pull interaction matrix of modes j = 2…210 on the normalised-frame signal and
    its pseudo-inverse; returns (sensor, basis, I0, valid, reconstructor)."""
    wfs = sensor(modulation)
    basis = zernike_basis(N, 210)
    valid = wfs.subpupil_mask()
    i0 = wfs.forward(np.zeros((N, N), np.float32))
    modes = basis.modes.astype(np.float32) * amplitude_rad
    im = (normalized_frame(wfs.forward(modes), i0, valid) - normalized_frame(wfs.forward(-modes), i0, valid)).T / (
        2 * amplitude_rad
    )
    return wfs, basis, i0, valid, np.linalg.pinv(im)


def _estimate(modulation: float, coeffs: np.ndarray) -> np.ndarray:
    wfs, basis, i0, valid, rec = _calibration(modulation)
    frames = wfs.forward(basis.reconstruct(coeffs).astype(np.float32))
    return normalized_frame(frames, i0, valid) @ rec.T


@pytest.mark.parametrize("modulation, amplitude", [(0.0, 0.01), (3.0, 0.05)])
def test_push_pull_recovers_single_modes_and_mixtures(modulation, amplitude):
    # Linear regime: 0.01 rad per mode non-modulated (the calibration amplitude; λ/630),
    # 0.05 rad with 3 λ/D. A single-sided measurement keeps the PyWFS's second-order term, so
    # the error grows linearly with amplitude: measured worst mode 0.57 % at 0.01 rad and
    # 1.1 % at 0.02 rad (non-modulated), 0.77 % at 0.05 rad (modulated). Asserted < 1 % for
    # each of the 209 modes and for 20 Kolmogorov-like mixtures of the same total rms.
    basis = _calibration(modulation)[1]
    coeffs = amplitude * np.eye(basis.n_modes)
    err = np.linalg.norm(_estimate(modulation, coeffs) - coeffs, axis=1) / amplitude
    assert err.max() < 0.01, (basis.j[np.argmax(err)], err.max())
    rng = np.random.default_rng(8)
    mix = rng.standard_normal((20, basis.n_modes)) * np.sqrt(_noll_spectrum(basis))
    mix *= amplitude / np.linalg.norm(mix, axis=1, keepdims=True)
    err = np.linalg.norm(_estimate(modulation, mix) - mix, axis=1) / amplitude
    assert err.max() < 0.01
    # The residual is the second-order term, not a calibration error: doubling the amplitude
    # makes the absolute error 4 × (relative error 2 ×).
    double = np.linalg.norm(_estimate(modulation, 2 * coeffs[:10]) - 2 * coeffs[:10], axis=1)
    single = np.linalg.norm(_estimate(modulation, coeffs[:10]) - coeffs[:10], axis=1)
    assert np.median(double / single) == pytest.approx(4.0, rel=0.1)


# -- optical gain vs input rms ------------------------------------------------------------------

RMS_RAD = (0.25, 0.5, 1.0, 1.5)
CHECKS_GAIN = {0.0: (0.94, 0.78, 0.41, 0.20), 3.0: (1.0, 1.0, 0.97, 0.93)}  # checks.md
N_DRAWS = 300


def _mixtures(rms_rad: float, seed: int) -> np.ndarray:
    """Kolmogorov-like mixtures of modes 2…210 (Noll's variance per mode, independent
    Gaussian coefficients), each scaled to exactly ``rms_rad`` over the pupil."""
    basis = zernike_basis(N, 210)
    c = np.random.default_rng(seed).standard_normal((N_DRAWS, basis.n_modes)) * np.sqrt(_noll_spectrum(basis))
    return c * rms_rad / np.linalg.norm(c, axis=1, keepdims=True)


@cache
def optical_gains(modulation: float) -> tuple[np.ndarray, np.ndarray]:
    """Optical gain per input rms: the least-squares gain g = ⟨ĉ·c⟩ / ⟨c·c⟩ of the small-
    signal reconstruction ĉ (push-pull at 0.01 rad, pseudo-inverse) over N_DRAWS mixtures,
    with its standard error. The small-signal value is 1 by construction."""
    gains, errors = [], []
    for i, rms in enumerate(RMS_RAD):
        c = _mixtures(rms, seed=40 + i)
        g = (_estimate(modulation, c) * c).sum(axis=1) / (c * c).sum(axis=1)
        gains.append(g.mean()), errors.append(g.std(ddof=1) / np.sqrt(len(g)))
    return np.array(gains), np.array(errors)


def test_small_signal_gain_is_one():
    c = _mixtures(0.01, seed=39)
    for modulation in (0.0, 3.0):
        g = (_estimate(modulation, c) * c).sum(axis=1) / (c * c).sum(axis=1)
        assert g.mean() == pytest.approx(1.0, abs=0.003)


def test_optical_gain_falls_without_modulation_and_holds_with_it():
    # Measured (300 draws, standard error ≤ 0.004 non-modulated, ≤ 0.002 modulated):
    #   non-modulated 0.947 0.818 0.526 0.341   (checks.md 0.94 0.78 0.41 0.20)
    #   3 λ/D         0.994 0.977 0.942 0.933   (checks.md 1.0  1.0  0.97 0.93)
    # at 0.25 0.5 1 1.5 rad rms; HCIPy gives the same to 0.001 (test_hcipy_crosscheck.py).
    # The value depends on the mixture's spectrum by ±0.03 (no tip/tilt, or (n+1)^(-11/3) per
    # mode, moves it by that much at 0.5-1.5 rad); so the tolerance on checks.md is 0.05 where
    # the two agree. At 1 and 1.5 rad non-modulated they do not: see the xfail below.
    g0, e0 = optical_gains(0.0)
    g3, e3 = optical_gains(3.0)
    assert np.all(e0 < 0.006) and np.all(e3 < 0.004)
    assert np.all(np.diff(g0) < 0) and np.all(np.diff(g3) < 0) and np.all(g3 > g0)
    assert np.allclose(g0[:2], CHECKS_GAIN[0.0][:2], atol=0.05)
    assert np.allclose(g3, CHECKS_GAIN[3.0], atol=0.05)
    assert g0[-1] < 0.4 and g3[-1] > 0.9


@pytest.mark.xfail(
    strict=True,
    reason=(
        "checks.md's non-modulated optical gains at 1 and 1.5 rad rms (0.41, 0.20) are not reproduced "
        "by this procedure (small-signal push-pull IM, pseudo-inverse, Kolmogorov-like mixtures): ours "
        "0.53 and 0.34, and HCIPy's independent model gives the same; reported to the lead, not tuned"
    ),
)
def test_non_modulated_optical_gain_at_large_rms_matches_checks_md():
    g0, _ = optical_gains(0.0)
    assert np.allclose(g0[2:], CHECKS_GAIN[0.0][2:], atol=0.05)
