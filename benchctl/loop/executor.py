"""The loop executor: grab WFS → preprocess → estimate → control → SLM write → science → record.

Frame k: both cameras see the SLM state written at the end of frame k−1 (turbulence k plus
correction k); the command computed from that WFS frame is written together with turbulence
k+1, so the loop has the usual one-frame delay. Every stage is timed; the per-frame latency
is WFS grab start → SLM write done.

Safety (benchctl.loop.safety): once closed, the loop opens, the SLM is flattened and the run
ends as "diverged" when the science image gets worse than without correction (windowed
Strehl below a fraction of the open-loop Strehl; on a simulated bench also the inner-pupil
residual above a multiple of the same frame's turbulence) or the command norm passes its
bound, never while the loop is at its best Strehl. Ctrl-C and device faults end the run
cleanly: the recording is finalised and the SLM left flat by the bench's close().

Residuals (simulated benches) are light-weighted rms over the full model pupil and over the
inner pupil (r < 0.9 R); the 209-mode fitting residual of the turbulence is sampled every
``FIT_EVERY`` closed frames and averaged.

A stop signal (``benchctl.loop.stop``: SIGINT, SIGTERM, SIGHUP) ends the run
"interrupted" at the next frame boundary; a device fault ends it "fault"; in every case the
SLM is flattened here and again by the bench's close().

Faults are reported, never integrated silently: each camera timeout, device frame drop, stuck
WFS frame (the same pixels as the previous frame although the SLM changed) and device error
is one entry of ``LoopResult.faults`` with its frame number. A timed-out or stuck WFS frame
holds the command; a timed-out science frame leaves that frame's Strehl unknown. Either
camera tolerates ``max_consecutive_timeouts`` in a row (``on_camera_timeout="abort"``: none).
"""

from __future__ import annotations

import signal
import time
from dataclasses import dataclass, field

import numpy as np

from benchctl.loop.controller import Integrator, modal_leak
from benchctl.loop.safety import DivergenceMonitor
from benchctl.loop.settings import LoopSettings
from benchctl.loop.truth import WavefrontTruth
from benchctl.optics.psf import peak_strehl
from benchctl.optics.pupil import inner_pupil, weighted_rms
from benchctl.optics.units import nm_per_rad
from benchctl.reconstructors import EstimateError
from drivers.protocols import DeviceDisconnected, DeviceError, DeviceTimeout
from sessions.decimation import RecordPlan
from sessions.series import INTEGRATION_FRAMES

FIT_EVERY = 10  # closed frames between two 209-mode fits of the turbulence (one lstsq each)
STAGES = ("grab", "preprocess", "estimate", "control", "slm_write", "science", "record")


@dataclass
class LoopResult:
    """How the run ended: ``state`` completed | diverged | interrupted | fault; ``reason`` says
    why; ``signal`` the stop signal's name when interrupted by one; ``faults`` one dict per
    fault seen: ``frame``, ``device`` (slm, wfs_camera, science_camera), ``kind`` (timeout,
    dropped, stuck, error, disconnected, flatten_failed), ``detail``."""

    frames_run: int = 0
    state: str = "completed"
    reason: str = ""
    signal: str | None = None
    faults: list = field(default_factory=list)
    closed_at: int | None = None
    strehl: list = field(default_factory=list)
    residual_nm: list = field(default_factory=list)  # full pupil, light-weighted, per frame (None: no truth)
    residual_inner_nm: list = field(default_factory=list)  # inner pupil r < 0.9 R, per frame
    latency_ms: list = field(default_factory=list)
    frame_times_s: list = field(default_factory=list)
    dropped_frames: int = 0
    fitting_residual_nm: float | None = None  # mean over the closed frames (sampled every FIT_EVERY)
    open_loop_residual_nm: float | None = None
    open_loop_strehl: float | None = None
    integrated_science: np.ndarray | None = None  # sum of science images over the integration window
    integrated_frames: int = 0  # how many images that sum holds


class LoopExecutor:
    """Runs one loop on an opened bench.

    ``preprocessor``: calib.preprocess.Preprocessor; ``reconstructor``: a
    benchctl.reconstructors.Reconstructor, fed ``preprocessor.signal`` or
    ``preprocessor.network_input`` of each WFS frame as its ``input_kind`` says;
    ``slm_modes``: calib.slm_modes.SLMModes; ``turbulence``: ``phase(frame, n_px)`` on the
    command grid or None (static bench aberrations only); ``psf_reference``: the
    diffraction-limited science image; ``truth``: WavefrontTruth where the bench is simulated;
    ``recorder``: sessions.writer.SessionWriter or None; ``record_plan``: which topics it gets
    on which frames (default: all, /slm/phase every 10th); ``on_frame(k, telemetry)`` for progress;
    ``stop``: benchctl.loop.stop.StopSignals or None.
    """

    def __init__(
        self,
        bench,
        preprocessor,
        reconstructor,
        slm_modes,
        settings: LoopSettings,
        psf_reference: np.ndarray,
        turbulence=None,
        truth: WavefrontTruth | None = None,
        recorder=None,
        wavelength_m: float = 550e-9,
        on_frame=None,
        stop=None,
        record_plan: RecordPlan | None = None,
    ):
        self.bench, self.pre, self.rec, self.modes, self.s = bench, preprocessor, reconstructor, slm_modes, settings
        self.turbulence, self.truth, self.recorder, self.on_frame = turbulence, truth, recorder, on_frame
        self.stop = stop
        self.record_plan = record_plan or RecordPlan()
        self.psf_reference = psf_reference.astype(np.float64)
        self.nm_per_rad = nm_per_rad(wavelength_m)
        clip = slm_modes.nyquist_limit_rad() if settings.clip_rad is None else settings.clip_rad
        leak = modal_leak(slm_modes.n_modes, settings.leak, settings.leak_from_order)
        self.controller = Integrator(slm_modes.n_modes, settings.gain, leak, clip)
        self.safety = DivergenceMonitor(
            settings.divergence_residual_ratio,
            settings.divergence_strehl_ratio,
            settings.divergence_command_rad,
            settings.divergence_window_frames,
            settings.divergence_window_frames,
        )
        self._inner = inner_pupil(truth.model.model_pupil.shape[0]) if truth is not None else None
        self._input = preprocessor.signal if reconstructor.input_kind == "signal" else preprocessor.network_input

    def _turbulence_grid(self, k: int) -> np.ndarray:
        g = self.modes.grid_px
        if self.turbulence is None:
            return np.zeros((g, g), np.float32)
        return self.turbulence.phase(k, g)

    def run(self) -> LoopResult:
        s, bench, result = self.s, self.bench, LoopResult()
        closed, open_loop_rms, fitting_nm = False, [], []
        timeouts = {"wfs_camera": 0, "science_camera": 0}  # consecutive, per camera
        faults = _FaultLog(result, bench.wfs_camera)
        turb = self._turbulence_grid(0)
        written = turb  # the phase on the SLM (command grid): turbulence plus correction
        self.rec.warm_up()
        stage = "slm_write"
        bench.slm.write(self.modes.to_slm(turb))
        if self.truth is not None:
            self.truth.slm_written(turb, np.zeros_like(turb))
        wfs_frame = None
        stuck = _StuckFrames()
        try:
            for k in range(s.frames):
                name = self.stop.requested() if self.stop is not None else None
                if name:
                    result.state, result.signal = "interrupted", name
                    result.reason = f"{name} received; the loop stopped before frame {k}"
                    break
                t = dict.fromkeys(STAGES, 0.0)
                if k == s.close_at_frame:
                    closed, result.closed_at = True, k
                t0 = time.perf_counter()
                stage = "grab"
                try:
                    wfs_frame = bench.wfs_camera.grab(s.camera_timeout_s)
                    timeouts["wfs_camera"] = 0
                except DeviceTimeout as exc:
                    result.dropped_frames += 1
                    wfs_frame = None
                    if self._timed_out(k, "wfs_camera", exc, timeouts, faults, result):
                        break
                faults.drops(k)
                exposed = wfs_frame is not None  # a stuck frame was exposed too, though not used
                if wfs_frame is not None and stuck.check(wfs_frame.data, written):
                    faults.add(
                        k,
                        "wfs_camera",
                        "stuck",
                        "the WFS frame repeats the previous one's pixels although the SLM changed; it is not used",
                    )
                    wfs_frame = None
                t1 = time.perf_counter()
                t["grab"] = t1 - t0
                if self.truth is not None:
                    self.truth.wfs_grabbed(delivered=exposed)
                estimate = None
                if wfs_frame is not None:
                    x = self._input(wfs_frame.data)
                    t2 = time.perf_counter()
                    t["preprocess"] = t2 - t1
                    estimate = self._checked(self.rec.estimate(x))
                    t3 = time.perf_counter()
                    t["estimate"] = t3 - t2
                    if closed:
                        self.controller.update(estimate)
                    t["control"] = time.perf_counter() - t3
                command = self.controller.command
                t4 = time.perf_counter()
                stage = "science"
                try:
                    science = bench.science_camera.grab(s.camera_timeout_s)
                    timeouts["science_camera"] = 0
                except DeviceTimeout as exc:
                    science = None
                    if self._timed_out(k, "science_camera", exc, timeouts, faults, result):
                        break
                t5 = time.perf_counter()
                t["science"] = t5 - t4
                strehl = peak_strehl(science.data, self.psf_reference) if science is not None else None
                if science is not None and closed and k - result.closed_at < INTEGRATION_FRAMES:
                    data = science.data.astype(np.float64)
                    result.integrated_science = (
                        data if result.integrated_science is None else result.integrated_science + data
                    )
                    result.integrated_frames += 1

                residual_nm = inner_nm = inner_turbulence_nm = fit_nm = None
                turb_model = residual_model = weight = None
                if self.truth is not None:
                    # What the cameras saw: the SLM state this frame's WFS exposure showed.
                    turb_model, turb_weight = self.truth.model.to_model(self.truth.turbulence)
                    inner_turbulence_nm = weighted_rms(turb_model, turb_weight * self._inner) * self.nm_per_rad
                    residual_model, weight = self.truth.residual_model()
                    residual_nm = weighted_rms(residual_model, weight) * self.nm_per_rad
                    inner_nm = weighted_rms(residual_model, weight * self._inner) * self.nm_per_rad
                    if closed and (k - result.closed_at) % FIT_EVERY == 0:
                        fit_nm = self.truth.model.fitting_residual_rad(self.truth.turbulence) * self.nm_per_rad
                        fitting_nm.append(fit_nm)
                    if not closed:
                        open_loop_rms.append(residual_nm)
                command_norm = float(np.linalg.norm(command))

                # Next SLM state: turbulence k+1 plus the new command.
                t6 = time.perf_counter()
                stage = "slm_write"
                applied_grid = self.modes.grid_phase(command)
                turb = self._turbulence_grid(k + 1)
                written = turb + applied_grid
                bench.slm.write(self.modes.to_slm(written))
                if self.truth is not None:
                    self.truth.slm_written(turb, applied_grid)
                t7 = time.perf_counter()
                t["slm_write"] = t7 - t6
                latency_ms = (t7 - t0) * 1e3

                telemetry = {
                    "frame": k,
                    "t_s": k / s.rate_hz,
                    "loop_closed": closed,
                    "state": "closed" if closed else "open",
                    "strehl": strehl,
                    "residual_rms_nm": residual_nm,
                    "residual_inner_rms_nm": inner_nm,
                    "fitting_residual_nm": fit_nm,
                    "timings_ms": {},
                    "latency_ms": latency_ms,
                    "dropped_frames": result.dropped_frames + bench.wfs_camera.stats.drops,
                    "command_norm_rad": command_norm,
                }
                stage = "record"
                if self.recorder is not None:
                    self._record(
                        k, wfs_frame, science, estimate, command, turb_model, residual_model, weight, telemetry, t
                    )
                t["record"] = time.perf_counter() - t7
                telemetry["timings_ms"] = {name: v * 1e3 for name, v in t.items()}

                result.frames_run = k + 1
                result.strehl.append(strehl)
                result.residual_nm.append(residual_nm)
                result.residual_inner_nm.append(inner_nm)
                result.latency_ms.append(latency_ms)
                result.frame_times_s.append(time.perf_counter())
                if self.on_frame is not None:
                    self.on_frame(k, telemetry)

                if not closed:
                    self.safety.open_frame(strehl)
                    why = ""
                else:
                    why = self.safety.closed_frame(
                        k - result.closed_at, strehl, inner_nm, inner_turbulence_nm, command_norm
                    )
                if why:
                    result.state, result.reason = "diverged", f"{why} at frame {k}"
                    self.controller.reset()
                    bench.slm.safe_state()
                    break
        except KeyboardInterrupt as exc:  # a Ctrl-C without StopSignals, or a second signal the loop did not see
            signum = getattr(exc, "signum", None)
            result.signal = signal.Signals(signum).name if signum else "SIGINT"
            result.state = "interrupted"
            result.reason = f"{result.signal} received; the loop stopped during frame {result.frames_run}"
        except DeviceError as exc:
            device = _STAGE_DEVICE.get(stage, "unknown device")
            kind = "disconnected" if isinstance(exc, DeviceDisconnected) else "error"
            faults.add(result.frames_run, device, kind, str(exc))
            result.state, result.reason = "fault", f"device fault at frame {result.frames_run}: {exc}"
        except EstimateError as exc:
            result.state, result.reason = "fault", f"estimator fault at frame {result.frames_run}: {exc}"
        finally:
            if self.stop is not None:
                self.stop.shutting_down()
            try:
                bench.slm.safe_state()
            except DeviceError as exc:
                # The bench's close() tries again; the fault is already the result.
                faults.add(result.frames_run, "slm", "flatten_failed", f"flattening the SLM failed: {exc}")
        faults.drops(result.frames_run)
        result.dropped_frames += bench.wfs_camera.stats.drops
        if open_loop_rms:
            result.open_loop_residual_nm = float(np.mean(open_loop_rms))
        if fitting_nm:
            result.fitting_residual_nm = float(np.mean(fitting_nm))
        result.open_loop_strehl = self.safety.open_loop_strehl
        return result

    def _timed_out(self, k, device, exc, timeouts, faults, result) -> bool:
        """Count a camera timeout; True when it ends the run (too many in a row, or "abort")."""
        timeouts[device] += 1
        faults.add(k, device, "timeout", str(exc))
        if self.s.on_camera_timeout == "abort" or timeouts[device] > self.s.max_consecutive_timeouts:
            what = "WFS" if device == "wfs_camera" else "science"
            result.state = "fault"
            result.reason = f"{what} camera timed out at frame {k} ({timeouts[device]} in a row): {exc}"
            return True
        return False

    def _checked(self, estimate) -> np.ndarray:
        estimate = np.asarray(estimate)
        if estimate.shape != (self.modes.n_modes,) or not np.all(np.isfinite(estimate)):
            what = f"shape {estimate.shape}" if estimate.shape != (self.modes.n_modes,) else "non-finite values"
            raise EstimateError(
                f"reconstructor {self.rec.name!r} returned {what}; expected "
                f"({self.modes.n_modes},) finite modes in rad rms"
            )
        return estimate.astype(np.float32, copy=False)

    def _record(self, k, wfs_frame, science, estimate, command, turb_model, residual_model, weight, telemetry, t):
        # One record for the frame's essential topics; the decimated SLM levels on their own,
        # so that back-pressure can drop them alone. What the plan skips is never copied.
        rec, now, frame_id, wants = self.recorder, time.time_ns(), str(k), self.record_plan.wants
        candidates = (
            ("/wfs/image", wfs_frame.data if wfs_frame is not None else None),
            ("/science/image", science.data if science is not None else None),
            ("/sim/truth/turbulence", turb_model),
            ("/sim/truth/residual", residual_model),
            ("/sim/truth/weight", weight),
        )
        images = [(topic, data, frame_id) for topic, data in candidates if data is not None and wants(topic, k)]
        modal = (("/loop/estimate", estimate), ("/loop/command", command))
        messages = [(topic, {"frame": k, "modes_rad": m}) for topic, m in modal if m is not None and wants(topic, k)]
        messages.append(("/loop/telemetry", {**telemetry, "timings_ms": {name: v * 1e3 for name, v in t.items()}}))
        rec.write_messages(now, images, messages)
        if wants("/slm/phase", k):
            levels = self.bench.slm.levels[self.bench.slm.pupil_slices]
            rec.write_image("/slm/phase", levels, now, frame_id)


_STAGE_DEVICE = {"grab": "wfs_camera", "science": "science_camera", "slm_write": "slm"}


class _FaultLog:
    """Appends faults to ``result.faults``; ``drops(k)`` turns the WFS camera's frame-id gaps
    since the last call into one "dropped" entry at frame ``k``."""

    def __init__(self, result: LoopResult, wfs_camera):
        self.result, self.camera, self._drops = result, wfs_camera, wfs_camera.stats.drops

    def add(self, frame: int, device: str, kind: str, detail: str) -> None:
        self.result.faults.append({"frame": frame, "device": device, "kind": kind, "detail": detail})

    def drops(self, frame: int) -> None:
        drops = self.camera.stats.drops
        if drops > self._drops:
            self.add(frame, "wfs_camera", "dropped", f"{drops - self._drops} device frame(s) skipped (frame id gap)")
            self._drops = drops


class _StuckFrames:
    """A WFS frame is stuck when its pixels equal the previous frame's although the SLM phase
    changed in each of the two writes before it: a camera that keeps delivering an old
    buffer. (With the phase unchanged, a noiseless twin repeats its image legitimately; two
    changes make it robust to a frame of SLM latency.) Rows are compared on a 1-in-8 sample,
    copied, since a driver may reuse its buffer."""

    ROWS = 8

    def __init__(self):
        self._rows: np.ndarray | None = None
        self._phases: list[np.ndarray] = []  # the last two SLM phases written before a grab

    def check(self, data: np.ndarray, phase_before_grab: np.ndarray) -> bool:
        rows = np.array(data[:: self.ROWS])
        self._phases = ([*self._phases, phase_before_grab])[-3:]
        changed = len(self._phases) == 3 and not (
            np.array_equal(self._phases[0], self._phases[1]) or np.array_equal(self._phases[1], self._phases[2])
        )
        repeated = self._rows is not None and np.array_equal(rows, self._rows)
        self._rows = rows
        return bool(changed and repeated)
