"""Von Kármán phase screens (FFT method with subharmonics) and their theory.

r0 is given at 550 nm and scaled to the wavelength of use, r0(λ) = r0(550 nm)·(λ/550 nm)^(6/5);
screens are returned in rad at the wavelength whose r0 they were made with.
"""

from __future__ import annotations

import numpy as np
from scipy.special import gamma, kv

R0_REFERENCE_WAVELENGTH_M = 550e-9


def r0_at_wavelength(r0_550_m: float, wavelength_m: float) -> float:
    """Fried parameter at ``wavelength_m`` from its value at 550 nm (m)."""
    return r0_550_m * (wavelength_m / R0_REFERENCE_WAVELENGTH_M) ** (6 / 5)


def von_karman_psd(f: np.ndarray, r0_m: float, L0_m: float) -> np.ndarray:
    """Phase PSD Φ(f) = 0.023 r0^(-5/3) (f² + L0^-2)^(-11/6), rad² m², f in cycles/m."""
    return 0.023 * r0_m ** (-5 / 3) * (f**2 + 1.0 / L0_m**2) ** (-11 / 6)


def von_karman_structure_function(r_m: np.ndarray, r0_m: float, L0_m: float) -> np.ndarray:
    """D(r) = 0.17253 (L0/r0)^(5/3) [1 − 2^(1/6)/Γ(5/6) x^(5/6) K_{5/6}(x)], x = 2πr/L0 (rad²)."""
    x = 2 * np.pi * np.asarray(r_m, float) / L0_m
    with np.errstate(invalid="ignore"):
        bessel_term = np.where(
            x > 0, 2 ** (1 / 6) / gamma(5 / 6) * x ** (5 / 6) * kv(5 / 6, np.maximum(x, 1e-300)), 1.0
        )
    return 0.17253 * (L0_m / r0_m) ** (5 / 3) * (1.0 - bessel_term)


def von_karman_covariance(r_m: np.ndarray, r0_m: float, L0_m: float) -> np.ndarray:
    """Phase covariance B(r) = D(∞)/2 − D(r)/2 of von Kármán turbulence (rad²), the closed form
    (L0/r0)^(5/3) · 2^(-5/6) Γ(11/6) π^(-8/3) [24/5 Γ(6/5)]^(5/6) · x^(5/6) K_{5/6}(x), x = 2πr/L0,
    whose value at r = 0 is σ² = 0.0863 (L0/r0)^(5/3)."""
    x = 2 * np.pi * np.asarray(r_m, float) / L0_m
    c = (
        (L0_m / r0_m) ** (5 / 3)
        * 2 ** (-5 / 6)
        * gamma(11 / 6)
        * np.pi ** (-8 / 3)
        * (24 / 5 * gamma(6 / 5)) ** (5 / 6)
    )
    with np.errstate(invalid="ignore"):
        shape = np.where(
            x > 0, np.maximum(x, 1e-300) ** (5 / 6) * kv(5 / 6, np.maximum(x, 1e-300)), 2 ** (-1 / 6) * gamma(5 / 6)
        )
    return c * shape


def kolmogorov_structure_function(r_m: np.ndarray, r0_m: float) -> np.ndarray:
    """D(r) = 6.88 (r/r0)^(5/3), rad²."""
    return 6.88 * (np.asarray(r_m, float) / r0_m) ** (5 / 3)


def phase_screen(
    shape: tuple[int, int], pixel_m: float, r0_m: float, L0_m: float, rng: np.random.Generator, subharmonics: int = 3
) -> np.ndarray:
    """One von Kármán screen (ny, nx) in rad, float64, zero mean.

    FFT screen on the (ny, nx) grid plus ``subharmonics`` levels of 3×3 sub-harmonic
    frequencies (Lane et al. 1992; Johansson & Gavel 1994) that restore the large scales
    the FFT grid misses. Non-square grids are fine (long strips for frozen flow).
    """
    ny, nx = shape
    dfx, dfy = 1.0 / (nx * pixel_m), 1.0 / (ny * pixel_m)
    fx = np.fft.fftfreq(nx, pixel_m)[None, :]
    fy = np.fft.fftfreq(ny, pixel_m)[:, None]
    amplitude = np.sqrt(von_karman_psd(np.hypot(fx, fy), r0_m, L0_m) * dfx * dfy)
    amplitude[0, 0] = 0.0
    coeffs = (rng.standard_normal((ny, nx)) + 1j * rng.standard_normal((ny, nx))) * amplitude
    screen = np.fft.ifft2(coeffs).real * (nx * ny)

    if subharmonics:
        x = np.arange(nx)[None, :] * pixel_m
        y = np.arange(ny)[:, None] * pixel_m
        low = np.zeros((ny, nx))
        for p in range(1, subharmonics + 1):
            sx, sy = dfx / 3**p, dfy / 3**p
            for a in (-1, 0, 1):
                for b in (-1, 0, 1):
                    if a == 0 and b == 0:
                        continue
                    f = np.hypot(a * sx, b * sy)
                    c = (rng.standard_normal() + 1j * rng.standard_normal()) * np.sqrt(
                        von_karman_psd(f, r0_m, L0_m) * sx * sy
                    )
                    low += (c * np.exp(2j * np.pi * (a * sx * x + b * sy * y))).real
        screen += low
    return screen - screen.mean()
