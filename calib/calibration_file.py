"""The calibration file: one ``.npz`` holding the arrays and a JSON metadata record.

Loading validates every field; ``check_compatible`` says in one line per difference why a
calibration does not fit the bench it is about to be used on.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.registration import Registration

FORMAT_VERSION = 1
ARRAYS = ("reference_camera", "reference_model", "valid_mask", "interaction_matrix", "singular_values", "reconstructor")
GEOMETRY_KEYS = (
    "preset",
    "frame_px",
    "subpupil_px",
    "camera_shape",
    "slm_shape",
    "slm_pupil_px",
    "wavelength_m",
    "n_modes",
)


class CalibrationError(ValueError):
    """A calibration file that cannot be read, or does not match the bench."""


@dataclass
class Calibration:
    """Arrays (see ``ARRAYS``; ``dark`` optional) and ``metadata`` (JSON-serialisable dict with
    at least ``GEOMETRY_KEYS``, ``registration``, ``id``, ``config_hash``, ``serials``)."""

    metadata: dict
    reference_camera: np.ndarray
    reference_model: np.ndarray
    valid_mask: np.ndarray
    interaction_matrix: np.ndarray
    singular_values: np.ndarray
    reconstructor: np.ndarray
    dark: np.ndarray | None = None
    extras: dict = field(default_factory=dict)

    @property
    def registration(self) -> Registration:
        return Registration.from_dict(self.metadata["registration"])

    @property
    def id(self) -> str:
        return self.metadata["id"]

    def save(self, path: Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {name: getattr(self, name) for name in ARRAYS}
        if self.dark is not None:
            arrays["dark"] = self.dark
        meta = {**self.metadata, "format_version": FORMAT_VERSION}
        tmp = path.with_suffix(".partial.npz")
        np.savez_compressed(tmp, metadata=np.array(json.dumps(meta)), **arrays)
        tmp.replace(path)  # a crash mid-write never leaves a half calibration under the real name
        return path


def load_calibration(path: Path) -> Calibration:
    """Read and validate a calibration file; CalibrationError names the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: no such calibration file; run 'benchctl calibrate' first")
    try:
        with np.load(path, allow_pickle=False) as data:
            contents = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise CalibrationError(
            f"{path}: not a readable calibration file ({exc}); recalibrate with 'benchctl calibrate'"
        ) from exc
    missing = [k for k in ("metadata", *ARRAYS) if k not in contents]
    if missing:
        raise CalibrationError(
            f"{path}: calibration file lacks {', '.join(missing)}; recalibrate with 'benchctl calibrate'"
        )
    try:
        meta = json.loads(str(contents.pop("metadata")))
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{path}: calibration metadata is not valid JSON ({exc}); recalibrate") from exc
    if meta.get("format_version") != FORMAT_VERSION:
        raise CalibrationError(
            f"{path}: calibration format {meta.get('format_version')!r}, this benchctl reads "
            f"{FORMAT_VERSION}; recalibrate with 'benchctl calibrate'"
        )
    absent = [k for k in (*GEOMETRY_KEYS, "registration", "id") if k not in meta]
    if absent:
        raise CalibrationError(f"{path}: calibration metadata lacks {', '.join(absent)}; recalibrate")
    cal = Calibration(metadata=meta, dark=contents.pop("dark", None), **{k: contents.pop(k) for k in ARRAYS})
    f = meta["frame_px"]
    n_valid = int(cal.valid_mask.sum())
    expected = {
        "reference_model": (f, f),
        "valid_mask": (f, f),
        "interaction_matrix": (n_valid, meta["n_modes"]),
        "reconstructor": (meta["n_modes"], n_valid),
        "reference_camera": tuple(meta["camera_shape"]),
    }
    for name, shape in expected.items():
        if getattr(cal, name).shape != shape:
            raise CalibrationError(
                f"{path}: {name} has shape {getattr(cal, name).shape}, expected {shape}; "
                "the file is corrupt, recalibrate"
            )
    if not all(np.isfinite(getattr(cal, name)).all() for name in ("interaction_matrix", "reconstructor")):
        raise CalibrationError(f"{path}: the interaction matrix or reconstructor holds NaN/inf; recalibrate")
    return cal


def check_compatible(cal: Calibration, geometry: dict) -> list[str]:
    """Differences between the calibration's geometry and the bench's, one readable line each."""
    problems = []
    for key in GEOMETRY_KEYS:
        have, want = cal.metadata.get(key), geometry.get(key)
        if key == "wavelength_m":
            if want is not None and (have is None or not np.isclose(have, want, rtol=1e-6)):
                have_nm = "none" if have is None else f"{have * 1e9:.1f} nm"
                problems.append(f"wavelength: calibration {have_nm}, bench {want * 1e9:.1f} nm")
            continue
        if isinstance(have, list):
            have = tuple(have)
        if isinstance(want, list):
            want = tuple(want)
        if want is not None and have != want:
            problems.append(f"{key}: calibration {have}, bench {want}")
    return problems


@dataclass(frozen=True)
class DriftTolerance:
    """Largest registration drift accepted before recalibration is required."""

    shift_px: float = 0.5
    rotation_deg: float = 0.2
    scale_rel: float = 0.005


def check_registration(
    cal: Calibration, current: Registration, tol: DriftTolerance = DriftTolerance()
) -> tuple[dict, list[str]]:
    """(drift, problems): drift of ``current`` from the calibration's registration and what exceeds ``tol``."""
    drift = current.drift_from(cal.registration)
    problems = []
    if drift["shift_px"] > tol.shift_px:
        problems.append(f"sub-pupils moved {drift['shift_px']:.2f} px on the WFS camera (tolerance {tol.shift_px} px)")
    if abs(drift["rotation_deg"]) > tol.rotation_deg:
        problems.append(f"pupil rotation changed {drift['rotation_deg']:+.2f} deg (tolerance {tol.rotation_deg} deg)")
    if abs(drift["scale_rel"]) > tol.scale_rel:
        problems.append(
            f"pupil magnification changed {100 * drift['scale_rel']:+.2f} % (tolerance {100 * tol.scale_rel} %)"
        )
    return drift, problems
