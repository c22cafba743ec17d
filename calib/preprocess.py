"""Camera frame → WFS signal, shared by calibration and the loop (one definition of the signal)."""

from __future__ import annotations

import numpy as np

from benchctl.optics.signals import network_frame, normalized_frame
from calib.registration import CameraToModel


class Preprocessor:
    """Dark subtraction, resampling to the model grid, and the normalised full-frame signal
    S = I/ΣI_valid − I0/ΣI0_valid on the valid pixels (paper convention).

    ``dark`` (H, W) camera ADU or None; ``reference`` (F, F) model-grid I0; ``valid`` (F, F) bool.
    """

    def __init__(
        self, resampler: CameraToModel, reference: np.ndarray, valid: np.ndarray, dark: np.ndarray | None = None
    ):
        self.resampler, self.reference, self.valid, self.dark = resampler, reference, valid, dark
        # Only valid pixels enter the signal: resample just those rows of the sparse matrix.
        self._valid_rows = resampler.matrix[np.flatnonzero(valid.ravel())]
        self._ref_norm = (reference[valid] / reference[valid].sum()).astype(np.float32)
        self._dark_flat = None if dark is None else dark.astype(np.float32).ravel()

    def model_frame(self, camera_frame: np.ndarray) -> np.ndarray:
        """(F, F) float32 model-grid frame."""
        return self.resampler.apply(camera_frame, self.dark)

    def network_input(self, camera_frame: np.ndarray) -> np.ndarray:
        """(F, F) float32 network input of one camera frame: ``network_frame`` of its model-grid
        frame against the calibration's reference (the input of a ``model_frame`` reconstructor)."""
        return network_frame(self.model_frame(camera_frame), self.reference)

    def signal(self, camera_frame: np.ndarray) -> np.ndarray:
        """(n_valid,) float32 signal of one camera frame."""
        flat = np.asarray(camera_frame, np.float32).ravel()
        if self._dark_flat is not None:
            flat = flat - self._dark_flat
        pixels = self._valid_rows @ flat
        total = pixels.sum()
        return (pixels / (total if total > 0 else 1.0) - self._ref_norm).astype(np.float32)

    def signal_of_model_frames(self, frames: np.ndarray) -> np.ndarray:
        """(..., n_valid) signals of model-grid frames (..., F, F)."""
        return normalized_frame(frames, self.reference, self.valid)
