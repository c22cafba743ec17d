"""PNG plots of a calibration: registration overlay, singular values, interaction-matrix columns."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchctl.files import atomic_output


def write_calibration_plots(cal, folder: Path) -> list[Path]:
    """Three PNGs in ``folder``; returns their paths."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    reg = cal.registration

    fig = Figure(figsize=(6, 5.5), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    ax.imshow(cal.reference_camera, cmap="gray", origin="upper", interpolation="nearest")
    for x, y in reg.subpupil_centres_xy:
        ax.add_patch(Circle((x, y), reg.radius_px, fill=False, color="tab:red", lw=1))
        ax.plot([x], [y], "+", color="tab:red")
    cx, cy = reg.centre_xy
    half = reg.scale * reg.frame_px / 2
    ax.set_xlim(cx - 1.2 * half, cx + 1.2 * half)
    ax.set_ylim(cy + 1.2 * half, cy - 1.2 * half)
    ax.set_title(
        f"registration: centre ({cx:.2f}, {cy:.2f}) px, r = {reg.radius_px:.2f} px, rot {reg.rotation_deg:+.3f}°",
        fontsize=9,
    )
    paths.append(folder / "registration.png")
    with atomic_output(paths[-1], force=True, suffix=".png") as tmp:  # the command checked the destination
        fig.savefig(tmp)

    fig = Figure(figsize=(6, 4), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    s = cal.singular_values
    kept = cal.metadata["modes_kept"]
    ax.semilogy(np.arange(1, len(s) + 1), s / s[0], ".-", lw=0.8)
    ax.axvline(kept + 0.5, color="tab:red", lw=0.8, label=f"{kept} kept ({cal.metadata['method']})")
    ax.set_xlabel("index")
    ax.set_ylabel("singular value / largest")
    ax.set_title(f"interaction matrix singular values (condition {cal.metadata['condition_number']:.1f})", fontsize=9)
    ax.legend()
    paths.append(folder / "singular_values.png")
    with atomic_output(paths[-1], force=True, suffix=".png") as tmp:  # the command checked the destination
        fig.savefig(tmp)

    fig = Figure(figsize=(9, 5), dpi=100, layout="constrained")
    columns = [0, 1, 2, 3, 9, 20, 54, 208]
    for i, j in enumerate([c for c in columns if c < cal.interaction_matrix.shape[1]]):
        ax = fig.add_subplot(2, 4, i + 1)
        img = np.full(cal.valid_mask.shape, np.nan, np.float32)
        img[cal.valid_mask] = cal.interaction_matrix[:, j]
        lim = float(np.nanmax(np.abs(img))) or 1.0
        ax.imshow(img, cmap="RdBu_r", vmin=-lim, vmax=lim, origin="upper", interpolation="nearest")
        ax.set_title(f"Noll j = {j + 2}", fontsize=9)
        ax.set_axis_off()
    fig.suptitle("interaction matrix columns (normalised-frame signal per rad rms)", fontsize=10)
    paths.append(folder / "interaction_matrix.png")
    with atomic_output(paths[-1], force=True, suffix=".png") as tmp:  # the command checked the destination
        fig.savefig(tmp)
    return paths
