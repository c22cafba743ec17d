"""Averaged camera frames: darks, the flat-SLM reference, and the settle-then-average grab
used after every SLM write."""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)


def average_frames(camera, n_frames: int, settle_frames: int = 0, timeout_s: float = 1.0) -> np.ndarray:
    """Mean of ``n_frames`` grabs (float32, camera shape) after discarding ``settle_frames``."""
    for _ in range(settle_frames):
        camera.grab(timeout_s)
    total = None
    for _ in range(n_frames):
        data = camera.grab(timeout_s).data
        total = data.astype(np.float64) if total is None else total + data
    return (total / n_frames).astype(np.float32)


def measure_dark(camera, n_frames: int, source=None) -> np.ndarray | None:
    """Dark frame with the source off, or None (with a warning) where the bench cannot switch it.

    ``source`` is any object with ``off()`` and ``on()``; it is switched back on afterwards.
    """
    if source is None:
        log.warning("the bench has no switchable source: dark frames skipped, the camera offset stays in the signal "
                    "(it cancels in the reference-subtracted signal, but lowers the normalisation slightly)")
        return None
    source.off()
    try:
        return average_frames(camera, n_frames, settle_frames=1)
    finally:
        source.on()


def measure_reference(slm, camera, n_frames: int, settle_frames: int) -> np.ndarray:
    """Camera frame with the SLM flat (float32, camera shape)."""
    slm.safe_state()
    return average_frames(camera, n_frames, settle_frames)
