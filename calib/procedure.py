"""The calibration procedure as plain functions of a driver set (any drivers that satisfy the
protocols): dark → reference → registration → valid mask → push-pull → reconstructor."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from typing import Protocol

import numpy as np

from benchctl.optics.presets import Preset
from benchctl.optics.pywfs import PyramidWFS
from calib.calibration_file import Calibration
from calib.frames import Switchable, average_frames, measure_dark, measure_reference
from calib.im_check import check_interaction_matrix, model_interaction_matrix
from calib.interaction import Progress, push_pull, reconstructor
from calib.preprocess import Preprocessor
from calib.registration import CameraToModel, Registration, register_pupils
from calib.slm_modes import SLMModes
from drivers.protocols import SLM, Camera


class WFSBench(Protocol):
    """What calibration needs of a bench (``drivers.bench.Bench`` is one): its SLM and its
    wavefront-sensor camera, opened, and the science camera whose serial the file records."""

    @property
    def slm(self) -> SLM: ...
    @property
    def wfs_camera(self) -> Camera: ...
    @property
    def science_camera(self) -> Camera: ...


@dataclass(frozen=True)
class CalibrationPlan:
    """What to calibrate and how. ``template_modulation_lambda_over_d``: modulation of the
    bench's PyWFS, used for the registration template only."""

    preset: Preset
    wavelength_m: float
    n_modes: int = 209
    amplitude_rad: float = 0.1
    averages: int = 1
    settle_frames: int = 1
    reference_frames: int = 10
    method: str = "tsvd"
    rcond: float = 1e-3
    tikhonov_alpha: float = 1e-2
    template_modulation_lambda_over_d: float = 0.0
    mode_grid_px: int = 128
    config_hash: str = ""


def model_sensor(plan: CalibrationPlan) -> PyramidWFS:
    return PyramidWFS(
        plan.preset.subpupil_px,
        plan.preset.fft_px,
        plan.preset.separation_px,
        modulation_lambda_over_d=plan.template_modulation_lambda_over_d,
    )


def bench_geometry(bench: WFSBench, plan: CalibrationPlan) -> dict:
    """The geometry a calibration must match (``calib.calibration_file.GEOMETRY_KEYS``)."""
    rows, _ = bench.slm.pupil_slices
    return {
        "preset": plan.preset.name,
        "frame_px": plan.preset.frame_px,
        "subpupil_px": plan.preset.subpupil_px,
        "camera_shape": list(bench.wfs_camera.shape),
        "slm_shape": list(bench.slm.shape),
        "slm_pupil_px": rows.stop - rows.start,
        "wavelength_m": plan.wavelength_m,
        "n_modes": plan.n_modes,
    }


def register(bench: WFSBench, plan: CalibrationPlan, reference_camera: np.ndarray) -> Registration:
    """Registration of the sub-pupils on a flat-SLM camera frame."""
    sensor = model_sensor(plan)
    template = sensor.forward(np.zeros((sensor.n_pupil,) * 2))
    return register_pupils(reference_camera, template, sensor.subpupil_centres(), plan.preset.subpupil_px)


def current_registration(bench: WFSBench, plan: CalibrationPlan, dark: np.ndarray | None = None) -> Registration:
    """Register the bench as it is now (flat SLM), e.g. to check a calibration before use."""
    frame = measure_reference(bench.slm, bench.wfs_camera, plan.reference_frames, plan.settle_frames)
    return register(bench, plan, frame if dark is None else frame - dark)


def calibrate(
    bench: WFSBench,
    plan: CalibrationPlan,
    source: Switchable | None = None,
    progress: Callable[[int], Progress] | None = None,
    log: Callable[[str], object] = print,
) -> Calibration:
    """Run the whole calibration on an opened bench; the SLM is left flat.

    ``progress(total) -> tqdm-like`` makes the push-pull progress bar; ``log`` gets one line per step.
    """
    started = time.perf_counter()
    cam, slm = bench.wfs_camera, bench.slm
    dark = measure_dark(cam, plan.reference_frames, source)
    ref_cam = measure_reference(slm, cam, plan.reference_frames, plan.settle_frames)
    if dark is not None:
        ref_cam = ref_cam - dark
    registration = register(bench, plan, ref_cam)
    log(
        f"registration: centre ({registration.centre_xy[0]:.2f}, {registration.centre_xy[1]:.2f}) px, "
        f"sub-pupil radius {registration.radius_px:.2f} px, rotation {registration.rotation_deg:+.3f} deg"
    )
    resampler = CameraToModel(registration, cam.shape)
    reference_model = resampler.apply(ref_cam)
    valid = model_sensor(plan).subpupil_mask()
    pre = Preprocessor(resampler, reference_model, valid, dark)

    rows, _ = slm.pupil_slices
    modes = SLMModes(rows.stop - rows.start, plan.n_modes, plan.mode_grid_px)
    bar = progress(plan.n_modes) if progress else None
    try:
        im = push_pull(slm, cam, modes, pre.signal, plan.amplitude_rad, plan.averages, plan.settle_frames, bar)
    finally:
        if bar is not None:
            bar.close()
    rec = reconstructor(im, plan.method, plan.rcond, plan.tikhonov_alpha)
    im_check = check_interaction_matrix(
        im, model_interaction_matrix(model_sensor(plan), modes, valid, plan.amplitude_rad), modes.basis
    )
    for line in im_check.summary():
        log(line)
    elapsed = time.perf_counter() - started
    from benchctl import __version__

    metadata = {
        "id": f"{datetime.now(timezone.utc):%Y%m%dT%H%M%SZ}-{uuid.uuid4().hex[:8]}",
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "software_version": __version__,
        "config_hash": plan.config_hash,
        "serials": {"slm": slm.serial, "wfs_camera": cam.serial, "science_camera": bench.science_camera.serial},
        **bench_geometry(bench, plan),
        "registration": registration.to_dict(),
        "amplitude_rad": plan.amplitude_rad,
        "averages": plan.averages,
        "settle_frames": plan.settle_frames,
        "method": rec.method,
        "regularisation": rec.regularisation,
        "modes_kept": rec.modes_kept,
        "condition_number": rec.condition_number,
        "n_valid": int(valid.sum()),
        "signal": "normalized_frame",
        "mode_grid_px": plan.mode_grid_px,
        "template_modulation_lambda_over_d": plan.template_modulation_lambda_over_d,
        "dark": dark is not None,
        "duration_s": elapsed,
        "im_check": im_check.to_dict(),
        "plan": {k: v for k, v in asdict(plan).items() if k != "preset"},
    }
    return Calibration(
        metadata=metadata,
        reference_camera=ref_cam.astype(np.float32),
        reference_model=reference_model,
        valid_mask=valid,
        interaction_matrix=im,
        singular_values=rec.singular_values,
        reconstructor=rec.matrix,
        dark=dark,
    )


def preprocessor_for(cal: Calibration) -> Preprocessor:
    """The loop's preprocessor, rebuilt from a calibration exactly as calibration used it."""
    resampler = CameraToModel(cal.registration, tuple(cal.metadata["camera_shape"]))
    return Preprocessor(resampler, cal.reference_model, cal.valid_mask, cal.dark)


def measure_modes(bench: WFSBench, cal: Calibration, coeffs: np.ndarray, averages: int = 1) -> np.ndarray:
    """Write ``coeffs`` (rad rms) on the SLM and return what the reconstructor reads back (rad rms)."""
    rows, _ = bench.slm.pupil_slices
    modes = SLMModes(rows.stop - rows.start, cal.metadata["n_modes"], cal.metadata["mode_grid_px"])
    pre = preprocessor_for(cal)
    bench.slm.write(modes.phase(coeffs))
    frame = average_frames(bench.wfs_camera, averages, cal.metadata["settle_frames"])
    return cal.reconstructor @ pre.signal(frame)
