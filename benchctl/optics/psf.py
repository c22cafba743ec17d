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
        self.m = round(pad_factor * self.n)
        self.crop_px = min(crop_px or self.m, self.m)
        self._amplitude = self.pupil.astype(np.float32) / np.sqrt(self.pupil.sum())
        # A crop much smaller than the M grid is computed as a matrix DFT: the rows of the
        # M-point DFT that land in the crop, fftshift-ed (zero frequency on pixel M/2 of the M
        # grid), at crop·n·(n + crop) operations instead of an M × M FFT.
        self._dft = None
        if 2 * self.crop_px < self.m:
            u = np.arange(self.crop_px) - self.crop_px // 2
            self._dft = np.exp(-2j * np.pi * np.outer(u, np.arange(self.n)) / self.m).astype(np.complex64)
        self.reference = self.psf(np.zeros(pupil.shape, np.float32))  # diffraction-limited

    def psf(self, phase_rad: np.ndarray) -> np.ndarray:
        return self.psf_field(np.exp(1j * np.asarray(phase_rad, np.float32)))

    def psf_field(self, pupil_field: np.ndarray) -> np.ndarray:
        """PSF of a complex pupil field (..., n, n), amplitude ≤ 1 (1 = full transmission)."""
        field = self._amplitude * pupil_field
        if self._dft is not None:
            focal = self._dft @ field @ self._dft.T
        else:
            from scipy import fft

            padded = np.zeros((*field.shape[:-2], self.m, self.m), np.complex64)
            padded[..., : self.n, : self.n] = field
            # Phasor-free centring: the padded pupil in the corner and an fftshift put the
            # zero frequency at pixel M/2 exactly, as the matrix DFT does.
            lo = self.m // 2 - self.crop_px // 2
            focal = fft.fftshift(fft.fft2(padded), axes=(-2, -1))[..., lo : lo + self.crop_px, lo : lo + self.crop_px]
        return (focal.real**2 + focal.imag**2).astype(np.float32) / self.m**2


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


def peak_strehl(image: np.ndarray, reference: np.ndarray, frames: int = 1, background: float = 0.0) -> float:
    """SR = (max I − background) / (frames · max I_ref): the paper's max PSF / max
    diffraction-limited PSF, for ``image`` the sum of ``frames`` exposures taken with the
    reference's source flux and exposure time.

    Unlike ``strehl_ratio`` it does not renormalise by the flux inside the image, so it stays
    right when the PSF spills out of the camera's crop (seeing-limited at D/r0 ≳ crop in λ/D,
    where a crop-normalised ratio can exceed 1).
    """
    peak = float(np.max(np.asarray(image, np.float64))) - background * frames
    return max(peak, 0.0) / (frames * float(np.max(reference)))


def marechal_strehl(rms_rad: float) -> float:
    """Extended Maréchal approximation exp(-sigma^2), sigma in rad rms."""
    return float(np.exp(-(rms_rad**2)))
