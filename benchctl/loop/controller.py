"""Modal integrator: c ← (1 − leak)·c − gain·estimate, clipped per mode; the leak may differ per mode."""

from __future__ import annotations

import numpy as np

from benchctl.optics.zernike import noll_to_nm


def modal_leak(n_modes: int, leak: float, from_order: int = 1) -> np.ndarray:
    """(n_modes,) float32 leak per frame of the command modes Noll j = 2 … n_modes+1: ``leak``
    on the modes of radial order >= ``from_order``, none on the lower ones.

    A leak bounds the drift of the modes the estimator reads poorly at a small residual, and
    costs every leaky mode a standing error (leak/gain)·command; the low orders, which carry most
    of the command and which the sensor reads well, are better integrated without one.
    """
    if not 0 <= leak < 1:
        raise ValueError(f"leak must be in [0, 1), got {leak}")
    if from_order < 1:
        raise ValueError(f"the leak's first radial order must be >= 1 (tip/tilt), got {from_order}")
    orders = np.array([noll_to_nm(j)[0] for j in range(2, n_modes + 2)])
    return np.where(orders >= from_order, leak, 0.0).astype(np.float32)


class Integrator:
    """Commands ``c`` (n_modes,) rad rms. The estimate is the residual the WFS saw (turbulence
    plus correction), so the correction moves against it."""

    def __init__(
        self, n_modes: int, gain: float, leak: float | np.ndarray = 0.0, clip_rad: float | np.ndarray = np.inf
    ):
        """``leak``: per frame, one for all modes or (n_modes,) (``modal_leak``); ``clip_rad``: the
        per-mode limit, rad rms, one for all modes or (n_modes,)."""
        if not 0 < gain <= 2:
            raise ValueError(f"integrator gain must be in (0, 2], got {gain}")
        leak_per_mode = np.broadcast_to(np.asarray(leak, np.float32), (n_modes,))
        if not np.all((leak_per_mode >= 0) & (leak_per_mode < 1)):
            raise ValueError(f"leak must be in [0, 1), got {leak}")
        self.gain = gain
        self.retain = (1.0 - leak_per_mode).astype(np.float32)
        self.clip_rad = np.broadcast_to(np.asarray(clip_rad, np.float32), (n_modes,))
        self.command = np.zeros(n_modes, np.float32)

    def update(self, estimate: np.ndarray) -> np.ndarray:
        self.command *= self.retain
        self.command -= self.gain * estimate.astype(np.float32)
        np.clip(self.command, -self.clip_rad, self.clip_rad, out=self.command)
        return self.command

    def reset(self) -> None:
        self.command[:] = 0.0
