"""Turbulence sequences for the bench: frozen-flow layers sampled at the loop rate.

The phase is what the SLM shows as the turbulence generator, in rad at the WFS wavelength.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from benchctl.optics.frozen_flow import FrozenFlow, Layer
from benchctl.optics.phasescreen import r0_at_wavelength


@dataclass(frozen=True)
class TurbulenceSpec:
    """r0 at 550 nm (m); one layer per wind speed (m/s) with equal Cn² weights; each layer's wind
    blows toward its direction (deg, counter-clockwise from +x toward +y: 0° moves the pattern
    toward increasing column, 90° toward increasing row). ``frames`` is the length the run asks
    for (recorded with it); the sequence itself has no end."""

    r0_550_m: float
    wavelength_m: float
    diameter_m: float
    wind_speeds_m_s: tuple[float, ...] = (5.0, 10.0)
    wind_directions_deg: tuple[float, ...] = (0.0, 90.0)
    L0_m: float = 25.0
    rate_hz: float = 250.0
    frames: int = 1000
    seed: int = 0
    screen_px_across: int = 128

    @property
    def d_over_r0(self) -> float:
        return self.diameter_m / self.r0_550_m


class TurbulenceSequence:
    """``phase(frame, n_px)`` (n_px, n_px) rad at the WFS wavelength for any frame >= 0, frame k
    at t = k / rate_hz. Cheapest in increasing frame order (each call makes only the rows the
    wind brought in); going back further than the screens keep (≈ 12 m of travel) regenerates
    them from the seed, so the same frame is always the same phase. Memory does not depend on
    the length of the sequence. All-zero wind speeds give frozen (static) turbulence.
    """

    def __init__(self, spec: TurbulenceSpec):
        if len(spec.wind_directions_deg) not in (1, len(spec.wind_speeds_m_s)):
            raise ValueError(f"{len(spec.wind_speeds_m_s)} wind speeds but {len(spec.wind_directions_deg)} directions")
        dirs = spec.wind_directions_deg * (len(spec.wind_speeds_m_s) if len(spec.wind_directions_deg) == 1 else 1)
        weight = 1.0 / len(spec.wind_speeds_m_s)
        layers = [Layer(weight, v, d) for v, d in zip(spec.wind_speeds_m_s, dirs, strict=True)]
        self.spec = spec
        self._flow = FrozenFlow(
            r0_at_wavelength(spec.r0_550_m, spec.wavelength_m),
            layers,
            spec.diameter_m,
            spec.seed,
            spec.L0_m,
            spec.screen_px_across,
        )

    def phase(self, frame: int, n_px: int) -> np.ndarray:
        if frame < 0:
            raise ValueError(f"frame {frame}: turbulence frames start at 0")
        return self._flow.phase(frame / self.spec.rate_hz, n_px)
