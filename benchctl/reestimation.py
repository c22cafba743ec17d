"""Re-estimation of a recorded session: its WFS frames through another (or the same) reconstructor.

The recording carries what re-estimation needs: the calibration as an attachment (the
preprocessing and the linear matrix), the bench config in its metadata, every ``/wfs/image``
and the estimate the loop computed from it (``/loop/estimate``). Each frame is preprocessed
exactly as the loop did (``Preprocessor.signal`` or ``Preprocessor.network_input``) and fed to
the reconstructor; the loop did not see these estimates, so this is open-loop estimation on
the closed loop's frames.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from benchctl.config import BenchConfig
from benchctl.optics.presets import get_preset
from benchctl.optics.units import nm_per_rad
from benchctl.reconstructors import Reconstructor, ReconstructorContext, make_reconstructor
from calib.calibration_file import Calibration, load_calibration
from calib.procedure import preprocessor_for
from sessions import schemas
from sessions.reader import ImageMessage, SessionReader, SessionReadError

CALIBRATION_ATTACHMENT = "calibration.npz"


def recorded_calibration(reader: SessionReader) -> Calibration:
    data = reader.attachments.get(CALIBRATION_ATTACHMENT)
    if data is None:
        raise SessionReadError(
            f"{reader.path}: no {CALIBRATION_ATTACHMENT} attachment; the frames cannot be preprocessed as the loop did"
        )
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / CALIBRATION_ATTACHMENT
        path.write_bytes(data)
        return load_calibration(path)


def recorded_symmetry_average(reader: SessionReader, name: str) -> int:
    """The symmetry average the recorded loop ran ``name`` with (1 where it ran another
    estimator, or was recorded before the setting existed)."""
    loop = reader.metadata.get("loop") or {}
    recorded = loop.get("reconstructor") or {}
    return int(recorded.get("symmetry_average", 1)) if recorded.get("name") == name else 1


def recorded_reconstructor(
    reader: SessionReader,
    name: str,
    checkpoint: Path | None = None,
    calibration: Calibration | None = None,
    symmetry_average: int | None = None,
) -> Reconstructor:
    """Reconstructor ``name`` built for the recorded bench (no ground truth: a replay has none),
    averaging over ``symmetry_average`` symmetries (None: as the recorded loop did), on the
    recorded loop's inference device where this machine has it, else on the CPU (a recording
    made with a GPU replays anywhere)."""
    cal = calibration if calibration is not None else recorded_calibration(reader)
    config = BenchConfig.model_validate(reader.metadata["config"])
    k = recorded_symmetry_average(reader, name) if symmetry_average is None else symmetry_average
    device = config.loop.reconstructor.device
    if device != "cpu":
        from benchctl.networks.inference import torch_sees

        device = device if torch_sees(device) else "cpu"
    loop = config.loop.with_overrides(
        reconstructor={**config.loop.reconstructor.model_dump(), "symmetry_average": k, "device": device}
    )
    config = config.model_copy(update={"loop": loop})
    context = ReconstructorContext(
        calibration=cal,
        checkpoint=checkpoint,
        preset=get_preset(config.preset),
        simulated=bool(reader.metadata.get("simulated")),
        truth=None,
        config=config,
    )
    return make_reconstructor(name, context)


def reestimates(
    reader: SessionReader, reconstructor: Reconstructor, calibration: Calibration
) -> Iterator[tuple[int, np.ndarray, np.ndarray | None]]:
    """(frame, new estimate (n_modes,), the loop's recorded estimate or None) per recorded WFS frame."""
    pre = preprocessor_for(calibration)
    to_input = pre.signal if reconstructor.input_kind == "signal" else pre.network_input
    reconstructor.warm_up()
    pending: dict[int, np.ndarray] = {}
    for message in reader.messages([schemas.WFS_IMAGE, schemas.LOOP_ESTIMATE]):
        if isinstance(message, ImageMessage):
            pending[int(message.frame_id)] = np.asarray(reconstructor.estimate(to_input(message.array)), np.float32)
            continue
        frame = int(message.data["frame"])
        new = pending.pop(frame, None)
        if new is not None:
            yield frame, new, np.asarray(message.data["modes_rad"], np.float32)
    for frame, new in sorted(pending.items()):
        yield frame, new, None


def recorded_truth_modes(reader: SessionReader) -> dict[int, np.ndarray]:
    """Frame → (n_modes,) rad rms: the Noll modes of the true residual each WFS frame saw, on a
    simulated session recorded with its truth (``/sim/truth/residual`` and its weights);
    empty otherwise."""
    from sessions.series import ModalProjector

    projector, pending, modes = ModalProjector(), {}, {}
    for message in reader.messages([schemas.TRUTH_RESIDUAL, schemas.TRUTH_WEIGHT]):
        frame = int(message.frame_id)
        if message.topic == schemas.TRUTH_RESIDUAL:
            pending[frame] = message.array
        elif frame in pending:
            modes[frame] = projector.project(pending.pop(frame), message.array).astype(np.float32)
    return modes


def reestimation_summary(
    reader: SessionReader, name: str, checkpoint: Path | None = None, symmetry_average: int | None = None
) -> dict:
    """``reconstructor``, ``frames`` re-estimated, and ``difference_nm_mean``: the mean over
    frames of the wavefront rms (nm; the modes are orthonormal, so the norm of the modal
    difference) between the new estimate and the one the loop recorded. On a simulated session
    recorded with its truth, also each one's error against the true residual's modes:
    ``truth_error_nm_mean`` (the new estimates) and ``recorded_truth_error_nm_mean`` (the
    loop's), over the frames that have both."""
    cal = recorded_calibration(reader)
    rec = recorded_reconstructor(reader, name, checkpoint, cal, symmetry_average)
    nm = nm_per_rad(float(reader.metadata["wavelength_m"]))
    truth = recorded_truth_modes(reader)
    frames, differences, new_errors, recorded_errors = 0, [], [], []
    for frame, new, recorded in reestimates(reader, rec, cal):
        frames += 1
        if recorded is not None:
            differences.append(float(np.linalg.norm(new - recorded)) * nm)
        true = truth.get(frame)
        if true is not None and len(true) == len(new):
            new_errors.append(float(np.linalg.norm(new - true)) * nm)
            if recorded is not None:
                recorded_errors.append(float(np.linalg.norm(recorded - true)) * nm)
    summary = {
        "reconstructor": name,
        "symmetry_average": getattr(rec, "symmetries", None),  # None: not a network
        "frames": frames,
        "difference_nm_mean": float(np.mean(differences)) if differences else None,
    }
    if new_errors:
        summary["truth_frames"] = len(new_errors)
        summary["truth_error_nm_mean"] = float(np.mean(new_errors))
        summary["recorded_truth_error_nm_mean"] = float(np.mean(recorded_errors)) if recorded_errors else None
    return summary
