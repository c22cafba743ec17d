"""Independent von Kármán theory for the turbulence tests: Zernike (Noll) variances from the
PSD through Noll's filters, and the temporal structure function of frozen flow."""

from __future__ import annotations

import numpy as np
from scipy import integrate, special

from benchctl.optics.zernike import noll_to_nm


def noll_residuals(j_max: int, L0_over_D: float) -> np.ndarray:
    """Δ_1 … Δ_jmax in (D/r0)^(5/3) rad² from Noll's filters integrated over the PSD:
    var(n) = ∫ Φ(f) (n+1) [2 J_{n+1}(π f D)/(π f D)]² 2π f df, Δ_1 the piston-removed variance.
    Dense trapezoid in x = π f D (log-spaced below 1, step 0.005 to 400, where the filters
    have decayed as x^-17/3). Δ_1's integrand goes as x^(-2/3) at small x (the slow
    convergence of the tilt) and as x^(-8/3) at large x: both ends beyond the grid are added
    analytically, and 1 − (2J1(x)/x)² uses its series below x = 1e-2 (no cancellation)."""
    x_min, x_max = 1e-8, 400.0
    x = np.concatenate([np.logspace(np.log10(x_min), 0, 4000, endpoint=False), np.arange(1.0, x_max, 0.005)])
    f = x / np.pi  # D = 1, r0 = 1
    psd = 0.023 * (f**2 + L0_over_D**-2.0) ** (-11 / 6)
    jacobian = 2 * f  # d²f = 2π f df with df = dx/π
    airy = 2 * special.j1(x) / x
    piston_removed = np.where(x < 1e-2, x**2 / 4 - 5 * x**4 / 192, 1 - airy**2)
    c = 0.023 * 2 * np.pi ** (8 / 3)  # psd · jacobian = c x^(-8/3) where L0 does not matter
    below = c / 4 * 3 * x_min ** (1 / 3) if L0_over_D > 1e6 / x_min else 0.0
    above = c * (3 / 5) * x_max ** (-5 / 3)
    deltas = [integrate.trapezoid(psd * piston_removed * jacobian, x) + below + above]
    for j in range(2, j_max + 1):
        n = noll_to_nm(j)[0]
        deltas.append(
            deltas[-1] - integrate.trapezoid(psd * (n + 1) * (2 * special.jv(n + 1, x) / x) ** 2 * jacobian, x)
        )
    return np.array(deltas)


def zernike_variances(j_max: int, d_over_r0: float, L0_over_D: float) -> np.ndarray:
    """Variance (rad²) of each Noll mode j = 2 … j_max: Δ_{j−1} − Δ_j times (D/r0)^(5/3)."""
    deltas = noll_residuals(j_max, L0_over_D)
    return -np.diff(deltas) * d_over_r0 ** (5 / 3)
