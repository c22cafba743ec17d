"""Replay summary of a session, reduced from its recorded series (``sessions.series``;
docs/recording-format.md): the numbers the plots draw are the numbers the summary averages.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sessions.reader import SessionReader, SessionReadError
from sessions.series import SessionSeries, read_series, strehl_integrated


def summarize(reader: SessionReader) -> dict[str, Any]:
    """The replay summary as a JSON-ready dict, reduced from ``read_series(reader)``.

    Keys: ``frames`` (telemetry messages), ``closed_at`` (frame the loop closed, or None),
    ``r0_m``, ``reconstructor``, ``gain`` (from metadata), ``strehl_mean_open`` (mean per-frame
    SR before closed_at; all frames of a run that never closed), ``strehl_mean_closed`` (mean
    per-frame SR over frames closed_at...last), ``strehl_integrated`` (SR of the science
    images summed over frames [closed_at, closed_at + 200)), ``residual_rms_nm_mean_closed``
    and ``residual_inner_rms_nm_mean_closed`` (mean over closed frames of the residual rms in
    nm over the full and the inner pupil; None without truth, i.e. on the real bench),
    ``open_loop_residual_nm`` (the same, full pupil, before closed_at), ``loop_rate_hz``
    (from host log times), ``latency_ms_p50``, ``latency_ms_p99``, ``dropped_frames`` (the
    end state's, else the last telemetry value), ``truncated``, ``state``, ``reason`` and
    ``faults`` (device and kind -> count) from the end-state record (state "unknown" when the
    file has none: cut short), ``fitting_residual_nm`` (the end state's: the 209-mode fitting
    residual of the first frame's turbulence), ``damage`` (the reader's report of damaged parts
    skipped, or None). ``closed_at`` is the frame the loop really closed at (the end state's,
    else the first telemetry frame with the loop closed). Values with nothing to compute them
    from are None.
    """
    return summary_of(read_series(reader), reader)


def summary_of(series: SessionSeries, reader: SessionReader) -> dict[str, Any]:
    """``summarize``'s dict from a session's already-read series."""
    closed_sr = series.in_closed_loop(series.strehl_frames)
    closed_res = series.in_closed_loop(series.residual_frames)
    frames = series.frames.size
    duration_s = float(series.log_time_s[-1]) if frames > 1 else 0.0
    p50, p99 = np.percentile(series.latency_ms, [50, 99]) if frames else (None, None)
    end = reader.end_state or {}
    return {
        "frames": frames,
        "closed_at": series.closed_at,
        "r0_m": _metadata(reader, "r0_m"),
        "reconstructor": _metadata(reader, "reconstructor"),
        "symmetry_average": reader.metadata.get("symmetry_average"),  # absent before the setting existed
        "gain": _metadata(reader, "gain"),
        "strehl_mean_open": _mean(series.strehl[~closed_sr]),
        "strehl_mean_closed": _mean(series.strehl[closed_sr]),
        "strehl_integrated": strehl_integrated(series),
        "residual_rms_nm_mean_closed": _mean(series.residual_full_nm[closed_res]),
        "residual_inner_rms_nm_mean_closed": (
            _mean(series.residual_inner_nm[closed_res]) if series.residual_inner_nm.size else None
        ),
        "open_loop_residual_nm": _mean(series.residual_full_nm[~closed_res]),
        "loop_rate_hz": (frames - 1) / duration_s if duration_s > 0 else None,
        "latency_ms_p50": _float(p50),
        "latency_ms_p99": _float(p99),
        "dropped_frames": end.get("dropped_frames", series.dropped_frames),
        "truncated": reader.truncated,
        "fitting_residual_nm": end.get("fitting_residual_nm"),
        "state": end.get("state", "unknown"),
        "reason": end.get("reason", "the recording has no end state: it was cut short (crash, kill, power loss)"),
        "faults": end.get("fault_counts", {}),
        "estimator_backend": end.get("estimator_backend"),
        "damage": reader.damage_report(),
    }


def _metadata(reader: SessionReader, key: str) -> Any:
    if key not in reader.metadata:
        raise SessionReadError(f"{reader.path}: session metadata has no {key!r}; it was recorded without it")
    return reader.metadata[key]


def _mean(values: np.ndarray) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _float(value: Any) -> float | None:
    return None if value is None else float(value)
