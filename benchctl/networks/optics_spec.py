"""The optics a network is trained for, and the hash a checkpoint and a bench must share."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

from benchctl.optics.presets import get_preset

COMMAND_GRID_PX = 128  # the loop's modal command grid (calib.slm_modes.SLMModes default)


@dataclass(frozen=True)
class OpticsSpec:
    """What a network is trained for; its hash must match the bench a checkpoint is used on."""

    preset: str = "compact"
    modulation_lambda_over_d: float = 0.0
    wavelength_m: float = 550e-9
    diameter_m: float = 1.5
    L0_m: float = 25.0
    grid_px: int = COMMAND_GRID_PX
    slm_levels: int = 256
    slm_oversampling: int = 8  # SLM px per model px the field is averaged from (the bench: 560 / 40 = 14)
    camera_subpupil_px: float = 110.0  # sub-pupil diameter on the WFS camera, px
    camera_roi_px: int = 620  # side of the WFS camera ROI, px

    def to_dict(self) -> dict:
        return asdict(self)

    def optics_hash(self) -> str:
        """12 hex digits over the numbers that change what a frame looks like for a phase."""
        p = get_preset(self.preset)
        key = {
            "subpupil_px": p.subpupil_px,
            "fft_px": p.fft_px,
            "n_modes": p.n_modes,
            "modulation_lambda_over_d": round(self.modulation_lambda_over_d, 6),
            "grid_px": self.grid_px,
        }
        return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
