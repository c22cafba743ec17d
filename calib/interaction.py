"""Push-pull interaction matrix over the modal SLM basis, and the reconstructor.

Column j = (S(+a·Z_j) − S(−a·Z_j)) / (2a): the even (quadratic) response of the PyWFS
cancels, which matters for a non-modulated sensor whose linear range is small.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from calib.frames import average_frames
from calib.slm_modes import SLMModes
from drivers.protocols import SLM, Camera


class Progress(Protocol):
    """A tqdm-like progress bar."""

    def update(self, n: int = 1) -> object: ...
    def close(self) -> None: ...


def push_pull(
    slm: SLM,
    camera: Camera,
    modes: SLMModes,
    signal: Callable[[np.ndarray], np.ndarray],
    amplitude_rad: float,
    averages: int,
    settle_frames: int,
    progress: Progress | None = None,
) -> np.ndarray:
    """Interaction matrix (n_signal, n_modes) in signal units per rad rms.

    ``modes.phase(coeffs)`` gives the SLM pupil phase of a command vector; ``signal`` turns
    an averaged camera frame into the WFS signal; ``progress`` (a tqdm-like object with
    ``update``) advances once per mode. The SLM is left flat, also on error.
    """
    n = modes.n_modes
    columns = []
    try:
        for j in range(n):
            coeffs = np.zeros(n, np.float32)
            response = []
            for sign in (1.0, -1.0):
                coeffs[j] = sign * amplitude_rad
                slm.write(modes.phase(coeffs))
                response.append(signal(average_frames(camera, averages, settle_frames)))
            columns.append((response[0] - response[1]) / (2 * amplitude_rad))
            if progress is not None:
                progress.update(1)
    finally:
        slm.safe_state()
    return np.stack(columns, axis=1).astype(np.float32)


@dataclass(frozen=True)
class Reconstructor:
    """``matrix`` (n_modes, n_signal): modes (rad rms) = matrix @ signal."""

    matrix: np.ndarray
    singular_values: np.ndarray
    method: str
    modes_kept: int
    condition_number: float
    regularisation: float


def reconstructor(
    interaction: np.ndarray, method: str = "tsvd", rcond: float = 1e-3, tikhonov_alpha: float = 1e-2
) -> Reconstructor:
    """Least-squares inverse of the interaction matrix.

    ``tsvd``: singular values below ``rcond``·s_max are dropped. ``tikhonov``: filter
    s/(s² + (α·s_max)²) on every singular value. ``condition_number`` is s_max/s_min over
    the values kept (tsvd) or of the whole matrix (tikhonov).
    """
    u, s, vt = np.linalg.svd(interaction.astype(np.float64), full_matrices=False)
    if method == "tsvd":
        keep = s > rcond * s[0]
        inv = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
        kept, cond, reg = int(keep.sum()), float(s[0] / s[keep][-1]), rcond
    elif method == "tikhonov":
        alpha = tikhonov_alpha * s[0]
        inv = s / (s**2 + alpha**2)
        kept, cond, reg = len(s), float(s[0] / s[-1]), tikhonov_alpha
    else:
        raise ValueError(f"unknown reconstructor method {method!r}; use 'tsvd' or 'tikhonov'")
    matrix = (vt.T * inv) @ u.T
    return Reconstructor(matrix.astype(np.float32), s.astype(np.float32), method, kept, cond, reg)
