"""The ``gcvit`` reconstructor plugin: a trained network reading the normalised WFS frame.

Without ``--checkpoint`` it loads the model shipped in the package for the bench's preset and
modulation (``benchctl/models/``); a checkpoint trained for other optics (preset, modulation,
modal basis) is refused with one line naming the difference.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

from benchctl.networks.checkpoint import CheckpointError, check_optics, read_metadata
from benchctl.networks.optics_spec import OpticsSpec
from benchctl.reconstructors import ReconstructorContext, ReconstructorError


def packaged_model(preset: str, modulation_lambda_over_d: float) -> Path:
    """The shipped model for a preset and modulation (ReconstructorError where none ships)."""
    name = f"{preset}-mod{modulation_lambda_over_d:g}-gcvit.safetensors"
    path = Path(str(resources.files("benchctl") / "models" / name))
    if not path.is_file():
        raise ReconstructorError(
            f"no GCViT ships for the {preset} preset at modulation {modulation_lambda_over_d:g} "
            f"λ/D; train one ('benchctl train --preset {preset} --modulation "
            f"{modulation_lambda_over_d:g}') and pass it with --checkpoint"
        )
    return path


def bench_optics(context: ReconstructorContext) -> OpticsSpec:
    """The optics a network must have been trained for on this bench."""
    simulation = context.config.simulation
    if simulation is None:
        modulation = 0.0  # the real bench's pyramid is not modulated
    elif isinstance(simulation, dict):
        modulation = float(simulation.get("modulation_lambda_over_d", 0.0))
    else:
        modulation = float(simulation.modulation_lambda_over_d)
    return OpticsSpec(
        preset=context.preset.name,
        modulation_lambda_over_d=modulation,
        wavelength_m=context.config.telescope.wavelength_m,
        grid_px=int(context.calibration.metadata.get("mode_grid_px", 128)),
    )


class NetworkReconstructor:
    """``estimate(frame)``: network input (F, F) → (n_modes,) float32 rad rms."""

    input_kind = "model_frame"

    def __init__(self, estimator, name: str, checkpoint: Path):
        self.name, self.checkpoint, self._estimator = name, checkpoint, estimator
        self.n_modes = estimator.n_modes

    def estimate(self, x: np.ndarray) -> np.ndarray:
        return self._estimator.estimate(x)

    def warm_up(self) -> None:
        self._estimator.warm_up()


def gcvit(context: ReconstructorContext) -> NetworkReconstructor:
    """Factory of the ``benchctl.reconstructors`` entry point ``gcvit``."""
    from benchctl.networks.inference import NetworkEstimator, load_network

    spec = bench_optics(context)
    path = (
        Path(context.checkpoint) if context.checkpoint else packaged_model(spec.preset, spec.modulation_lambda_over_d)
    )
    try:
        check_optics(
            path,
            read_metadata(path),
            spec.optics_hash(),
            f"{spec.preset}, modulation {spec.modulation_lambda_over_d:g} λ/D",
        )
        net, meta = load_network(path)
    except CheckpointError as exc:
        raise ReconstructorError(str(exc)) from None
    return NetworkReconstructor(NetworkEstimator(net, meta, backend="eager"), "gcvit", path)
