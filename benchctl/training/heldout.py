"""The held-out set: fixed, seeded samples in shards, and its evaluation (the paper's Table 1).

A shard ``shard-NNNN.npz`` holds ``frames`` (n, F, F) float32 noiseless model-grid frames,
``labels`` (n, n_modes) rad rms and ``r0_m`` (n,) at 550 nm, written atomically (no pickles:
read back with ``allow_pickle=False``); ``dataset.json`` holds the optics, its hash, the seed
and the shard size. Shard k is the generator's batch (seed, stage ``HELDOUT_STAGE``, step k)
without misregistration, so it is reproducible anywhere, never overlaps a training batch
(those use stages 0-3), and the same phases can be pushed through other optics (the linear
reconstructor at modulation 3, 5, 12 λ/D sees exactly the network's test phases).
"""

from __future__ import annotations

import json
import math
import os
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchctl.networks.optics_spec import OpticsSpec
from benchctl.optics.units import nm_per_rad
from benchctl.training.generator import WFSDataGenerator, add_photon_noise, batch_seed

HELDOUT_STAGE = 1_000
HELDOUT_SEED = 20240101
D_OVER_R0_BINS = ((7.5, 15.0), (15.0, 30.0), (30.0, 75.0), (75.0, 150.0))


def write_dataset(
    out: Path, spec: OpticsSpec, samples: int, shard_size: int = 500, seed: int = HELDOUT_SEED, progress=None, log=print
) -> Path:
    """Write (or complete) a held-out set in ``out``; shards already there are kept."""
    out = Path(out)
    meta = {
        "format": "benchctl-dataset/1",
        "optics": spec.to_dict(),
        "optics_hash": spec.optics_hash(),
        "seed": seed,
        "stage": HELDOUT_STAGE,
        "shard_size": shard_size,
        "samples": samples,
        "r0_range_m": [0.01, 0.20],
        "noise": "none (added at evaluation)",
        "misregistration": False,
    }
    path = out / "dataset.json"
    if path.exists():
        old = json.loads(path.read_text())
        if {k: v for k, v in old.items() if k != "samples"} != {k: v for k, v in meta.items() if k != "samples"}:
            raise ValueError(f"{out}: holds a dataset made with other settings; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write(path, json.dumps(meta, indent=1).encode())
    generator = WFSDataGenerator(spec, _input_px(spec))
    n_shards = math.ceil(samples / shard_size)
    bar = progress(n_shards) if progress else None
    for k in range(n_shards):
        shard = out / f"shard-{k:04d}.npz"
        if not shard.exists():
            frames, labels, r0 = _shard(generator, seed, k, min(shard_size, samples - k * shard_size))
            tmp = shard.with_name(f".{shard.name}.{uuid.uuid4().hex[:8]}.partial.npz")
            np.savez(tmp, frames=frames, labels=labels, r0_m=r0)
            os.replace(tmp, shard)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return out


def _shard(generator: WFSDataGenerator, seed: int, k: int, n: int):
    import torch

    g = torch.Generator().manual_seed(batch_seed(seed, HELDOUT_STAGE, k, 0))
    u = torch.rand(n, generator=g)
    r0 = 0.01 + 0.19 * u
    phase, labels = generator.phases(r0, g)
    frames = generator.frames_of_phase(phase, misregister=False)
    return frames.numpy(), labels.numpy(), r0.numpy()


def read_dataset(folder: Path) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    """(metadata, frames, labels, r0_m) of a held-out set; a damaged shard is named in the error."""
    folder = Path(folder)
    try:
        meta = json.loads((folder / "dataset.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{folder}: not a benchctl dataset ({exc}); write one with 'benchctl dataset'") from None
    parts = []
    for shard in sorted(folder.glob("shard-*.npz")):
        try:
            with np.load(shard, allow_pickle=False) as z:
                parts.append((z["frames"], z["labels"], z["r0_m"]))
        except Exception as exc:  # numpy raises several types for a damaged zip
            raise ValueError(
                f"{shard}: damaged shard ({type(exc).__name__}); delete it and rerun 'benchctl dataset' to rewrite it"
            ) from None
    if not parts:
        raise ValueError(f"{folder}: no shards; write them with 'benchctl dataset --out {folder}'")
    return meta, *(np.concatenate([p[i] for p in parts]) for i in range(3))


def phases_of_dataset(meta: dict, spec: OpticsSpec, n: int):
    """Frames (n, F, F) of the dataset's phases through other optics ``spec`` (same seeds)."""
    import torch

    generator = WFSDataGenerator(spec, _input_px(spec))
    size, frames = meta["shard_size"], []
    for k in range(math.ceil(n / size)):
        frames.append(torch.as_tensor(_shard(generator, meta["seed"], k, min(size, n - k * size))[0]))
    return torch.cat(frames).numpy()


def _input_px(spec: OpticsSpec) -> int:
    from benchctl.optics.presets import get_preset

    return get_preset(spec.preset).network_input_px


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.partial")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def linear_model_reconstructor(spec: OpticsSpec, amplitude_rad: float = 0.1, rcond: float = 1e-3):
    """(reconstructor (modes, n_valid), valid mask, reference) from a push-pull interaction
    matrix of the generator's own optics (``calib.interaction.reconstructor`` inverts it), so
    the linear baseline is calibrated on exactly the optics the test frames come from."""
    import torch

    from benchctl.optics.signals import normalized_frame
    from calib.interaction import reconstructor

    generator = WFSDataGenerator(spec, _input_px(spec))
    valid = generator.wfs.subpupil_mask()
    reference = generator.reference.numpy()
    eye = torch.eye(generator.n_modes) * amplitude_rad
    signals = [
        normalized_frame(
            generator.frames_of_phase(generator.modal_phase(sign * eye), misregister=False).numpy(), reference, valid
        )
        for sign in (1, -1)
    ]
    im = ((signals[0] - signals[1]) / (2 * amplitude_rad)).T  # (n_valid, modes)
    return reconstructor(im, "tsvd", rcond).matrix, valid, reference


def noisy(frames: np.ndarray, snr: float | None, seed: int) -> np.ndarray:
    """Frames with photon noise at the paper's SNR (the generator's noise model), or unchanged."""
    if snr is None:
        return frames
    import torch

    t = torch.as_tensor(frames)
    return add_photon_noise(t, torch.full((len(t),), float(snr)), torch.Generator().manual_seed(seed)).numpy()


def per_mode_error_nm(estimate, truth, wavelength_m: float):
    """(n,) rms over modes of estimate − truth, nm of wavefront (the paper's residual error);
    numpy or torch."""
    return ((estimate - truth) ** 2).mean(-1) ** 0.5 * nm_per_rad(wavelength_m)


def binned(errors: np.ndarray, d_over_r0: np.ndarray) -> dict:
    """Mean ± std overall and per D/r0 bin."""
    out = {"all": [float(errors.mean()), float(errors.std())]}
    for lo, hi in D_OVER_R0_BINS:
        sel = (d_over_r0 >= lo) & (d_over_r0 <= hi if hi == D_OVER_R0_BINS[-1][1] else d_over_r0 < hi)
        if sel.any():
            out[f"{lo:g}-{hi:g}"] = [float(errors[sel].mean()), float(errors[sel].std())]
    return out


def with_modulation(spec: OpticsSpec, modulation: float) -> OpticsSpec:
    return replace(spec, modulation_lambda_over_d=modulation)
