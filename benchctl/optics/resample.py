"""Geometric resampling shared by the simulated light path and the calibration/loop preprocessing.

Matrices are 2×3 affine maps in pixel-centre coordinates (x, y), from a source image to a
destination image; ``warp`` applies one so that the same geometry code maps model → camera
(simulation) and camera → model (registration) by inversion.
"""

from __future__ import annotations

import numpy as np

_INTERPOLATION = {"linear": 1, "cubic": 2, "area": 3}  # cv2.INTER_* values, cv2 imported lazily


def similarity_transform(scale: float, rotation_deg: float, src_centre_xy, dst_centre_xy) -> np.ndarray:
    """(2, 3) map x_dst = c_dst + scale·R(θ)·(x_src − c_src), θ counter-clockwise in image (x right, y down)."""
    t = np.deg2rad(rotation_deg)
    a = scale * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    offset = np.asarray(dst_centre_xy, float) - a @ np.asarray(src_centre_xy, float)
    return np.hstack([a, offset[:, None]])


def invert(matrix: np.ndarray) -> np.ndarray:
    """Inverse of a (2, 3) affine map."""
    a, b = matrix[:, :2], matrix[:, 2]
    ai = np.linalg.inv(a)
    return np.hstack([ai, (-ai @ b)[:, None]])


def warp(
    image: np.ndarray,
    src_to_dst: np.ndarray,
    out_shape: tuple[int, int],
    interpolation: str = "linear",
    border_value: float = 0.0,
) -> np.ndarray:
    """Resample ``image`` (h, w) onto a (H, W) = ``out_shape`` grid through ``src_to_dst``; float32."""
    import cv2

    return cv2.warpAffine(
        np.ascontiguousarray(image, np.float32),
        np.asarray(src_to_dst, np.float64),
        (out_shape[1], out_shape[0]),
        flags=_INTERPOLATION[interpolation],
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=float(border_value),
    )


def resize(image: np.ndarray, out_shape: tuple[int, int], interpolation: str = "area") -> np.ndarray:
    """Resize (h, w) → (H, W) spanning the same extent; ``area`` averages when shrinking; float32."""
    import cv2

    return cv2.resize(
        np.ascontiguousarray(image, np.float32),
        (out_shape[1], out_shape[0]),
        interpolation=_INTERPOLATION[interpolation],
    )


def resize_field(field: np.ndarray, out_shape: tuple[int, int]) -> np.ndarray:
    """Area-average a complex field (h, w) to (H, W): unresolved phase lowers the amplitude,
    and phase wraps are handled (averaging exp(iφ), not φ). complex64 out."""
    import cv2

    # A complex64 array is an (h, w, 2) float32 image to cv2: one pass for both parts.
    pairs = np.ascontiguousarray(field, np.complex64).view(np.float32).reshape((*field.shape, 2))
    out = cv2.resize(pairs, (out_shape[1], out_shape[0]), interpolation=_INTERPOLATION["area"])
    return np.ascontiguousarray(out).view(np.complex64).reshape(out_shape)
