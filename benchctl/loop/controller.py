"""Modal integrator: c ← (1 − leak)·c − gain·estimate, clipped per mode."""

from __future__ import annotations

import numpy as np


class Integrator:
    """Commands ``c`` (n_modes,) rad rms. The estimate is the residual the WFS saw (turbulence
    plus correction), so the correction moves against it."""

    def __init__(self, n_modes: int, gain: float, leak: float = 0.0, clip_rad: float | np.ndarray = np.inf):
        """``clip_rad``: the per-mode limit, rad rms, one for all modes or (n_modes,)."""
        if not 0 < gain <= 2:
            raise ValueError(f"integrator gain must be in (0, 2], got {gain}")
        if not 0 <= leak < 1:
            raise ValueError(f"leak must be in [0, 1), got {leak}")
        self.gain, self.leak = gain, leak
        self.clip_rad = np.broadcast_to(np.asarray(clip_rad, np.float32), (n_modes,))
        self.command = np.zeros(n_modes, np.float32)

    def update(self, estimate: np.ndarray) -> np.ndarray:
        self.command *= 1.0 - self.leak
        self.command -= self.gain * estimate.astype(np.float32)
        np.clip(self.command, -self.clip_rad, self.clip_rad, out=self.command)
        return self.command

    def reset(self) -> None:
        self.command[:] = 0.0
