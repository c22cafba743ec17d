"""Pupil geometry on a pixel grid."""

from __future__ import annotations

import numpy as np


def pixel_coordinates(n_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates (y, x), each (n_px, n_px), in units of the pupil radius.

    The grid is centred between the two middle pixels, so a pupil of even ``n_px`` is
    symmetric and has no pixel on its axis (as on a camera).
    """
    c = (np.arange(n_px) + 0.5 - n_px / 2) / (n_px / 2)
    return np.meshgrid(c, c, indexing="ij")


def circular_pupil(n_px: int, obstruction: float = 0.0) -> np.ndarray:
    """Boolean circular pupil (n_px, n_px) of diameter n_px, with an optional central
    obstruction given as a fraction of the diameter."""
    if n_px < 2:
        raise ValueError(f"pupil needs at least 2 px across, got {n_px}")
    if not 0.0 <= obstruction < 1.0:
        raise ValueError(f"central obstruction must be in [0, 1), got {obstruction}")
    y, x = pixel_coordinates(n_px)
    r = np.hypot(x, y)
    return (r <= 1.0) & (r >= obstruction)


INNER_PUPIL_FRACTION = 0.9  # "inner pupil": r < 0.9 R, away from the partly lit rim


def inner_pupil(n_px: int, fraction: float = INNER_PUPIL_FRACTION) -> np.ndarray:
    """Boolean (n_px, n_px): the pixels whose centre lies at r < ``fraction`` of the pupil
    radius (the inner pupil; its complement inside the pupil is the outer ring)."""
    y, x = pixel_coordinates(n_px)
    return np.hypot(x, y) < fraction


def weighted_rms(phase: np.ndarray, weight: np.ndarray) -> float:
    """Piston-removed rms of ``phase`` over the pixels with ``weight`` > 0, each weighted
    (e.g. by the light it carries); same units as ``phase``."""
    ok = np.asarray(weight) > 0
    values, w = np.asarray(phase, np.float64)[ok], np.asarray(weight, np.float64)[ok]
    mean = (w * values).sum() / w.sum()
    return float(np.sqrt((w * (values - mean) ** 2).sum() / w.sum()))
