"""A trained network at batch 1 for the loop: preallocated input, no autograd, a chosen backend.

``NetworkEstimator.estimate(frame)``: frame (F, F) float32, the network input of one WFS frame
(``optics.signals.network_frame``) → (n_modes,) float32 rad rms. Backends: ``eager``,
``channels-last``, ``compile`` (torch.compile), ``onnxruntime`` (the network exported with
torch.onnx and run by ONNX Runtime's CPU provider: ``benchmarks/inference.py`` measures it the
fastest at batch 1 on a CPU; CPU only), ``half`` (weights and input in float16 on a GPU,
bfloat16 on a CPU) and ``cuda-graph`` (the batch-1 forward captured once as a CUDA graph and
replayed per frame: one launch instead of one per kernel; CUDA only) — each checked against
eager float32 at warm-up to 1e-4 of the output rms, so a backend that computes something else
is never used (half precision, 1e-3 to 1e-2 of the output rms apart, is measured by the
benchmark and refused by that rule). One intra-op thread by default (``threads``). A network
averaged over the pyramid's symmetries (``averaged_network``) runs the same way, its K frames
one batch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchctl.networks.checkpoint import CheckpointError, load_checkpoint
from benchctl.networks.symmetry import symmetrised

BACKENDS = ("eager", "channels-last", "compile", "onnxruntime", "half", "cuda-graph")
CPU_ONLY, CUDA_ONLY = ("onnxruntime",), ("cuda-graph",)
AGREEMENT = 1e-4  # of the output rms


def load_network(path: Path, device="cpu"):
    """(EstimatorNet in eval mode, float32, on ``device``; metadata) from a model checkpoint."""
    import torch

    from benchctl.networks.estimator_net import EstimatorNet

    tensors, meta = load_checkpoint(path, device)
    try:
        net = EstimatorNet(meta["architecture"], meta["config"])
        net.load_state_dict(
            {k: v.float() for k, v in tensors.items() if not k.startswith("optim.")}
            if meta.get("kind") == "model"
            else {k[6:]: v.float() for k, v in tensors.items() if k.startswith("model.")}
        )
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(
            f"{path}: weights do not fit the architecture its metadata names "
            f"({str(exc).splitlines()[0][:160]}); the file is damaged or mislabelled"
        ) from None
    return net.to(device).eval().to(torch.float32), meta


class NetworkEstimator:
    """Batch-1 estimation with a network; ``backend`` one of ``BACKENDS``."""

    def __init__(self, net, metadata: dict, backend: str = "eager", device="cpu", threads: int | None = 1):
        import torch

        self._threads = threads or 1
        if threads:
            # The loop is one thread and the recording writer has the other core: with two
            # intra-op threads each parallel region at batch 1 waits for a thread the
            # scheduler has given away, and an estimate takes seconds instead of milliseconds.
            torch.set_num_threads(threads)
        if backend not in BACKENDS:
            raise ValueError(f"unknown inference backend {backend!r}; choose one of {', '.join(BACKENDS)}")
        self.metadata, self.backend, self.device = metadata, backend, torch.device(device)
        if backend in CPU_ONLY and self.device.type != "cpu":
            raise ValueError(f"inference backend {backend!r} runs on the CPU, not on {self.device}")
        if backend in CUDA_ONLY and self.device.type != "cuda":
            raise ValueError(f"inference backend {backend!r} needs a CUDA device, not {self.device}")
        self.n_modes = int(metadata["config"]["n_outputs"])
        p, f = metadata["input"]["input_px"], metadata["input"]["frame_px"]
        self._pad = (p - f) // 2
        self._frame_px = f
        self._input = torch.zeros((1, 1, p, p), device=self.device)
        self._eager = net.to(self.device)
        self._net = self._prepare(net, backend)

    def _prepare(self, net, backend: str):
        import torch

        if backend == "channels-last":
            self._input = self._input.contiguous(memory_format=torch.channels_last)
            return net.to(memory_format=torch.channels_last)
        if backend == "compile":
            return torch.compile(net, dynamic=False)
        if backend == "onnxruntime":
            return onnx_runner(net, self._input, self._threads)
        if backend == "half":
            import copy

            dtype = half_dtype(self.device)
            self._input = self._input.to(dtype)
            return copy.deepcopy(net).to(dtype)
        if backend == "cuda-graph":
            return cuda_graph_runner(net, self._input)
        return net

    def estimate(self, frame: np.ndarray) -> np.ndarray:
        import torch

        f, pad = self._frame_px, self._pad
        with torch.inference_mode():
            self._input[0, 0, pad : pad + f, pad : pad + f].copy_(torch.from_numpy(np.asarray(frame, np.float32)))
            out = self._net(self._input)
        return np.asarray(out[0], np.float32) if isinstance(out, np.ndarray) else out[0].float().cpu().numpy()

    def warm_up(self) -> None:
        """Run once (torch.compile compiles here, not at frame 0) and check the backend against eager."""
        import torch

        rng = np.random.default_rng(0)
        frame = (rng.standard_normal((self._frame_px,) * 2) * 1e-4).astype(np.float32)
        got = self.estimate(frame)
        if self.backend != "eager":
            with torch.inference_mode():
                x = torch.zeros(self._input.shape, device=self.device)
                x[0, 0, self._pad : self._pad + self._frame_px, self._pad : self._pad + self._frame_px] = (
                    torch.from_numpy(frame)
                )
                want = self._eager(x)[0].float().cpu().numpy()
            err = float(np.sqrt(np.mean((got - want) ** 2)) / max(np.sqrt(np.mean(want**2)), 1e-30))
            if err > AGREEMENT:
                raise RuntimeError(
                    f"inference backend {self.backend!r} disagrees with eager by {err:.1e} of the "
                    f"output rms (limit {AGREEMENT:g})"
                )


def output_basis(metadata: dict):
    """The modal basis (ZernikeBasis) a network's outputs are coefficients of, from its metadata."""
    from benchctl.optics.zernike import zernike_basis

    basis = metadata["modal_basis"]
    return zernike_basis(int(basis["grid_px"]), j_max=int(basis["j_max"]), j_min=int(basis["j_min"]))


def averaged_network(net, metadata: dict, symmetries: int):
    """``net`` averaged over ``symmetries`` of the pyramid's symmetries in the output basis its
    metadata names (``benchctl.networks.symmetry.symmetrised``); ``net`` itself for 1, without
    building the basis."""
    return net if symmetries == 1 else symmetrised(net, symmetries, output_basis(metadata))


def torch_sees(device: str) -> bool:
    """Whether this torch can run on ``device`` ('cpu', 'cuda' or 'cuda:N')."""
    import torch

    if not device.startswith("cuda"):
        return True
    return torch.cuda.is_available() and int(device.partition(":")[2] or 0) < torch.cuda.device_count()


def half_dtype(device):
    """The half-precision dtype of the ``half`` backend on ``device``: float16 on a GPU,
    bfloat16 on a CPU (whose float16 kernels are few and slow)."""
    import torch

    return torch.float16 if torch.device(device).type == "cuda" else torch.bfloat16


def best_backend(device="cpu") -> str:
    """The loop's backend on ``device``: ``cuda-graph`` on a GPU; on a CPU ``onnxruntime`` where
    it and ``onnx`` import (both are dependencies; a trimmed install may lack them), else
    ``eager``."""
    import importlib.util

    import torch

    if torch.device(device).type == "cuda":
        return "cuda-graph"
    return "onnxruntime" if importlib.util.find_spec("onnxruntime") and importlib.util.find_spec("onnx") else "eager"


def cuda_graph_runner(net, static_input):
    """A callable running ``net`` on ``static_input`` (a CUDA tensor the caller fills in place) as
    one captured CUDA graph; it returns the graph's own output tensor, rewritten by each call."""
    import torch

    stream = torch.cuda.Stream(static_input.device)
    stream.wait_stream(torch.cuda.current_stream(static_input.device))
    with torch.inference_mode(), torch.cuda.stream(stream):
        for _ in range(3):  # cuDNN picks its kernels and the allocator warms before capture
            net(static_input)
    torch.cuda.current_stream(static_input.device).wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.inference_mode(), torch.cuda.graph(graph):
        output = net(static_input)

    def run(_x):
        graph.replay()
        return output

    return run


def onnx_runner(net, example, threads: int):
    """A callable (1, 1, P, P) tensor → (1, n) numpy running ``net`` exported to ONNX."""
    import tempfile
    import warnings
    from pathlib import Path

    import onnxruntime as ort
    import torch

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "net.onnx"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the exporter's notes on tracing a fixed-shape network
            torch.onnx.export(
                net, (example.contiguous(),), str(path), input_names=["x"], output_names=["y"], dynamo=False
            )
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return lambda x: session.run(None, {"x": x.numpy()})[0]
