"""The simulated twin's settings, typed: the bench YAML's ``simulation:`` section (source,
misregistration, science sampling, latency) and the detector fields of a simulated camera.

Kept apart from the light path so the bench config can hold these settings typed without
importing the optics (``benchctl.config`` validates the section; the twins read it).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from benchctl.optics.units import Angle_deg, LambdaOverD


class Misregistration(BaseModel):
    """Where the model frame lands on the WFS camera, relative to the nominal placement."""

    model_config = ConfigDict(extra="forbid")

    shift_px: tuple[float, float] = Field((0.0, 0.0), description="(dx, dy) shift on the WFS camera, px")
    rotation_deg: Angle_deg = Field(
        0.0,
        description="rotation about the ROI centre, deg: x' = x cosθ − y sinθ, "
        "y' = x sinθ + y cosθ in camera px (x right, y down)",
    )
    magnification: float = Field(1.0, gt=0, description="scale error of the pupil images, 1 = nominal")


class Source(BaseModel):
    """The star (or fibre laser) feeding both cameras."""

    model_config = ConfigDict(extra="forbid")

    magnitude: float | None = Field(None, description="source magnitude; null = noiseless images at magnitude 0")
    zero_point_photons_per_s: float = Field(1e10, gt=0, description="photons/s of a magnitude-0 source on a camera")


class ScienceOptics(BaseModel):
    """Sampling of the science camera."""

    model_config = ConfigDict(extra="forbid")

    pad_factor: int = Field(4, ge=2, le=16, description="science px per λ/D")
    crop_px: int = Field(128, ge=8, description="side of the science image, px (at most pad_factor·N)")
    photon_noise: bool = Field(
        False,
        description="false: the science image is the noiseless PSF whatever the source "
        "magnitude (the paper's SNR is the WFS's; its Strehl is of the PSF); "
        "true: the science camera sees the source's photon noise too",
    )


class SimulationSettings(BaseModel):
    """The bench YAML's ``simulation:`` section."""

    model_config = ConfigDict(extra="forbid")

    preset: Literal["compact", "paper"] = Field("compact", description="model geometry (benchctl.optics.presets)")
    seed: int = Field(0, ge=0, description="seed of every random draw of the simulated bench")
    modulation_lambda_over_d: LambdaOverD = Field(
        0.0, ge=0, description="PyWFS modulation radius, λ/D (accepts '3 lambda/D')"
    )
    misregistration: Misregistration = Field(default_factory=Misregistration)
    source: Source = Field(default_factory=Source)
    latency_frames: int = Field(
        0,
        ge=0,
        le=100,
        description="WFS frames after an SLM write that still show the previous state (liquid-crystal settling)",
    )
    science: ScienceOptics = Field(default_factory=ScienceOptics)


class DetectorSettings(BaseModel):
    """Detector fields of a simulated camera (mixed into its ``Settings``)."""

    model_config = ConfigDict(extra="forbid")

    gain_adu_per_e: float = Field(1.0, gt=0, description="conversion gain, ADU per electron")
    offset_adu: float = Field(0.0, ge=0, description="bias added to every pixel, ADU")
    read_noise_e: float = Field(0.0, ge=0, description="read noise, electrons rms (applied with a magnitude)")
    dark_current_e_per_s: float = Field(0.0, ge=0, description="dark current, electrons per pixel per second")
