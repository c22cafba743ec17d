"""The paper's Table 1 on our held-out set: networks and the linear reconstructor at 0/3/5/12 λ/D.

For each estimator: parameters, batch-1 latency on this machine (median of repeated calls),
and the per-mode residual error (nm, mean ± std) overall and per D/r0 bin, noiseless and at
each requested SNR. Noise is drawn once per SNR with a fixed seed, so every estimator sees
the same noisy frames (the linear reconstructors at other modulations see the same phases
through their own optics, with noise drawn at the same SNR).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from benchctl.networks.optics_spec import OpticsSpec
from benchctl.optics.pupil import INNER_PUPIL_FRACTION, inner_pupil
from benchctl.optics.units import nm_per_rad
from benchctl.training.heldout import (
    D_OVER_R0_BINS,
    binned,
    linear_model_reconstructor,
    noisy,
    per_mode_error_nm,
    phases_of_dataset,
    with_modulation,
)

NOISE_SEED = 7


def pupil_error_map(error: np.ndarray, basis, wavelength_m: float) -> np.ndarray:
    """rms over samples of the wavefront error, per pupil pixel (n, n) in nm (NaN outside the
    pupil), from modal errors ``error`` (samples, n_modes; rad rms at ``wavelength_m``) on
    ``basis`` (``optics.zernike.ZernikeBasis``): diag(Bᵀ C B) for the error covariance C,
    without building one phase per sample."""
    covariance = error.T @ error / len(error)
    modes = basis.matrix  # (n_valid, n_modes)
    mean_square = np.einsum("pi,ij,pj->p", modes, covariance, modes)
    out = np.full(basis.pupil.shape, np.nan)
    out[basis.pupil] = np.sqrt(mean_square) * nm_per_rad(wavelength_m)
    return out


def border_and_inner_nm(error_map: np.ndarray) -> tuple[float, float]:
    """rms (nm) of a ``pupil_error_map`` over the border (the pupil outside the summary's inner
    pupil, ``optics.pupil.inner_pupil``) and over the inner pupil."""
    inside, inner = np.isfinite(error_map), inner_pupil(error_map.shape[0])
    rms = [float(np.sqrt(np.mean(error_map[m] ** 2))) for m in (inside & ~inner, inside & inner)]
    return rms[0], rms[1]


def evaluate(
    meta: dict,
    frames: np.ndarray,
    labels: np.ndarray,
    r0_m: np.ndarray,
    models: dict[str, Path],
    modulations=(0.0, 3.0, 5.0, 12.0),
    snrs=(None, 7.0, 1.41, 0.7),
    batch: int = 64,
    log=print,
    symmetries=(1,),
) -> tuple[dict, dict[str, np.ndarray]]:
    """Table 1 as a dict: ``rows`` (one per estimator) with errors per SNR label and D/r0 bin
    and where in the pupil the noiseless error falls (``pupil_error``: border and inner rms,
    nm); and each estimator's ``pupil_error_map`` by name. Each network is a row for each
    symmetry average in ``symmetries`` (``benchctl.networks.symmetry``; 1: the network alone)."""
    from benchctl.networks.gcvit import parameter_count
    from benchctl.networks.inference import NetworkEstimator, averaged_network, load_network
    from benchctl.optics.signals import network_frame, normalized_frame
    from benchctl.optics.zernike import zernike_basis

    spec = OpticsSpec(**meta["optics"])
    basis = zernike_basis(spec.grid_px, j_max=labels.shape[1] + 1)
    maps: dict[str, np.ndarray] = {}

    def where_in_pupil(name: str, estimate: np.ndarray) -> dict:
        maps[name] = pupil_error_map(estimate - labels, basis, wavelength)
        border, inner = border_and_inner_nm(maps[name])
        return {"border_nm": border, "inner_nm": inner, "border_over_inner": border / inner}

    wavelength = spec.wavelength_m
    d_r0 = spec.diameter_m / r0_m
    rows = []
    open_loop = per_mode_error_nm(np.zeros_like(labels), labels, wavelength)
    rows.append(
        {
            "estimator": "zero (open loop)",
            "parameters": 0,
            "latency_ms": 0.0,
            "errors": {_label(s): binned(open_loop, d_r0) for s in snrs},
            "pupil_error": where_in_pupil("zero (open loop)", np.zeros_like(labels)),
        }
    )
    reference = frames_reference(spec) if models else None
    runs = [(name, path, k) for name, path in models.items() for k in symmetries]
    for model_name, path, k in runs:
        name = model_name if k == 1 else f"{model_name}, {k} symmetries"
        net, net_meta = load_network(path)
        if net_meta.get("optics_hash") != spec.optics_hash():
            raise ValueError(
                f"{path}: trained for optics {net_meta.get('optics_hash')}, the dataset is "
                f"{spec.optics_hash()}; evaluate it on a dataset of its own optics"
            )
        averaged = averaged_network(net, net_meta, k)
        errors, pupil_error = {}, {}
        for snr in snrs:
            x = network_frame(noisy(frames, snr, NOISE_SEED), reference)
            est = _batched(averaged, x, net_meta["input"], batch)
            errors[_label(snr)] = binned(per_mode_error_nm(est, labels, wavelength), d_r0)
            if snr is None:
                pupil_error = where_in_pupil(name, est)
        estimator = NetworkEstimator(averaged, net_meta)
        rows.append(
            {
                "estimator": name,
                "symmetry_average": k,
                "parameters": parameter_count(net.backbone),
                "latency_ms": _latency_ms(lambda e=estimator, f=x[0]: e.estimate(f)),
                "errors": errors,
                "pupil_error": pupil_error,
                "samples_seen": net_meta.get("samples_seen"),
                "stages_run": net_meta.get("stages_run"),
            }
        )
        log(f"{name}: {errors[_label(None)]['all'][0]:.1f} nm noiseless")
    for m in modulations:
        mspec = with_modulation(spec, m)
        matrix, valid, reference = linear_model_reconstructor(mspec)
        mframes = frames if m == spec.modulation_lambda_over_d else phases_of_dataset(meta, mspec, len(labels))
        errors, pupil_error = {}, {}
        for snr in snrs:
            signals = normalized_frame(noisy(mframes, snr, NOISE_SEED), reference, valid)
            errors[_label(snr)] = binned(per_mode_error_nm(signals @ matrix.T, labels, wavelength), d_r0)
            if snr is None:
                pupil_error = where_in_pupil(f"linear {m:g} λ/D", signals @ matrix.T)
        sig0 = signals[0]
        rows.append(
            {
                "estimator": f"linear {m:g} λ/D",
                "parameters": int(matrix.size),
                "latency_ms": _latency_ms(lambda m=matrix, v=sig0: m @ v),
                "errors": errors,
                "pupil_error": pupil_error,
            }
        )
        log(f"linear {m:g} λ/D: {errors[_label(None)]['all'][0]:.1f} nm noiseless")
    return {
        "samples": len(labels),
        "optics": meta["optics"],
        "optics_hash": spec.optics_hash(),
        "bins": [f"{lo:g}-{hi:g}" for lo, hi in D_OVER_R0_BINS],
        "snrs": [_label(s) for s in snrs],
        "rows": rows,
    }, maps


def frames_reference(spec: OpticsSpec) -> np.ndarray:
    from benchctl.optics.presets import get_preset
    from benchctl.training.generator import WFSDataGenerator

    return WFSDataGenerator(spec, get_preset(spec.preset).network_input_px).reference.numpy()


def _batched(net, x: np.ndarray, input_meta: dict, batch: int) -> np.ndarray:
    import torch
    from torch.nn import functional as F

    pad = (input_meta["input_px"] - input_meta["frame_px"]) // 2
    out = []
    with torch.inference_mode():
        for i in range(0, len(x), batch):
            t = F.pad(torch.as_tensor(x[i : i + batch]), (pad,) * 4)[:, None]
            out.append(net(t).float().numpy())
    return np.concatenate(out)


def _latency_ms(call, repeats: int = 30) -> float:
    for _ in range(3):
        call()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        call()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def _label(snr) -> str:
    return "noiseless" if snr is None else f"SNR {snr:g}"


def markdown(table: dict) -> str:
    """Table 1 as Markdown: one row per estimator, errors mean ± std in nm."""
    lines = []
    for snr in table["snrs"]:
        lines.append(
            f"\n**{snr}** — per-mode residual error, nm (mean ± std) over {table['samples']} held-out samples\n"
        )
        lines.append(
            "| estimator | parameters | batch-1 latency | all D/r0 | "
            + " | ".join(f"D/r0 {b}" for b in table["bins"])
            + " |"
        )
        lines.append("|---|---|---|---|" + "---|" * len(table["bins"]))
        for row in table["rows"]:
            e = row["errors"][snr]
            cells = [f"{e[k][0]:.1f} ± {e[k][1]:.1f}" if k in e else "–" for k in ["all", *table["bins"]]]
            lines.append(
                f"| {row['estimator']} | {_count(row['parameters'])} | {row['latency_ms']:.2f} ms | "
                + " | ".join(cells)
                + " |"
            )
    # No rows, or a table written before the pupil errors were measured: no pupil section.
    if not table["rows"] or not all("pupil_error" in row for row in table["rows"]):
        return "\n".join(lines).lstrip() + "\n"
    lines.append("\n**Where the noiseless error falls** — rms over samples and pupil pixels, nm\n")
    lines.append(f"| estimator | border (r > {INNER_PUPIL_FRACTION:g} R) | inner | border / inner |")
    lines.append("|---|---|---|---|")
    for row in table["rows"]:
        p = row["pupil_error"]
        lines.append(
            f"| {row['estimator']} | {p['border_nm']:.1f} | {p['inner_nm']:.1f} | {p['border_over_inner']:.2f} |"
        )
    return "\n".join(lines).lstrip() + "\n"


def _count(n: int) -> str:
    return f"{n / 1e6:.2f} M" if n >= 1e5 else str(n)


def plot(table: dict, png: Path) -> None:
    """Per-mode error against D/r0 (the paper's figure), one panel per SNR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    centres = [np.sqrt(lo * hi) for lo, hi in D_OVER_R0_BINS]
    fig, axes = plt.subplots(1, len(table["snrs"]), figsize=(4.2 * len(table["snrs"]), 4), sharey=True, squeeze=False)
    for ax, snr in zip(axes[0], table["snrs"], strict=False):
        for row in table["rows"]:
            e = row["errors"][snr]
            mean = [e.get(b, [np.nan])[0] for b in table["bins"]]
            std = [e.get(b, [np.nan, np.nan])[1] for b in table["bins"]]
            style = "k--" if row["parameters"] == 0 else "o-"
            ax.errorbar(centres, mean, yerr=std, fmt=style, capsize=3, label=row["estimator"])
        ax.set(xscale="log", yscale="log", xlabel="D/r0 (bin centre)", title=snr)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("per-mode residual error (nm)")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def plot_error_maps(maps: dict[str, np.ndarray], png: Path) -> None:
    """The per-pixel rms of each estimator's noiseless error (``evaluate``'s ``maps``), one
    panel each on a common colour scale, the border circle r = 0.9 R drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in maps if not n.startswith("zero")]
    top = max(float(np.nanmax(maps[n])) for n in names)
    fig, axes = plt.subplots(1, len(names), figsize=(3.3 * len(names), 3.3), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        image = ax.imshow(maps[name], origin="lower", vmin=0, vmax=top, cmap="magma")
        n = maps[name].shape[0]
        border = plt.Circle(((n - 1) / 2, (n - 1) / 2), INNER_PUPIL_FRACTION * n / 2, fill=False, color="c", lw=0.8)
        ax.add_patch(border)
        ax.set(title=name, xticks=[], yticks=[])
    fig.colorbar(image, ax=axes[0].tolist(), label="wavefront error rms (nm), noiseless", shrink=0.85)
    fig.savefig(png, dpi=100)
    plt.close(fig)


def write(table: dict, maps: dict[str, np.ndarray], out: Path) -> dict[str, Path]:
    """evaluation.json, .md, .png and error_maps.png in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": out / "evaluation.json",
        "markdown": out / "evaluation.md",
        "png": out / "evaluation.png",
        "maps": out / "error_maps.png",
    }
    paths["json"].write_text(json.dumps(table, indent=1, allow_nan=False))
    paths["markdown"].write_text(markdown(table))
    plot(table, paths["png"])
    plot_error_maps(maps, paths["maps"])
    return paths
