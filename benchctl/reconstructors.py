"""Reconstructor plugins: the estimator seam of the loop.

A reconstructor turns one WFS frame into the modal residual (n_modes,) float32, rad rms in
the calibration's command basis (Noll j = 2 .., each mode 1 rad rms on the pupil), as the
linear reconstructor reads it: the estimate of the residual phase the WFS saw, which the
integrator subtracts (``c ← c − gain·estimate``). It declares which input it reads:

- ``"signal"``: the valid-pixel signal (n_valid,) of ``Preprocessor.signal``
  (S = I/ΣI_valid − I0/ΣI0_valid, the calibrated matrix's input);
- ``"model_frame"``: the network input (F, F) of ``Preprocessor.network_input``
  (``benchctl.optics.signals.network_frame`` of the model-grid frame against the
  calibration's reference), the one definition the loop, the data generator and replay share.

Every reconstructor, the built-in ones included, is an entry point of the group
``benchctl.reconstructors``: a callable ``factory(context: ReconstructorContext) ->
Reconstructor``::

    [project.entry-points."benchctl.reconstructors"]
    my-net = "mypkg.estimator:make_my_net"

The factory does no heavy work beyond loading what it needs (a checkpoint); ``warm_up()`` is
called once before frame 0 (compile, allocate, first inference) so frame 0 is not slower.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

ENTRY_POINT_GROUP = "benchctl.reconstructors"
INPUT_KINDS = ("signal", "model_frame")


@runtime_checkable
class Reconstructor(Protocol):
    name: str
    input_kind: Literal["signal", "model_frame"]
    n_modes: int

    def estimate(self, x: np.ndarray) -> np.ndarray:
        """Modal residual (n_modes,) float32, rad rms, from one input (see ``input_kind``)."""
        ...

    def warm_up(self) -> None:
        """Called once before frame 0; may do nothing."""
        ...


@dataclass(frozen=True)
class ReconstructorContext:
    """What a factory may use to build its reconstructor.

    ``calibration``: calib.calibration_file.Calibration of the bench (its reference, valid
    mask, registration, matrix and ``metadata["n_modes"]``); ``checkpoint``: the file asked
    for with ``--checkpoint`` / ``loop.reconstructor.checkpoint`` (None: the factory's
    default); ``preset``: benchctl.optics.presets.Preset of the bench; ``simulated``: whether
    the bench is the simulated twin; ``truth``: on a simulated bench, the ground truth of what
    the WFS saw (``residual_modes()`` → (n_modes,) rad rms, benchctl.loop.truth.WavefrontTruth),
    else None; ``config``: the validated bench config (benchctl.config.BenchConfig).
    """

    calibration: Any
    checkpoint: Path | None
    preset: Any
    simulated: bool
    truth: Any
    config: Any

    @property
    def n_modes(self) -> int:
        return int(self.calibration.metadata["n_modes"])


class ReconstructorError(ValueError):
    """A reconstructor that cannot be had: unknown name, failed import, wrong inputs, refused bench."""


class EstimateError(RuntimeError):
    """A reconstructor returned something the loop cannot apply (wrong shape, NaN): the run ends as a fault."""


def _entry_points() -> dict[str, Any]:
    found: dict[str, Any] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, ep)
    return found


def available() -> list[str]:
    """Names of the installed reconstructors, without importing them."""
    return sorted(_entry_points())


def make_reconstructor(name: str, context: ReconstructorContext) -> Reconstructor:
    """The reconstructor registered as ``name``, built for ``context`` and checked against the seam."""
    eps = _entry_points()
    if name not in eps:
        raise ReconstructorError(
            f"no reconstructor named {name!r} is installed (available: "
            f"{', '.join(sorted(eps)) or 'none'}); choose one of them with --reconstructor "
            "or loop.reconstructor.name, or install the package that provides it"
        )
    try:
        factory = eps[name].load()
    except Exception as exc:  # an import failure in a plugin is the plugin's: say so
        raise ReconstructorError(f"reconstructor {name!r} ({eps[name].value}) failed to import: {exc}") from exc
    rec = factory(context)
    target = eps[name].value
    if not isinstance(rec, Reconstructor):
        missing = [a for a in ("name", "input_kind", "n_modes", "estimate", "warm_up") if not hasattr(rec, a)]
        raise ReconstructorError(
            f"reconstructor {name!r} ({target}) built a {type(rec).__name__} without "
            f"{', '.join(missing)}; it is not a benchctl reconstructor"
        )
    if rec.input_kind not in INPUT_KINDS:
        raise ReconstructorError(
            f"reconstructor {name!r} ({target}) reads {rec.input_kind!r}; expected one of {', '.join(INPUT_KINDS)}"
        )
    if rec.n_modes != context.n_modes:
        raise ReconstructorError(
            f"reconstructor {name!r} estimates {rec.n_modes} modes but the calibration "
            f"commands {context.n_modes}; use a checkpoint trained for {context.n_modes} modes "
            "or calibrate with --modes to match"
        )
    return rec


# -- built-in reconstructors (registered in pyproject.toml like any other) -------------------


class LinearReconstructor:
    """The calibrated reconstructor matrix (n_modes, n_valid): one MVM of the signal.

    The ``linear`` factory filters the pupil-rim directions out of it (``loop.rim_filter_energy``,
    benchmarks/pupil_rim.py): directions the sensor cannot hold in closed loop.
    """

    name = "linear"
    input_kind = "signal"

    def __init__(self, matrix: np.ndarray):
        self.matrix = np.ascontiguousarray(matrix, np.float32)
        self.n_modes = self.matrix.shape[0]

    def estimate(self, x: np.ndarray) -> np.ndarray:
        return self.matrix @ x

    def warm_up(self) -> None:
        pass


def linear(context: ReconstructorContext) -> LinearReconstructor:
    if context.checkpoint is not None:
        raise ReconstructorError(
            f"the linear reconstructor takes no checkpoint (got {context.checkpoint}): its "
            "matrix is the calibration's; leave --checkpoint out"
        )
    matrix = context.calibration.reconstructor
    fraction = context.config.loop.rim_filter_energy if context.config is not None else None
    if fraction is not None:
        from benchctl.loop.modal_filter import rim_filter
        from benchctl.optics.zernike import zernike_basis

        meta = context.calibration.metadata
        basis = zernike_basis(int(meta["mode_grid_px"]), j_max=context.n_modes + 1)
        matrix = rim_filter(basis, context.preset.subpupil_px, fraction) @ matrix
    return LinearReconstructor(matrix)


class TruthReconstructor:
    """Simulation only: the modal projection of the residual phase the WFS frame saw, read
    from the simulated bench's ground truth instead of the frame; it goes through the same
    delay, controller and SLM as any estimator, so it is the ceiling of all of them."""

    name = "truth"
    input_kind = "signal"

    def __init__(self, truth: Any, n_modes: int):
        self.truth, self.n_modes = truth, n_modes

    def estimate(self, x: np.ndarray) -> np.ndarray:
        return self.truth.residual_modes()

    def warm_up(self) -> None:
        self.truth.prepare()


def truth(context: ReconstructorContext) -> TruthReconstructor:
    if not context.simulated or context.truth is None:
        raise ReconstructorError(
            "the truth reconstructor reads the simulated bench's ground truth, which a real "
            "bench (or a replay) does not have; use --reconstructor linear or a trained network"
        )
    if context.checkpoint is not None:
        raise ReconstructorError(
            f"the truth reconstructor takes no checkpoint (got {context.checkpoint}); leave --checkpoint out"
        )
    return TruthReconstructor(context.truth, context.n_modes)
