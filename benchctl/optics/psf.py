"""Science-camera PSF and Strehl ratio (paper, sec. 3: SR = max PSF / max diffraction-limited PSF)."""

from __future__ import annotations

import numpy as np


class ImagingModel:
    """Focal-plane imaging of a pupil phase with ``pad_factor`` pixels per lambda/D.

    The PSF is centred on pixel (M/2, M/2) of an (M, M) grid, M = pad_factor * n_pupil,
    then cropped to ``crop_px`` (square, centred). ``psf(phase)`` takes phase in rad
    (..., n, n) and returns float32 intensity (..., crop, crop) normalised to unit total
    flux over the full focal plane.
    """

    def __init__(self, pupil: np.ndarray, pad_factor: int = 4, crop_px: int | None = None):
        self.pupil = pupil.astype(bool)
        self.n = pupil.shape[0]
        self.m = int(round(pad_factor * self.n))
        self.crop_px = min(crop_px or self.m, self.m)
        self._amplitude = self.pupil.astype(np.float32) / np.sqrt(self.pupil.sum())
        self.reference = self.psf(np.zeros(pupil.shape, np.float32))  # diffraction-limited

    def psf(self, phase_rad: np.ndarray) -> np.ndarray:
        return self.psf_field(np.exp(1j * np.asarray(phase_rad, np.float32)))

    def psf_field(self, pupil_field: np.ndarray) -> np.ndarray:
        """PSF of a complex pupil field (..., n, n), amplitude ≤ 1 (1 = full transmission)."""
        from scipy import fft

        field = np.zeros(pupil_field.shape[:-2] + (self.m, self.m), np.complex64)
        field[..., : self.n, : self.n] = self._amplitude * pupil_field
        # Phasor-free centring: shifting the padded pupil to the corner and fftshift-ing
        # the result puts the zero frequency at pixel M/2 exactly.
        focal = fft.fftshift(fft.fft2(field, workers=-1), axes=(-2, -1))
        intensity = (focal.real**2 + focal.imag**2).astype(np.float32) / self.m**2
        lo = self.m // 2 - self.crop_px // 2
        return intensity[..., lo : lo + self.crop_px, lo : lo + self.crop_px]


def strehl_ratio(image: np.ndarray, reference: np.ndarray, background: float = 0.0) -> float:
    """SR = (max I / sum I) / (max I_ref / sum I_ref): peak ratio at equal total flux.

    ``image`` and ``reference`` are on the same pixel grid (any dtype); ``background``
    (counts per pixel) is subtracted from ``image`` first.
    """
    img = np.asarray(image, np.float64) - background
    ref = np.asarray(reference, np.float64)
    total = img.sum()
    if total <= 0:
        return 0.0
    return float((img.max() / total) / (ref.max() / ref.sum()))


def marechal_strehl(rms_rad: float) -> float:
    """Extended Maréchal approximation exp(-sigma^2), sigma in rad rms."""
    return float(np.exp(-rms_rad**2))
