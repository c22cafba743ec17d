"""The one simulated light path every twin of a bench shares: SLM → PyWFS camera and science camera.

Optics: the SLM levels of the pupil region (d × d px) become the field exp(i·LUT[level]),
area-averaged onto the preset's N × N model pupil (complex averaging, so phase wraps are
exact and unresolved phase lowers the amplitude). The aperture stop is imaged on the SLM as
the disc inscribed in the pupil region: the field is cut by it at the SLM's resolution, so
a model pixel on the pupil rim carries the phase of its illuminated part only (cutting on
the coarse model grid instead biases rim pixels towards the flat SLM around the pupil:
3 % tip gain loss and 10 % cross-talk into other modes at N = 32). Light is at the SLM's
LUT wavelength.

- WFS: ``PyramidWFS`` (preset geometry, ``modulation_lambda_over_d``) gives the model frame
  (F × F, sub-pupils N px), placed on the camera ROI by a similarity warp of scale
  (camera sub-pupil px / N)·magnification, centred on the ROI centre, rotated about it and
  shifted by ``misregistration.shift_px``.
- Science: ``ImagingModel`` (``science.pad_factor`` px per λ/D) gives the PSF on a
  ``crop_px`` grid; ``psf_reference()`` is its diffraction-limited PSF on that grid.

Detector (``Detector``): photons = I·F0·10^(−0.4 Mag)·T_e, then Poisson (+ dark, read
noise), ADU = gain·e⁻ + offset, rounded and saturated at the pixel format. With
``source.magnitude: null`` the images are the noiseless expected values at magnitude 0.

Time is a simulated clock (ns) advanced by every exposure; nothing sleeps. With
``latency_frames`` = k the SLM settles slowly: for the first k WFS frames after a write the
cameras still see the state before it (calibration's ``settle_frames`` discards them).
"""

from __future__ import annotations

from collections import deque

import cv2
import numpy as np

from benchctl.optics.noise import add_noise, photons
from benchctl.optics.presets import get_preset
from benchctl.optics.psf import ImagingModel
from benchctl.optics.pupil import circular_pupil
from benchctl.optics.pywfs import PyramidWFS
from benchctl.optics.resample import resize, resize_field, similarity_transform, warp
from drivers.protocols import DeviceError, DriverContext
from drivers.sim.settings import DetectorSettings, SimulationSettings, Source

SHARED_KEY = "sim.light_path"


class Detector:
    """Photons → electrons → ADU → pixel format for one camera; ``rng`` is its own stream."""

    def __init__(self, settings: DetectorSettings, source: Source, max_adu: int, dtype, rng: np.random.Generator):
        self.settings, self.source, self.max_adu, self.dtype, self.rng = settings, source, max_adu, dtype, rng

    def photons_per_unit_flux(self, exposure_s: float) -> float:
        """Expected photons in an exposure for an image of unit total flux."""
        magnitude = self.source.magnitude if self.source.magnitude is not None else 0.0
        return float(photons(1.0, magnitude, exposure_s, self.source.zero_point_photons_per_s))

    def read_out(self, expected_e: np.ndarray, exposure_s: float) -> np.ndarray:
        """Device image from expected photo-electrons per pixel (float32, overwritten)."""
        s = self.settings
        dark_e = s.dark_current_e_per_s * exposure_s
        if self.source.magnitude is None:
            electrons = expected_e
            electrons += np.float32(dark_e)
        else:
            # The dark is a signal (dark frames show it), so it goes in before the draw.
            electrons = add_noise(expected_e + np.float32(dark_e), self.rng, s.read_noise_e)
        return self.to_adu(electrons, s.offset_adu)

    def to_adu(self, electrons: np.ndarray, offset_adu: float) -> np.ndarray:
        """Round ``gain·e⁻ + offset`` and saturate at the pixel format (``electrons`` overwritten)."""
        electrons *= np.float32(self.settings.gain_adu_per_e)
        electrons += np.float32(offset_adu)
        np.clip(electrons, 0, self.max_adu, out=electrons)
        np.rint(electrons, out=electrons)
        return electrons.astype(self.dtype)


class _Snapshot:
    """One SLM frame as the light path holds it (pupil levels; None = never written, flat),
    with what the cameras derived from it, computed once."""

    __slots__ = ("field", "levels", "psf", "wfs_frame")

    def __init__(self, levels: np.ndarray | None):
        self.levels = levels
        self.field = self.wfs_frame = self.psf = None


class LightPath:
    """Shared optics state of one simulated bench; get it with ``LightPath.shared(context)``."""

    def __init__(self, settings: SimulationSettings):
        self.settings = settings
        self.preset = get_preset(settings.preset)
        n = self.preset.subpupil_px
        self.wfs = PyramidWFS(n, self.preset.fft_px, self.preset.separation_px, settings.modulation_lambda_over_d)
        self.imaging = ImagingModel(self.wfs.pupil, settings.science.pad_factor, settings.science.crop_px)
        self.clock_ns = 0
        self._slm = None
        self._lut_field: np.ndarray | None = None
        self._slm_field: np.ndarray | None = None
        self._flat_field: np.ndarray | None = None  # (d, d) scratch field, reused at every write
        self._pupil_slices: tuple[slice, slice] | None = None
        # (snapshot, WFS frames taken before it was written); the newest one at least
        # ``latency_frames`` WFS frames old is what the cameras see.
        self._wfs_frames = 0
        self._history: deque[tuple[_Snapshot, int]] = deque(
            [(_Snapshot(None), -(10**9))], maxlen=settings.latency_frames + 2
        )
        self._science_camera = None

    @classmethod
    def shared(cls, context: DriverContext) -> LightPath:
        """The light path of the bench ``context`` belongs to, created on first use from
        ``context.simulation`` (raises pydantic.ValidationError naming a bad key)."""
        if SHARED_KEY not in context.shared:
            context.shared[SHARED_KEY] = cls(SimulationSettings.model_validate(context.simulation or {}))
        return context.shared[SHARED_KEY]

    # -- devices register here ------------------------------------------------------------
    def attach_slm(self, slm) -> None:
        """The SLM twin whose writes the cameras see (one per bench)."""
        if self._slm is not None and self._slm is not slm:
            raise DeviceError(
                f"{type(slm).__name__} {slm.serial}: this simulated bench already has an SLM "
                f"({self._slm.serial}); give each bench its own DriverContext"
            )
        self._slm = slm
        self._lut_field = np.exp(1j * slm.lut).astype(np.complex64)
        self._pupil_slices = rows, cols = slm.pupil_slices
        shape = (rows.stop - rows.start, cols.stop - cols.start)
        self._slm_field = np.empty(shape, np.complex64)
        self._slm_planes = (np.empty(shape, np.float32), np.empty(shape, np.float32))  # real, imaginary
        self._lut_parts = (np.ascontiguousarray(self._lut_field.real), np.ascontiguousarray(self._lut_field.imag))
        self._aperture = circular_pupil(rows.stop - rows.start).astype(np.float32)
        n = self.preset.subpupil_px
        self._flat_field = resize_field(self._aperture.astype(np.complex64), (n, n))
        self._flat_field.flags.writeable = False

    def attach_science_camera(self, camera) -> None:
        """The science twin whose detector ``psf_reference`` is expressed in."""
        self._science_camera = camera

    def slm_written(self, levels: np.ndarray) -> None:
        """Record a level frame (rows, cols) the attached SLM now shows (copied)."""
        self._history.append((_Snapshot(levels[self._pupil_slices].copy()), self._wfs_frames))

    def expose(self, exposure_s: float) -> int:
        """Advance the simulated clock by one exposure; the device timestamp (ns) at its end."""
        self.clock_ns += round(exposure_s * 1e9)
        return self.clock_ns

    # -- optics on the model grid ---------------------------------------------------------
    def model_field(self) -> np.ndarray:
        """(N, N) complex64 pupil field the cameras see now."""
        snap = self._visible()
        if snap.field is None:
            n = self.preset.subpupil_px
            snap.field = self.flat_field() if snap.levels is None else self._field_of(snap.levels, n)
            snap.field.flags.writeable = False
        return snap.field

    def _field_of(self, levels: np.ndarray, n: int) -> np.ndarray:
        """(n, n) complex64: the field exp(i·LUT[level]) of SLM pupil levels (d, d), cut by the
        aperture stop and area-averaged."""
        if levels.dtype != np.uint8:
            np.take(self._lut_field, levels, out=self._slm_field, mode="clip")
            self._slm_field *= self._aperture
            return resize_field(self._slm_field, (n, n))
        # 8-bit levels: cv2.LUT reads them straight into float32 real and imaginary planes,
        # where np.take widens the indices to int64 and gathers complex pairs: half the time a
        # frame for the 560 px pupil.
        for plane, table in zip(self._slm_planes, self._lut_parts, strict=True):
            cv2.LUT(levels, table, dst=plane)
            plane *= self._aperture
        field = np.empty((n, n), np.complex64)
        field.real, field.imag = (resize(plane, (n, n)) for plane in self._slm_planes)
        return field

    def flat_field(self) -> np.ndarray:
        """(N, N) complex64 field of a flat SLM through the aperture stop (rim pixels partly lit)."""
        if self._flat_field is None:
            n = self.preset.subpupil_px
            return np.ones((n, n), np.complex64)  # no SLM attached: the stop is the model pupil
        return self._flat_field

    def _visible(self) -> _Snapshot:
        for snap, frames_before in reversed(self._history):
            if self._wfs_frames - frames_before >= self.settings.latency_frames:
                return snap
        return self._history[0][0]

    def wfs_model_frame(self) -> np.ndarray:
        """(F, F) float32 PyWFS frame on the model grid, unit input flux."""
        snap = self._visible()
        if snap.wfs_frame is None:
            snap.wfs_frame = self.wfs.forward_field(self.model_field())
            snap.wfs_frame.flags.writeable = False
        return snap.wfs_frame

    def science_psf(self) -> np.ndarray:
        """(crop, crop) float32 science PSF, unit total flux over the full focal plane."""
        snap = self._visible()
        if snap.psf is None:
            snap.psf = self.imaging.psf_field(self.model_field())
            snap.psf.flags.writeable = False
        return snap.psf

    @property
    def science_shape(self) -> tuple[int, int]:
        return (self.imaging.crop_px, self.imaging.crop_px)

    # -- camera images --------------------------------------------------------------------
    def wfs_transform(self, roi_shape_px: tuple[int, int], subpupil_diameter_px: float) -> np.ndarray:
        """(2, 3) model-frame → camera-ROI map (x, y pixel centres) with the misregistration."""
        m = self.settings.misregistration
        f = self.preset.frame_px
        h, w = roi_shape_px
        scale = subpupil_diameter_px / self.preset.subpupil_px * m.magnification
        return similarity_transform(
            scale,
            m.rotation_deg,
            ((f - 1) / 2, (f - 1) / 2),
            ((w - 1) / 2 + m.shift_px[0], (h - 1) / 2 + m.shift_px[1]),
        )

    def wfs_image(
        self, transform: np.ndarray, roi_shape_px: tuple[int, int], detector: Detector, exposure_s: float
    ) -> np.ndarray:
        """WFS camera image (ROI shape, device dtype) of the current SLM state."""
        # Photons per camera pixel: the model frame's, shared over the (scale²) pixels it covers.
        area_px = abs(np.linalg.det(transform[:, :2]))
        model = self.wfs_model_frame() * np.float32(detector.photons_per_unit_flux(exposure_s) / area_px)
        image = detector.read_out(warp(model, transform, roi_shape_px), exposure_s)
        self._wfs_frames += 1
        return image

    def science_image(self, detector: Detector, exposure_s: float) -> np.ndarray:
        """Science camera image (``science_shape``, device dtype) of the current SLM state."""
        return detector.read_out(
            self.science_psf() * np.float32(detector.photons_per_unit_flux(exposure_s)), exposure_s
        )

    def psf_reference(self) -> np.ndarray:
        """Diffraction-limited PSF as the attached science camera records it, noiseless and
        without offset (``strehl_ratio(image, reference, background=offset_adu)``)."""
        camera = self._science_camera
        if camera is None:
            raise DeviceError("simulated light path: no science camera attached; open the science camera first")
        detector = camera.detector
        flat_psf = self.imaging.psf_field(self.flat_field())
        expected = flat_psf * np.float32(detector.photons_per_unit_flux(camera.exposure_s))
        return detector.to_adu(expected, 0.0)
