"""A network's estimate averaged over the pyramid's symmetries (test-time symmetrisation).

An ideal four-sided pyramid WFS is symmetric under the eight rotations and reflections of the
square (the dihedral group D4): the frame of a mirrored or rotated phase is the frame of the
phase, mirrored or rotated the same way (the twin's within 1e-4 of its peak; ``tests/test_symmetry.py``).
A Zernike mode goes under each of them to ± itself or ± its sine/cosine partner, so the
network's estimate from a transformed frame, mapped back, is another estimate of the same
phase. A trained network is equivariant only approximately; the mean of K such estimates is
exactly equivariant under those K, and its errors that are not (the part of the network's error
that depends on the orientation) average down.

Frames are (..., rows, columns) with x along columns and y along rows, as everywhere in the
project; ``flip-x`` mirrors the columns.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

# K -> the group elements averaged: a subgroup of D4 each time, so the mean is equivariant under it.
SYMMETRY_SETS: dict[int, tuple[str, ...]] = {
    1: ("identity",),
    2: ("identity", "rotate-180"),
    4: ("identity", "flip-x", "flip-y", "rotate-180"),
    8: ("identity", "flip-x", "flip-y", "rotate-180", "transpose", "rotate-90", "rotate-270", "anti-transpose"),
}


def _ops() -> dict[str, Callable]:
    import torch

    def t(a):
        return a.transpose(-1, -2)

    return {
        "identity": lambda a: a,
        "flip-x": lambda a: torch.flip(a, dims=[-1]),
        "flip-y": lambda a: torch.flip(a, dims=[-2]),
        "rotate-180": lambda a: torch.flip(a, dims=[-2, -1]),
        "transpose": t,
        "rotate-90": lambda a: torch.flip(t(a), dims=[-1]),
        "rotate-270": lambda a: torch.flip(t(a), dims=[-2]),
        "anti-transpose": lambda a: torch.flip(t(a), dims=[-2, -1]),
    }


def frame_op(name: str) -> Callable:
    """The array transform ``name`` of ``SYMMETRY_SETS[8]`` on torch tensors (..., n, n)."""
    ops = _ops()
    if name not in ops:
        raise ValueError(f"unknown symmetry {name!r}; choose one of {', '.join(ops)}")
    return ops[name]


def modal_map(name: str, basis) -> np.ndarray:
    """(n_modes, n_modes) A with row i the coefficients of transform ``name`` of mode i of
    ``basis`` (benchctl.optics.zernike.ZernikeBasis: modes orthonormal on its pupil): a signed
    permutation for Zernikes on a pupil with the square's symmetry. ValueError where the basis
    is not closed under the transform (an asymmetric pupil), so averaging would mix modes."""
    import torch

    z = torch.as_tensor(np.asarray(basis.modes, np.float64))
    moved = frame_op(name)(z)
    inside = torch.as_tensor(np.asarray(basis.pupil, bool))
    n_valid = float(inside.sum())
    a = (moved[:, inside] @ z[:, inside].T / n_valid).numpy()
    signed = np.round(a)
    if np.abs(a - signed).max() > 1e-3 or not np.array_equal(np.abs(signed).sum(axis=1), np.ones(len(a))):
        raise ValueError(
            f"the modal basis is not closed under {name} (a mode goes to a mix of modes or out of the "
            "basis); average over symmetries only with whole radial orders on a pupil with the square's symmetry"
        )
    return signed.astype(np.float32)


def symmetrised(net, k: int, basis):
    """``net`` (B, 1, P, P) → (B, n_modes) averaged over ``SYMMETRY_SETS[k]`` for its output
    basis ``basis`` (ZernikeBasis): a torch module running the K transformed frames as one batch
    of K·B; ``net`` itself for k = 1."""
    import torch

    if k not in SYMMETRY_SETS:
        raise ValueError(f"symmetry average over {k} symmetries: choose one of {', '.join(map(str, SYMMETRY_SETS))}")
    if k == 1:
        return net
    names = SYMMETRY_SETS[k]
    back = np.stack([modal_map(n, basis).T for n in names])  # A orthogonal: A^-1 = A^T

    class SymmetryAveraged(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net
            self.register_buffer("back", torch.as_tensor(back))  # (K, n_modes, n_modes)
            self._ops = [frame_op(n) for n in names]

        def forward(self, x):
            b = x.shape[0]
            y = self.net(torch.cat([op(x) for op in self._ops])).reshape(len(names), b, -1)
            return torch.einsum("kbn,knm->bm", y, self.back.to(y.dtype)) / len(names)

    return SymmetryAveraged().eval()
