"""The conventions docs/conventions.md states: axes, Zernike orientation, what the PyWFS model
shows where, and the wind direction of the loop's turbulence sequences. (The PyWFS against
HCIPy is in test_hcipy_crosscheck.py; the frozen-flow shifts in test_optics_phasescreen.py.)"""

from __future__ import annotations

import numpy as np
import pytest

from benchctl.optics.pupil import circular_pupil, pixel_coordinates
from benchctl.optics.pywfs import PyramidWFS
from benchctl.optics.signals import slopes
from benchctl.optics.zernike import zernike_basis
from benchctl.turbulence import TurbulenceSequence, TurbulenceSpec

N = 40


def test_zernike_modes_are_oriented_x_along_columns_y_along_rows():
    basis = zernike_basis(64, 6, 2)
    y, x = pixel_coordinates(64)
    pupil = basis.pupil
    z = {j: basis.modes[j - 2][pupil] for j in (2, 3, 5, 6)}

    def correlation(a, b):
        return float(a @ b / np.sqrt((a @ a) * (b @ b)))

    # Noll: Z2 = 2x, Z3 = 2y, Z5 ∝ xy (sin 2θ), Z6 ∝ x² − y² (cos 2θ), θ from +x toward +y.
    assert correlation(z[2], x[pupil]) > 0.999 and abs(correlation(z[2], y[pupil])) < 1e-6
    assert correlation(z[3], y[pupil]) > 0.999
    assert correlation(z[5], (x * y)[pupil]) > 0.999
    assert correlation(z[6], (x**2 - y**2)[pupil]) > 0.999
    assert basis.modes[0][32, 63] > 0 > basis.modes[0][32, 0]  # tip rises toward the last column


@pytest.fixture(scope="module")
def wfs() -> PyramidWFS:
    return PyramidWFS(N, 4 * N, modulation_lambda_over_d=3.0)


def test_a_tip_brightens_the_left_pupils_and_a_tilt_the_top_ones(wfs):
    y, x = pixel_coordinates(N)
    pupil = circular_pupil(N)
    flat = wfs.forward(np.zeros((N, N), np.float32))
    for gradient, brighter in ((x, (0, 2)), (y, (0, 1))):
        frame = wfs.forward((0.2 * gradient).astype(np.float32))
        gain = np.array([frame[r, c].sum() - flat[r, c].sum() for r, c in wfs.subpupil_slices()])
        assert np.all(gain[list(brighter)] > 0) and np.all(np.delete(gain, brighter) < 0), gain
    # ... so the slope option reads both as positive.
    sx = slopes(wfs.forward((0.2 * x).astype(np.float32)), wfs.subpupil_slices(), pupil)[0]
    sy = slopes(wfs.forward((0.2 * y).astype(np.float32)), wfs.subpupil_slices(), pupil)[1]
    s0 = slopes(flat, wfs.subpupil_slices(), pupil)
    assert (sx - s0[0]).mean() > 0 and (sy - s0[1]).mean() > 0


def test_each_subpupil_shows_the_pupil_upright(wfs):
    # A dark patch on the pupil quadrant at low row, high column (−y, +x) appears at that
    # quadrant of every sub-pupil image: the images are neither flipped nor rotated. The
    # pyramid's diffraction fills the patch partly (its quadrant holds 0.68 of the next
    # darkest, measured, non-modulated 3 λ/D model): asserted below 0.8.
    y, x = pixel_coordinates(N)
    amplitude = circular_pupil(N) * ~((x > 0.3) & (y < -0.3))
    frame = wfs.forward_field(amplitude.astype(np.complex64))
    for rows, cols in wfs.subpupil_slices():
        image = frame[rows, cols]
        quadrants = {
            "-y+x": image[: N // 2, N // 2 :],
            "-y-x": image[: N // 2, : N // 2],
            "+y+x": image[N // 2 :, N // 2 :],
            "+y-x": image[N // 2 :, : N // 2],
        }
        dark = min(quadrants, key=lambda q: quadrants[q].sum())
        assert dark == "-y+x"
        assert quadrants[dark].sum() < 0.8 * min(v.sum() for k, v in quadrants.items() if k != dark)


@pytest.mark.parametrize("direction_deg,shift_yx", [(0.0, (0, 1)), (90.0, (1, 0)), (180.0, (0, -1)), (270.0, (-1, 0))])
def test_the_loops_wind_blows_toward_its_direction(direction_deg, shift_yx):
    # TurbulenceSequence as the loop uses it: 128 px screens on the 128 px command grid; one
    # layer at 10 m/s and 250 Hz moves 0.04 m = 3.41 px per frame. The pattern of frame k
    # reappears in frame k + 3 displaced by ~10.2 px toward the wind direction: the
    # best-matching whole-pixel displacement is found by search.
    n = 128
    seq = TurbulenceSequence(TurbulenceSpec(0.1, 550e-9, 1.5, (10.0,), (direction_deg,), seed=2, screen_px_across=n))
    a, b = seq.phase(10, n).astype(np.float64), seq.phase(13, n).astype(np.float64)

    def mismatch(dy, dx):
        ys, xs = slice(max(dy, 0), n + min(dy, 0)), slice(max(dx, 0), n + min(dx, 0))
        ya, xa = slice(max(-dy, 0), n + min(-dy, 0)), slice(max(-dx, 0), n + min(-dx, 0))
        return ((b[ys, xs] - a[ya, xa]) ** 2).mean()

    candidates = [(dy, dx) for dy in range(-12, 13) for dx in range(-12, 13)]
    best = min(candidates, key=lambda d: mismatch(*d))
    assert best == (10 * shift_yx[0], 10 * shift_yx[1])
