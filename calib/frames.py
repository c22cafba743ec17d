"""Averaged camera frames: darks, the flat-SLM reference, and the settle-then-average grab
used after every SLM write."""

from __future__ import annotations

import logging
from typing import Protocol

import numpy as np

from drivers.protocols import SLM, Camera

log = logging.getLogger(__name__)


class Switchable(Protocol):
    """A light source the bench can turn off for darks and on again."""

    def off(self) -> None: ...
    def on(self) -> None: ...


def average_frames(camera: Camera, n_frames: int, settle_frames: int = 0, timeout_s: float = 1.0) -> np.ndarray:
    """Mean of ``n_frames`` grabs (float32, camera shape) after discarding ``settle_frames``."""
    for _ in range(settle_frames):
        camera.grab(timeout_s)
    total = camera.grab(timeout_s).data.astype(np.float64)
    for _ in range(n_frames - 1):
        total += camera.grab(timeout_s).data
    return (total / n_frames).astype(np.float32)


def measure_dark(camera: Camera, n_frames: int, source: Switchable | None = None) -> np.ndarray | None:
    """Dark frame with the source off, or None (with a warning) where the bench cannot switch it.

    ``source`` is any object with ``off()`` and ``on()``; it is switched back on afterwards.
    """
    if source is None:
        log.warning(
            "the bench has no switchable source: dark frames skipped, the camera offset stays in the signal "
            "(it cancels in the reference-subtracted signal, but lowers the normalisation slightly)"
        )
        return None
    source.off()
    try:
        return average_frames(camera, n_frames, settle_frames=1)
    finally:
        source.on()


def measure_reference(slm: SLM, camera: Camera, n_frames: int, settle_frames: int) -> np.ndarray:
    """Camera frame with the SLM flat (float32, camera shape)."""
    slm.safe_state()
    return average_frames(camera, n_frames, settle_frames)
