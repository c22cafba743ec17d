"""Simulated ground truth on the model pupil grid: what the light sees, known to the loop
because it wrote it (turbulence plus correction), and the best any 209-mode correction can do."""

from __future__ import annotations

import numpy as np

from benchctl.optics.pupil import circular_pupil
from benchctl.optics.resample import resize


class ModelGridTruth:
    """Pupil-weighted area average of command-grid phases (g, g) onto the model pupil (n, n).

    ``rms_rad(phase_n)`` is the piston-removed rms over the model pupil; ``fitting_residual``
    removes the best combination of the SLM modes as the model grid sees them.
    """

    def __init__(self, grid_pupil: np.ndarray, model_px: int, slm_modes):
        self.model_pupil = circular_pupil(model_px)
        self._grid_pupil = grid_pupil.astype(np.float32)
        shape = (model_px, model_px)
        self._weight = resize(self._grid_pupil, shape)
        self._ok = self.model_pupil & (self._weight > 0)
        self._shape = shape
        self._slm_modes = slm_modes
        self._fit_matrix = None

    def to_model(self, grid_phase: np.ndarray) -> np.ndarray:
        """(n, n) float32, NaN outside the model pupil."""
        out = np.full(self._shape, np.nan, np.float32)
        avg = resize(grid_phase * self._grid_pupil, self._shape)
        out[self._ok] = avg[self._ok] / self._weight[self._ok]
        return out

    def rms_rad(self, phase_model: np.ndarray) -> float:
        return float(np.nanstd(phase_model))

    def fitting_residual_rad(self, phase_model: np.ndarray) -> float:
        """rms of ``phase_model`` after removing its least-squares fit by the SLM modes."""
        if self._fit_matrix is None:
            n = self._slm_modes.n_modes
            cols = [self.to_model(self._slm_modes.grid_phase(np.eye(n, dtype=np.float32)[j]))[self._ok] for j in range(n)]
            self._fit_matrix = np.stack(cols, axis=1).astype(np.float64)
        values = phase_model[self._ok].astype(np.float64)
        design = np.column_stack([self._fit_matrix, np.ones_like(values)])
        coef, *_ = np.linalg.lstsq(design, values, rcond=None)
        return float(np.std(values - design @ coef))
