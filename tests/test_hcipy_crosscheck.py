"""Cross-check of the PyWFS model against HCIPy, an independent code (checks.md: flat-wavefront
fluxes, interaction matrix, tip response, optical gain).

Same geometry: pupil N = 32 px over diameter 1, output grid 2N px over 2 diameters, separation
1 diameter, q = 4 focal px per λ/D (our M = 128). Two differences between the codes, both
established below rather than assumed:

* Conventions. HCIPy propagates pupil → focal → pupil with two forward Fourier transforms and
  a pyramid surface of opposite sign; the result is our frame rotated by 180° for the
  conjugate phase: ours(φ) = R180[HCIPy(−φ)]. ``hcipy_frames`` applies that map.
* Focal-plane extent. HCIPy stops the focal field with a circular filter of radius
  num_airy = N/2 = 16 λ/D; ours is the full square FFT field, |u|, |v| < M/2 px = 16 λ/D,
  whose corners reach 22.6 λ/D. With the same circular stop in a plain FFT computation the two
  agree to 1e-7: every difference between our model and HCIPy is this stop. It changes the
  pixel-scale diffraction pattern of the non-modulated sub-pupil images (7 % relative L2 on a
  flat frame, 7-16 % on interaction-matrix columns, correlation > 0.988), the sub-pupil fluxes
  by < 1 %, and the physics numbers (tip sensitivity, optical gains) by < 0.5 %.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from scipy.special import gammaln

hcipy = pytest.importorskip(
    "hcipy",
    reason="HCIPy is not installed: the cross-check against an independent PyWFS model is skipped (pip install hcipy)",
)

from benchctl.optics.pupil import circular_pupil, pixel_coordinates  # noqa: E402
from benchctl.optics.pywfs import PyramidWFS  # noqa: E402
from benchctl.optics.signals import normalized_frame, slopes  # noqa: E402
from benchctl.optics.zernike import noll_to_nm, zernike_basis  # noqa: E402

N, M = 32, 128
Q = M // N


@cache
def _hcipy_optics(modulation: float = 0.0, n_points: int = 1):
    pupil_grid = hcipy.make_pupil_grid(N, 1.0)
    output_grid = hcipy.make_pupil_grid(2 * N, 2.0)
    optics = hcipy.PyramidWavefrontSensorOptics(
        pupil_grid, output_grid, separation=1.0, pupil_diameter=1.0, wavelength_0=1.0, q=Q
    )
    if modulation:
        # HCIPy's modulation is in radians of tilt = λ/D here (λ = D = 1); same K points,
        # starting at angle 0 as ours.
        optics = hcipy.ModulatedPyramidWavefrontSensorOptics(optics, modulation, num_steps=n_points)
    return pupil_grid, optics


def hcipy_frames(phases: np.ndarray, modulation: float = 0.0, n_points: int = 1) -> np.ndarray:
    """HCIPy detector frames (..., 2N, 2N) for phases (..., N, N) in our convention, unit input
    flux, our pupil as HCIPy's aperture."""
    pupil_grid, optics = _hcipy_optics(modulation, n_points)
    amplitude = circular_pupil(N).ravel().astype(float)
    phases = np.asarray(phases, np.float64)
    out = []
    for phase in phases.reshape(-1, N, N):
        wf = hcipy.Wavefront(hcipy.Field(amplitude * np.exp(-1j * phase.ravel()), pupil_grid), 1.0)
        wf.total_power = 1.0
        result = optics.forward(wf)
        power = sum(w.power for w in result) / len(result) if isinstance(result, list) else result.power
        out.append(np.asarray(power.shaped)[::-1, ::-1])
    return np.array(out).reshape((*phases.shape[:-2], 2 * N, 2 * N))


@cache
def ours(modulation: float = 0.0) -> PyramidWFS:
    return PyramidWFS(N, M, modulation_lambda_over_d=modulation)


def _circular_stop_fft(phase: np.ndarray) -> np.ndarray:
    """Our non-modulated model as a plain float64 FFT computation, with HCIPy's circular
    focal stop (radius N/2 λ/D = M/2 px about the apex) added."""
    lo = M // 2 - N // 2
    idx = np.arange(M)
    field = np.zeros((M, M), complex)
    field[lo : lo + N, lo : lo + N] = circular_pupil(N) / np.sqrt(circular_pupil(N).sum()) * np.exp(1j * phase)
    field *= np.exp(1j * np.pi * (idx[:, None] + idx[None, :]) / M)  # half-pixel phasor
    u = idx - 0.5
    u = np.where(u >= M / 2, u - M, u)
    mask = np.exp(2j * np.pi * (N / 2) * (np.abs(u)[:, None] + np.abs(u)[None, :]) / M)
    mask *= np.hypot(u[:, None], u[None, :]) <= M / 2
    det = np.fft.ifft2(mask * np.fft.fft2(field))
    c = M // 2 - N
    return np.abs(det[c : c + 2 * N, c : c + 2 * N]) ** 2


# -- geometry and conventions --------------------------------------------------------------------


def test_hcipy_aperture_is_our_pupil():
    pupil_grid, _ = _hcipy_optics()
    aperture = np.asarray(hcipy.make_circular_aperture(1.0)(pupil_grid).shaped) > 0.5
    # Same pixel-centre grid and the same r <= D/2 test: identical (812 px); the cross-check
    # passes our pupil to HCIPy anyway.
    assert np.array_equal(aperture, circular_pupil(N))


def test_same_circular_stop_gives_the_same_frames():
    # Independent propagators (MFT in HCIPy, FFT here) agree to rounding once the focal stop is
    # the same: measured 2e-8 relative L2 for flat and random phases. This pins down both the
    # convention map and that the only model difference is the stop.
    rng = np.random.default_rng(0)
    for phase in (np.zeros((N, N)), 0.4 * rng.standard_normal((N, N))):
        reference = hcipy_frames(phase)
        assert np.linalg.norm(_circular_stop_fft(phase) - reference) / np.linalg.norm(reference) < 1e-6


def test_our_image_of_phi_is_hcipys_image_of_minus_phi_rotated_by_180_degrees():
    # The convention map itself (docs/conventions.md), on HCIPy's raw output: E = A·exp(iφ) in
    # both codes, HCIPy's frame as it comes (no flip). Same circular focal stop on our side, so
    # the codes must agree to rounding for the right map (measured 2e-14 relative L2) and be
    # far apart for every other of the four sign/180° combinations (measured 0.36 for HCIPy(φ),
    # 1.25 for R180[HCIPy(φ)], 1.28 for HCIPy(−φ)): a phase of about a radian with no
    # symmetry (tip + astigmatism + coma) tells them apart.
    pupil_grid, optics = _hcipy_optics()
    amplitude = circular_pupil(N).ravel().astype(float)
    y, x = pixel_coordinates(N)
    phase = 1.5 * x + 1.0 * x * y + 0.8 * (3 * (x**2 + y**2) - 2) * y

    def raw(p):
        wf = hcipy.Wavefront(hcipy.Field(amplitude * np.exp(1j * p.ravel()), pupil_grid), 1.0)
        wf.total_power = 1.0
        return np.asarray(optics.forward(wf).power.shaped)

    mine = _circular_stop_fft(phase)

    def distance(frame):
        return np.linalg.norm(mine - frame) / np.linalg.norm(mine)

    assert distance(raw(-phase)[::-1, ::-1]) < 1e-6
    for other in (raw(phase), raw(phase)[::-1, ::-1], raw(-phase)):
        assert distance(other) > 0.2


# -- flat wavefront ---------------------------------------------------------------------------------


def test_flat_wavefront_subpupil_fluxes_agree():
    wfs = ours()
    disc = circular_pupil(N)
    mine = wfs.forward(np.zeros((N, N), np.float32)).astype(np.float64)
    theirs = hcipy_frames(np.zeros((N, N)))
    for frame in (mine, theirs):
        quadrants = [frame[r, c].sum() for r, c in wfs.subpupil_slices()]
        assert np.ptp(quadrants) / np.mean(quadrants) < 1e-4
    q_mine, q_theirs = mine[wfs.subpupil_slices()[0]].sum(), theirs[wfs.subpupil_slices()[0]].sum()
    d_mine = mine[wfs.subpupil_slices()[0]][disc].sum()
    d_theirs = theirs[wfs.subpupil_slices()[0]][disc].sum()
    # Fractions of the input light: quadrant 0.2343 (ours) vs 0.2333 (HCIPy), geometric disc
    # 0.1565 vs 0.1555: the square field keeps its corners' light. Both ≈ 0.156 in the discs,
    # not the ≈ 0.22 of checks.md (0.25 of the frame per quadrant, 0.167 of it per disc).
    assert q_mine == pytest.approx(q_theirs, rel=0.01) and d_mine == pytest.approx(d_theirs, rel=0.01)
    assert d_theirs == pytest.approx(0.1555, abs=0.001) and q_theirs == pytest.approx(0.2333, abs=0.001)
    # The frames themselves differ at the pixel scale (the stop): 6.9 % relative L2.
    assert np.linalg.norm(mine - theirs) / np.linalg.norm(theirs) < 0.1


# -- interaction matrix ---------------------------------------------------------------------------


def _push_pull(forward, modes: np.ndarray, valid: np.ndarray, amplitude: float = 0.01) -> np.ndarray:
    i0 = forward(np.zeros((1, N, N)))[0]
    return (
        normalized_frame(forward(amplitude * modes), i0, valid)
        - normalized_frame(forward(-amplitude * modes), i0, valid)
    ).T / (2 * amplitude)


def test_interaction_matrix_columns_agree_for_the_first_20_modes():
    modes = zernike_basis(N, 21).modes  # j = 2 … 21: the first 20 Noll modes after piston
    valid = ours().subpupil_mask()
    mine = _push_pull(lambda p: ours().forward(p.astype(np.float32)), modes, valid)
    theirs = _push_pull(hcipy_frames, modes, valid)
    stop = _push_pull(lambda p: np.stack([_circular_stop_fft(x) for x in p]), modes, valid)
    # With the circular stop the columns are HCIPy's to 1e-5 (float64 vs float64).
    assert np.all(np.linalg.norm(stop - theirs, axis=0) / np.linalg.norm(theirs, axis=0) < 1e-5)
    # Ours: correlation per column 0.988-0.997, column norms within 4.4 % (higher orders, which
    # put more light into the far focal field, differ most); relative L2 7-16 %, the
    # pixel-scale pattern of the square-field corners.
    corr = np.array([np.corrcoef(mine[:, k], theirs[:, k])[0, 1] for k in range(20)])
    norm_ratio = np.linalg.norm(mine, axis=0) / np.linalg.norm(theirs, axis=0)
    rel = np.linalg.norm(mine - theirs, axis=0) / np.linalg.norm(theirs, axis=0)
    assert corr.min() > 0.985, corr
    assert np.all(np.abs(norm_ratio - 1) < 0.05), norm_ratio
    assert rel.max() < 0.2, rel


# -- tip response and optical gain -------------------------------------------------------------------


def _tip_sensitivity(forward) -> float:
    _, x = pixel_coordinates(N)
    frames = forward(np.stack([np.pi * a * x for a in (0.01, -0.01)]))
    sx = slopes(frames, ours().subpupil_slices(), circular_pupil(N))[:, 0].mean(axis=-1)
    return float((sx[0] - sx[1]) / 0.02)


def test_tip_sensitivity_agrees():
    # Modulated 3 λ/D with the same K = 20 points: ours 0.23685, HCIPy 0.23667 (0.08 %), both
    # 1.117 × 2/(π r). Non-modulated: 2.7390 vs 2.7399 per λ/D (0.03 %).
    k = ours(3.0).modulation_points
    mod_mine = _tip_sensitivity(lambda p: ours(3.0).forward(p.astype(np.float32)))
    mod_theirs = _tip_sensitivity(lambda p: hcipy_frames(p, 3.0, k))
    assert mod_mine == pytest.approx(mod_theirs, rel=0.01)
    assert mod_theirs * np.pi * 3 / 2 == pytest.approx(1.117, abs=0.01)
    flat_mine = _tip_sensitivity(lambda p: ours().forward(p.astype(np.float32)))
    flat_theirs = _tip_sensitivity(hcipy_frames)
    assert flat_mine == pytest.approx(flat_theirs, rel=0.02)


def _optical_gains(forward, n_draws: int, seed: int = 50) -> np.ndarray:
    """Least-squares gain of the small-signal reconstruction (as in test_optics_pywfs.py) for
    the same Kolmogorov-like mixtures, at 0.25, 0.5, 1, 1.5 rad rms."""
    basis = zernike_basis(N, 210)
    valid = ours().subpupil_mask()
    rec = np.linalg.pinv(_push_pull(forward, basis.modes, valid))
    i0 = forward(np.zeros((1, N, N)))[0]
    n = np.array([noll_to_nm(j)[0] for j in basis.j])  # Noll's Kolmogorov variance per mode
    variance = np.exp(np.log(n + 1) + gammaln(n - 5 / 6) - gammaln(n + 23 / 6))
    variance /= variance.sum()
    rng = np.random.default_rng(seed)
    gains = []
    for rms in (0.25, 0.5, 1.0, 1.5):
        c = rng.standard_normal((n_draws, basis.n_modes)) * np.sqrt(variance)
        c *= rms / np.linalg.norm(c, axis=1, keepdims=True)
        est = normalized_frame(forward(basis.reconstruct(c)), i0, valid) @ rec.T
        gains.append(((est * c).sum(axis=1) / (c * c).sum(axis=1)).mean())
    return np.array(gains)


def test_non_modulated_optical_gains_agree():
    # Same 150 draws through both models: the gains agree to 0.0005 (measured 0.9458 0.8139
    # 0.5205 0.3422 ours, 0.9458 0.8138 0.5209 0.3426 HCIPy). So checks.md's 0.41 / 0.20 at 1 /
    # 1.5 rad are not a property of the forward model (see test_optics_pywfs.py).
    mine = _optical_gains(lambda p: ours().forward(np.asarray(p, np.float32)), 150)
    theirs = _optical_gains(hcipy_frames, 150)
    assert np.allclose(mine, theirs, atol=0.005), (mine, theirs)


@pytest.mark.slow
def test_modulated_optical_gains_agree():
    k = ours(3.0).modulation_points
    mine = _optical_gains(lambda p: ours(3.0).forward(np.asarray(p, np.float32)), 100)
    theirs = _optical_gains(lambda p: hcipy_frames(p, 3.0, k), 100)
    # Measured 0.9932 0.9769 0.9422 0.9358 ours, 0.9935 0.9780 0.9454 0.9398 HCIPy: the
    # modulated light reaches further into the focal plane, where the stops differ most.
    assert np.allclose(mine, theirs, atol=0.01), (mine, theirs)
