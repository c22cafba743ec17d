"""Multi-layer frozen-flow turbulence sampled on a pupil grid at any time, sub-pixel exact.

Each layer is a long von Kármán strip along its wind direction; the pupil window is cut
out of it by one affine warp (rotation + translation + scale) with bicubic interpolation,
so shifts are continuous in time and there are no integer-pixel stepping artefacts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from benchctl.optics.phasescreen import phase_screen


@dataclass(frozen=True)
class Layer:
    """One turbulent layer: fraction of the total Cn² (weights sum to 1), wind speed, direction."""

    weight: float
    speed_m_s: float
    direction_deg: float = 0.0


class FrozenFlow:
    """Turbulence phase over a pupil of diameter ``diameter_m`` for 0 <= t <= ``duration_s``.

    ``r0_m`` is the Fried parameter at the wavelength the phase is wanted in (see
    ``phasescreen.r0_at_wavelength``). Screens are made at ``screen_pixel_m`` sampling
    and resampled to the requested output grid by ``phase(t_s, n_px)``.
    """

    def __init__(
        self,
        r0_m: float,
        layers: list[Layer],
        diameter_m: float,
        duration_s: float,
        rng: np.random.Generator,
        L0_m: float = 25.0,
        screen_px_across: int = 128,
    ):
        if not layers:
            raise ValueError("frozen flow needs at least one layer")
        total = sum(layer.weight for layer in layers)
        if not np.isclose(total, 1.0, atol=1e-6):
            raise ValueError(f"layer weights must sum to 1, got {total}")
        self.r0_m, self.layers, self.diameter_m, self.duration_s = r0_m, layers, diameter_m, duration_s
        self.screen_pixel_m = diameter_m / screen_px_across
        # Window edge needed in the layer frame for any pupil orientation, plus a guard for the
        # bicubic kernel.
        width_px = int(np.ceil(np.sqrt(2) * screen_px_across)) + 8
        self._strips = []
        for layer in layers:
            r0_layer = r0_m * layer.weight ** (-3 / 5)
            travel_px = layer.speed_m_s * duration_s / self.screen_pixel_m
            length_px = width_px + int(np.ceil(travel_px)) + 8
            strip = phase_screen((width_px, length_px), self.screen_pixel_m, r0_layer, L0_m, rng)
            self._strips.append(strip.astype(np.float32))

    def phase(self, t_s: float, n_px: int) -> np.ndarray:
        """Total phase (n_px, n_px) in rad, float32, on a grid spanning the pupil diameter."""
        import cv2

        if not -1e-9 <= t_s <= self.duration_s + 1e-9:
            raise ValueError(f"t = {t_s} s is outside the generated sequence [0, {self.duration_s}] s")
        out = np.zeros((n_px, n_px), np.float32)
        scale = (self.diameter_m / n_px) / self.screen_pixel_m  # strip px per output px
        for layer, strip in zip(self.layers, self._strips, strict=True):
            theta = np.deg2rad(layer.direction_deg)
            c, s = np.cos(theta), np.sin(theta)
            h = strip.shape[0]
            # Output pixel centre (j, i) -> strip coordinates (u, w): rotate the pupil by the
            # wind direction, translate along the strip by v·t.
            start = 4 + h / 2 + layer.speed_m_s * t_s / self.screen_pixel_m
            a = scale * np.array([[c, -s], [s, c]])
            centre_out = np.array([(n_px - 1) / 2, (n_px - 1) / 2])
            offset = np.array([start, h / 2 - 0.5]) - a @ centre_out
            matrix = np.hstack([a, offset[:, None]]).astype(np.float64)
            out += cv2.warpAffine(
                strip, matrix, (n_px, n_px), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT
            )
        return out
