"""The loop's per-mode command clip is where the SLM stops displaying a mode as commanded:
its steepest slope at π rad per SLM pixel (the phase is shown modulo 2π; past that slope the
wrapped pattern aliases). Checked against the Noll polynomials' own slopes, and in the loop."""

from __future__ import annotations

import numpy as np
import pytest

from benchctl.loop.controller import Integrator
from calib.slm_modes import SLMModes


def test_tilt_and_defocus_limits_are_the_polynomials_slopes():
    # Command grid = SLM pupil: the SLM shows the polynomials as sampled. Noll: Z2 = 2ρcosθ has
    # slope 2/R everywhere; Z4 = √3(2ρ²−1) has 4√3ρ/R, steepest at the rim (the last pixel
    # whose neighbours are all inside sits about one pixel in).
    radius_px = 64
    limits = SLMModes(128, 209, 128).nyquist_limit_rad()
    assert limits[:2] == pytest.approx(np.pi * radius_px / 2, rel=0.01)
    assert limits[2] == pytest.approx(np.pi * radius_px / (4 * np.sqrt(3)), rel=0.03)


def test_upsampled_modes_keep_their_slope_per_pupil_radius():
    # Bilinear upsampling to a 560 px pupil divides every slope by 560/128; the filled rim
    # ring steepens tilt at the outermost pixels (up to 15 %); defocus, steepest at the rim,
    # is judged one pixel inside it (its limit a little above the rim value).
    radius_px = 280
    limits = SLMModes(560, 209, 128).nyquist_limit_rad()
    for j, polynomial_limit in ((2, np.pi * radius_px / 2), (4, np.pi * radius_px / (4 * np.sqrt(3)))):
        assert 0.85 * polynomial_limit < limits[j - 2] < 1.03 * polynomial_limit, j
    # Radial order n = 19 (j = 191 ... 210) is far steeper at the rim than tilt.
    assert limits[189:].max() < limits[0] / 20


def test_the_integrator_stops_each_mode_at_its_limit():
    limits = SLMModes(128, 209, 128).nyquist_limit_rad()
    integrator = Integrator(209, gain=1.0, clip_rad=limits)
    np.testing.assert_allclose(integrator.update(np.full(209, -1e4, np.float32)), limits)
    np.testing.assert_allclose(integrator.update(np.full(209, 2e4, np.float32)), -limits)
    small = np.linspace(-0.1, 0.1, 209).astype(np.float32)
    integrator.reset()
    np.testing.assert_allclose(integrator.update(small), -small)
