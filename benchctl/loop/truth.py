"""Simulated ground truth on the model pupil grid: what the light sees, known to the loop
because it wrote it (turbulence plus correction), and the best any 209-mode correction can do."""

from __future__ import annotations

import numpy as np

from benchctl.optics.pupil import circular_pupil, weighted_rms
from benchctl.optics.resample import resize


class ModelGridTruth:
    """Command-grid phases (g, g) seen on the model pupil grid (n, n).

    ``to_model`` gives each model pixel the mean phase of the command-grid pixels it covers
    (pupil-weighted, unwrapped) and a weight: its illuminated fraction times the coherence
    |⟨exp(i(φ − φ̄))⟩|² of the light inside it. A rim pixel half outside the stop carries half
    the light; a pixel whose phase varies by radians inside it sends its light out of the
    core, where neither the WFS nor the PSF peak sees its mean phase. ``rms_rad`` is the
    piston-removed, weighted rms; ``fitting_residual_rad`` removes the best weighted fit by
    the SLM modes as the model grid sees them.
    """

    def __init__(self, grid_pupil: np.ndarray, model_px: int, slm_modes):
        self.model_pupil = circular_pupil(model_px)
        self._grid_pupil = grid_pupil.astype(np.float32)
        self._shape = (model_px, model_px)
        self._area = resize(self._grid_pupil, self._shape)
        self._ok = self.model_pupil & (self._area > 0)
        self._slm_modes = slm_modes
        self._fit_matrix = None

    def to_model(self, grid_phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(phase, weight), each (n, n) float32; phase NaN and weight 0 outside the model pupil."""
        p, area, ok = self._grid_pupil, self._area[self._ok], self._ok
        mean = resize(grid_phase * p, self._shape)[ok] / area
        cos = resize(np.cos(grid_phase) * p, self._shape)[ok] / area
        sin = resize(np.sin(grid_phase) * p, self._shape)[ok] / area
        phase = np.full(self._shape, np.nan, np.float32)
        weight = np.zeros(self._shape, np.float32)
        phase[ok] = mean
        weight[ok] = area * (cos**2 + sin**2)
        return phase, weight

    def rms_rad(self, grid_phase: np.ndarray) -> float:
        return weighted_rms(*self.to_model(grid_phase))

    def fitting_residual_rad(self, grid_phase: np.ndarray) -> float:
        """rms of the phase after removing its weighted least-squares fit by the SLM modes."""
        phase, weight = self.to_model(grid_phase)
        return weighted_rms(self.fit_residual(phase, weight), weight)

    def fit_residual(self, phase: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """(n, n) model-grid ``phase`` minus its ``weight``-ed least-squares fit by the SLM
        modes (and piston) as the model grid sees them; NaN outside the model pupil."""
        if self._fit_matrix is None:
            eye = np.eye(self._slm_modes.n_modes, dtype=np.float32)
            self._fit_matrix = np.stack(
                [self.to_model(self._slm_modes.grid_phase(row))[0][self._ok] for row in eye], axis=1
            ).astype(np.float64)
        values = phase[self._ok].astype(np.float64)
        sw = np.sqrt(weight[self._ok].astype(np.float64))
        design = np.column_stack([self._fit_matrix, np.ones_like(values)])
        coef, *_ = np.linalg.lstsq(design * sw[:, None], values * sw, rcond=None)
        residual = np.full(phase.shape, np.nan)
        residual[self._ok] = values - design @ coef
        return residual
