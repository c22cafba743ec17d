"""The calibration file: one ``.npz`` holding the arrays and a JSON metadata record.

Loading validates every field; ``check_compatible`` says in one line per difference why a
calibration does not fit the bench it is about to be used on.
"""

from __future__ import annotations

import json
import math
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchctl.files import atomic_output, damaged, not_a_file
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

    def save(self, path: Path, force: bool = False) -> Path:
        """Write the file through a unique temporary name (``benchctl.files.atomic_output``);
        an existing ``path`` is refused unless ``force``."""
        path = Path(path)
        arrays = {name: getattr(self, name) for name in ARRAYS}
        if self.dark is not None:
            arrays["dark"] = self.dark
        meta = {**self.metadata, "format_version": FORMAT_VERSION}
        with atomic_output(path, force, suffix=".npz") as tmp:  # .npz: numpy adds it to names without
            np.savez_compressed(tmp, metadata=np.array(json.dumps(meta)), **arrays)
        return path


# What numpy, zipfile and zlib raise on a damaged .npz: a bad zip directory, a CRC or
# deflate error inside a member, a truncated member, a malformed .npy header.
_UNREADABLE = (OSError, ValueError, zipfile.BadZipFile, zlib.error, EOFError, KeyError, TypeError)
_RECALIBRATE = "recalibrate with 'benchctl calibrate'"


def load_calibration(path: Path) -> Calibration:
    """Read and validate a calibration file; CalibrationError names the file and the problem
    in one line, whatever the damage (bytes, arrays, metadata)."""
    path = Path(path)
    problem = not_a_file(path, "calibration file")
    if problem is not None:
        raise CalibrationError(f"{problem}; run 'benchctl calibrate' first or give the .npz it wrote")
    try:
        with np.load(path, allow_pickle=False) as data:
            contents = {k: data[k] for k in data.files}
    except _UNREADABLE as exc:
        raise CalibrationError(
            damaged(path, f"not a readable calibration file ({type(exc).__name__}: {exc})", _RECALIBRATE)
        ) from exc
    missing = [k for k in ("metadata", *ARRAYS) if k not in contents]
    if missing:
        raise CalibrationError(damaged(path, f"calibration file lacks {', '.join(missing)}", _RECALIBRATE))
    try:
        meta = json.loads(str(contents.pop("metadata")))
    except (json.JSONDecodeError, RecursionError) as exc:
        raise CalibrationError(damaged(path, f"calibration metadata is not valid JSON ({exc})", _RECALIBRATE)) from exc
    meta = _checked_metadata(path, meta)
    arrays = {k: contents.pop(k) for k in ARRAYS}
    dark = contents.pop("dark", None)
    for name, array in {**arrays, "dark": dark}.items():
        if array is not None and array.dtype.kind not in "biuf":
            raise CalibrationError(damaged(path, f"{name} holds {array.dtype} values, not numbers", _RECALIBRATE))
    cal = Calibration(metadata=meta, dark=dark, **arrays)
    f = meta["frame_px"]
    n_valid = int(cal.valid_mask.sum())
    expected = {
        "reference_model": (f, f),
        "valid_mask": (f, f),
        "interaction_matrix": (n_valid, meta["n_modes"]),
        "reconstructor": (meta["n_modes"], n_valid),
        "reference_camera": tuple(meta["camera_shape"]),
    }
    if dark is not None:
        expected["dark"] = tuple(meta["camera_shape"])
    for name, shape in expected.items():
        if getattr(cal, name).shape != shape:
            raise CalibrationError(
                damaged(
                    path,
                    f"{name} has shape {getattr(cal, name).shape}, expected {shape}",
                    "the file is corrupt, " + _RECALIBRATE,
                )
            )
    if not all(np.isfinite(getattr(cal, name)).all() for name in ("interaction_matrix", "reconstructor")):
        raise CalibrationError(damaged(path, "the interaction matrix or reconstructor holds NaN/inf", _RECALIBRATE))
    return cal


def _checked_metadata(path: Path, meta: object) -> dict:
    """The metadata record if every field the loop reads is there with the right type."""

    def bad(problem: str) -> CalibrationError:
        return CalibrationError(damaged(path, f"calibration metadata: {problem}", _RECALIBRATE))

    if not isinstance(meta, dict):
        raise bad(f"expected a JSON object, got a JSON {type(meta).__name__}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CalibrationError(
            f"{path}: calibration format {meta.get('format_version')!r}, this benchctl reads "
            f"{FORMAT_VERSION}; {_RECALIBRATE}"
        )
    absent = [k for k in (*GEOMETRY_KEYS, "registration", "id", "mode_grid_px") if k not in meta]
    if absent:
        raise bad(f"lacks {', '.join(absent)}")

    def whole(key: str, low: int = 1) -> None:
        value = meta[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise bad(f"{key} must be a whole number >= {low}, got {value!r}")

    for key in ("frame_px", "subpupil_px", "slm_pupil_px", "n_modes", "mode_grid_px"):
        whole(key)
    for key in ("camera_shape", "slm_shape"):
        value = meta[key]
        if not (
            isinstance(value, list)
            and len(value) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)
        ):
            raise bad(f"{key} must be two positive whole numbers, got {value!r}")
    wavelength = meta["wavelength_m"]
    if (
        isinstance(wavelength, bool)
        or not isinstance(wavelength, (int, float))
        or not (math.isfinite(wavelength) and wavelength > 0)
    ):
        raise bad(f"wavelength_m must be a positive number, got {wavelength!r}")
    if not isinstance(meta["id"], str) or not meta["id"]:
        raise bad(f"id must be a non-empty string, got {meta['id']!r}")
    if not isinstance(meta.get("plan", {}), dict) or not isinstance(meta.get("config_hash", ""), str):
        raise bad("plan must be a JSON object and config_hash a string")
    try:
        registration = Registration.from_dict(meta["registration"])
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise bad(f"registration is malformed ({type(exc).__name__}: {exc})") from None
    numbers = [
        *registration.centre_xy,
        registration.scale,
        registration.rotation_deg,
        registration.radius_px,
        *(v for c in registration.subpupil_centres_xy for v in c),
    ]
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in numbers) or registration.scale <= 0:
        raise bad("registration holds a non-finite number or a non-positive scale")
    return meta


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
