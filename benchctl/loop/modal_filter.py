"""Modal filtering of the pupil rim: the command directions a linear loop cannot hold.

The outermost ring of model pixels is lit only in part (the SLM's aperture stop cuts it), and
209 Noll modes can combine into phases that live almost entirely there (polynomials of degree
19 concentrate at the edge). The sensor sees such a direction around a flat wavefront but
hardly in closed loop, while the uncorrected turbulence biases the estimate along it, so an
integrator walks the command along it without bound (README, "Pupil rim"). Filtering the
directions whose phase energy lies mostly in that ring out of the linear reconstructor keeps
the command in the directions the sensor sees in closed loop, with no leak.
"""

from __future__ import annotations

import numpy as np

from benchctl.optics.pupil import pixel_coordinates
from benchctl.optics.zernike import ZernikeBasis


def rim_edge(model_px: int) -> float:
    """Inner edge of the outermost ring of model pixels, in units of the pupil radius (1 − 2/N)."""
    return 1.0 - 2.0 / model_px


def rim_directions(basis: ZernikeBasis, edge: float, energy_fraction: float) -> np.ndarray:
    """(n_modes, k) orthonormal coefficient directions of ``basis`` holding more than
    ``energy_fraction`` of their phase energy at r >= ``edge`` (radius units) on the basis's
    grid: the eigenvectors of the rim-energy matrix ZᵀDZ above that eigenvalue."""
    y, x = pixel_coordinates(basis.pupil.shape[0])
    in_rim = (np.hypot(x, y) >= edge)[basis.pupil]
    z = basis.matrix.astype(np.float64)
    energy, vectors = np.linalg.eigh((z * in_rim[:, None]).T @ z / basis.n_valid)
    return vectors[:, energy > energy_fraction]


def rim_filter(basis: ZernikeBasis, model_px: int, energy_fraction: float) -> np.ndarray:
    """(n_modes, n_modes) float32 projector I − VVᵀ removing ``rim_directions`` of the
    outermost model-pixel ring from a modal vector."""
    v = rim_directions(basis, rim_edge(model_px), energy_fraction)
    return (np.eye(basis.n_modes) - v @ v.T).astype(np.float32)
