"""Photon and detector noise, and the paper's SNR (sec. 2).

I_ref = I·10^(−0.4·Mag)·T_e (photons, with I the image of a magnitude-0 source per second);
noisy = Poisson(I_ref + dark) + read noise; SNR = σ(I_ref) / σ(I_ref − I_noisy).
"""

from __future__ import annotations

import numpy as np


def photons(intensity: np.ndarray, magnitude: float, exposure_s: float, zero_point_photons_per_s: float) -> np.ndarray:
    """Expected photons per pixel: ``intensity`` (unit total flux) × F0 × 10^(−0.4 Mag) × T_e."""
    return np.asarray(intensity, np.float64) * zero_point_photons_per_s * 10 ** (-0.4 * magnitude) * exposure_s


def add_noise(
    expected: np.ndarray, rng: np.random.Generator, read_noise_e: float = 0.0, dark_e: float = 0.0
) -> np.ndarray:
    """One noisy exposure (electrons, float32): Poisson(expected + dark) − dark + N(0, read_noise)."""
    lam = np.asarray(expected, np.float64) + dark_e
    # Poisson(0) is 0 and numpy draws nothing for it, so drawing the other pixels only gives the
    # same numbers: 4.6x faster on the WFS ROI, whose pupil images light an eighth of it.
    out = np.zeros(lam.shape, np.float32)
    drawn = lam != 0
    out[drawn] = rng.poisson(lam[drawn])
    if dark_e:
        out -= np.float32(dark_e)
    if read_noise_e:
        out += rng.standard_normal(out.shape, dtype=np.float32) * np.float32(read_noise_e)
    return out


def snr(reference: np.ndarray, noisy: np.ndarray) -> float:
    """The paper's SNR = σ(I_ref) / σ(I_ref − I_noisy) over all pixels."""
    reference = np.asarray(reference, np.float64)
    return float(reference.std() / (reference - np.asarray(noisy, np.float64)).std())


def flux_scale_for_snr(intensity: np.ndarray, target_snr: float, read_noise_e: float = 0.0) -> float:
    """Scale k such that k·``intensity`` (photons) has expected SNR ``target_snr`` under Poisson
    and read noise: solves k²σ_I² = SNR²(k·μ_I + σ_r²), the expected noise variance per pixel
    being k·I + σ_r² averaged over the frame."""
    intensity = np.asarray(intensity, np.float64)
    var_i, mean_i = intensity.var(), intensity.mean()
    if var_i <= 0:
        raise ValueError("a uniform image has no signal: SNR is undefined")
    s2 = target_snr**2
    return float((s2 * mean_i + np.sqrt(s2**2 * mean_i**2 + 4 * var_i * s2 * read_noise_e**2)) / (2 * var_i))


def magnitude_for_flux_scale(scale: float, exposure_s: float, zero_point_photons_per_s: float) -> float:
    """Source magnitude whose photons = scale × (unit-flux image): inverse of ``photons``."""
    return float(-2.5 * np.log10(scale / (zero_point_photons_per_s * exposure_s)))
