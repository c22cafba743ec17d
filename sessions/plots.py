"""The figures of a session, drawn from its series (``sessions.series``) and nothing else.

``write_session_plots`` draws the four figures of one session (Strehl and residual against
frame, integrated PSF with its profile, modal residual variance, stage timings) and saves
the series they were drawn from as ``series.npz`` beside them, so two sets of figures can be
checked for coming from the same numbers. ``plot_strehl_overlay`` draws several sessions'
Strehl curves on one axis. Figures use matplotlib's Agg canvas through
``matplotlib.figure.Figure`` (no pyplot, no global state); matplotlib is imported only here,
when a figure is drawn.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from benchctl.optics.pupil import INNER_PUPIL_FRACTION
from sessions.series import INTEGRATION_FRAMES, SETTLE_FRAMES, SessionSeries, horizontal_profiles

STREHL_RESIDUAL = "strehl_residual.png"
INTEGRATED_PSF = "integrated_psf.png"
MODAL_VARIANCE = "modal_variance.png"
TIMINGS = "stage_timings.png"
SERIES = "series.npz"


def plots_dir_for(recording: Path) -> Path:
    """Where ``close-loop`` puts a recording's figures: ``<name>.plots/`` beside ``<name>.mcap``."""
    return recording.with_name(recording.stem + ".plots")


def title_of(metadata: dict, recording: Path) -> str:
    """A one-line figure title: the recording's name and what the run was."""
    r0, gain = metadata.get("r0_m"), metadata.get("gain")
    what = [
        f"r0 = {r0 * 100:g} cm" if isinstance(r0, (int, float)) else None,
        metadata.get("reconstructor"),
        f"gain {gain:g}" if isinstance(gain, (int, float)) else None,
    ]
    return f"{recording.name}: " + ", ".join(w for w in what if w)


def write_session_plots(series: SessionSeries, directory: Path, title: str = "") -> list[Path]:
    """Draw the session's figures into ``directory`` (created); the paths written, the saved
    series last. A figure with nothing to draw (no science images, no closed loop, no truth)
    is left out."""
    directory.mkdir(parents=True, exist_ok=True)
    written = [plot_strehl_residual(series, directory / STREHL_RESIDUAL, title)]
    for path in (
        plot_integrated_psf(series, directory / INTEGRATED_PSF, title),
        plot_modal_variance(series, directory / MODAL_VARIANCE, title),
        plot_timings(series, directory / TIMINGS, title),
    ):
        if path is not None:
            written.append(path)
    np.savez_compressed(directory / SERIES, **series.arrays())
    written.append(directory / SERIES)
    return written


def _figure(*args, **kwargs):
    from matplotlib.figure import Figure

    return Figure(*args, layout="constrained", dpi=100, **kwargs)


def _mark_close(ax, closed_at: int | None) -> None:
    if closed_at is not None:
        ax.axvline(closed_at, color="0.3", ls="--", lw=1, label=f"loop closed (frame {closed_at})")


def plot_strehl_residual(series: SessionSeries, path: Path, title: str = "") -> Path:
    """Strehl ratio (top) and residual rms over the full and inner pupil (bottom) against frame."""
    fig = _figure(figsize=(7.5, 5.6))
    top, bottom = fig.subplots(2, 1, sharex=True)
    if series.strehl.size:
        top.plot(
            series.strehl_frames,
            series.strehl,
            ".-",
            ms=2,
            lw=0.8,
            color="C0",
            label=f"per frame (from {series.source})",
        )
    _mark_close(top, series.closed_at)
    top.set_ylabel("Strehl ratio")
    top.set_ylim(bottom=0)
    top.grid(alpha=0.3)
    top.legend(loc="upper left", fontsize=8)
    if series.residual_frames.size:
        bottom.plot(series.residual_frames, series.residual_full_nm, lw=0.9, color="C3", label="full pupil")
        if series.residual_inner_nm.size == series.residual_frames.size:
            bottom.plot(
                series.residual_frames,
                series.residual_inner_nm,
                lw=0.9,
                color="C2",
                label=f"inner pupil (r < {INNER_PUPIL_FRACTION:g} R)",
            )
        bottom.set_yscale("log")
    else:
        bottom.text(
            0.5,
            0.5,
            "no residual recorded (real bench: the true wavefront is unknown)",
            transform=bottom.transAxes,
            ha="center",
            va="center",
            fontsize=9,
            color="0.4",
        )
    _mark_close(bottom, series.closed_at)
    bottom.set_ylabel("residual wavefront rms (nm)")
    bottom.set_xlabel("frame")
    bottom.grid(alpha=0.3, which="both")
    bottom.legend(loc="upper right", fontsize=8)
    fig.suptitle(title or "Strehl ratio and residual against frame", fontsize=10)
    fig.savefig(path)
    return path


def plot_integrated_psf(series: SessionSeries, path: Path, title: str = "") -> Path | None:
    """The integrated closed-loop PSF (log scale, reference-peak units) and its horizontal
    profile through the peak against the diffraction-limited one."""
    profiles = horizontal_profiles(series)
    if profiles is None:
        return None
    x, row, ref_row = profiles
    psf = series.integrated_psf
    unit = "λ/D" if series.px_per_lambda_over_d else "px"
    ref_row_i, ref_col_i = np.unravel_index(np.argmax(series.reference_psf), psf.shape)
    scale = series.px_per_lambda_over_d or 1.0
    extent = (
        (-0.5 - ref_col_i) / scale,
        (psf.shape[1] - 0.5 - ref_col_i) / scale,
        (-0.5 - ref_row_i) / scale,
        (psf.shape[0] - 0.5 - ref_row_i) / scale,
    )
    floor = 1e-4
    fig = _figure(figsize=(10.5, 4.4))
    left, right = fig.subplots(1, 2, width_ratios=[1, 1.25])
    image = left.imshow(
        np.log10(np.maximum(psf, floor)),
        origin="lower",
        extent=extent,
        cmap="inferno",
        vmin=np.log10(floor),
        vmax=0,
        interpolation="nearest",
    )
    fig.colorbar(image, ax=left, label="log10 intensity / diffraction-limited peak")
    left.set_xlabel(f"x ({unit})")
    left.set_ylabel(f"y ({unit})")
    last = series.closed_at + series.integrated_frames - 1
    left.set_title(f"integrated PSF, frames {series.closed_at}-{last} ({series.integrated_frames} frames)", fontsize=9)
    right.semilogy(x, np.maximum(ref_row, floor / 10), color="0.4", lw=1, label="diffraction-limited")
    right.semilogy(
        x, np.maximum(row, floor / 10), color="C1", lw=1.2, label=f"closed loop, SR = {float(psf.max()):.3f}"
    )
    right.set_ylim(floor / 10, 1.5)
    right.set_xlabel(f"x ({unit}), row through the peak")
    right.set_ylabel("intensity / diffraction-limited peak")
    right.grid(alpha=0.3, which="both")
    right.legend(fontsize=8)
    fig.suptitle(title or f"integrated closed-loop PSF (window of {INTEGRATION_FRAMES} frames)", fontsize=10)
    fig.savefig(path)
    return path


def plot_modal_variance(series: SessionSeries, path: Path, title: str = "") -> Path | None:
    """Closed-loop residual variance per Noll mode: the true residual's (simulation) and the
    reconstructor's estimate's."""
    true_var, estimate_var = series.modal_variance_true_nm2, series.modal_variance_estimate_nm2
    if true_var is None and estimate_var is None:
        return None
    fig = _figure(figsize=(7.5, 4.4))
    ax = fig.add_subplot()
    if true_var is not None:
        ax.loglog(
            series.noll_j[: true_var.size],
            np.maximum(true_var, 1e-6),
            ".-",
            ms=3,
            lw=0.8,
            color="C3",
            label="true residual (simulation)",
        )
    if estimate_var is not None:
        ax.loglog(
            series.noll_j[: estimate_var.size],
            np.maximum(estimate_var, 1e-6),
            ".-",
            ms=3,
            lw=0.8,
            color="C0",
            label="reconstructor estimate (as the sensor sees it)",
        )
    ax.set_xlabel("Noll mode index j")
    first = series.closed_at + SETTLE_FRAMES if series.closed_at is not None else None
    ax.set_ylabel(f"mean square coefficient, frames {first}+ (nm²)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(title or "modal residual variance over the settled closed-loop frames", fontsize=10)
    fig.savefig(path)
    return path


def plot_timings(series: SessionSeries, path: Path, title: str = "") -> Path | None:
    """Histogram of each loop stage's time and of the frame latency, ms (log axis)."""
    stages = {name: values[np.isfinite(values) & (values > 0)] for name, values in series.timings_ms.items()}
    stages = {name: values for name, values in stages.items() if values.size}
    if not stages:
        return None
    latency = series.latency_ms[series.latency_ms > 0]
    everything = np.concatenate([*stages.values(), latency])
    bins = np.logspace(np.log10(everything.min()), np.log10(everything.max()), 60)
    fig = _figure(figsize=(9.5, 4.4))
    ax = fig.add_subplot()
    for i, (name, values) in enumerate(stages.items()):
        ax.hist(
            values,
            bins=bins,
            histtype="step",
            lw=1.1,
            color=f"C{i % 10}",
            label=f"{name} (p50 {np.median(values):.3g} ms)",
        )
    if latency.size:
        ax.hist(
            latency,
            bins=bins,
            histtype="stepfilled",
            alpha=0.2,
            color="k",
            label=f"latency, WFS grab to SLM write (p50 {np.median(latency):.3g} ms)",
        )
    ax.set_xscale("log")
    ax.set_xlabel("time per frame (ms)")
    ax.set_ylabel("frames")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title(title or f"loop stage timings ({series.frames.size} frames)", fontsize=10)
    fig.savefig(path)
    return path


def plot_strehl_overlay(runs: Sequence[tuple[str, SessionSeries]], path: Path) -> Path:
    """The Strehl curves of several sessions on one axis, each with its loop-close marker."""
    fig = _figure(figsize=(8.5, 4.8))
    ax = fig.add_subplot()
    for i, (label, series) in enumerate(runs):
        colour = f"C{i % 10}"
        ax.plot(series.strehl_frames, series.strehl, lw=0.9, color=colour, label=label)
        if series.closed_at is not None:
            ax.axvline(series.closed_at, color=colour, ls=":", lw=0.8)
    ax.set_xlabel("frame (dotted: loop closed)")
    ax.set_ylabel("Strehl ratio (max PSF / max diffraction-limited)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Strehl ratio against frame", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path
