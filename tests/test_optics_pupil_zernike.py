"""Pupil geometry and the Noll Zernike basis (checks.md "Zernike basis").

Each test compares against an independent statement of the physics: Noll's (1976) published
table, the analytic polynomials integrated on the continuous disk, or exact linear algebra.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchctl.optics.pupil import circular_pupil, pixel_coordinates
from benchctl.optics.zernike import ZernikeBasis, noll_to_nm, zernike_analytic, zernike_basis

# Noll (1976), J. Opt. Soc. Am. 66, 207, Table I: j -> (n, m). Even j carry cos(m θ), odd j
# sin(m θ) (written here as m < 0), for m != 0; within an order, |m| increases with j.
NOLL_TABLE = {
    1: (0, 0),
    2: (1, 1),
    3: (1, -1),
    4: (2, 0),
    5: (2, -2),
    6: (2, 2),
    7: (3, -1),
    8: (3, 1),
    9: (3, -3),
    10: (3, 3),
    11: (4, 0),
    12: (4, 2),
    13: (4, -2),
    14: (4, 4),
    15: (4, -4),
    16: (5, 1),
    17: (5, -1),
    18: (5, 3),
    19: (5, -3),
    20: (5, 5),
    21: (5, -5),
    22: (6, 0),
}


# -- pupil ---------------------------------------------------------------------------------


def test_pixel_coordinates_are_centred_between_pixels():
    y, x = pixel_coordinates(8)
    assert np.allclose(x[0], (np.arange(8) - 3.5) / 4)
    assert np.allclose(y[:, 0], x[0]) and np.all(x != 0)  # even grid: no pixel on the axis
    assert np.allclose(x.mean(), 0) and np.allclose(y.mean(), 0)


@pytest.mark.parametrize("n", [16, 32, 68])
def test_circular_pupil_is_symmetric_with_the_disc_area(n):
    p = circular_pupil(n)
    assert p.shape == (n, n) and p.dtype == bool
    assert np.array_equal(p, p[::-1]) and np.array_equal(p, p[:, ::-1]) and np.array_equal(p, p.T)
    # Pixel count vs π n²/4 (a lattice-point count): the ~π n boundary pixels each miss or add
    # a fraction of a pixel, partly cancelling, so the relative error falls at least as 1/n.
    # Measured +3.5 % at 16 px, +0.96 % at 32, +0.23 % at 68; bound asserted: 0.6/n.
    assert abs(p.sum() / (np.pi * n**2 / 4) - 1) < 0.6 / n


def test_central_obstruction_and_bad_arguments():
    p = circular_pupil(64, obstruction=0.3)
    y, x = pixel_coordinates(64)
    r = np.hypot(x, y)
    assert not p[r < 0.3].any() and p[(r > 0.31) & (r < 0.99)].all()
    with pytest.raises(ValueError):
        circular_pupil(1)
    with pytest.raises(ValueError):
        circular_pupil(32, obstruction=1.0)


# -- Noll indexing -------------------------------------------------------------------------


def test_noll_index_table_matches_noll_1976():
    for j, nm in NOLL_TABLE.items():
        assert noll_to_nm(j) == nm, f"j = {j}"
    with pytest.raises(ValueError):
        noll_to_nm(0)


def test_noll_index_covers_each_order_once():
    # Order n holds n + 1 modes, j from n(n+1)/2 + 1 to (n+1)(n+2)/2, each (n, m) exactly once.
    for n in range(20):
        js = range(n * (n + 1) // 2 + 1, (n + 1) * (n + 2) // 2 + 1)
        nms = [noll_to_nm(j) for j in js]
        assert all(k == n for k, _ in nms)
        assert sorted(m for _, m in nms) == sorted(range(-n, n + 1, 2))


# -- analytic polynomials ------------------------------------------------------------------


def test_analytic_zernikes_have_the_textbook_form():
    r = np.linspace(0, 1, 7)[:, None]
    t = np.linspace(0, 2 * np.pi, 5)[None, :]
    assert np.allclose(zernike_analytic(1, r, t), 1.0)
    assert np.allclose(zernike_analytic(2, r, t), 2 * r * np.cos(t))
    assert np.allclose(zernike_analytic(3, r, t), 2 * r * np.sin(t))
    assert np.allclose(zernike_analytic(4, r, t), np.sqrt(3) * (2 * r**2 - 1))
    assert np.allclose(zernike_analytic(5, r, t), np.sqrt(6) * r**2 * np.sin(2 * t))
    assert np.allclose(zernike_analytic(8, r, t), np.sqrt(8) * (3 * r**3 - 2 * r) * np.cos(t))
    assert np.allclose(zernike_analytic(11, r, t), np.sqrt(5) * (6 * r**4 - 6 * r**2 + 1))


def test_analytic_zernikes_are_orthonormal_on_the_continuous_disk():
    # Gauss-Legendre in r (exact for the polynomial radial products up to degree 2·60) and the
    # trapezoid rule in θ (exact for trigonometric polynomials below the number of nodes):
    # the quadrature is exact to rounding, so the tolerance is 1e-10.
    x, w = np.polynomial.legendre.leggauss(64)
    r, wr = (x + 1) / 2, w / 2
    t = 2 * np.pi * np.arange(128) / 128
    rr, tt = np.meshgrid(r, t, indexing="ij")
    weight = (wr * r)[:, None] * (2 * np.pi / 128) / np.pi  # dA / area of the unit disk
    z = np.stack([zernike_analytic(j, rr, tt) for j in range(1, 67)])
    gram = np.einsum("iab,jab,ab->ij", z, z, weight)
    assert np.abs(gram - np.eye(len(z))).max() < 1e-10


# -- discrete basis ------------------------------------------------------------------------


@pytest.mark.parametrize("n", [32, 64])
def test_discrete_basis_is_orthonormal_and_piston_free(n):
    b = zernike_basis(n, 210)
    assert b.n_modes == 209 and b.matrix.shape == (b.n_valid, 209)
    gram = b.matrix.T @ b.matrix / b.n_valid
    # QR orthonormalisation in float64: rounding ~ 1e-15 per entry (measured 2e-15).
    assert np.abs(gram - np.eye(209)).max() < 1e-10
    assert np.abs(b.matrix.mean(axis=0)).max() < 1e-10  # orthogonal to piston


def test_discrete_modes_follow_the_analytic_ones():
    # Gram-Schmidt on the pixel pupil only repairs the small non-orthogonality of the sampled
    # polynomials (the pixel disc is not a disc), so each discrete mode stays close to its
    # analytic polynomial. Measured on 64 px: correlation >= 0.9998 for j <= 21, >= 0.9994
    # for j <= 36, >= 0.997 to j = 61; on 32 px >= 0.9989 for j <= 21 and >= 0.990 to j = 61.
    # Asserted: 0.998 for the low orders (j <= 21) on both grids; to j = 61, 0.995 on 64 px
    # and 0.985 on 32 px (the coarser disc departs more from a circle).
    for n in (32, 64):
        b = zernike_basis(n, 61)
        y, x = pixel_coordinates(n)
        r, t = np.hypot(x, y)[b.pupil], np.arctan2(y, x)[b.pupil]
        for k, j in enumerate(b.j):
            corr = np.corrcoef(zernike_analytic(j, r, t), b.matrix[:, k])[0, 1]
            assert corr > (0.998 if j <= 21 else 0.995 if n == 64 else 0.985), f"n = {n}, j = {j}: corr {corr:.5f}"


def test_project_and_reconstruct_are_inverse_and_unit_rms():
    b = zernike_basis(32, 210)
    rng = np.random.default_rng(0)
    c = rng.standard_normal((3, b.n_modes))
    phase = b.reconstruct(c)
    assert phase.shape == (3, 32, 32) and np.all(phase[:, ~b.pupil] == 0)
    assert np.allclose(b.project(phase), c, atol=1e-10)
    # Orthonormal modes: the rms phase over the pupil is the norm of the coefficients.
    assert np.allclose(np.sqrt((phase[:, b.pupil] ** 2).mean(axis=1)), np.linalg.norm(c, axis=1))
    modes = b.modes
    assert modes.shape == (209, 32, 32)
    assert np.allclose((modes[:, b.pupil] ** 2).mean(axis=1), 1.0)


@pytest.mark.parametrize(
    "n_px, j_max, obstruction", [(128, 210, 0.0), (64, 210, 0.0), (20, 210, 0.0), (48, 51, 0.0), (64, 120, 0.3)]
)
def test_phase_map_is_the_matrix_reconstruction(n_px, j_max, obstruction):
    # The product-of-Legendre form must give what the QR basis matrix gives (exact linear
    # algebra: each orthonormalised mode is a polynomial of degree <= its radial order),
    # for a full set of orders (210), a partial last order (51, 120) and an annulus.
    b = zernike_basis(n_px, j_max, obstruction=obstruction)
    c = np.random.default_rng(n_px).standard_normal(b.n_modes)
    expected = b.reconstruct(c)
    got = b.phase_map(c)
    assert got.dtype == np.float32 and np.all(got[~b.pupil] == 0)
    rms = np.sqrt(np.mean(expected[b.pupil] ** 2))
    assert np.abs(got - expected).max() < 1e-6 * rms * np.sqrt(b.n_modes)


@pytest.mark.parametrize("n_px, j_max", [(16, 210), (128, 406)])
def test_phase_map_is_the_matrix_reconstruction_where_the_polynomial_form_is_not_resolved(n_px, j_max):
    # 208 pupil pixels for 209 modes; 405 modes on 128 px, where the polynomials' fit in the
    # corners is too ill-conditioned to reproduce the basis: the matrix product is used.
    b = ZernikeBasis(circular_pupil(n_px), j_max=j_max)
    c = np.random.default_rng(n_px).standard_normal(b.n_modes)
    expected = b.reconstruct(c)
    got = b.phase_map(c)
    assert got.dtype == np.float32 and np.all(got[~b.pupil] == 0)
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-5)


def test_basis_options_and_cache():
    assert zernike_basis(32, 50) is zernike_basis(32, 50)
    with_piston = ZernikeBasis(circular_pupil(16), j_max=10, j_min=1)
    assert with_piston.n_modes == 10 and np.allclose(with_piston.matrix[:, 0], 1.0)
    # Modes j >= j_min are the same whichever j_min, since piston always leads the QR.
    assert np.allclose(with_piston.matrix[:, 1:], ZernikeBasis(circular_pupil(16), 10, 2).matrix)
    with pytest.raises(ValueError):
        ZernikeBasis(circular_pupil(16), j_max=3, j_min=5)
