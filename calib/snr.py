"""The source magnitude that gives a WFS frame the paper's SNR (simulated benches).

SNR = σ(I)/σ(I − I_noisy), I being the detector image at the model's resolution (the
paper's 268 px frame; here the frame the reconstructor sees). The camera's noiseless
magnitude-0 image is resampled onto that frame by the calibration's registration, and each
model pixel collects the photons (and read noise) of the camera pixels it covers: measured
on the camera's own pixels, the same magnitude reads (110 / 40) ≈ 2.8x lower at compact.
"""

from __future__ import annotations

import math

import numpy as np

from benchctl.optics.noise import flux_scale_for_snr
from calib.calibration_file import Calibration
from calib.registration import CameraToModel
from drivers.protocols import SimulatedSource


def magnitude_for_snr(noiseless_adu: np.ndarray, camera: SimulatedSource, cal: Calibration, snr: float) -> float:
    """Magnitude at which the WFS frame whose noiseless magnitude-0 camera image (ADU) is
    ``noiseless_adu`` has signal-to-noise ratio ``snr``, with ``camera``'s detector noise."""
    electrons = (np.asarray(noiseless_adu, np.float64) - camera.offset_adu) / camera.gain_adu_per_e
    registration = cal.registration
    camera_px_per_model_px = (2 * registration.radius_px / cal.metadata["subpupil_px"]) ** 2
    model_electrons = CameraToModel(registration, electrons.shape).apply(electrons).astype(np.float64)
    read_noise_e = camera.read_noise_e * math.sqrt(camera_px_per_model_px)
    scale = flux_scale_for_snr(model_electrons * camera_px_per_model_px, snr, read_noise_e)
    return float(-2.5 * math.log10(scale))
