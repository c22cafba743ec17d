"""Optics presets: the numbers that differ between the paper's geometry and the CPU-sized one.

Both presets share every line of code; only these numbers differ (README, "Design choices").
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    """Model geometry. ``subpupil_px``: pupil diameter on the model grid and on the model
    detector (px); ``fft_px``: padded FFT size M (M/N px per λ/D in the focal plane);
    ``n_modes``: Noll modes j = 2 … n_modes+1; ``network_input_px``: GCViT input size."""

    name: str
    subpupil_px: int
    fft_px: int
    n_modes: int
    network_input_px: int

    @property
    def separation_px(self) -> int:
        return self.subpupil_px  # sub-pupils touch, as in the paper (68 px in a 136 px crop)

    @property
    def frame_px(self) -> int:
        return self.separation_px + self.subpupil_px


PRESETS: dict[str, Preset] = {
    "compact": Preset("compact", subpupil_px=40, fft_px=160, n_modes=209, network_input_px=96),
    "paper": Preset("paper", subpupil_px=68, fft_px=268, n_modes=209, network_input_px=224),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None
