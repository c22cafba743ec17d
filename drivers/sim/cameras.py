"""Simulated PyWFS camera (Emergent HR-500-S-M geometry) and science camera.

Both are ``CameraBase`` with ``_acquire`` reading the shared light path; the WFS twin
places the model frame on its ROI, the science twin images the PSF at the science sampling
(its shape is ``simulation.science.crop_px`` square).
"""

from __future__ import annotations

import abc
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from drivers.camera_base import Acquisition, CameraBase, CameraSettings
from drivers.protocols import DriverContext
from drivers.sim.faults import CameraFaultInjector, CameraFaults
from drivers.sim.light_path import Detector, LightPath
from drivers.sim.settings import DetectorSettings


class _SimCameraSettings(CameraSettings, DetectorSettings):
    faults: CameraFaults = Field(default_factory=CameraFaults, description="injected faults (all off by default)")


class _SimCamera(CameraBase):
    """A camera of the simulated bench; subclasses say what it images (``_render``)."""

    _rng_stream: ClassVar[int]  # each camera draws its noise from its own stream of the bench seed

    def __init__(self, settings: _SimCameraSettings, context: DriverContext):
        super().__init__(settings, context)
        self.light_path = LightPath.shared(context)
        self.detector = Detector(
            settings,
            self._source(),
            self.max_adu,
            self.dtype,
            np.random.default_rng([self.light_path.settings.seed, self._rng_stream]),
        )
        self._faults = CameraFaultInjector(settings.faults, f"{type(self).__name__} {settings.serial}")
        self._previous: np.ndarray | None = None

    def _source(self):
        """The source as this camera sees it."""
        return self.light_path.settings.source

    @property
    def serial(self) -> str:
        return self.settings.serial

    @abc.abstractmethod
    def _render(self) -> np.ndarray:
        """The image of the light path's current state (shape, device dtype)."""

    def _open_device(self) -> None:
        self._faults.reset()
        self._previous = None

    def _close_device(self) -> None:
        """Nothing to release."""

    def _set_device_exposure(self, exposure_s: float) -> None:
        """Nothing to program: each exposure reads ``exposure_s``."""

    def _acquire(self, timeout_s: float) -> Acquisition:
        stuck = self._faults.start_grab() and self._previous is not None
        data = self._previous.copy() if stuck else self._render()
        self._previous = data
        return Acquisition(data, self.light_path.expose(self.exposure_s), self._faults.next_frame_id())


class SimWFSCameraSettings(_SimCameraSettings):
    """Emergent HR-500-S-M as on the bench: 620 × 812 sensor, centred 620 × 620 ROI, 110 px sub-pupils."""

    # Mono12 by default: Mono8 steps are ~4 % of the pupil level, larger than the signal of a
    # 0.1 rad push-pull, and would set the calibration's accuracy instead of the optics.
    pixel_format: Literal["Mono8", "Mono12"] = Field("Mono12", description="Mono8 → uint8, Mono12 → uint16")
    serial: str = Field("SIM-WFS", description="serial number the twin reports")
    sensor_shape_px: tuple[int, int] = Field((620, 812), description="(rows, cols) of the sensor, px")
    roi_shape_px: tuple[int, int] = Field((620, 620), description="(rows, cols) of the centred ROI read out, px")
    subpupil_diameter_px: float = Field(110.0, gt=0, description="sub-pupil image diameter on the camera, px")
    # A flat SLM at 1 ms and magnitude 0 then peaks near 2400 of 4095 ADU (mean ≈ 330 in the pupils).
    gain_adu_per_e: float = Field(2.0, gt=0, description="conversion gain, ADU per electron")

    @model_validator(mode="after")
    def _roi_fits(self) -> SimWFSCameraSettings:
        (h, w), (sh, sw) = self.roi_shape_px, self.sensor_shape_px
        if not (0 < h <= sh and 0 < w <= sw):
            raise ValueError(
                f"roi_shape_px {self.roi_shape_px} must be positive and fit sensor_shape_px {self.sensor_shape_px}"
            )
        return self


class SimWFSCamera(_SimCamera):
    summary = "simulated PyWFS camera (Emergent HR-500-S-M geometry) on the simulated light path"
    Settings = SimWFSCameraSettings
    _rng_stream = 1

    def __init__(self, settings: SimWFSCameraSettings, context: DriverContext):
        super().__init__(settings, context)
        self._transform = self.light_path.wfs_transform(settings.roi_shape_px, settings.subpupil_diameter_px)

    @property
    def shape(self) -> tuple[int, int]:
        return self.settings.roi_shape_px

    def _render(self) -> np.ndarray:
        return self.light_path.wfs_image(self._transform, self.shape, self.detector, self.exposure_s)


class SimScienceCameraSettings(_SimCameraSettings):
    """Science camera; its image is the PSF at ``simulation.science`` sampling."""

    pixel_format: Literal["Mono12", "Mono16"] = Field("Mono12", description="LSB-aligned uint16")
    # The diffraction-limited peak at 1 ms and magnitude 0 is then ≈ 2450 of 4095 ADU (Mono12).
    gain_adu_per_e: float = Field(0.005, gt=0, description="conversion gain, ADU per electron")
    serial: str = Field("SIM-SCI", description="serial number the twin reports")


class SimScienceCamera(_SimCamera):
    summary = "simulated science camera imaging the PSF of the simulated light path"
    Settings = SimScienceCameraSettings
    _rng_stream = 2

    @property
    def shape(self) -> tuple[int, int]:
        return self.light_path.science_shape

    def _source(self):
        source = self.light_path.settings.source
        if self.light_path.settings.science.photon_noise:
            return source
        # Noiseless: a magnitude-0 flux (the Strehl does not depend on it) and no noise.
        return source.model_copy(update={"magnitude": None})

    def _open_device(self) -> None:
        super()._open_device()
        self.light_path.attach_science_camera(self)

    def _render(self) -> np.ndarray:
        return self.light_path.science_image(self.detector, self.exposure_s)

    def psf_reference(self) -> np.ndarray:
        """Diffraction-limited image (shape, float) at the current exposure (``PSFReference``)."""
        return self.light_path.psf_reference().astype(np.float64)
