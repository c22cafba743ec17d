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

_NYQUIST_LIMITS: dict[tuple[int, int, int], np.ndarray] = {}


class SLMModes:
    """``phase(coeffs)``: coeffs (n_modes,) rad rms → phase (d, d) float32 on the SLM pupil, zero outside."""

    def __init__(self, slm_pupil_px: int, n_modes: int, grid_px: int = 128):
        self.slm_pupil_px, self.n_modes, self.grid_px = slm_pupil_px, n_modes, grid_px
        self.basis = zernike_basis(grid_px, j_max=n_modes + 1)
        from benchctl.optics.pupil import circular_pupil

        self.slm_pupil = circular_pupil(slm_pupil_px)
        self._slm_pupil_f32 = self.slm_pupil.astype(np.float32)  # a product is 2x faster than a masked store
        self._ring: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def phase(self, coeffs: np.ndarray) -> np.ndarray:
        return self.to_slm(self.grid_phase(coeffs))

    def nyquist_limit_rad(self) -> np.ndarray:
        """(n_modes,) float32 rad rms: each mode's amplitude at which its steepest phase
        slope on the SLM pupil reaches π rad per SLM pixel. The SLM shows phase modulo 2π;
        past that slope neighbouring pixels step by more than π and the wrapped pattern aliases,
        so a larger command is not displayed as commanded.

        Measured on what the SLM is sent (``phase`` of each unit mode, rim included): the
        central difference between the neighbours of every pixel whose four neighbours lie in
        the pupil. About 1 s for 209 modes on a 560 px pupil, once per geometry and process.
        """
        key = (self.slm_pupil_px, self.n_modes, self.grid_px)
        if key not in _NYQUIST_LIMITS:
            _NYQUIST_LIMITS[key] = self._nyquist_limit_rad()
        return _NYQUIST_LIMITS[key].copy()

    def _nyquist_limit_rad(self) -> np.ndarray:
        p = self.slm_pupil
        inner = p[1:-1, 1:-1] & p[1:-1, 2:] & p[1:-1, :-2] & p[2:, 1:-1] & p[:-2, 1:-1]
        slopes = np.empty(self.n_modes)
        unit = np.zeros(self.n_modes, np.float32)
        for k in range(self.n_modes):
            unit[:] = 0.0
            unit[k] = 1.0
            phase = self.phase(unit)
            slope = np.hypot(phase[1:-1, 2:] - phase[1:-1, :-2], phase[2:, 1:-1] - phase[:-2, 1:-1]) / 2
            slopes[k] = slope[inner].max()
        return (np.pi / slopes).astype(np.float32)

    def grid_phase(self, coeffs: np.ndarray) -> np.ndarray:
        """(grid_px, grid_px) float32 phase of ``coeffs`` on the command grid, zero outside the pupil."""
        return self.basis.phase_map(coeffs)

    def to_slm(self, grid: np.ndarray) -> np.ndarray:
        """Upsample a command-grid phase (grid_px, grid_px) to the SLM pupil (d, d), zero outside it.

        Only the pupil pixels of ``grid`` are used; any phase (turbulence plus correction) may be passed.
        """
        if self.grid_px == self.slm_pupil_px:
            return np.where(self.slm_pupil, grid, 0.0).astype(np.float32)
        out = resize(self._fill_edge(grid), (self.slm_pupil_px, self.slm_pupil_px), "linear")
        out *= self._slm_pupil_f32
        return out

    def _fill_edge(self, grid: np.ndarray) -> np.ndarray:
        # Bilinear upsampling mixes in the zeros outside the pupil; extend the edge values by
        # one pixel first (each ring pixel: the mean of its in-pupil 3x3 neighbours) so the
        # pupil rim keeps its phase.
        if self._ring is None:
            self._ring = _rim_fill_operator(self.basis.pupil)
        ring_index, neighbours, counts = self._ring
        filled = np.where(self.basis.pupil, grid, 0.0).astype(np.float32)
        flat = filled.reshape(-1)
        flat[ring_index] = flat[neighbours].sum(axis=1) / counts
        return filled


def _rim_fill_operator(pupil: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For the pixels just outside ``pupil`` (8-connected): their flat indices (r,), the flat
    indices of their 3x3 neighbourhood (r, 9; outside-pupil ones point at a zero pixel of the
    ring itself, so they add nothing), and the number of in-pupil neighbours (r,) float32."""
    from scipy.ndimage import binary_dilation

    n_rows, n_cols = pupil.shape
    rows, cols = np.nonzero(binary_dilation(pupil, np.ones((3, 3), bool)) & ~pupil)
    neighbours, counts = [], []
    for r, c in zip(rows, cols, strict=True):
        idx = [
            (r + dy) * n_cols + (c + dx)
            for dy in (-1, 0, 1)
            for dx in (-1, 0, 1)
            if 0 <= r + dy < n_rows and 0 <= c + dx < n_cols and pupil[r + dy, c + dx]
        ]
        counts.append(len(idx))
        neighbours.append(idx + [r * n_cols + c] * (9 - len(idx)))
    return rows * n_cols + cols, np.array(neighbours), np.array(counts, np.float32)
