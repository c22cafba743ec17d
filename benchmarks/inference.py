"""Network inference speed: batch-1 latency (what the loop pays per frame) and batch-64
throughput, for both presets' networks, per backend and thread count, on the CPU or a GPU.

    python benchmarks/inference.py                 # compact and paper, every backend, 1 and 2 threads
    python benchmarks/inference.py --quick         # compact only, no torch.compile
    python benchmarks/inference.py --device cuda   # on a GPU (results/inference_cuda.json)

Backends (``benchctl.networks.inference``): ``eager``; ``channels-last`` (NHWC tensors and
weights); ``compile`` (torch.compile, compile time reported apart); ``onnxruntime`` (the network
exported with torch.onnx, run by ONNX Runtime's CPU provider; CPU only) where ``onnx`` and
``onnxruntime`` are installed; ``half`` (weights and input in float16 on a GPU, bfloat16 on a
CPU); ``cuda-graph`` (the forward captured once per batch size as a CUDA graph and replayed;
GPU only). Every call includes the output's copy to host memory, as the loop's estimate does.
``agrees`` is the rms difference from eager float32 over the output rms on the same input (the
loop accepts ≤ 1e-4). Weights are random (speed does not depend on them). JSON:
benchmarks/results/inference.json (inference_cuda.json on a GPU).
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, time_call, write_json

NETWORKS = {"compact": ("gcvit-narrow", 96), "paper": ("gcvit-xxtiny", 224)}


def _backends(device: str, quick: bool) -> list[str]:
    names = ["eager", "channels-last"]
    if not quick:
        names.append("compile")
    if device == "cpu" and importlib.util.find_spec("onnxruntime") and importlib.util.find_spec("onnx"):
        names.append("onnxruntime")
    names.append("half")
    if device.startswith("cuda"):
        names.append("cuda-graph")
    return names


def _runner(name: str, net, x, threads: int):
    """A callable running backend ``name`` of ``net`` on ``x``'s shape, → host array."""
    import torch

    from benchctl.networks.inference import cuda_graph_runner, half_dtype, onnx_runner

    host = lambda out: out if isinstance(out, np.ndarray) else out.float().cpu().numpy()  # noqa: E731
    if name == "onnxruntime":
        run = onnx_runner(net, x.contiguous(), threads)
        return lambda t: run(t.contiguous())
    if name == "channels-last":
        model = copy.deepcopy(net).to(memory_format=torch.channels_last)
        return lambda t: host(model(t.contiguous(memory_format=torch.channels_last)))
    if name == "compile":
        model = torch.compile(copy.deepcopy(net), dynamic=False)
        return lambda t: host(model(t))
    if name == "half":
        dtype = half_dtype(x.device)
        model = copy.deepcopy(net).to(dtype)
        return lambda t: host(model(t.to(dtype)))
    if name == "cuda-graph":
        static = x.clone()
        run = cuda_graph_runner(net, static)

        def replay(t):
            static.copy_(t)
            return host(run(static))

        return replay
    return lambda t: host(net(t))


def measure(preset: str, threads: int, quick: bool, device: str = "cpu") -> list[dict]:
    import torch

    from benchctl.networks.estimator_net import EstimatorNet, architecture_config
    from benchctl.networks.gcvit import parameter_count

    torch.set_num_threads(threads)
    arch, px = NETWORKS[preset]
    torch.manual_seed(0)
    net = EstimatorNet(arch, architecture_config(arch, px, 209)).eval().to(device)
    rows = []
    for name in _backends(device, quick):
        row = {
            "preset": preset,
            "network": arch,
            "parameters_m": parameter_count(net.backbone) / 1e6,
            "backend": name,
            "device": device,
            "threads": threads,
        }
        for batch in (1, 64):
            x = torch.randn(batch, 1, px, px, device=device) * 1e-4
            with torch.inference_mode():
                want = net(x).cpu().numpy()
                t0 = time.perf_counter()
                call = _runner(name, net, x, threads)
                got = call(x)  # compiles here for torch.compile, captures for a CUDA graph
                first_s = time.perf_counter() - t0
                timing = time_call(lambda c=call, t=x: c(t), repeats=5 if batch == 64 else 20, max_time_s=20.0)
            agree = float(np.sqrt(np.mean((got - want) ** 2)) / np.sqrt(np.mean(want**2)))
            if batch == 1:
                row.update(latency_ms=timing["median_s"] * 1e3, agrees=agree, first_call_s=first_s)
            else:
                row.update(throughput_per_s=64 / timing["median_s"], agrees=max(agree, row["agrees"]))
        rows.append(row)
        print(f"  {preset} {name} x{threads}: {row['latency_ms']:.2f} ms, {row['throughput_per_s']:.0f}/s", flush=True)
    eager = {r["threads"]: r for r in rows if r["backend"] == "eager"}
    for r in rows:
        r["speedup_vs_eager"] = eager[r["threads"]]["latency_ms"] / r["latency_ms"]
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="compact only, no torch.compile")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--device", default="cpu", help="cpu (default) or cuda / cuda:N")
    parser.add_argument("--out", type=Path, help="JSON (default results/inference.json, inference_cuda.json on a GPU)")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            parser.error(f"--device {args.device}: this torch ({torch.__version__}) sees no CUDA device")
    out = args.out or RESULTS_DIR / ("inference.json" if args.device == "cpu" else "inference_cuda.json")
    rows = []
    for preset in ("compact",) if args.quick else ("compact", "paper"):
        for threads in args.threads:
            rows += measure(preset, threads, args.quick, args.device)
    columns = [
        ("preset", "preset"),
        ("network", "network"),
        ("parameters_m", "params (M)"),
        ("backend", "backend"),
        ("device", "device"),
        ("threads", "threads"),
        ("latency_ms", "batch-1 ms"),
        ("speedup_vs_eager", "vs eager"),
        ("throughput_per_s", "batch-64 /s"),
        ("agrees", "rms diff"),
        ("first_call_s", "first call s"),
    ]
    print(format_table(rows, columns))
    write_json(
        out,
        "inference",
        rows,
        {"quick": args.quick, "threads": args.threads, "device": args.device},
        machine=machine_description(["torch", "onnxruntime"]),
    )
    print(f"written: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
