"""The measured interaction matrix against the twin's model of it, mode by mode, and the
orientation error that explains a mismatch: a flip, a rotation by 90°/180°/270° or a sign
inversion of the phase between what the calibration commands and what the model assumes.

The model IM is the same push-pull (±a per mode, column = (S₊ − S₋)/2a of the normalised
frame on the valid pixels) through the model PyWFS on the model grid, with each command-grid
mode area-averaged onto the model pupil. Orientation candidates are the eight symmetries of the
square pupil grid (identity, rotations by 90/180/270°, flips of x, of y and of the two
diagonals) times ±1. Applied to a Noll mode each is a signed permutation of the modes, P_T
(found by projecting the transformed modes on the basis), so the model IM of a bench that
applies T is IM_model · P_T without running the model again. The candidates are scored by the
mean correlation over the first ORIENTATION_MODES modes (whole radial orders, so the set is
closed under every candidate); a median would not do: a flip inverts about half the modes. Geometry as in
docs/conventions.md: arrays [y, x], x along columns, y along rows, rotations counter-clockwise
from +x toward +y; T acts on the phase: (Tφ)(p) = φ(T⁻¹p).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from benchctl.optics.pywfs import PyramidWFS
from benchctl.optics.resample import resize
from benchctl.optics.signals import normalized_frame
from benchctl.optics.zernike import ZernikeBasis


class CommandModes(Protocol):
    """What the model IM needs of a mode set (calib.slm_modes.SLMModes is one)."""

    n_modes: int

    def grid_phase(self, coeffs: np.ndarray) -> np.ndarray: ...


# Transforms of a phase map a[y, x] on a centred square grid (see the module docstring).
TRANSFORMS = {
    "as modelled": lambda a: a,
    "rotated by 90°": lambda a: np.rot90(a, -1),  # +90° from +x toward +y, with y along rows
    "rotated by 180°": lambda a: np.rot90(a, 2),
    "rotated by 270°": lambda a: np.rot90(a, 1),
    "flipped in x": lambda a: a[:, ::-1],
    "flipped in y": lambda a: a[::-1, :],
    "transposed (x ↔ y)": lambda a: a.T,
    "anti-transposed (x ↔ −y)": lambda a: np.rot90(a, 2).T,
}
# Below this mean correlation the model is not a usable description of the bench, whatever
# the orientation; a candidate must beat the modelled orientation by this margin to be named.
MIN_MATCH, MARGIN = 0.5, 0.2
ORIENTATION_MODES = 65  # j = 2 … 66: radial orders 1-10


@dataclass(frozen=True)
class IMCheck:
    """Per-mode correlations (n_modes,) of the measured IM with the model as modelled; the best
    orientation candidate (``best``, e.g. "flipped in x, sign inverted") and its score; every
    candidate's score (mean correlation over the first ORIENTATION_MODES modes)."""

    j: np.ndarray
    correlation: np.ndarray
    best: str
    best_score: float
    scores: dict[str, float]

    @property
    def median(self) -> float:
        return float(np.median(self.correlation))

    @property
    def orientation_error(self) -> str | None:
        """The candidate that explains the measurement, if it is not the modelled orientation."""
        if self.best == "as modelled" or self.best_score < MIN_MATCH:
            return None
        if self.best_score - self.scores["as modelled"] < MARGIN:
            return None
        return self.best

    def summary(self) -> list[str]:
        worst = np.argsort(self.correlation)[:3]
        lines = [
            f"interaction matrix vs the twin's model: correlation median {self.median:.3f}, "
            f"lowest {', '.join(f'j={self.j[i]} {self.correlation[i]:.2f}' for i in worst)}"
        ]
        low = self.j[self.correlation < MIN_MATCH]
        if len(low):
            lines.append(
                f"  {len(low)} mode(s) correlate below {MIN_MATCH}: j = {', '.join(map(str, low[:12]))}"
                + (" …" if len(low) > 12 else "")
            )
        error = self.orientation_error
        if error is not None:
            lines.append(
                f"  WARNING: the measurement matches the model {error} (mean correlation "
                f"{self.best_score:.3f} against {self.scores['as modelled']:.3f} as modelled): the SLM or the "
                "camera is mounted differently from the model; fix the bench config or the optics "
                "before training or using a network on this bench"
            )
        elif self.best_score < MIN_MATCH:
            lines.append(
                f"  WARNING: no orientation explains the measurement (best: {self.best}, mean "
                f"correlation {self.best_score:.3f}); check the registration and the SLM pupil"
            )
        return lines

    def to_dict(self) -> dict:
        return {
            "median_correlation": self.median,
            "correlation": [float(c) for c in self.correlation],
            "best_orientation": self.best,
            "best_orientation_score": self.best_score,
            "orientation_error": self.orientation_error,
            "orientation_scores": self.scores,
        }


def model_interaction_matrix(
    sensor: PyramidWFS, modes: CommandModes, valid: np.ndarray, amplitude_rad: float
) -> np.ndarray:
    """(n_valid, n_modes) push-pull IM of ``sensor`` (PyramidWFS on the model grid) for the
    command-grid modes of ``modes`` (calib.slm_modes.SLMModes), signal units per rad rms."""
    n = sensor.n_pupil * sensor.binning
    reference = sensor.forward(np.zeros((n, n), np.float32))
    columns = []
    for j in range(modes.n_modes):
        coeffs = np.zeros(modes.n_modes, np.float32)
        coeffs[j] = amplitude_rad
        phase = resize(modes.grid_phase(coeffs), (n, n))
        frames = sensor.forward(np.stack([phase, -phase]))
        s = normalized_frame(frames, reference, valid)
        columns.append((s[0] - s[1]) / (2 * amplitude_rad))
    return np.stack(columns, axis=1)


def orientation_matrices(basis: ZernikeBasis, n_modes: int) -> dict[str, np.ndarray]:
    """P_T (n_modes, n_modes) per transform for the first ``n_modes`` modes of ``basis``
    (a ZernikeBasis on a square grid): column j holds the modal coefficients of T(Z_j). The
    pupil is symmetric under every T, so T is a permutation of its pixels."""
    index = np.full(basis.pupil.shape, -1)
    index[basis.pupil] = np.arange(basis.n_valid)
    z = basis.matrix[:, :n_modes]
    out = {}
    for name, transform in TRANSFORMS.items():
        source = transform(index)[basis.pupil]
        out[name] = z.T @ z[source] / basis.n_valid
    return out


def column_correlation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Correlation coefficient of each column pair (uncentred: the signal's zero is meaningful)."""
    num = (a * b).sum(axis=0)
    den = np.sqrt((a * a).sum(axis=0) * (b * b).sum(axis=0))
    return num / np.where(den > 0, den, 1.0)


def check_interaction_matrix(measured: np.ndarray, model: np.ndarray, basis: ZernikeBasis) -> IMCheck:
    """Compare ``measured`` with ``model`` (both (n_valid, n_modes), the modes those of ``basis``)
    mode by mode, and score every orientation candidate."""
    measured, model = np.asarray(measured, np.float64), np.asarray(model, np.float64)
    k = min(ORIENTATION_MODES, measured.shape[1])
    scores = {}
    for name, p in orientation_matrices(basis, k).items():
        c = column_correlation(measured[:, :k], model[:, :k] @ p)
        scores[name] = float(c.mean())
        scores["sign inverted" if name == "as modelled" else f"{name}, sign inverted"] = float(-c.mean())
    best = max(scores, key=scores.__getitem__)
    return IMCheck(basis.j.copy(), column_correlation(measured, model), best, scores[best], scores)
