"""The modal command basis as written on the SLM: Noll Zernikes j = 2 … n_modes+1.

Modes are orthonormalised on a ``grid_px`` command grid (1 rad rms each) and upsampled
bilinearly to the SLM pupil, so a command vector costs one small MVM and one resize per
frame instead of an MVM at the SLM's full pupil resolution (560 px: 65 MFLOP at 209 modes).
Push-pull calibration and the loop's correction both go through ``phase``.
"""

from __future__ import annotations

import numpy as np

from benchctl.optics.resample import resize
from benchctl.optics.zernike import zernike_basis


class SLMModes:
    """``phase(coeffs)``: coeffs (n_modes,) rad rms → phase (d, d) float32 on the SLM pupil, zero outside."""

    def __init__(self, slm_pupil_px: int, n_modes: int, grid_px: int = 128):
        self.slm_pupil_px, self.n_modes, self.grid_px = slm_pupil_px, n_modes, grid_px
        self.basis = zernike_basis(grid_px, j_max=n_modes + 1)
        self._matrix = self.basis.matrix.astype(np.float32)
        from benchctl.optics.pupil import circular_pupil

        self.slm_pupil = circular_pupil(slm_pupil_px)

    def phase(self, coeffs: np.ndarray) -> np.ndarray:
        return self.to_slm(self.grid_phase(coeffs))

    def grid_phase(self, coeffs: np.ndarray) -> np.ndarray:
        """(grid_px, grid_px) float32 phase of ``coeffs`` on the command grid, zero outside the pupil."""
        grid = np.zeros((self.grid_px, self.grid_px), np.float32)
        grid[self.basis.pupil] = self._matrix @ np.asarray(coeffs, np.float32)
        return grid

    def to_slm(self, grid: np.ndarray) -> np.ndarray:
        """Upsample a command-grid phase (grid_px, grid_px) to the SLM pupil (d, d), zero outside it.

        Only the pupil pixels of ``grid`` are used; any phase (turbulence plus correction) may be passed.
        """
        if self.grid_px == self.slm_pupil_px:
            return np.where(self.slm_pupil, grid, 0.0).astype(np.float32)
        out = resize(self._fill_edge(grid), (self.slm_pupil_px, self.slm_pupil_px), "linear")
        out[~self.slm_pupil] = 0.0
        return out

    def _fill_edge(self, grid: np.ndarray) -> np.ndarray:
        # Bilinear upsampling mixes in the zeros outside the pupil; extend the edge values by
        # one pixel first so the pupil rim keeps its phase.
        import cv2

        inside = self.basis.pupil.astype(np.float32)
        ring = cv2.dilate(inside, np.ones((3, 3), np.uint8)).astype(bool) & ~self.basis.pupil
        total = cv2.boxFilter(np.where(self.basis.pupil, grid, 0.0).astype(np.float32), -1, (3, 3), normalize=False)
        count = cv2.boxFilter(inside, -1, (3, 3), normalize=False)
        filled = np.where(self.basis.pupil, grid, 0.0).astype(np.float32)
        filled[ring] = total[ring] / np.maximum(count[ring], 1)  # mean of the in-pupil neighbours
        return filled
