"""Small figure helpers: one image with a colour bar to one PNG.

Figures are drawn on matplotlib's Agg canvas through ``matplotlib.figure.Figure`` (no
pyplot, so no global backend or window state); matplotlib is imported only when a figure
is drawn.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchctl.files import atomic_output


def save_image(
    path: Path,
    image: np.ndarray,
    title: str,
    colorbar_label: str,
    *,
    cmap: str = "viridis",
    log_floor: float | None = None,
    extent: tuple[float, float, float, float] | None = None,
    axis_label: str | None = None,
    symmetric: bool = False,
) -> Path:
    """Write ``image`` (H, W) as a PNG at ``path`` and return ``path``.

    NaN pixels (outside a pupil) are drawn white. ``log_floor``: show log10 of the image,
    values below the floor clipped to it (for PSFs, whose wings span decades).
    ``symmetric``: colour range centred on zero (for phases). ``extent`` (left, right,
    bottom, top) in ``axis_label`` units; pixels otherwise.
    """
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    data = np.asarray(image, np.float64)
    kwargs = {}
    if log_floor is not None:
        data = np.log10(np.maximum(data, log_floor))
        colorbar_label = f"log10 {colorbar_label}"
    if symmetric:
        limit = float(np.nanmax(np.abs(data))) or 1.0
        kwargs.update(vmin=-limit, vmax=limit)
    fig = Figure(figsize=(5.2, 4.4), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    colours = ax.imshow(
        np.ma.masked_invalid(data),
        cmap=colormaps[cmap].with_extremes(bad="white"),
        origin="lower",
        extent=extent,
        interpolation="nearest",
        **kwargs,
    )
    fig.colorbar(colours, ax=ax, label=colorbar_label)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(axis_label or "px")
    ax.set_ylabel(axis_label or "px")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path, force=True, suffix=".png") as tmp:  # the command checked the destination
        fig.savefig(tmp)
    return path
