"""One table of several sessions' summaries: what ``benchctl sessions list`` and ``sessions
compare`` print, as Markdown or JSON.

A row holds what tells runs apart (r0, reconstructor, modulation, gain, SNR) and what they
reached (Strehl open, closed and integrated, closed-loop residual over the full and inner
pupil, loop rate, end state), taken from ``sessions.summary`` and the session metadata.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

# (key, Markdown header, format of a number)
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("session", "session", "{}"),
    ("r0_cm", "r0 (cm)", "{:.3g}"),
    ("reconstructor", "reconstructor", "{}"),
    ("modulation_lambda_over_d", "modulation (λ/D)", "{:g}"),
    ("gain", "gain", "{:g}"),
    ("snr", "SNR", "{:.3g}"),
    ("strehl_open", "SR open", "{:.3f}"),
    ("strehl_closed", "SR closed", "{:.3f}"),
    ("strehl_integrated", "SR integrated", "{:.3f}"),
    ("residual_nm", "residual (nm)", "{:.1f}"),
    ("residual_inner_nm", "inner residual (nm)", "{:.1f}"),
    ("loop_rate_hz", "rate (Hz)", "{:.0f}"),
    ("state", "end state", "{}"),
)


def row_of(name: str, summary: dict[str, Any], metadata: dict[str, Any]) -> dict[str, Any]:
    """The table row of one session from its summary and its ``benchctl.session`` metadata."""
    r0 = summary.get("r0_m")
    simulation = (metadata.get("config") or {}).get("simulation") or {}
    return {
        "session": name,
        "r0_cm": r0 * 100 if isinstance(r0, (int, float)) else None,
        "reconstructor": summary.get("reconstructor"),
        "modulation_lambda_over_d": simulation.get("modulation_lambda_over_d"),
        "gain": summary.get("gain"),
        "snr": metadata.get("snr"),
        "strehl_open": summary.get("strehl_mean_open"),
        "strehl_closed": summary.get("strehl_mean_closed"),
        "strehl_integrated": summary.get("strehl_integrated"),
        "residual_nm": summary.get("residual_rms_nm_mean_closed"),
        "residual_inner_nm": summary.get("residual_inner_rms_nm_mean_closed"),
        "loop_rate_hz": summary.get("loop_rate_hz"),
        "state": summary.get("state"),
    }


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as a GitHub-flavoured Markdown table; missing values as "–"."""
    lines = ["| " + " | ".join(header for _, header, _ in COLUMNS) + " |", "|" + "|".join("---" for _ in COLUMNS) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row.get(key), fmt) for key, _, fmt in COLUMNS) + " |")
    return "\n".join(lines)


def _cell(value: Any, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return str(value).replace("|", "\\|")
    return fmt.format(value)
