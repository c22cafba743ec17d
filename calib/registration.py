"""Pupil registration: where the four sub-pupils sit on the WFS camera, and the resampling
from camera pixels to the model's detector grid that every later step uses.

The camera image of a flat wavefront is fitted by the model's own flat-wavefront frame
(the template, F × F with N px sub-pupils) placed through a similarity transform
(centre, scale, rotation) plus gain and offset, by least squares. Fitting the whole
four-pupil pattern works when the sub-pupils touch (they do in the paper's geometry), where
blob detection cannot separate them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import optimize, sparse

from benchctl.optics import resample


@dataclass(frozen=True)
class Registration:
    """Model frame → camera map: camera_xy = centre + scale·R(rotation)·(model_xy − model_centre).

    ``centre_xy`` camera px (x, y) of the frame centre; ``scale`` camera px per model px;
    ``rotation_deg`` counter-clockwise in the image; ``subpupil_centres_xy`` (4, 2) camera px;
    ``radius_px`` sub-pupil radius in camera px; ``frame_px`` model frame size F.
    """

    centre_xy: tuple[float, float]
    scale: float
    rotation_deg: float
    subpupil_centres_xy: tuple[tuple[float, float], ...]
    radius_px: float
    frame_px: int
    residual_rms: float

    def model_to_camera(self) -> np.ndarray:
        c = (self.frame_px - 1) / 2
        return resample.similarity_transform(self.scale, self.rotation_deg, (c, c), self.centre_xy)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Registration:
        return cls(
            centre_xy=tuple(d["centre_xy"]),
            scale=float(d["scale"]),
            rotation_deg=float(d["rotation_deg"]),
            subpupil_centres_xy=tuple(tuple(c) for c in d["subpupil_centres_xy"]),
            radius_px=float(d["radius_px"]),
            frame_px=int(d["frame_px"]),
            residual_rms=float(d["residual_rms"]),
        )

    def drift_from(self, other: Registration) -> dict:
        """Shift (camera px, worst sub-pupil), rotation (deg) and relative scale change vs ``other``."""
        a, b = np.asarray(self.subpupil_centres_xy), np.asarray(other.subpupil_centres_xy)
        return {
            "shift_px": float(np.max(np.hypot(*(a - b).T))),
            "rotation_deg": float(self.rotation_deg - other.rotation_deg),
            "scale_rel": float(self.scale / other.scale - 1.0),
        }


class RegistrationError(RuntimeError):
    """The sub-pupils could not be found on the camera image."""


def register_pupils(
    camera_image: np.ndarray, template: np.ndarray, subpupil_centres_yx: np.ndarray, subpupil_px: int
) -> Registration:
    """Fit ``template`` (F, F; the model's flat-wavefront frame) to ``camera_image`` (H, W).

    ``subpupil_centres_yx`` (4, 2) are the sub-pupil centres on the template (model px),
    ``subpupil_px`` their diameter. Returns the registration; raises RegistrationError when
    the image holds no light or the fit does not explain it.
    """
    img = np.asarray(camera_image, np.float64)
    background = np.median(img)
    light = np.clip(img - background, 0, None)
    if light.sum() <= 0 or light.max() < 10 * (img.std() / max(np.sqrt(img.size), 1.0)):
        raise RegistrationError("no light on the WFS camera: check the source, the exposure and the ROI")
    f = template.shape[0]
    c_model = (f - 1) / 2

    # Initial guess from moments: centroid for the centre, radius of gyration for the scale.
    yy, xx = np.indices(img.shape)
    cx, cy = (light * xx).sum() / light.sum(), (light * yy).sum() / light.sum()
    gyr_img = np.sqrt((light * ((xx - cx) ** 2 + (yy - cy) ** 2)).sum() / light.sum())
    ty, tx = np.indices(template.shape)
    gyr_tpl = np.sqrt((template * ((tx - c_model) ** 2 + (ty - c_model) ** 2)).sum() / template.sum())
    p0 = np.array([cx, cy, gyr_img / gyr_tpl, 0.0])

    # Fit on a window around the pupils only: the rest of the sensor carries no information.
    half = int(np.ceil(p0[2] * f * 0.8)) + 4
    rows = slice(max(0, int(cy) - half), min(img.shape[0], int(cy) + half))
    cols = slice(max(0, int(cx) - half), min(img.shape[1], int(cx) + half))
    window = img[rows, cols]
    origin = np.array([cols.start, rows.start], float)

    def model(p: np.ndarray) -> np.ndarray:
        m = resample.similarity_transform(p[2], p[3], (c_model, c_model), (p[0] - origin[0], p[1] - origin[1]))
        return resample.warp(template, m, window.shape, "linear")

    def residual(p: np.ndarray) -> np.ndarray:
        pred = model(p).ravel()
        design = np.stack([pred, np.ones_like(pred)], axis=1)
        coef, *_ = np.linalg.lstsq(design, window.ravel(), rcond=None)
        return design @ coef - window.ravel()

    fit = optimize.least_squares(residual, p0, x_scale=[1.0, 1.0, 0.01, 0.1], diff_step=1e-4)
    rms = float(np.sqrt(np.mean(fit.fun**2)) / max(window.std(), 1e-12))
    if not fit.success or rms > 0.5:
        raise RegistrationError(
            f"the four sub-pupils could not be fitted (residual {rms:.2f} of the image rms): "
            "check that the SLM is flat, the pupils are inside the ROI and not saturated"
        )
    cx, cy, scale, rot = fit.x
    reg = Registration(
        centre_xy=(float(cx), float(cy)),
        scale=float(scale),
        rotation_deg=float(rot),
        subpupil_centres_xy=(),
        radius_px=float(scale * subpupil_px / 2),
        frame_px=f,
        residual_rms=rms,
    )
    m = reg.model_to_camera()
    centres = [tuple(float(v) for v in m @ np.array([x, y, 1.0])) for y, x in subpupil_centres_yx]
    return Registration(**{**asdict(reg), "subpupil_centres_xy": tuple(centres)})


class CameraToModel:
    """Resample camera frames (H, W) onto the model detector grid (F, F) by area averaging.

    Each model pixel is the mean of ``supersample``² bilinear samples of the camera image
    inside its footprint, precomputed as one sparse matrix, so the loop pays one sparse
    mat-vec per frame and calibration and loop resample identically.
    """

    def __init__(self, registration: Registration, camera_shape: tuple[int, int], supersample: int = 4):
        f, s = registration.frame_px, supersample
        h, w = camera_shape
        sub = (np.arange(f * s) + 0.5) / s - 0.5  # sub-sample centres in model px
        my, mx = np.meshgrid(sub, sub, indexing="ij")
        m = registration.model_to_camera()
        x = m[0, 0] * mx + m[0, 1] * my + m[0, 2]
        y = m[1, 0] * mx + m[1, 1] * my + m[1, 2]
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = x - x0, y - y0
        target = (np.arange(f)[:, None, None, None] * f + np.arange(f)[None, None, :, None]).repeat(s, 1).repeat(s, 3)
        target = np.broadcast_to(target, (f, s, f, s)).reshape(-1)
        rows, cols, vals = [], [], []
        for dy, dx, wgt in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
            xi, yi = (x0 + dx).ravel(), (y0 + dy).ravel()
            ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            rows.append(target[ok])
            cols.append((yi * w + xi)[ok])
            vals.append(wgt.ravel()[ok] / s**2)
        self.frame_shape = (f, f)
        self.camera_shape = (h, w)
        self.matrix = sparse.csr_matrix(
            (np.concatenate(vals).astype(np.float32), (np.concatenate(rows), np.concatenate(cols))),
            shape=(f * f, h * w),
        )

    def apply(self, camera_frame: np.ndarray, dark: np.ndarray | None = None) -> np.ndarray:
        """Model-grid frame (F, F) float32 from a camera frame (H, W) of any dtype, dark subtracted."""
        flat = np.asarray(camera_frame, np.float32).ravel()
        if dark is not None:
            flat = flat - dark.ravel()
        return (self.matrix @ flat).reshape(self.frame_shape)
