"""WFS signals from detector frames on the model grid.

Default (paper): the full normalised frame on the valid pixels,
S = I/ΣI_valid − I0/ΣI0_valid. Option: slope maps from the four sub-pupils.
"""

from __future__ import annotations

import numpy as np


def normalized_frame(frames: np.ndarray, reference: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Signal (..., n_valid) float32 from frames (..., F, F), reference I0 (F, F), valid mask (F, F)."""
    pixels = np.asarray(frames, np.float32)[..., valid]
    ref = np.asarray(reference, np.float64)[valid]
    total = pixels.sum(axis=-1, keepdims=True)
    total = np.where(total > 0, total, 1.0)
    return (pixels / total - (ref / ref.sum())).astype(np.float32)


def slopes(frames: np.ndarray, subpupil_slices, pupil: np.ndarray) -> np.ndarray:
    """Slope maps (..., 2, n_pupil_px): (Sx, Sy) per pupil pixel, normalised by the mean
    pupil-summed intensity (global normalisation, robust at low flux).

    Sub-pupil order is that of ``PyramidWFS.subpupil_slices``: (top-left, top-right,
    bottom-left, bottom-right); x runs along columns, y along rows.
    """
    frames = np.asarray(frames, np.float64)
    a, b, c, d = (frames[..., rows, cols][..., pupil] for rows, cols in subpupil_slices)
    total = a + b + c + d
    norm = total.mean(axis=-1, keepdims=True)
    sx = ((a + c) - (b + d)) / norm
    sy = ((a + b) - (c + d)) / norm
    return np.stack([sx, sy], axis=-2)


def network_frame(frames, reference):
    """Network input (..., F, F) float32 from model-grid frames (..., F, F) and the reference
    I0 (F, F): the full normalised frame I/ΣI − I0/ΣI0 over the whole frame (the light a
    non-modulated pyramid diffracts outside the geometric sub-pupils carries signal too).

    numpy in, numpy out; torch in, torch out (the data generator runs it batched on torch).
    One definition for the loop, the data generator and replay, so the network sees the same
    input in all three.
    """
    if type(frames).__module__.startswith("torch"):
        import torch

        ref = torch.as_tensor(reference, dtype=torch.float32, device=frames.device)
        total = frames.sum(dim=(-2, -1), keepdim=True).clamp_min(1e-30)
        return (frames / total - ref / ref.sum()).to(torch.float32)
    frames = np.asarray(frames, np.float32)
    ref = np.asarray(reference, np.float64)
    total = frames.sum(axis=(-2, -1), keepdims=True, dtype=np.float64)
    total = np.where(total > 0, total, 1.0)
    return (frames / total - ref / ref.sum()).astype(np.float32)
