"""One closed-loop session: config → calibration → turbulence → loop → MCAP recording → summary."""

from __future__ import annotations

import io
import sys
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from benchctl.calibration_store import calibrate_bench, data_dir, find_calibration, plan_from_config
from benchctl.config import load_config, open_bench
from benchctl.loop.executor import LoopExecutor, LoopResult
from benchctl.loop.settings import LoopSettings
from benchctl.loop.truth import ModelGridTruth, WavefrontTruth
from benchctl.optics.psf import peak_strehl
from benchctl.reconstructors import ReconstructorContext, make_reconstructor
from benchctl.turbulence import TurbulenceSequence, TurbulenceSpec
from calib.calibration_file import CalibrationError, check_compatible, check_registration, load_calibration
from calib.frames import average_frames
from calib.procedure import bench_geometry, current_registration, preprocessor_for
from calib.slm_modes import SLMModes
from calib.snr import magnitude_for_snr
from drivers.protocols import SimulatedSource


@dataclass(frozen=True)
class LoopRequest:
    """What the user asked for: the turbulence, the bench, where to record, and overrides of
    the config's loop settings (None: the config's value), applied by ``settings``."""

    r0_550_m: float
    config: str | Path | None = None
    reconstructor: str | None = None  # None: the config's loop.reconstructor.name
    checkpoint: Path | None = None
    gain: float | None = None
    leak: float | None = None
    frames: int | None = None
    close_at: int | None = None
    snr: float | None = None
    magnitude: float | None = None
    wind_m_s: list[float] | None = None
    rate_hz: float | None = None
    calibration: Path | None = None
    out: Path | None = None
    seed: int | None = None
    record: bool = True
    compression: str = "zstd"

    def settings(self, loop: LoopSettings) -> LoopSettings:
        """``loop`` (the config's) with this request's overrides: one validated copy."""
        directions = None
        if self.wind_m_s is not None and len(self.wind_m_s) != len(loop.wind_directions_deg):
            directions = [0.0] * len(self.wind_m_s)  # another number of layers: each along x
        reconstructor = None
        if self.reconstructor is not None or self.checkpoint is not None:
            name = self.reconstructor or loop.reconstructor.name
            # The config's checkpoint belongs to the config's reconstructor.
            kept = loop.reconstructor.checkpoint if name == loop.reconstructor.name else None
            checkpoint = str(self.checkpoint) if self.checkpoint is not None else kept
            reconstructor = {"name": name, "checkpoint": checkpoint}
        return loop.with_overrides(
            reconstructor=reconstructor,
            gain=self.gain,
            leak=self.leak,
            frames=self.frames,
            close_at_frame=self.close_at,
            wind_speeds_m_s=self.wind_m_s,
            wind_directions_deg=directions,
            rate_hz=self.rate_hz,
        )


@dataclass
class SessionOutcome:
    result: LoopResult
    summary: dict
    path: Path | None
    calibration_path: Path


def _resolve_calibration(loaded, request, bench, plan, log) -> Path | None:
    """The calibration to use, or None where the simulated bench should be calibrated first."""
    if request.calibration is not None:
        return request.calibration
    found = find_calibration(loaded, bench_geometry(bench, plan), plan)
    if found is not None:
        return found
    if loaded.config.simulation is None:
        raise CalibrationError(
            "no calibration for this bench under "
            f"{data_dir(loaded) / 'calibrations'}; run 'benchctl calibrate --config ...' first"
        )
    return None


def run_session(request: LoopRequest, log=print, progress: bool = False, on_frame=None) -> SessionOutcome:
    """Run the loop a request describes (calibrating a simulated bench first if it has no
    calibration yet). ``on_frame(k, telemetry)``, if given, sees every frame's telemetry."""
    loaded = load_config(request.config)
    for warning in loaded.warnings:
        log(f"benchctl: warning: {warning}")
    cfg = loaded.config
    simulated = cfg.simulation is not None
    if (request.snr is not None or request.magnitude is not None) and not simulated:
        raise ValueError("--snr and --mag set the simulated source; on a real bench the source is what it is")
    settings = request.settings(cfg.loop)
    rec_name = settings.reconstructor.name
    checkpoint = Path(settings.reconstructor.checkpoint) if settings.reconstructor.checkpoint else None
    if checkpoint is not None and not checkpoint.is_file():
        raise FileNotFoundError(f"{checkpoint}: no such checkpoint file; give --checkpoint an existing model file")
    sim = loaded.simulation
    seed = request.seed if request.seed is not None else (sim.seed if sim is not None else 0)
    spec = TurbulenceSpec(
        r0_550_m=request.r0_550_m,
        wavelength_m=cfg.telescope.wavelength_m,
        diameter_m=cfg.telescope.diameter_m,
        wind_speeds_m_s=tuple(settings.wind_speeds_m_s),
        wind_directions_deg=tuple(settings.wind_directions_deg),
        L0_m=settings.L0_m,
        rate_hz=settings.rate_hz,
        frames=settings.frames,
        seed=seed,
    )
    plan = plan_from_config(loaded)
    turbulence = TurbulenceSequence(spec)

    magnitude = request.magnitude
    with open_bench(loaded) as bench:  # the one time this command opens the bench
        cal_path = _resolve_calibration(loaded, request, bench, plan, log)
        if cal_path is None:
            log("no calibration of this bench yet: calibrating the simulated bench first")
            cal_path = calibrate_bench(loaded, bench=bench, log=log)
        cal = load_calibration(cal_path)
        problems = check_compatible(cal, bench_geometry(bench, plan))
        if problems:
            raise CalibrationError(
                f"{cal_path}: calibration does not match this bench: {'; '.join(problems)}; "
                "recalibrate with 'benchctl calibrate'"
            )
        # A lab checks the pupils with the source as calibrated (bright): at SNR < 1 the
        # registration cannot be fitted on the dimmed source's frames.
        _check_registration(bench, cal, cal_path, plan, log)
        rows, _ = bench.slm.pupil_slices
        modes = SLMModes(rows.stop - rows.start, cal.metadata["n_modes"], cal.metadata["mode_grid_px"])
        if request.snr is not None or request.magnitude is not None:
            camera = _simulated_source(bench)
            if request.snr is not None:
                camera.set_source_magnitude(None)
                bench.slm.write(modes.to_slm(turbulence.phase(0, modes.grid_px)))
                noiseless = average_frames(bench.wfs_camera, 1, cal.metadata["settle_frames"])
                magnitude = magnitude_for_snr(noiseless, camera, cal, request.snr)
                log(f"source magnitude {magnitude:.2f} gives WFS SNR {request.snr:g}")
            camera.set_source_magnitude(magnitude)
        elif sim is not None:
            magnitude = sim.source.magnitude
        psf_reference = _psf_reference(bench)
        truth = (
            WavefrontTruth(
                ModelGridTruth(modes.basis.pupil, plan.preset.subpupil_px, modes),
                sim.latency_frames,
            )
            if sim is not None
            else None
        )
        reconstructor = make_reconstructor(
            rec_name,
            ReconstructorContext(
                calibration=cal, checkpoint=checkpoint, preset=plan.preset, simulated=simulated, truth=truth, config=cfg
            ),
        )
        recorder, path = None, None
        if request.record:
            from sessions.writer import SessionWriter

            path = request.out or data_dir(loaded) / "recordings" / (
                f"{datetime.now(timezone.utc):%Y%m%dT%H%M%SZ}-r0-{request.r0_550_m * 100:g}cm-{rec_name}.mcap"
            )
            path.parent.mkdir(parents=True, exist_ok=True)
            metadata = _metadata(loaded, cal, request, settings, spec, plan, magnitude)
            recorder = SessionWriter(path, metadata, compression=request.compression)
        bar = _progress(settings.frames) if progress else None

        def each_frame(k, telemetry):
            if on_frame is not None:
                on_frame(k, telemetry)
            if bar is not None:
                bar.update(1)
                if k % 25 == 0:
                    bar.set_postfix(state=telemetry["state"], SR=f"{telemetry['strehl']:.3f}", refresh=False)

        executor = LoopExecutor(
            bench,
            preprocessor_for(cal),
            reconstructor,
            modes,
            settings,
            psf_reference,
            turbulence=turbulence,
            truth=truth,
            recorder=recorder,
            wavelength_m=cfg.telescope.wavelength_m,
            on_frame=each_frame,
        )
        try:
            if recorder is not None:
                recorder.open()
                recorder.attach("calibration.npz", Path(cal_path).read_bytes(), "application/octet-stream", 0)
                buffer = io.BytesIO()
                np.save(buffer, psf_reference)
                recorder.attach("psf_reference.npy", buffer.getvalue(), "application/x-npy", 0)
            # One BLAS thread for the loop: its matrices are small, and on a 2-core machine an
            # idle OpenBLAS worker spins on the core the recording process needs, which multiplies
            # the recording cost several times (``recording_cost`` in benchmarks/results/closed_loop.json
            # is measured with one).
            with threadpool_limits(limits=1, user_api="blas"):
                result = executor.run()
        finally:
            if bar is not None:
                bar.close()
            if recorder is not None:
                recorder.close()
                _report_drops(recorder.stats, path, log)
    return SessionOutcome(result, live_summary(result, request, settings, psf_reference), path, Path(cal_path))


def _report_drops(stats, path: Path, log) -> None:
    """Say what the recording lost to back-pressure (the writer process fell behind the loop)."""
    if stats.dropped_essential or stats.dropped_droppable:
        log(
            f"benchctl: warning: {path}: the recording dropped {stats.dropped_essential + stats.dropped_droppable} "
            f"messages ({stats.dropped_droppable} of them the decimated /slm/phase): the writer fell behind the loop "
            "or a message did not fit its buffer; record at a lower frame rate or to a faster disk"
        )


def _check_registration(bench, cal, cal_path, plan, log) -> None:
    drift, problems = check_registration(cal, current_registration(bench, plan, cal.dark))
    if problems:
        raise CalibrationError(
            f"{cal_path}: the pupils moved since calibration: {'; '.join(problems)}; "
            "recalibrate with 'benchctl calibrate'"
        )
    log(f"calibration {cal.id}: registration drift {drift['shift_px']:.3f} px, {drift['rotation_deg']:+.3f} deg")


def _simulated_source(bench) -> SimulatedSource:
    if not isinstance(bench.wfs_camera, SimulatedSource):
        raise ValueError(
            f"WFS camera {bench.wfs_camera.serial} has no simulated source to dim; --snr and --mag "
            "are for simulated benches"
        )
    return bench.wfs_camera


def _psf_reference(bench) -> np.ndarray:
    from drivers.protocols import PSFReference

    if not isinstance(bench.science_camera, PSFReference):
        raise ValueError(
            f"science camera {bench.science_camera.serial} gives no diffraction-limited reference PSF; "
            "a real science camera needs one measured or modelled on its pixel grid"
        )
    return np.asarray(bench.science_camera.psf_reference(), np.float64)


def _progress(total: int):
    from tqdm import tqdm

    return tqdm(total=total, desc="close-loop", unit="frame", dynamic_ncols=True, file=sys.stderr, mininterval=0.5)


def _metadata(loaded, cal, request, settings: LoopSettings, spec, plan, magnitude: float | None) -> dict:
    import mcap

    import benchctl

    return {
        "config": loaded.config.model_dump(mode="json"),
        "config_source": loaded.source,
        "calibration_id": cal.id,
        "loop": settings.model_dump(mode="json"),
        "reconstructor": settings.reconstructor.name,
        "gain": settings.gain,
        "leak": settings.leak,
        "r0_m": request.r0_550_m,
        "close_frame": settings.close_at_frame,
        "frames": settings.frames,
        "rate_hz": settings.rate_hz,
        "wind_speeds_m_s": list(spec.wind_speeds_m_s),
        "wind_directions_deg": list(spec.wind_directions_deg),
        "seed": spec.seed,
        "snr": request.snr,
        "magnitude": magnitude,
        "wavelength_m": loaded.config.telescope.wavelength_m,
        "pupil_pixel_scale_m": loaded.config.telescope.diameter_m / plan.preset.subpupil_px,
        "simulated": loaded.config.simulation is not None,
        "versions": {
            "benchctl": benchctl.__version__,
            "numpy": np.__version__,
            "mcap": getattr(mcap, "__version__", "?"),
            "python": sys.version.split()[0],
        },
    }


def live_summary(result: LoopResult, request: LoopRequest, settings: LoopSettings, psf_reference: np.ndarray) -> dict:
    """The replay summary's fields, from the values the loop computed as it ran."""
    closed = result.closed_at
    strehl = result.strehl[closed:] if closed is not None else []
    residual = [r for r in (result.residual_nm[closed:] if closed is not None else []) if r is not None]
    inner = [r for r in (result.residual_inner_nm[closed:] if closed is not None else []) if r is not None]
    times = result.frame_times_s
    return {
        "frames": result.frames_run,
        "closed_at": closed,
        "r0_m": request.r0_550_m,
        "reconstructor": settings.reconstructor.name,
        "gain": settings.gain,
        "strehl_mean_closed": float(np.mean(strehl)) if strehl else None,
        "residual_rms_nm_mean_closed": float(np.mean(residual)) if residual else None,
        "residual_inner_rms_nm_mean_closed": float(np.mean(inner)) if inner else None,
        "loop_rate_hz": (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else None,
        "latency_ms_p50": float(np.percentile(result.latency_ms, 50)) if result.latency_ms else None,
        "latency_ms_p99": float(np.percentile(result.latency_ms, 99)) if result.latency_ms else None,
        "dropped_frames": result.dropped_frames,
        "strehl_integrated": (
            peak_strehl(result.integrated_science, psf_reference, frames=result.integrated_frames)
            if result.integrated_science is not None
            else None
        ),
        "fitting_residual_nm": result.fitting_residual_nm,
        "open_loop_residual_nm": result.open_loop_residual_nm,
        "open_loop_strehl": result.open_loop_strehl,
        "state": result.state,
        "reason": result.reason,
    }
