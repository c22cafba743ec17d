"""The simulated bench's source: its magnitude set directly or chosen for the paper's WFS SNR.

A twin's source is part of its construction, as a lamp's power is outside the control
software on a real bench: a dimmed source is a copy of the config (``with_source``) opened
as a new bench. The SNR is measured on a bright (noiseless) bench the caller has opened.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from benchctl.config import LoadedConfig
from benchctl.optics.noise import flux_scale_for_snr
from calib.calibration_file import Calibration
from calib.registration import CameraToModel
from drivers.sim.settings import DetectorSettings


def with_source(loaded: LoadedConfig, **source: object) -> LoadedConfig:
    """A copy of ``loaded`` whose simulated source has these ``source`` fields replaced
    (``magnitude=None``: noiseless images at magnitude 0)."""
    sim = loaded.config.simulation
    if sim is None:
        raise ValueError(f"{loaded.source} is a real bench: it has no simulated source to set")
    sim = sim.model_copy(update={"source": sim.source.model_copy(update=source)})
    return replace(loaded, config=loaded.config.model_copy(update={"simulation": sim}))


def magnitude_for_snr(bright_bench, loaded: LoadedConfig, cal: Calibration, phase_slm: np.ndarray, snr: float) -> float:
    """Source magnitude at which the WFS image of ``phase_slm`` (SLM pupil px, rad) has the
    paper's SNR = σ(I)/σ(I − I_noisy), I being the detector image at the model's resolution
    (the paper's 268 px frame; here the frame the reconstructor sees).

    ``bright_bench``: the opened bench of ``with_source(loaded, magnitude=None)``; its SLM is
    left showing ``phase_slm``. The camera's noiseless magnitude-0 image is resampled onto
    the model frame by the calibration's registration, and each model pixel collects the
    photons (and read noise) of the camera pixels it covers: measured on the camera's own
    pixels, the same magnitude reads (110 / 40) ≈ 2.8x lower at compact."""
    detector = DetectorSettings.model_validate(
        {k: v for k, v in loaded.config.wfs_camera.settings.items() if k in DetectorSettings.model_fields}
    )
    bright_bench.slm.write(phase_slm)
    adu = bright_bench.wfs_camera.grab().data.astype(np.float64)
    electrons = (adu - detector.offset_adu) / detector.gain_adu_per_e
    registration = cal.registration
    camera_px_per_model_px = (2 * registration.radius_px / cal.metadata["subpupil_px"]) ** 2
    model_electrons = CameraToModel(registration, electrons.shape).apply(electrons).astype(np.float64)
    model_electrons *= camera_px_per_model_px
    read_noise_e = detector.read_noise_e * math.sqrt(camera_px_per_model_px)
    scale = flux_scale_for_snr(model_electrons, snr, read_noise_e)
    return float(-2.5 * math.log10(scale))
