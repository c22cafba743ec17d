"""Von Kármán phase screens and frozen flow (checks.md "Phase-screen structure function",
"Noll residual variance after J modes", "Frozen flow").

Three levels of comparison, so a failure says where the error is:
1. the closed-form theory (structure function, PSD) against itself and the literature numbers;
2. the screens against the exact expectation of the generator's own discrete spectrum (FFT grid
   plus sub-harmonics): tests the implementation, tight, limited only by the number of screens;
3. the screens against the continuous theory (von Kármán, Kolmogorov, Noll 1976): tests the
   method, with tolerances that state the method's known biases (finite pixel: the FFT screen
   holds no power above Nyquist; point-sampled low-frequency cells: the FFT + sub-harmonic
   method (Lane et al. 1992) underestimates the largest scales by a few per cent).
Every random draw is seeded.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from _turbulence_theory import noll_residuals
from scipy import integrate, special

from benchctl.optics.frozen_flow import FrozenFlow, Layer
from benchctl.optics.phasescreen import (
    kolmogorov_structure_function,
    phase_screen,
    r0_at_wavelength,
    von_karman_psd,
    von_karman_structure_function,
)
from benchctl.optics.zernike import zernike_basis

# Kolmogorov in practice: L0 = 1e9 m. The brief's "L0 = 1e4 m" is not large enough for the
# low orders: with D = 1.5 m it still lowers the tip/tilt variance by 7 % and Δ_1 by 6 % (Noll
# integrals below), and the structure function by 1.485 (r/L0)^(1/3) = 2-3 % at r = 4-32 cm.
# At 1e9 m these are < 0.2 %. Sub-harmonic levels then have to reach below 1/L0's effect:
# 15 levels put the lowest frequency at df/3^15 (checked below: the missing power is < 1 %).
L0_KOLMOGOROV_M = 1e9
SUBHARMONICS_KOLMOGOROV = 15

# Noll (1976), Table IV: residual variance after removing modes 1..J, in (D/r0)^(5/3) rad².
NOLL_DELTA = {
    1: 1.0299,
    2: 0.582,
    3: 0.134,
    4: 0.111,
    5: 0.0880,
    6: 0.0648,
    10: 0.0401,
    11: 0.0377,
    20: 0.0220,
    21: 0.0208,
}


def noll_asymptotic(j: int) -> float:
    """Noll's large-J fit Δ_J ≈ 0.2944 J^(−√3/2) (D/r0)^(5/3)."""
    return 0.2944 * j ** (-np.sqrt(3) / 2)


# -- theory ---------------------------------------------------------------------------------


def test_r0_scales_as_wavelength_to_the_six_fifths():
    assert r0_at_wavelength(0.06, 550e-9) == pytest.approx(0.06)
    assert r0_at_wavelength(0.06, 1100e-9) == pytest.approx(0.06 * 2**1.2)
    assert r0_at_wavelength(0.06, 635e-9) == pytest.approx(0.06 * (635 / 550) ** 1.2)


def test_psd_is_kolmogorov_inside_the_outer_scale_and_flat_beyond():
    f = np.array([10.0, 100.0])
    kolmogorov = 0.023 * 0.1 ** (-5 / 3) * f ** (-11 / 3)
    assert np.allclose(von_karman_psd(f, 0.1, 25.0) / kolmogorov, 1.0, atol=1e-4)
    assert von_karman_psd(np.array(0.0), 0.1, 25.0) == pytest.approx(0.023 * 0.1 ** (-5 / 3) * 25.0 ** (11 / 3))


def _structure_function_from_psd(r_m: float, r0_m: float, L0_m: float) -> float:
    """D(r) = 2 ∫ Φ(f) [1 − J0(2π f r)] 2π f df, by quadrature over log-spaced intervals."""

    def integrand(f):
        return 2 * von_karman_psd(f, r0_m, L0_m) * (1 - special.j0(2 * np.pi * f * r_m)) * 2 * np.pi * f

    edges = np.concatenate([[0.0], np.logspace(-4, 3, 71) / r_m])
    return sum(integrate.quad(integrand, a, b, limit=200)[0] for a, b in itertools.pairwise(edges))


@pytest.mark.parametrize("r_m", [0.01, 0.1, 1.0, 10.0])
def test_structure_function_formula_is_the_transform_of_the_psd(r_m):
    # The closed form and the PSD use the rounded constants 0.17253 and 0.023; the exact pair
    # is 0.023 ↔ 0.17341 (6.88 ↔ 0.02289), so the two agree to 0.51 % (measured 0.513 %),
    # not better; a wrong exponent or a missing 2π would be off by far more.
    ratio = _structure_function_from_psd(r_m, 0.1, 25.0) / von_karman_structure_function(r_m, 0.1, 25.0)
    assert ratio == pytest.approx(1.0051, abs=1e-3)


def test_von_karman_tends_to_kolmogorov_only_slowly():
    # checks.md: with L0 = 25 m, D_vK / D_Kolmogorov = 0.89, 0.81, 0.76, 0.60 at r = 1, 5, 10,
    # 50 cm, ≈ 1 − 1.485 (r/L0)^(1/3). The exact closed form gives 0.8906, 0.8129, 0.7643,
    # 0.5984: the two-digit values hold to 0.005.
    r = np.array([0.01, 0.05, 0.10, 0.50])
    ratio = von_karman_structure_function(r, 0.1, 25.0) / kolmogorov_structure_function(r, 0.1)
    assert np.allclose(ratio, [0.89, 0.81, 0.76, 0.60], atol=0.005)
    # The expansion's next term is O((r/L0)^(5/3)·...): at r/L0 <= 1e-4 the first-order form
    # holds to 1e-4 (measured 1e-5), and the ratio tends to 1.
    x = np.array([1e-6, 1e-5, 1e-4])
    ratio = von_karman_structure_function(x * 25.0, 0.1, 25.0) / kolmogorov_structure_function(x * 25.0, 0.1)
    assert np.allclose(ratio, 1 - 1.485 * x ** (1 / 3), atol=1e-4)
    assert von_karman_structure_function(np.array(0.0), 0.1, 25.0) == 0.0


def test_noll_residuals_from_the_psd_reproduce_noll_1976():
    # Independent of the screens: Noll's table follows from our PSD normalisation. 0.023 vs the
    # exact 0.02289 adds +0.5 %, and Noll's table is given to 3 digits: tolerance 1.5 %.
    deltas = noll_residuals(50, L0_over_D=1e12)
    for j, value in NOLL_DELTA.items():
        assert deltas[j - 1] == pytest.approx(value, rel=0.015), f"Δ_{j}"
    # Noll's power law is a fit, good to ~3 % from J ≈ 20 (measured 0.5 % at 50).
    for j in (20, 50):
        assert deltas[j - 1] == pytest.approx(noll_asymptotic(j), rel=0.03), f"Δ_{j}"


def test_finite_outer_scale_lowers_mostly_the_low_orders():
    inf = noll_residuals(10, 1e12)
    for L0_m, tilt_drop in ((1e4, 0.07), (25.0, 0.55)):
        vk = noll_residuals(10, L0_m / 1.5)
        tilt = lambda d: d[0] - d[2]  # noqa: E731 - tip + tilt variance
        # Tip/tilt falls most (measured 7.4 % at L0 = 1e4 m, 55 % at 25 m, D = 1.5 m) ...
        assert 1 - tilt(vk) / tilt(inf) == pytest.approx(tilt_drop, abs=0.02)
        # ... while the residual after 10 modes moves by < 1 %.
        assert vk[9] == pytest.approx(inf[9], rel=0.01)


# -- screens: basic properties ---------------------------------------------------------------


def test_screen_shape_mean_and_seeding():
    a = phase_screen((48, 160), 0.02, 0.1, 25.0, np.random.default_rng(3))
    b = phase_screen((48, 160), 0.02, 0.1, 25.0, np.random.default_rng(3))
    c = phase_screen((48, 160), 0.02, 0.1, 25.0, np.random.default_rng(4))
    assert a.shape == (48, 160) and a.dtype == np.float64
    assert abs(a.mean()) < 1e-12
    assert np.array_equal(a, b) and not np.allclose(a, c)


# -- screens: structure function ------------------------------------------------------------

SCREEN_PX, PIXEL_M, R0_M = 128, 0.02, 0.1
SEPARATIONS_PX = np.array([1, 2, 4, 8, 16, 32])


def _generator_frequencies(n_px: int, pixel_m: float, subharmonics: int):
    """(fx, fy, cell area) of every component the generator draws: the FFT grid without
    f = 0 and 8 sub-harmonics per level (phasescreen.phase_screen)."""
    df = 1.0 / (n_px * pixel_m)
    f = np.fft.fftfreq(n_px, pixel_m)
    fx, fy = (a.ravel() for a in np.meshgrid(f, f))
    keep = (fx != 0) | (fy != 0)
    fx, fy, area = list(fx[keep]), list(fy[keep]), [df * df] * int(keep.sum())
    for p in range(1, subharmonics + 1):
        s = df / 3**p
        for a in (-1, 0, 1):
            for b in (-1, 0, 1):
                if a or b:
                    fx.append(a * s), fy.append(b * s), area.append(s * s)
    return np.array(fx), np.array(fy), np.array(area)


def _expected_structure_function(L0_m: float, subharmonics: int) -> np.ndarray:
    """Exact mean of the generator's D(r) along x: each component Re[c e^{2πi f·x}] with
    E|c|² = 2 Φ(f) Δf² adds Φ Δf² · 2 [1 − cos(2π fx r)]."""
    fx, fy, area = _generator_frequencies(SCREEN_PX, PIXEL_M, subharmonics)
    weight = von_karman_psd(np.hypot(fx, fy), R0_M, L0_m) * area
    return np.array([2 * (weight * (1 - np.cos(2 * np.pi * fx * r * PIXEL_M))).sum() for r in SEPARATIONS_PX])


def _measured_structure_function(n_screens: int, L0_m: float, subharmonics: int, seed: int):
    """Mean and standard error over screens of D(r), along x and y, all positions (no wrap)."""
    rng = np.random.default_rng(seed)
    d = np.empty((n_screens, len(SEPARATIONS_PX)))
    for i in range(n_screens):
        s = phase_screen((SCREEN_PX, SCREEN_PX), PIXEL_M, R0_M, L0_m, rng, subharmonics)
        d[i] = [0.5 * (((s[:, k:] - s[:, :-k]) ** 2).mean() + ((s[k:] - s[:-k]) ** 2).mean()) for k in SEPARATIONS_PX]
    return d.mean(axis=0), d.std(axis=0, ddof=1) / np.sqrt(n_screens)


def test_generator_method_bias_against_the_theory():
    # Deterministic: the generator's exact mean D(r) vs the continuous formulas, 128 px screens
    # of 2 cm (2.56 m). Measured ratios at 1, 2, 4, 8, 16, 32 px:
    #   von Kármán L0 = 25 m, 3 levels: 0.908 0.964 0.974 0.972 0.961 0.938
    #   Kolmogorov, 15 levels:           0.901 0.947 0.952 0.944 0.929 0.908
    #   Kolmogorov,  3 levels:           0.841 0.871 0.855 0.822 0.776 0.714
    #   Kolmogorov,  0 levels:           far lower (the FFT grid alone has no scale > 2.56 m)
    # 1 px: the FFT screen holds no power beyond Nyquist (−9 %). Large r: the point-sampled
    # low-frequency cells (FFT ring at df and the sub-harmonic rings) carry less than their
    # cell's integral of the steep f^(-11/3) PSD. Asserted: within 4 % (von Kármán) and 6 %
    # (Kolmogorov) from 2 px to S/16 = 8 px, and that sub-harmonics matter for Kolmogorov.
    theory_vk = von_karman_structure_function(SEPARATIONS_PX * PIXEL_M, R0_M, 25.0)
    theory_k = kolmogorov_structure_function(SEPARATIONS_PX * PIXEL_M, R0_M)
    mid = slice(1, 4)
    vk = _expected_structure_function(25.0, 3) / theory_vk
    assert np.all(np.abs(vk[mid] - 1) < 0.04) and 0.88 < vk[0] < 0.94
    kol = _expected_structure_function(L0_KOLMOGOROV_M, SUBHARMONICS_KOLMOGOROV) / theory_k
    assert np.all(np.abs(kol[mid] - 1) < 0.06)
    few = _expected_structure_function(L0_KOLMOGOROV_M, 3) / theory_k
    none = _expected_structure_function(L0_KOLMOGOROV_M, 0) / theory_k
    assert np.all(none[2:] < few[2:] - 0.05) and np.all(few[2:] < kol[2:] - 0.09)
    # More levels than 15 change nothing that matters (< 1 % at 8 px).
    assert _expected_structure_function(L0_KOLMOGOROV_M, 25)[3] / theory_k[3] == pytest.approx(kol[3], abs=0.01)


def _check_structure_function(n_screens: int, L0_m: float, subharmonics: int, theory, method_bias: float):
    mean, err = _measured_structure_function(n_screens, L0_m, subharmonics, seed=11)
    expected = _expected_structure_function(L0_m, subharmonics)
    # Implementation: screens vs the generator's own expectation within 4 standard errors
    # (standard error measured from the screens: 0.4-1.8 % of D for 400 screens from 1 to
    # 32 px; the estimate of the error is itself good to ~5 %, hence 4σ, not 3σ).
    assert np.all(np.abs(mean - expected) < 4 * err), (mean / expected, err / expected)
    # Method: vs the continuous formula, 2-8 px, within the generator's bias plus 3σ.
    mid = slice(1, 4)
    assert np.all(np.abs(mean[mid] / theory[mid] - 1) < method_bias + 3 * err[mid] / theory[mid]), mean / theory


def test_structure_function_von_karman():
    theory = von_karman_structure_function(SEPARATIONS_PX * PIXEL_M, R0_M, 25.0)
    _check_structure_function(200, 25.0, 3, theory, method_bias=0.04)


def test_structure_function_kolmogorov():
    theory = kolmogorov_structure_function(SEPARATIONS_PX * PIXEL_M, R0_M)
    _check_structure_function(150, L0_KOLMOGOROV_M, SUBHARMONICS_KOLMOGOROV, theory, method_bias=0.06)


@pytest.mark.slow
def test_structure_function_many_screens():
    theory = von_karman_structure_function(SEPARATIONS_PX * PIXEL_M, R0_M, 25.0)
    _check_structure_function(2000, 25.0, 3, theory, method_bias=0.04)
    theory = kolmogorov_structure_function(SEPARATIONS_PX * PIXEL_M, R0_M)
    _check_structure_function(800, L0_KOLMOGOROV_M, SUBHARMONICS_KOLMOGOROV, theory, method_bias=0.06)


# -- screens: Noll residual variances --------------------------------------------------------


def _noll_residuals(n_screens: int, pupil_px: int, tiles: int, j_max: int, seed: int):
    """Δ_J (J = 1 … j_max) in (D/r0)^(5/3) rad² from Kolmogorov screens: each screen spans
    ``tiles`` × ``tiles`` pupils of D = 1.5 m = r0 (so the unit is rad²); each pupil's phase
    is projected on the discrete Noll basis. Returns mean and standard error over screens
    (tiles of one screen are averaged first: they share the large scales)."""
    basis = zernike_basis(pupil_px, j_max, 2)
    n = pupil_px * tiles
    rng = np.random.default_rng(seed)
    per_screen = np.empty((n_screens, j_max))
    for i in range(n_screens):
        s = phase_screen((n, n), 1.5 / pupil_px, 1.5, L0_KOLMOGOROV_M, rng, SUBHARMONICS_KOLMOGOROV)
        pupils = s.reshape(tiles, pupil_px, tiles, pupil_px).transpose(0, 2, 1, 3).reshape(-1, pupil_px, pupil_px)
        values = pupils[:, basis.pupil]
        total = values.var(axis=1)  # piston removed: Δ_1
        removed = np.cumsum(basis.project(pupils) ** 2, axis=1)
        per_screen[i] = np.column_stack([total, total[:, None] - removed]).mean(axis=0)
    return per_screen.mean(axis=0), per_screen.std(axis=0, ddof=1) / np.sqrt(n_screens)


# Method biases of Δ_J measured with 20 000 screens (4 × 4 pupils of 16 px, 15 levels):
# Δ_1 −4.4 %, Δ_2 −3.8 % (sub-harmonic cells under-weight the largest scales, which make the
# tip/tilt), Δ_3 +1.9 %, Δ_4 +1.4 % (16 px pupil and the rounded 0.023). With 2 × 2 pupils of
# 64 px: Δ_20 +1 %, Δ_50 −0.5 % (band limit at Nyquist, Noll's fit). Allowances below are these
# biases rounded up; the statistical part is 3 standard errors of the run itself.
LOW_ORDER_BIAS = {1: 0.06, 2: 0.06, 3: 0.03, 4: 0.03}
HIGH_ORDER_BIAS = {20: 0.03, 50: 0.03}


def _check_noll(mean, err, references, biases):
    for j, bias in biases.items():
        ref = references(j)
        assert abs(mean[j - 1] / ref - 1) < bias + 3 * err[j - 1] / ref, (
            f"Δ_{j} = {mean[j - 1]:.4f} ± {err[j - 1]:.4f}, Noll {ref:.4f}"
        )


def test_noll_residual_variances_low_orders():
    # 600 screens × 16 pupils: standard error 2 % on Δ_1 (per-screen scatter 50 %: the tilt
    # has two degrees of freedom, shared by the 16 pupils), 2.5 % on Δ_2, 0.5 % on Δ_3, Δ_4.
    mean, err = _noll_residuals(600, 16, 4, 4, seed=21)
    assert err[0] / mean[0] < 0.03
    _check_noll(mean, err, NOLL_DELTA.get, LOW_ORDER_BIAS)


def test_noll_residual_variances_high_orders():
    # 80 screens × 4 pupils of 64 px: standard error ~1.2 % on Δ_20, ~0.7 % on Δ_50.
    mean, err = _noll_residuals(80, 64, 2, 50, seed=22)
    _check_noll(mean, err, noll_asymptotic, HIGH_ORDER_BIAS)
    assert mean[20 - 1] == pytest.approx(NOLL_DELTA[20], rel=0.03 + 3 * err[19] / mean[19])


@pytest.mark.slow
def test_noll_residual_variances_many_screens():
    # 4000 screens: standard error 0.8 % on Δ_1, 0.2 % on Δ_3; 400 screens of 64 px: 0.5 %.
    mean, err = _noll_residuals(4000, 16, 4, 4, seed=31)
    _check_noll(mean, err, NOLL_DELTA.get, LOW_ORDER_BIAS)
    mean, err = _noll_residuals(400, 64, 2, 50, seed=32)
    _check_noll(mean, err, noll_asymptotic, HIGH_ORDER_BIAS)


# -- frozen flow --------------------------------------------------------------------------------

DIAMETER_M, FLOW_PX, SPEED_M_S = 1.5, 64, 10.0
FLOW_PIXEL_M = DIAMETER_M / FLOW_PX


def _flow(direction_deg: float = 0.0, seed: int = 0) -> FrozenFlow:
    # One output pixel = one screen pixel, so the shifts below are in screen pixels too.
    return FrozenFlow(
        0.1, [Layer(1.0, SPEED_M_S, direction_deg)], DIAMETER_M, seed, L0_m=25.0, screen_px_across=FLOW_PX
    )


def _dt(shift_px: float) -> float:
    return shift_px * FLOW_PIXEL_M / SPEED_M_S


T0_S = 0.013  # a generic start: the window sits at a fractional position of the screen


def test_frozen_flow_integer_shift_reproduces_the_window():
    # The pattern moves by v·Δt toward the wind direction: 0° toward +x (increasing column),
    # 90° toward +y (increasing row), 180° toward −x (docs/conventions.md). An integer shift
    # keeps the interpolation phase, so the overlap is identical up to float32 rounding of
    # phases near 50 rad (one ulp = 4e-6 rad): asserted to 1e-4 rad.
    flow = _flow(0.0)
    a, b = flow.phase(T0_S, FLOW_PX), flow.phase(T0_S + _dt(3), FLOW_PX)
    assert np.abs(b[:, 3:] - a[:, :-3]).max() < 1e-4
    assert np.abs(b[:, :-3] - a[:, 3:]).max() > 1.0  # and not the other way round
    flow = _flow(90.0)
    a, b = flow.phase(T0_S, FLOW_PX), flow.phase(T0_S + _dt(2), FLOW_PX)
    assert np.abs(b[2:] - a[:-2]).max() < 1e-4
    flow = _flow(180.0)
    a, b = flow.phase(T0_S, FLOW_PX), flow.phase(T0_S + _dt(2), FLOW_PX)
    assert np.abs(b[:, :-2] - a[:, 2:]).max() < 1e-4


def test_frozen_flow_diagonal_wind_moves_along_its_direction():
    # 45°: one step of √2 px moves the pattern by (+1, +1) px; 135°: by (−1, +1). The rotated
    # window is interpolated everywhere, so the copy is exact only up to the bicubic kernel's
    # placement on the 1/32-px grid: within 2 % of the one-pixel phase difference.
    for direction, (dy, dx) in ((45.0, (1, 1)), (135.0, (1, -1))):
        flow = _flow(direction, seed=4)
        a, b = flow.phase(T0_S, FLOW_PX), flow.phase(T0_S + _dt(np.sqrt(2)), FLOW_PX)
        ys, xs = slice(max(dy, 0), FLOW_PX + min(dy, 0)), slice(max(dx, 0), FLOW_PX + min(dx, 0))
        ya, xa = slice(max(-dy, 0), FLOW_PX + min(-dy, 0)), slice(max(-dx, 0), FLOW_PX + min(-dx, 0))
        pixel_difference = np.sqrt(((a[:, 1:] - a[:, :-1]) ** 2).mean())
        assert np.sqrt(((b[ys, xs] - a[ya, xa]) ** 2).mean()) < 0.02 * pixel_difference, direction
        # ... and not the mirrored move.
        assert np.sqrt(((b[ya, xa] - a[ys, xs]) ** 2).mean()) > pixel_difference, direction


def _shifted(image: np.ndarray, shift_px: float) -> np.ndarray:
    """Independent sub-pixel shift along x: quintic B-spline interpolation (scipy)."""
    from scipy import ndimage

    return ndimage.shift(image.astype(np.float64), (0, shift_px), order=5, mode="nearest")


@pytest.mark.parametrize("shift_px", [0.5, 0.25, 1.5])
def test_frozen_flow_subpixel_shift_reproduces_the_window(shift_px):
    # phase(t + Δt) against phase(t) shifted by v·Δt with an independent interpolator. The two
    # interpolators (OpenCV bicubic, Keys a = −0.75, with 1/32 px position steps; quintic
    # spline) disagree by ~0.045 rad rms on this rough field (D/r0 = 15, D(1 px)^½ ≈ 0.8 rad),
    # so "reproduces" is asserted as: the commanded shift matches better than shifts 1/4 px off
    # by at least a factor 2 (measured 0.045 vs 0.19-0.20 rad at 0.5 px), and the residual is
    # < 15 % of the rms one-pixel phase difference (measured 6 % at 0.5 px).
    flow = _flow(0.0, seed=1)
    a, b = flow.phase(T0_S, FLOW_PX), flow.phase(T0_S + _dt(shift_px), FLOW_PX)
    inner = (slice(None), slice(6, FLOW_PX - 4))

    def residual(s):
        return np.sqrt(((b - _shifted(a, s))[inner] ** 2).mean())

    best = residual(shift_px)
    assert 2 * best < min(residual(shift_px - 0.25), residual(shift_px + 0.25))
    pixel_difference = np.sqrt(((a[:, 1:] - a[:, :-1]) ** 2).mean())
    assert best < 0.15 * pixel_difference


def _radial_psd(frames: np.ndarray) -> np.ndarray:
    """Radially averaged PSD of Hann-windowed frames (k, n, n), in bins of 1/n cycles/px."""
    n = frames.shape[-1]
    window = np.outer(np.hanning(n), np.hanning(n))
    spectrum = (np.abs(np.fft.fft2((frames - frames.mean(axis=(-2, -1), keepdims=True)) * window)) ** 2).mean(axis=0)
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(n), np.fft.fftfreq(n), indexing="ij")) * n
    bins = np.round(f).astype(int).ravel()
    return np.bincount(bins, spectrum.ravel()) / np.bincount(bins)


def test_frozen_flow_subpixel_shift_preserves_the_psd():
    # Windows at shift 0 and 0.5 px of the same screens (40 screens × 8 positions 3 px apart).
    # One of the two is an interpolation between samples: the bicubic kernel at half a pixel
    # has |H(f)|² = [1.1875 cos πf − 0.1875 cos 3πf]², between 0.945 and 1.04 up to f = 0.25
    # cycles/px (half Nyquist), 0.77 at 0.3. Same screens, so the ratio's scatter is small
    # (< 1 % per bin). Measured ratio 1.000 … 1.038 from 2/n to half Nyquist; above it the
    # interpolation removes power (0.61 at 0.8 Nyquist, 0.18 at Nyquist), which is why the
    # default screen sampling (128 px across) is finer than the model grids (32-68 px).
    # Asserted: ratio within 7 % from 2/n to half Nyquist.
    shifts = np.arange(8) * 3
    p0, p5 = [], []
    for seed in range(40):
        flow = _flow(0.0, seed=100 + seed)
        p0 += [flow.phase(_dt(s), FLOW_PX) for s in shifts]
        p5 += [flow.phase(_dt(s + 0.5), FLOW_PX) for s in shifts]
    ratio = _radial_psd(np.array(p5)) / _radial_psd(np.array(p0))
    band = slice(2, FLOW_PX // 4 + 1)  # 2/n … 0.25 cycles/px
    assert np.all(np.abs(ratio[band] - 1) < 0.07), ratio[band]


def test_frozen_flow_layers_add_up_to_r0():
    # Two layers of weight 0.5 each (r0_layer = r0 · 0.5^(-3/5)) sum to the Cn² of one layer of
    # r0: the total D(4 px) matches the von Kármán formula. 30 sequences: standard error ≈ 4 %
    # (measured); the extruded screens are point samples of the von Kármán covariance (no
    # band-limit bias at 4 px) and the output a bicubic resampling: tolerance 12 %.
    d = []
    for seed in range(30):
        flow = FrozenFlow(
            0.1,
            [Layer(0.5, 5.0, 0.0), Layer(0.5, 10.0, 30.0)],
            DIAMETER_M,
            200 + seed,
            L0_m=25.0,
            screen_px_across=FLOW_PX,
        )
        p = flow.phase(0.005, FLOW_PX).astype(np.float64)
        d.append(0.5 * (((p[:, 4:] - p[:, :-4]) ** 2).mean() + ((p[4:] - p[:-4]) ** 2).mean()))
    theory = von_karman_structure_function(4 * FLOW_PIXEL_M, 0.1, 25.0)
    assert np.mean(d) / theory == pytest.approx(1.0, abs=0.12)


def test_frozen_flow_rejects_bad_input():
    with pytest.raises(ValueError):
        FrozenFlow(0.1, [], DIAMETER_M, 0)
    with pytest.raises(ValueError):
        FrozenFlow(0.1, [Layer(0.6, 5.0), Layer(0.6, 10.0)], DIAMETER_M, 0)
    with pytest.raises(ValueError):
        FrozenFlow(0.1, [Layer(1.0, -5.0)], DIAMETER_M, 0)
    flow = _flow()
    with pytest.raises(ValueError):
        flow.phase(-0.01, FLOW_PX)
    assert flow.phase(0.01, 32).shape == (32, 32) and flow.phase(0.0, 32).dtype == np.float32
