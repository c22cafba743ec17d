"""Divergence safety: open the loop when the correction makes the science image worse.

Judged on what the science camera sees, against the loop's own open-loop level:

- Strehl collapse: the mean Strehl of the last ``window_frames`` closed frames below
  ``strehl_ratio`` × the mean open-loop Strehl (real and simulated benches alike);
- inner-pupil residual growth (simulated benches, whose truth is known): the residual rms
  inside r < 0.9 R above ``residual_ratio`` × the rms of the uncorrected turbulence of the
  same frame there (the turbulence itself wanders with the outer scale, so each frame is
  compared with its own); the partly lit rim ring is left out, as the science core hardly
  sees it;
- the command norm past ``command_rad``.

A loop at its best Strehl is never opened: a trip needs the windowed Strehl below the best
windowed Strehl seen since the loop closed; and nothing trips in the first
``min_closed_frames`` closed frames (the loop is converging).
"""

from __future__ import annotations

from collections import deque

import numpy as np


class DivergenceMonitor:
    def __init__(
        self, residual_ratio: float, strehl_ratio: float, command_rad: float, min_closed_frames: int, window_frames: int
    ):
        self.residual_ratio, self.strehl_ratio, self.command_rad = residual_ratio, strehl_ratio, command_rad
        self.min_closed_frames = max(min_closed_frames, window_frames)
        self._open: list[float] = []
        self._window: deque[float] = deque(maxlen=window_frames)
        self._best = -np.inf

    @property
    def open_loop_strehl(self) -> float | None:
        return float(np.mean(self._open)) if self._open else None

    def open_frame(self, strehl: float | None) -> None:
        if strehl is not None:  # None: the science frame timed out
            self._open.append(strehl)

    def closed_frame(
        self,
        frames_closed: int,
        strehl: float | None,
        inner_residual_nm: float | None,
        inner_turbulence_nm: float | None,
        command_norm_rad: float,
    ) -> str:
        """Why the loop must open now ("" if it need not); ``frames_closed`` counts from 0 at the
        close; a frame without a Strehl (science timeout) is not judged."""
        if strehl is None:
            return ""
        self._window.append(strehl)
        if frames_closed + 1 < self.min_closed_frames:
            return ""
        windowed = float(np.mean(self._window))
        if windowed >= self._best:
            self._best = windowed
            return ""  # at its best Strehl: whatever else grows, the science image has not got worse
        if command_norm_rad > self.command_rad:
            return f"command norm {command_norm_rad:.1f} rad exceeds {self.command_rad} rad"
        growing = inner_residual_nm is not None and inner_turbulence_nm
        if growing and inner_residual_nm > self.residual_ratio * inner_turbulence_nm:
            return (
                f"inner-pupil residual {inner_residual_nm:.0f} nm exceeds {self.residual_ratio}x the "
                f"uncorrected turbulence there ({inner_turbulence_nm:.0f} nm)"
            )
        reference = self.open_loop_strehl
        if reference is not None and windowed < self.strehl_ratio * reference:
            return (
                f"Strehl {windowed:.3g} (mean of the last {len(self._window)} frames) fell below "
                f"{self.strehl_ratio}x the open-loop {reference:.3g}"
            )
        return ""
