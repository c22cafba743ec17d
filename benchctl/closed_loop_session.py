"""One closed-loop session: config → calibration → turbulence → loop → MCAP recording → summary."""

from __future__ import annotations

import io
import sys
import uuid
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from benchctl.calibration_store import calibrate_bench, check_made_for, data_dir, find_calibration, plan_from_config
from benchctl.config import load_config, open_bench
from benchctl.files import check_new, publish
from benchctl.loop.executor import LoopExecutor, LoopResult
from benchctl.loop.settings import LoopSettings
from benchctl.loop.stop import StopSignals
from benchctl.loop.truth import ModelGridTruth, WavefrontTruth
from benchctl.optics.psf import peak_strehl
from benchctl.progress import Progress
from benchctl.reconstructors import ReconstructorContext, make_reconstructor
from benchctl.simulated_source import magnitude_for_snr, with_source
from benchctl.turbulence import TurbulenceSequence, TurbulenceSpec
from calib.calibration_file import CalibrationError, check_compatible, check_registration, load_calibration
from calib.procedure import bench_geometry, current_registration, preprocessor_for
from calib.slm_modes import SLMModes
from drivers.protocols import DeviceError
from sessions.schemas import END_STATE, MAX_FAULTS_RECORDED


@dataclass(frozen=True)
class LoopRequest:
    """What the user asked for: the turbulence, the bench, where to record, and overrides of
    the config's loop settings (None: the config's value), applied by ``settings``."""

    r0_550_m: float
    config: str | Path | None = None
    reconstructor: str | None = None  # None: the config's loop.reconstructor.name
    checkpoint: Path | None = None
    symmetry_average: int | None = None  # None: the config's loop.reconstructor.symmetry_average
    gain: float | None = None
    leak: float | None = None
    leak_from_order: int | None = None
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
    compression: str | None = None  # None: the config's recording.compression
    force: bool = False  # replace an existing ``out``
    record_images: bool | None = None  # None: the config's recording.images
    record_every: dict[str, int] | None = None  # topic -> every N frames, over the config's recording.every_frames
    live: tuple[str, int] | None = None  # (host, port): serve the recorded topics to Foxglove (sessions.live)

    def settings(self, loop: LoopSettings) -> LoopSettings:
        """``loop`` (the config's) with this request's overrides: one validated copy."""
        directions = None
        if self.wind_m_s is not None and len(self.wind_m_s) != len(loop.wind_directions_deg):
            directions = [0.0] * len(self.wind_m_s)  # another number of layers: each along x
        reconstructor = None
        if self.reconstructor is not None or self.checkpoint is not None or self.symmetry_average is not None:
            name = self.reconstructor or loop.reconstructor.name
            # The config's checkpoint belongs to the config's reconstructor.
            kept = loop.reconstructor.checkpoint if name == loop.reconstructor.name else None
            checkpoint = str(self.checkpoint) if self.checkpoint is not None else kept
            reconstructor = {
                **loop.reconstructor.model_dump(),
                "name": name,
                "checkpoint": checkpoint,
                **({} if self.symmetry_average is None else {"symmetry_average": self.symmetry_average}),
            }
        return loop.with_overrides(
            reconstructor=reconstructor,
            gain=self.gain,
            leak=self.leak,
            leak_from_order=self.leak_from_order,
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
    found = find_calibration(loaded, bench_geometry(bench, plan), plan, warn=log)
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
    calibration yet). ``on_frame(k, telemetry)``, if given, sees every frame's telemetry.

    SIGINT, SIGTERM and SIGHUP end it alike (``benchctl.loop.stop``): during set-up they
    raise ``Stopped`` (a KeyboardInterrupt) out of here with the devices closed and nothing
    recorded; once the loop runs, the outcome says "interrupted", the SLM is flat and the
    recording is finalised with its end state."""
    with StopSignals(log) as stop:
        return _run_session(request, log, progress, on_frame, stop)


def _run_session(request: LoopRequest, log, progress: bool, on_frame, stop: StopSignals) -> SessionOutcome:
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
    frames, close_at = settings.frames, settings.close_at_frame
    if close_at >= frames:
        raise ValueError(
            f"the loop closes at frame {close_at} but the run has {frames} frames (0 .. {frames - 1}), "
            "so it would never close; give --close-at below --frames"
        )
    if request.record and request.out is not None:
        if request.out.suffix != ".mcap":
            raise ValueError(f"--out {request.out}: a recording is an .mcap file; give a name ending in .mcap")
        check_new(request.out, request.force, "recording")
    sim = cfg.simulation
    seed = request.seed if request.seed is not None else (sim.seed if sim is not None else 0)
    spec = TurbulenceSpec(
        r0_550_m=request.r0_550_m,
        wavelength_m=cfg.telescope.wavelength_m,
        diameter_m=cfg.telescope.diameter_m,
        wind_speeds_m_s=tuple(settings.wind_speeds_m_s),
        wind_directions_deg=tuple(settings.wind_directions_deg),
        L0_m=settings.L0_m,
        rate_hz=settings.rate_hz,
        frames=frames,
        seed=seed,
    )
    plan = plan_from_config(loaded)
    turbulence = TurbulenceSequence(spec)

    bench = open_bench(loaded)  # built, not opened: its geometry picks the calibration
    cal_path = _resolve_calibration(loaded, request, bench, plan, log)
    if cal_path is None:
        log("no calibration of this bench yet: calibrating the simulated bench first")
        cal_path = calibrate_bench(loaded, log=log)
    cal = load_calibration(cal_path)
    if request.calibration is not None:
        refusals, warnings = check_made_for(cal, loaded, plan)
        if refusals:
            raise CalibrationError(
                f"{cal_path}: calibration does not fit this bench: {'; '.join(refusals)}; "
                "recalibrate with 'benchctl calibrate'"
            )
        for warning in warnings:
            log(f"benchctl: warning: {cal_path}: {warning}")

    if request.magnitude is not None or request.snr is not None:
        # A lab checks the pupils with the source bright: at SNR < 1 the registration cannot
        # be fitted on the dimmed source's frames. The SNR is measured on the same bench.
        with open_bench(with_source(loaded, magnitude=None)) as bright:
            _check_registration(bright, cal, cal_path, plan, log)
            magnitude = request.magnitude
            if magnitude is None:
                rows, _ = bright.slm.pupil_slices
                probe = SLMModes(rows.stop - rows.start, cal.metadata["n_modes"], cal.metadata["mode_grid_px"])
                first_phase = probe.to_slm(turbulence.phase(0, probe.grid_px))
                magnitude = magnitude_for_snr(bright, loaded, cal, first_phase, request.snr)
                log(f"source magnitude {magnitude:.2f} gives WFS SNR {request.snr:g}")
        loaded = with_source(loaded, magnitude=magnitude)
        bench = open_bench(loaded)

    result, recording, close_error = None, None, None
    try:
        with bench:
            problems = check_compatible(cal, bench_geometry(bench, plan))
            if problems:
                raise CalibrationError(
                    f"{cal_path}: calibration does not match this bench: {'; '.join(problems)}; "
                    "recalibrate with 'benchctl calibrate'"
                )
            if request.magnitude is None and request.snr is None:
                _check_registration(bench, cal, cal_path, plan, log)
            rows, _ = bench.slm.pupil_slices
            modes = SLMModes(rows.stop - rows.start, cal.metadata["n_modes"], cal.metadata["mode_grid_px"])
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
                    calibration=cal,
                    checkpoint=checkpoint,
                    preset=plan.preset,
                    simulated=simulated,
                    truth=truth,
                    config=cfg.model_copy(update={"loop": settings}),  # the loop as it runs, overrides in
                ),
            )
            symmetries = getattr(reconstructor, "symmetries", None)  # None: not a network
            bar = Progress(frames, "close-loop") if progress else None

            def each_frame(k, telemetry):
                if on_frame is not None:
                    on_frame(k, telemetry)
                if bar is not None:
                    shown = k % 25 == 0 and telemetry["strehl"] is not None
                    bar.update(1, **({"state": telemetry["state"], "SR": telemetry["strehl"]} if shown else {}))

            # From here a stop signal ends the run at a frame boundary, and the recording, once
            # open, is always finalised with the run's end state.
            stop.loop_starts()
            try:
                if request.record:
                    metadata = _metadata(loaded, cal, request, settings, spec, plan, rec_name, symmetries)
                    recording = _Recording.open(request, loaded, rec_name, metadata)
                    if request.live is not None:
                        log(
                            f"live view: ws://{request.live[0]}:{recording.writer.live_port} (Foxglove: Open "
                            "connection → Foxglove WebSocket; layout: sessions/foxglove_layout.json)"
                        )
                    _attach(recording.writer, cal_path, psf_reference)
                executor = LoopExecutor(
                    bench,
                    preprocessor_for(cal),
                    reconstructor,
                    modes,
                    settings,
                    psf_reference,
                    turbulence=turbulence,
                    truth=truth,
                    recorder=recording.writer if recording else None,
                    wavelength_m=cfg.telescope.wavelength_m,
                    on_frame=each_frame,
                    stop=stop,
                    record_plan=cfg.recording.plan(request.record_images, request.record_every),
                )
                # One BLAS thread for the loop: its matrices are small, and on a 2-core machine an
                # idle OpenBLAS worker spins on the core the recording process needs, which multiplies
                # the recording cost several times (``recording_cost`` in benchmarks/results/closed_loop.json
                # is measured with one).
                with threadpool_limits(limits=1, user_api="blas"):
                    result = executor.run()
            finally:
                stop.shutting_down()
                backend = getattr(reconstructor, "backend", None)  # after its warm-up: a fall-back shows
                if bar is not None:
                    bar.close()
                if recording is not None:
                    recording.finish(result, settings, log, backend)
    except DeviceError as exc:
        if result is None:
            raise
        # The loop ended and was recorded; closing the devices failed afterwards (an SLM that
        # went away cannot be flattened). The outcome is still the user's.
        close_error = str(exc)
        if result.state == "completed":
            result.state, result.reason = "fault", close_error
    summary = live_summary(result, request, settings, psf_reference, rec_name, symmetries, backend)
    if close_error is not None:
        summary["close_error"] = close_error
    return SessionOutcome(result, summary, recording.path if recording else None, Path(cal_path))


def _attach(writer, cal_path, psf_reference: np.ndarray) -> None:
    writer.attach("calibration.npz", Path(cal_path).read_bytes(), "application/octet-stream", 0)
    buffer = io.BytesIO()
    np.save(buffer, psf_reference)
    writer.attach("psf_reference.npy", buffer.getvalue(), "application/x-npy", 0)


@dataclass
class _Recording:
    """The session's recording: ``writer`` records to ``tmp`` (``path`` itself unless an
    existing file is being replaced with --force), published at ``finish``."""

    writer: object
    path: Path | None
    tmp: Path
    force: bool

    @classmethod
    def open(cls, request: LoopRequest, loaded, reconstructor: str, metadata: dict) -> _Recording:
        from sessions.writer import SessionFileExists, SessionWriter

        compression = request.compression or loaded.config.recording.compression
        if request.out is not None:
            # Checked before the set-up; written beside it when it is to be replaced.
            replace = request.force and request.out.exists()
            tmp = (
                request.out.with_name(f".{request.out.name}.{uuid.uuid4().hex[:8]}.partial.mcap")
                if replace
                else request.out
            )
            request.out.parent.mkdir(parents=True, exist_ok=True)
            writer = SessionWriter(tmp, metadata, compression=compression, live=request.live)
            writer.open()
            return cls(writer, request.out, tmp, replace)
        # The default name: the UTC second, then -2, -3 ... where a concurrent run took it.
        folder = data_dir(loaded) / "recordings"
        folder.mkdir(parents=True, exist_ok=True)
        stem = f"{datetime.now(timezone.utc):%Y%m%dT%H%M%SZ}-r0-{request.r0_550_m * 100:g}cm-{reconstructor}"
        for attempt in range(1, 1000):
            path = folder / (f"{stem}.mcap" if attempt == 1 else f"{stem}-{attempt}.mcap")
            writer = SessionWriter(path, metadata, compression=compression, live=request.live)
            try:
                writer.open()
            except SessionFileExists:
                continue
            return cls(writer, path, path, False)
        raise FileExistsError(f"{folder}: 999 recordings named {stem}*.mcap already; give --out")

    def finish(self, result: LoopResult | None, settings: LoopSettings, log, backend: str | None = None) -> None:
        """Write the end state, finalise the file and publish it. A run stopped before its
        first frame leaves no recording: it holds nothing to replay."""
        writer = self.writer
        try:
            if result is not None:
                writer.write_metadata(END_STATE, end_state(result, settings, backend))
        finally:
            writer.close()
        _report_drops(writer.stats, self.path, log)
        if result is None or (result.frames_run == 0 and result.state == "interrupted"):
            self.tmp.unlink(missing_ok=True)
            log(f"benchctl: no frame was run; the recording {self.path} was not kept")
            self.path = None
        elif self.tmp != self.path:
            publish(self.tmp, self.path, force=True)


def end_state(result: LoopResult, settings: LoopSettings, backend: str | None = None) -> dict:
    """The ``benchctl.end`` record (``sessions.schemas.END_STATE``) of a run; ``backend``: the
    inference backend a network estimator ran on, as it stood after its warm-up's check (None
    for one that is not a network)."""
    return {
        "state": result.state,
        "reason": result.reason,
        "signal": result.signal,
        "frames_run": result.frames_run,
        "frames_planned": settings.frames,
        "closed_at": result.closed_at,
        "close_frame_planned": settings.close_at_frame,
        "fitting_residual_nm": result.fitting_residual_nm,
        "ended_utc": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
        "dropped_frames": result.dropped_frames,
        "fault_counts": fault_counts(result.faults),
        "faults": result.faults[:MAX_FAULTS_RECORDED],
        "estimator_backend": backend,
    }


def fault_counts(faults: list[dict]) -> dict[str, int]:
    """ "device kind" -> how many, e.g. {"wfs_camera timeout": 2}."""
    counts: dict[str, int] = {}
    for fault in faults:
        key = f"{fault['device']} {fault['kind']}"
        counts[key] = counts.get(key, 0) + 1
    return counts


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


def _psf_reference(bench) -> np.ndarray:
    from drivers.protocols import PSFReference

    if not isinstance(bench.science_camera, PSFReference):
        raise ValueError(
            f"science camera {bench.science_camera.serial} gives no diffraction-limited reference PSF; "
            "a real science camera needs one measured or modelled on its pixel grid"
        )
    return np.asarray(bench.science_camera.psf_reference(), np.float64)


def _metadata(loaded, cal, request, settings, spec, plan, rec_name, symmetries) -> dict:
    import mcap

    import benchctl

    return {
        "config": loaded.config.model_dump(mode="json"),
        "config_source": loaded.source,
        "calibration_id": cal.id,
        "loop": settings.model_dump(mode="json"),
        "reconstructor": rec_name,
        "gain": settings.gain,
        "leak": settings.leak,
        "leak_from_order": settings.leak_from_order,
        "symmetry_average": symmetries,
        "r0_m": request.r0_550_m,
        "close_frame": settings.close_at_frame,
        "frames": settings.frames,
        "rate_hz": settings.rate_hz,
        "wind_speeds_m_s": list(spec.wind_speeds_m_s),
        "wind_directions_deg": list(spec.wind_directions_deg),
        "seed": spec.seed,
        "snr": request.snr,
        "magnitude": loaded.config.simulation.source.magnitude if loaded.config.simulation is not None else None,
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


def live_summary(
    result: LoopResult,
    request: LoopRequest,
    settings: LoopSettings,
    psf_reference: np.ndarray,
    reconstructor: str,
    symmetries: int | None = None,
    backend: str | None = None,
) -> dict:
    """The replay summary's fields, from the values the loop computed as it ran."""
    closed = result.closed_at
    strehl = [v for v in (result.strehl[closed:] if closed is not None else []) if v is not None]
    opened = [v for v in (result.strehl[:closed] if closed is not None else result.strehl) if v is not None]
    residual = [r for r in (result.residual_nm[closed:] if closed is not None else []) if r is not None]
    inner = [r for r in (result.residual_inner_nm[closed:] if closed is not None else []) if r is not None]
    times = result.frame_times_s
    return {
        "frames": result.frames_run,
        "closed_at": closed,
        "r0_m": request.r0_550_m,
        "reconstructor": reconstructor,
        "symmetry_average": symmetries,
        "gain": settings.gain,
        "strehl_mean_open": float(np.mean(opened)) if opened else None,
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
        "faults": fault_counts(result.faults),
        "estimator_backend": backend,
    }
