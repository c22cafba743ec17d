"""Reconstructor plugins: ``estimate(signal) -> modes``.

``linear`` is the calibrated reconstructor matrix (one MVM). The GCViT estimator joins this
table when its training lands; asking for it before then is a clear error, not a stub.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from calib.calibration_file import Calibration


class Reconstructor(Protocol):
    name: str

    def estimate(self, signal: np.ndarray) -> np.ndarray:
        """Modal residual (n_modes,) rad rms from a WFS signal (n_valid,)."""
        ...


class LinearReconstructor:
    name = "linear"

    def __init__(self, matrix: np.ndarray):
        self.matrix = np.ascontiguousarray(matrix, np.float32)

    def estimate(self, signal: np.ndarray) -> np.ndarray:
        return self.matrix @ signal


def make_reconstructor(name: str, calibration: Calibration) -> Reconstructor:
    if name == "linear":
        return LinearReconstructor(calibration.reconstructor)
    raise ValueError(
        f"unknown reconstructor {name!r}; available: linear (the GCViT estimator needs a trained "
        "model, which 'benchctl train' will provide)"
    )
