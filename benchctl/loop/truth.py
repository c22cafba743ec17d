"""Simulated ground truth on the model pupil grid: what the light sees, known to the loop
because it wrote it (turbulence plus correction), and the best any 209-mode correction can do."""

from __future__ import annotations

from collections import deque

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve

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
        values, coef, design = self._fit(phase, weight)
        residual = np.full(phase.shape, np.nan)
        residual[self._ok] = values - design @ coef
        return residual

    def modes(self, phase: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """(n_modes,) float32 rad rms: the SLM-mode coefficients of the ``weight``-ed
        least-squares fit of the model-grid ``phase`` (piston fitted and left out). A command
        of minus these removes the fit: the projection a perfect estimator would return."""
        return self._fit(phase, weight)[1][:-1].astype(np.float32)

    def prepare(self) -> None:
        """Build the fit's design matrix now (209 model-grid views of the SLM modes)."""
        if self._fit_matrix is None:
            eye = np.eye(self._slm_modes.n_modes, dtype=np.float32)
            modes = np.stack([self.to_model(self._slm_modes.grid_phase(row))[0][self._ok] for row in eye], axis=1)
            self._fit_matrix = np.column_stack([modes.astype(np.float64), np.ones(int(self._ok.sum()))])

    def _fit(self, phase, weight):
        self.prepare()
        design = self._fit_matrix
        values = phase[self._ok].astype(np.float64)
        weighted = design * weight[self._ok].astype(np.float64)[:, None]
        # Normal equations: 4x faster than lstsq's SVD (the truth reconstructor solves one per
        # frame), and well conditioned, the model-grid modes being nearly orthonormal.
        try:
            coef = cho_solve(cho_factor(weighted.T @ design), weighted.T @ values)
        except LinAlgError:  # strong turbulence darkens pixels (coherence loss) until the normal matrix is singular
            sw = np.sqrt(weight[self._ok].astype(np.float64))
            coef = np.linalg.lstsq(design * sw[:, None], values * sw, rcond=None)[0]
        return values, coef, design


class WavefrontTruth:
    """The simulated bench's ground truth, frame by frame: what the WFS frame saw.

    The loop reports every SLM write (``slm_written``: the turbulence and the correction on
    the command grid) and every WFS grab (``wfs_grabbed``); as the twin's light path does, a
    grab sees the newest write at least ``latency_frames`` grabs old. ``turbulence`` and
    ``residual`` (command grid, rad) are that state; ``residual_model()`` its model-grid
    (phase, weight) and ``residual_modes()`` its modal projection (the truth reconstructor),
    each computed once per grab.
    """

    def __init__(self, model: ModelGridTruth, latency_frames: int = 0):
        self.model, self.latency_frames = model, latency_frames
        self._writes: deque[tuple[np.ndarray, np.ndarray, int]] = deque(maxlen=latency_frames + 2)
        self._grabs = 0
        self.turbulence = self.residual = None
        self._model = self._modes = None

    def slm_written(self, turbulence: np.ndarray, correction: np.ndarray) -> None:
        self._writes.append((turbulence, correction, self._grabs))

    def wfs_grabbed(self, delivered: bool = True) -> None:
        """A WFS exposure happened (``delivered``: a frame came back; a timeout advances nothing)."""
        turbulence, correction, _ = next(
            (w for w in reversed(self._writes) if self._grabs - w[2] >= self.latency_frames), self._writes[0]
        )
        self.turbulence, self.residual = turbulence, turbulence + correction
        self._model = self._modes = None
        if delivered:
            self._grabs += 1

    def residual_model(self) -> tuple[np.ndarray, np.ndarray]:
        if self._model is None:
            self._model = self.model.to_model(self.residual)
        return self._model

    def residual_modes(self) -> np.ndarray:
        if self._modes is None:
            self._modes = self.model.modes(*self.residual_model())
        return self._modes

    def prepare(self) -> None:
        self.model.prepare()
