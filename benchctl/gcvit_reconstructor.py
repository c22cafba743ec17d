"""The ``gcvit`` reconstructor plugin: a trained network reading the normalised WFS frame.

Without ``--checkpoint`` it loads the model shipped in the package for the bench's preset and
modulation (``benchctl/models/``); a checkpoint trained for other optics (preset, modulation,
modal basis) is refused with one line naming the difference.
"""

from __future__ import annotations

import warnings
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
    # The real bench's pyramid is not modulated.
    modulation = float(simulation.modulation_lambda_over_d) if simulation is not None else 0.0
    return OpticsSpec(
        preset=context.preset.name,
        modulation_lambda_over_d=modulation,
        wavelength_m=context.config.telescope.wavelength_m,
        grid_px=int(context.calibration.metadata.get("mode_grid_px", 128)),
    )


class NetworkReconstructor:
    """``estimate(frame)``: network input (F, F) → (n_modes,) float32 rad rms, averaged over
    ``symmetries`` of the pyramid's symmetries, on the fastest inference backend installed that
    agrees with eager (checked in ``warm_up``)."""

    input_kind = "model_frame"

    def __init__(self, net, metadata: dict, name: str, checkpoint: Path, symmetries: int = 1, device: str = "cpu"):
        from benchctl.networks.inference import NetworkEstimator, averaged_network, best_backend

        try:
            net = averaged_network(net, metadata, symmetries)
        except ValueError as exc:  # a basis without the square's symmetry: no backend can help
            raise ReconstructorError(
                f"{checkpoint}: {exc}; set loop.reconstructor.symmetry_average: 1 for this network"
            ) from None
        self.name, self.checkpoint, self._net, self._metadata = name, checkpoint, net, metadata
        self.symmetries, self.device = symmetries, device
        self.n_modes = int(metadata["config"]["n_outputs"])
        backend = best_backend(device)
        try:
            self._estimator = NetworkEstimator(net, metadata, backend=backend, device=device)
        except Exception as exc:  # an exporter or runtime that cannot take this network: eager always can
            self._fall_back(backend, exc)

    def _fall_back(self, backend: str, why: Exception) -> None:
        from benchctl.networks.inference import NetworkEstimator

        warnings.warn(
            f"inference backend {backend!r} unusable ({str(why).splitlines()[0][:120]}); running the "
            "network in eager torch",
            RuntimeWarning,
            stacklevel=3,
        )
        self._estimator = NetworkEstimator(self._net, self._metadata, backend="eager", device=self.device)

    @property
    def backend(self) -> str:
        return self._estimator.backend

    def estimate(self, x: np.ndarray) -> np.ndarray:
        return self._estimator.estimate(x)

    def warm_up(self) -> None:
        try:
            self._estimator.warm_up()
        except RuntimeError as exc:
            self._fall_back(self._estimator.backend, exc)
            self._estimator.warm_up()


def gcvit(context: ReconstructorContext) -> NetworkReconstructor:
    """Factory of the ``benchctl.reconstructors`` entry point ``gcvit``."""
    from benchctl.networks.inference import load_network

    settings = context.config.loop.reconstructor
    device = inference_device(settings.device)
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
        net, meta = load_network(path, device)
    except CheckpointError as exc:
        raise ReconstructorError(str(exc)) from None
    return NetworkReconstructor(net, meta, "gcvit", path, settings.symmetry_average, device)


def inference_device(device: str) -> str:
    """``device`` (loop.reconstructor.device) where this torch can run on it, else a
    ReconstructorError naming the setting and the fix."""
    import torch

    from benchctl.networks.inference import torch_sees

    if not torch_sees(device):
        raise ReconstructorError(
            f"loop.reconstructor.device: {device}, but this torch ({torch.__version__}) sees "
            f"{torch.cuda.device_count() if torch.cuda.is_available() else 'no'} CUDA device(s); "
            "set device: cpu, or install torch for this machine's CUDA "
            "(README, 'torch on CPU-only and GPU machines')"
        )
    return device
