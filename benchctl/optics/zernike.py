"""Noll-ordered Zernike basis, orthonormalised on the pixel pupil.

Each mode has 1 rad rms over the pupil pixels and zero mean (piston excluded), so a
coefficient vector in rad is directly the rms phase of each mode.
"""

from __future__ import annotations

from functools import cached_property, lru_cache
from math import factorial

import numpy as np

from benchctl.optics.pupil import pixel_coordinates


def noll_to_nm(j: int) -> tuple[int, int]:
    """Radial order n and azimuthal frequency m of Noll index j (j = 1 is piston).

    m > 0 is the cosine term (even j), m < 0 the sine term (odd j), per Noll (1976).
    """
    if j < 1:
        raise ValueError(f"Noll index starts at 1, got {j}")
    n = int(np.sqrt(2 * j - 1) + 0.5) - 1
    if n % 2:
        m = 2 * ((2 * (j + 1) - n * (n + 1)) // 4) - 1
    else:
        m = 2 * ((2 * j + 1 - n * (n + 1)) // 4)
    return n, m * (-1) ** (j % 2)


def _radial(n: int, m: int, r: np.ndarray) -> np.ndarray:
    m = abs(m)
    out = np.zeros_like(r)
    for k in range((n - m) // 2 + 1):
        coef = (-1) ** k * factorial(n - k) / (factorial(k) * factorial((n + m) // 2 - k) * factorial((n - m) // 2 - k))
        out += coef * r ** (n - 2 * k)
    return out


def zernike_analytic(j: int, r: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Noll-normalised Zernike j (unit rms over the unit disk) at polar coordinates (r <= 1)."""
    n, m = noll_to_nm(j)
    if m == 0:
        return np.sqrt(n + 1) * _radial(n, 0, r)
    trig = np.cos(m * theta) if m > 0 else np.sin(-m * theta)
    return np.sqrt(2 * (n + 1)) * _radial(n, m, r) * trig


class ZernikeBasis:
    """Modes j = j_min … j_max on a boolean pupil (n, n).

    ``matrix`` is (n_valid, n_modes) with ``matrix.T @ matrix / n_valid == I``;
    ``modes`` is (n_modes, n, n) with zeros outside the pupil; ``phase_map`` is
    ``reconstruct`` for one coefficient vector, evaluated as a product of small matrices.
    """

    def __init__(self, pupil: np.ndarray, j_max: int = 210, j_min: int = 2):
        if j_min < 1 or j_max < j_min:
            raise ValueError(f"need 1 <= j_min <= j_max, got {j_min}..{j_max}")
        self.pupil = pupil.astype(bool)
        self.j = np.arange(j_min, j_max + 1)
        y, x = pixel_coordinates(pupil.shape[0])
        r, theta = np.hypot(x, y)[self.pupil], np.arctan2(y, x)[self.pupil]
        # Piston leads the Gram-Schmidt (QR) so every kept mode is orthogonal to it.
        js = ([1] if j_min > 1 else []) + list(self.j)
        raw = np.stack([zernike_analytic(j, r, theta) for j in js], axis=1)
        q, rr = np.linalg.qr(raw)
        q *= np.sign(np.diag(rr))  # keep each mode's sign as in the analytic polynomial
        self.n_valid = int(self.pupil.sum())
        self.matrix = (q[:, len(js) - len(self.j) :] * np.sqrt(self.n_valid)).astype(np.float64)
        self._pinv = self.matrix.T / self.n_valid

    @property
    def n_modes(self) -> int:
        return self.matrix.shape[1]

    @property
    def modes(self) -> np.ndarray:
        return self.reconstruct(np.eye(self.n_modes))

    def project(self, phase: np.ndarray) -> np.ndarray:
        """Coefficients (..., n_modes) in rad rms of phase (..., n, n) in rad."""
        return phase[..., self.pupil] @ self._pinv.T

    def phase_map(self, coeffs: np.ndarray) -> np.ndarray:
        """Phase (n, n) float32 in rad from coefficients (n_modes,); zero outside the pupil.

        Every mode up to radial order n_max is a polynomial of degree <= n_max in (x, y), so the
        map is L · A · Lᵀ with L (n, n_max+1) Legendre polynomials of the pixel coordinates and
        A = reshape(T · coeffs): 0.05 ms at n = 128 and 209 modes instead of the 0.3-0.5 ms of
        ``matrix @ coeffs``, which streams 11 MB of float32 from memory every frame. Float64
        throughout: the polynomials grow large in the corners outside the pupil, where they
        cancel. Where that form does not reproduce the basis (high orders on a coarse pupil:
        above ~250 modes at n = 128 the fit in the corners is too ill-conditioned), it is
        ``reconstruct``.
        """
        if self._tensor_form is None:
            return self.reconstruct(coeffs).astype(np.float32)
        legendre_px, coefficients, inside = self._tensor_form
        k = legendre_px.shape[1]
        a = (coefficients @ np.asarray(coeffs, np.float64)).reshape(k, k)
        out = (legendre_px @ a @ legendre_px.T).astype(np.float32)
        out *= inside
        return out

    @cached_property
    def _tensor_form(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(L, T, pupil): L (n, k) Legendre P_0 … P_{k-1} at the pixel coordinates, T (k·k,
        n_modes) each mode's coefficients of P_p(y)·P_q(x) at row p·k + q (zero where p + q
        >= k), and the pupil as float32 (n, n); None where L·T misses the basis by > 1e-6."""
        from numpy.polynomial import legendre

        k = max(noll_to_nm(int(j))[0] for j in self.j) + 1
        n = self.pupil.shape[0]
        legendre_px = legendre.legvander(pixel_coordinates(n)[1][0], k - 1)
        rows, cols = np.nonzero(self.pupil)
        pq = [(p, q) for p in range(k) for q in range(k - p)]
        design = np.stack([legendre_px[rows, p] * legendre_px[cols, q] for p, q in pq], axis=1)
        fit, *_ = np.linalg.lstsq(design, self.matrix, rcond=None)
        if np.abs(design @ fit - self.matrix).max() > 1e-6:
            return None
        coefficients = np.zeros((k * k, self.n_modes))
        coefficients[[p * k + q for p, q in pq]] = fit
        return legendre_px, coefficients, self.pupil.astype(np.float32)

    def reconstruct(self, coeffs: np.ndarray) -> np.ndarray:
        """Phase (..., n, n) in rad from coefficients (..., n_modes); zero outside the pupil."""
        coeffs = np.asarray(coeffs)
        out = np.zeros(coeffs.shape[:-1] + self.pupil.shape, np.float64)
        out[..., self.pupil] = coeffs @ self.matrix.T
        return out


@lru_cache(maxsize=8)
def _cached(n_px: int, obstruction: float, j_max: int, j_min: int) -> ZernikeBasis:
    from benchctl.optics.pupil import circular_pupil

    return ZernikeBasis(circular_pupil(n_px, obstruction), j_max, j_min)


def zernike_basis(n_px: int, j_max: int = 210, j_min: int = 2, obstruction: float = 0.0) -> ZernikeBasis:
    """Cached basis on a circular pupil of n_px across (bases are reused by loop and calibration)."""
    return _cached(n_px, float(obstruction), j_max, j_min)
