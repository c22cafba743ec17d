"""The per-frame numbers of a recorded session, read in one streaming pass: what the summary
reduces and what the plots draw, so both come from one computation.

Strehl ratios are recomputed from ``/science/image`` against the ``psf_reference.npy``
attachment (max image / max reference at equal source flux and exposure); residuals from
``/sim/truth/residual`` weighted by ``/sim/truth/weight``, over the full pupil and over the
inner pupil (r < ``INNER_PUPIL_FRACTION`` R, benchctl.optics.pupil); the modal residual variance from the truth residual
projected on the Noll Zernike basis of the model grid and from the reconstructor's own
estimates; telemetry supplies what has no raw record (host log times, stage timings,
latency, dropped frames, loop state). A topic that was decimated or not recorded leaves its
series shorter or empty; each series carries its own frame numbers.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from benchctl.optics.psf import peak_strehl
from benchctl.optics.pupil import INNER_PUPIL_FRACTION, pixel_coordinates, weighted_rms
from benchctl.optics.units import nm_per_rad
from benchctl.optics.zernike import ZernikeBasis
from sessions import schemas
from sessions.reader import ImageMessage, SessionReader, SessionReadError

INTEGRATION_FRAMES = 200  # frames summed for the integrated PSF (the paper's frames 100-300)
# Closed-loop frames the modal residual leaves out: the convergence (gain 0.3-0.5 settles
# within ~20 frames), whose large low-order residual would otherwise dominate it.
SETTLE_FRAMES = 50


@dataclass
class SessionSeries:
    """Per-frame series of one session (arrays of equal length within each group).

    ``frames``, ``log_time_s`` (host log time since the first telemetry message, s),
    ``loop_closed``, ``latency_ms`` and ``timings_ms`` (stage -> ms) come from telemetry.
    ``strehl`` at ``strehl_frames`` (one per recorded science image). ``residual_full_nm`` and
    ``residual_inner_nm`` at ``residual_frames`` (piston-removed, light-weighted rms in nm of
    wavefront; empty on a real bench). ``source``: "science images", or "telemetry" for a
    session recorded without images, whose Strehl and full-pupil residual are then the values
    the loop computed as it ran (and the inner-pupil residual is empty).

    ``integrated_psf``: the science images of frames [closed_at, closed_at + 200) summed and
    divided by (their number × the reference peak), so its peak is the integrated Strehl;
    ``reference_psf``: the diffraction-limited PSF divided by its peak.
    ``px_per_lambda_over_d``: science sampling where the recording says it (simulated bench),
    else None (pixels). ``modal_variance_true_nm2``: each Noll mode's (j = 2…) share of the
    residual variance, the mean of its squared coefficient in the true residual (nm² of
    wavefront) over the closed-loop frames from closed_at + ``SETTLE_FRAMES`` (all closed
    frames of a shorter run); their sum is about the residual's variance less what no mode holds.
    ``modal_variance_estimate_nm2``: the same of the reconstructor's estimate, the residual as
    the sensor sees it.
    """

    closed_at: int | None
    nm_per_rad: float | None
    frames: np.ndarray
    log_time_s: np.ndarray
    loop_closed: np.ndarray
    latency_ms: np.ndarray
    timings_ms: dict[str, np.ndarray]
    dropped_frames: int | None
    strehl_frames: np.ndarray
    strehl: np.ndarray
    residual_frames: np.ndarray
    residual_full_nm: np.ndarray
    residual_inner_nm: np.ndarray
    integrated_psf: np.ndarray | None
    integrated_frames: int
    reference_psf: np.ndarray | None
    px_per_lambda_over_d: float | None
    source: str = "science images"
    noll_j: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    modal_variance_true_nm2: np.ndarray | None = None
    modal_variance_estimate_nm2: np.ndarray | None = None

    def in_closed_loop(self, frames: np.ndarray) -> np.ndarray:
        """Boolean mask of ``frames`` at or after the loop closed (all False if it never did)."""
        if self.closed_at is None:
            return np.zeros(frames.shape, bool)
        return frames >= self.closed_at

    def arrays(self) -> dict[str, np.ndarray]:
        """Every series as a named array (for saving beside the plots and comparing runs)."""
        out: dict[str, np.ndarray] = {}
        for name, value in self.__dict__.items():
            if name == "timings_ms":
                out.update({f"timings_ms.{stage}": v for stage, v in value.items()})
            elif value is not None:
                out[name] = np.asarray(value)
        return out


def read_series(reader: SessionReader) -> SessionSeries:
    """The session's series from an open ``reader`` (one pass over its messages)."""
    metadata = reader.metadata
    closed_at = _closed_at(reader)
    wavelength_m = metadata.get("wavelength_m")
    nm = nm_per_rad(wavelength_m) if wavelength_m else None
    telemetry: list[tuple[int, int, bool, float, dict]] = []
    dropped_frames = None
    reference = None
    strehl_frames: list[int] = []
    strehls: list[float] = []
    integrated, n_integrated = None, 0
    residual_frames: list[int] = []
    full_nm: list[float] = []
    inner_nm: list[float] = []
    pending_residual: dict[int, np.ndarray] = {}
    projector = ModalProjector()
    estimates: list[list[float]] = []

    topics = [
        schemas.LOOP_TELEMETRY,
        schemas.LOOP_ESTIMATE,
        schemas.SCIENCE_IMAGE,
        schemas.TRUTH_RESIDUAL,
        schemas.TRUTH_WEIGHT,
    ]
    for message in reader.messages(topics):
        if not isinstance(message, ImageMessage):
            data = message.data
            if message.topic == schemas.LOOP_TELEMETRY:
                telemetry.append(
                    (
                        data["frame"],
                        message.log_time_ns,
                        bool(data["loop_closed"]),
                        data["latency_ms"],
                        data.get("timings_ms") or {},
                        data.get("strehl"),
                        data.get("residual_rms_nm"),
                    )
                )
                dropped_frames = data["dropped_frames"]
            elif closed_at is not None and data["frame"] >= closed_at:
                estimates.append((data["frame"], data["modes_rad"]))
            continue
        frame = int(message.frame_id)
        if message.topic == schemas.SCIENCE_IMAGE:
            if reference is None:
                reference = _psf_reference(reader, message.array.shape)
            strehl_frames.append(frame)
            strehls.append(peak_strehl(message.array, reference))
            if closed_at is not None and closed_at <= frame < closed_at + INTEGRATION_FRAMES:
                if integrated is None:
                    integrated = np.zeros(message.array.shape, np.float64)
                integrated += message.array
                n_integrated += 1
        elif message.topic == schemas.TRUTH_RESIDUAL:
            pending_residual[frame] = message.array
        else:  # the weights follow the residual of their frame
            residual = pending_residual.pop(frame, None)
            if residual is None:
                continue
            if nm is None:
                raise SessionReadError(
                    f"{reader.path}: session metadata has no 'wavelength_m'; residuals in nm cannot be computed"
                )
            weight = message.array
            residual_frames.append(frame)
            full_nm.append(weighted_rms(residual, weight) * nm)
            inner_nm.append(weighted_rms(residual, inner_weight(weight)) * nm)
            if closed_at is not None and frame >= closed_at:
                projector.add(frame, residual, weight)

    frames = np.array([t[0] for t in telemetry], int)
    source = "science images"
    if not strehls and any(t[5] is not None for t in telemetry):
        # Recorded without science images: the values the loop computed from them as it ran.
        source = "telemetry"
        strehl_frames, strehls = zip(*[(t[0], t[5]) for t in telemetry if t[5] is not None], strict=True)
        if not full_nm:
            pairs = [(t[0], t[6]) for t in telemetry if t[6] is not None]
            if pairs:
                residual_frames, full_nm = (list(v) for v in zip(*pairs, strict=True))
    log_ns = np.array([t[1] for t in telemetry], np.int64)
    stages = list(dict.fromkeys(stage for t in telemetry for stage in t[4]))  # in the loop's order
    reference_peak = float(np.max(reference)) if reference is not None else None
    series = SessionSeries(
        closed_at=closed_at,
        nm_per_rad=nm,
        frames=frames,
        log_time_s=(log_ns - log_ns[0]) * 1e-9 if log_ns.size else np.zeros(0),
        loop_closed=np.array([t[2] for t in telemetry], bool),
        latency_ms=np.array([t[3] for t in telemetry], np.float64),
        timings_ms={stage: np.array([t[4].get(stage, np.nan) for t in telemetry], np.float64) for stage in stages},
        dropped_frames=dropped_frames,
        strehl_frames=np.array(strehl_frames, int),
        strehl=np.array(strehls, np.float64),
        residual_frames=np.array(residual_frames, int),
        residual_full_nm=np.array(full_nm, np.float64),
        residual_inner_nm=np.array(inner_nm, np.float64),
        integrated_psf=integrated / (n_integrated * reference_peak) if integrated is not None else None,
        integrated_frames=n_integrated,
        reference_psf=reference / reference_peak if reference is not None else None,
        px_per_lambda_over_d=_science_sampling(metadata),
        source=source,
    )
    if nm is not None:
        if projector.frames:
            series.modal_variance_true_nm2 = (
                _settled_mean_square(closed_at, projector.frames, projector.coefficients) * nm**2
            )
        if estimates:
            series.modal_variance_estimate_nm2 = (
                _settled_mean_square(closed_at, [f for f, _ in estimates], [m for _, m in estimates]) * nm**2
            )
        n_modes = max(
            len(v) for v in (series.modal_variance_true_nm2, series.modal_variance_estimate_nm2, []) if v is not None
        )
        series.noll_j = np.arange(2, 2 + n_modes)
    return series


def _closed_at(reader: SessionReader) -> int | None:
    """The frame the loop really closed at: the end-state record's; in a file cut short (no
    end state), the planned one if the telemetry shows the loop closed; else None."""
    end = reader.end_state or {}
    if "closed_at" in end:
        return end["closed_at"]
    planned = reader.metadata.get("close_frame")
    if planned is None:
        return None
    closed = any(message.data.get("loop_closed") for message in reader.messages([schemas.LOOP_TELEMETRY]))
    return planned if closed else None


def inner_weight(weight: np.ndarray, radius: float = INNER_PUPIL_FRACTION) -> np.ndarray:
    """``weight`` (n, n) on the model pupil grid, zeroed at r ≥ ``radius`` pupil radii."""
    y, x = pixel_coordinates(weight.shape[0])
    return np.where(np.hypot(x, y) < radius, weight, 0.0)


def strehl_integrated(series: SessionSeries) -> float | None:
    """The integrated PSF's Strehl ratio (its peak: the PSF is in reference-peak units)."""
    return float(series.integrated_psf.max()) if series.integrated_psf is not None else None


def horizontal_profiles(series: SessionSeries) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(x, integrated, reference): the rows through the peak of the integrated PSF and of the
    diffraction-limited one, in reference-peak units; x in λ/D from the reference peak where
    the sampling is known, else in px. None without an integrated PSF."""
    psf, ref = series.integrated_psf, series.reference_psf
    if psf is None or ref is None:
        return None
    ref_row, ref_col = np.unravel_index(np.argmax(ref), ref.shape)
    row, _ = np.unravel_index(np.argmax(psf), psf.shape)
    x = np.arange(psf.shape[1]) - ref_col
    if series.px_per_lambda_over_d:
        x = x / series.px_per_lambda_over_d
    return x.astype(np.float64), psf[row].astype(np.float64), ref[ref_row].astype(np.float64)


class ModalProjector:
    """Accumulates the Noll-mode coefficients of residual phases on the model pupil grid.

    Each residual, piston removed with its light weights w, is projected on the Zernike basis
    j = 2…210 of the circular pupil of its grid, orthonormal there (ZᵀZ/n = I), in the
    light-weighted inner product: a_j = Σ w Z_j φ / Σ w. Pixels that carry no light count
    as zero residual, as the science camera sees them.
    """

    def __init__(self):
        self._basis: ZernikeBasis | None = None
        self.frames: list[int] = []
        self.coefficients: list[np.ndarray] = []

    def add(self, frame: int, residual: np.ndarray, weight: np.ndarray) -> None:
        self.frames.append(frame)
        self.coefficients.append(self.project(residual, weight))

    def project(self, residual: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """(n_modes,) rad rms: the Noll coefficients of one model-grid residual (n, n) with its
        light weights (n, n)."""
        if self._basis is None:
            from benchctl.optics.zernike import zernike_basis

            self._basis = zernike_basis(residual.shape[0])
        lit = (weight > 0) & np.isfinite(residual)
        w = np.where(lit, weight, 0.0).astype(np.float64)
        values = np.where(lit, residual, 0.0).astype(np.float64)
        piston = (w * values).sum() / w.sum()
        weighted = w * np.where(lit, values - piston, 0.0)
        # ⟨Z_j, φ⟩ in the light-weighted inner product: the plain projection where every pixel
        # is lit, and where the rim is partly lit (or its light incoherent) its phase counts
        # for the light it carries, as in the residual rms.
        return self._basis.project(weighted) * (self._basis.n_valid / w[self._basis.pupil].sum())


def _settled_mean_square(closed_at: int, frames: list[int], coefficients: list) -> np.ndarray:
    """Mean over the frames from closed_at + SETTLE_FRAMES (all given, if none is that late)
    of each mode's squared coefficient."""
    values = np.asarray(coefficients, np.float64)
    settled = np.asarray(frames) >= closed_at + SETTLE_FRAMES
    return np.mean(values[settled] ** 2 if settled.any() else values**2, axis=0)


def _science_sampling(metadata: dict[str, Any]) -> float | None:
    """Science px per λ/D of a simulated session (the twin's ``science.pad_factor``)."""
    if not metadata.get("simulated"):
        return None
    simulation = (metadata.get("config") or {}).get("simulation") or {}
    return float((simulation.get("science") or {}).get("pad_factor", 4))


def _psf_reference(reader: SessionReader, shape: tuple[int, ...]) -> np.ndarray:
    data = reader.attachments.get(schemas.PSF_REFERENCE)
    if data is None:
        raise SessionReadError(f"{reader.path}: no {schemas.PSF_REFERENCE} attachment; Strehl cannot be recomputed")
    try:
        reference = np.load(io.BytesIO(data), allow_pickle=False).astype(np.float64)
    except (ValueError, SyntaxError, EOFError, OSError) as exc:  # numpy's errors for a damaged .npy header or body
        raise SessionReadError(
            f"{reader.path}: the {schemas.PSF_REFERENCE} attachment is damaged ({type(exc).__name__}); "
            "Strehl cannot be recomputed from this recording"
        ) from None
    if reference.shape != shape:
        raise SessionReadError(
            f"{reader.path}: {schemas.PSF_REFERENCE} is {reference.shape} but "
            f"{schemas.SCIENCE_IMAGE} frames are {shape}; they must share one pixel grid"
        )
    return reference
