"""Replay summary of a session, recomputed from what was recorded (docs/recording-format.md).

Strehl ratios are recomputed from ``/science/image`` against the ``psf_reference.npy``
attachment, residuals from ``/sim/truth/residual``; telemetry supplies only what has no raw
record (loop rate from host log times, latency, dropped frames). One streaming pass.
"""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np

from benchctl.optics.psf import peak_strehl
from benchctl.optics.pupil import weighted_rms
from sessions import schemas
from sessions.reader import ImageMessage, SessionReader, SessionReadError

INTEGRATION_FRAMES = 200  # frames summed for strehl_integrated (the paper's integrated PSF)


def summarize(reader: SessionReader) -> dict[str, Any]:
    """The replay summary as a JSON-ready dict.

    Keys: ``frames`` (telemetry messages), ``closed_at`` (frame the loop really closed at: the
    end-state record's, else the first telemetry frame with the loop closed; None if it never
    closed),
    ``r0_m``, ``reconstructor``, ``gain`` (from metadata), ``strehl_mean_closed`` (mean
    per-frame SR over frames closed_at...last), ``strehl_integrated`` (SR of the science
    images summed over frames [closed_at, closed_at + 200)), ``residual_rms_nm_mean_closed``
    (mean over closed frames of the residual rms in nm; None without truth, i.e. on the real
    bench), ``loop_rate_hz``, ``latency_ms_p50``, ``latency_ms_p99``, ``dropped_frames``
    (the end state's, else the last telemetry value), ``truncated``, ``state``, ``reason`` and
    ``faults`` (device and kind -> count) from the end-state record (state "unknown" when the
    file has none: cut short), ``damage`` (the reader's report of damaged parts skipped, or
    None). Values with nothing to compute them from are None. An image's
    frame is its ``frame_id``.
    """
    # The loop closes at the planned frame if it gets there: images are taken from there on,
    # and kept only if the telemetry (or the end state) says the loop did close.
    planned = _metadata(reader, "close_frame")
    end = reader.end_state or {}
    closed_at = planned
    closed_seen = None
    frames, first_ns, last_ns = 0, 0, 0
    latencies_ms: list[float] = []
    dropped_frames = None
    reference: np.ndarray | None = None
    strehls: list[float] = []
    integrated: np.ndarray | None = None
    n_integrated = 0
    nm_per_rad = None
    residuals_nm: list[float] = []

    pending_residual: dict[int, np.ndarray] = {}
    topics = [schemas.LOOP_TELEMETRY, schemas.SCIENCE_IMAGE, schemas.TRUTH_RESIDUAL, schemas.TRUTH_WEIGHT]
    for message in reader.messages(topics):
        if not isinstance(message, ImageMessage):
            if frames == 0:
                first_ns = message.log_time_ns
            last_ns = message.log_time_ns
            frames += 1
            latencies_ms.append(message.data["latency_ms"])
            dropped_frames = message.data["dropped_frames"]
            if closed_seen is None and message.data.get("loop_closed"):
                closed_seen = message.data["frame"]
            continue
        frame = int(message.frame_id)
        if closed_at is None or frame < closed_at:
            continue
        if message.topic == schemas.SCIENCE_IMAGE:
            if reference is None:
                reference = _psf_reference(reader, message.array.shape)
            strehls.append(peak_strehl(message.array, reference))
            if frame < closed_at + INTEGRATION_FRAMES:
                if integrated is None:
                    integrated = np.zeros(message.array.shape, np.float64)
                integrated += message.array
                n_integrated += 1
        elif message.topic == schemas.TRUTH_RESIDUAL:
            pending_residual[frame] = message.array
        else:  # the weights follow the residual of their frame
            if nm_per_rad is None:
                nm_per_rad = _metadata(reader, "wavelength_m") / (2 * math.pi) * 1e9
            residual = pending_residual.pop(frame, None)
            if residual is not None:
                residuals_nm.append(weighted_rms(residual, message.array) * nm_per_rad)

    p50, p99 = np.percentile(latencies_ms, [50, 99]) if latencies_ms else (None, None)
    actually_closed = end.get("closed_at", closed_seen) if planned is not None else None
    if actually_closed is None:  # the run ended before the planned frame: nothing was closed-loop
        strehls, residuals_nm, integrated = [], [], None
    if "dropped_frames" in end:
        dropped_frames = end["dropped_frames"]
    return {
        "frames": frames,
        "closed_at": actually_closed,
        "r0_m": _metadata(reader, "r0_m"),
        "reconstructor": _metadata(reader, "reconstructor"),
        "gain": _metadata(reader, "gain"),
        "strehl_mean_closed": _mean(strehls),
        "strehl_integrated": (
            peak_strehl(integrated, reference, n_integrated)
            if integrated is not None and reference is not None
            else None
        ),
        "residual_rms_nm_mean_closed": _mean(residuals_nm),
        "loop_rate_hz": (frames - 1) / ((last_ns - first_ns) * 1e-9) if last_ns > first_ns else None,
        "latency_ms_p50": _float(p50),
        "latency_ms_p99": _float(p99),
        "dropped_frames": dropped_frames,
        "truncated": reader.truncated,
        "state": end.get("state", "unknown"),
        "reason": end.get("reason", "the recording has no end state: it was cut short (crash, kill, power loss)"),
        "faults": end.get("fault_counts", {}),
        "damage": reader.damage_report(),
    }


def _metadata(reader: SessionReader, key: str) -> Any:
    if key not in reader.metadata:
        raise SessionReadError(f"{reader.path}: session metadata has no {key!r}; it was recorded without it")
    return reader.metadata[key]


def _psf_reference(reader: SessionReader, shape: tuple[int, ...]) -> np.ndarray:
    data = reader.attachments.get(schemas.PSF_REFERENCE)
    if data is None:
        raise SessionReadError(f"{reader.path}: no {schemas.PSF_REFERENCE} attachment; Strehl cannot be recomputed")
    reference = np.load(io.BytesIO(data), allow_pickle=False)
    if reference.shape != shape:
        raise SessionReadError(
            f"{reader.path}: {schemas.PSF_REFERENCE} is {reference.shape} but "
            f"{schemas.SCIENCE_IMAGE} frames are {shape}; they must share one pixel grid"
        )
    return reference


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def _float(value: Any) -> float | None:
    return None if value is None else float(value)
