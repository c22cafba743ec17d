"""Network inference speed: batch-1 latency (what the loop pays per frame) and batch-64
throughput, for both presets' networks, per backend and thread count.

    python benchmarks/inference.py                 # compact and paper, every backend, 1 and 2 threads
    python benchmarks/inference.py --quick         # compact only, no torch.compile

Backends: ``eager``; ``channels-last`` (NHWC tensors and weights); ``compile`` (torch.compile,
compile time reported apart); ``onnxruntime`` (the network exported with torch.onnx, run by
ONNX Runtime's CPU provider) where ``onnx`` and ``onnxruntime`` are installed. ``agrees`` is the
rms difference from eager over the output rms on the same input (the loop accepts ≤ 1e-4).
Weights are random (speed does not depend on them). JSON: benchmarks/results/inference.json.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, time_call, write_json

NETWORKS = {"compact": ("gcvit-narrow", 96), "paper": ("gcvit-xxtiny", 224)}


def _backends(net, quick: bool):
    import torch

    yield "eager", net
    cl = _copy(net).to(memory_format=torch.channels_last)
    yield "channels-last", cl
    if not quick:
        yield "compile", torch.compile(_copy(net), dynamic=False)
    if importlib.util.find_spec("onnxruntime") and importlib.util.find_spec("onnx"):
        yield "onnxruntime", net  # exported per batch size below


def _copy(net):
    import copy

    return copy.deepcopy(net)


def measure(preset: str, threads: int, quick: bool) -> list[dict]:
    import torch

    from benchctl.networks.estimator_net import EstimatorNet, architecture_config
    from benchctl.networks.gcvit import parameter_count
    from benchctl.networks.inference import onnx_runner

    torch.set_num_threads(threads)
    arch, px = NETWORKS[preset]
    torch.manual_seed(0)
    net = EstimatorNet(arch, architecture_config(arch, px, 209)).eval()
    rows = []
    for name, model in _backends(net, quick):
        row = {
            "preset": preset,
            "network": arch,
            "parameters_m": parameter_count(net.backbone) / 1e6,
            "backend": name,
            "threads": threads,
        }
        for batch in (1, 64):
            x = torch.randn(batch, 1, px, px) * 1e-4
            if name == "channels-last":
                x = x.contiguous(memory_format=torch.channels_last)
            with torch.inference_mode():
                want = net(x.contiguous()).numpy()
                t0 = time.perf_counter()
                call = onnx_runner(net, x.contiguous(), threads) if name == "onnxruntime" else None
                if call is None:
                    got = model(x).numpy()  # compiles here for torch.compile
                else:
                    got = call(x.contiguous())
                first_s = time.perf_counter() - t0
                xc = x.contiguous()
                fn = (lambda m=model, t=x: m(t)) if call is None else (lambda c=call, t=xc: c(t))
                timing = time_call(fn, repeats=5 if batch == 64 else 20, max_time_s=20.0)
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
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "inference.json")
    args = parser.parse_args(argv)
    rows = []
    for preset in ("compact",) if args.quick else ("compact", "paper"):
        for threads in args.threads:
            rows += measure(preset, threads, args.quick)
    columns = [
        ("preset", "preset"),
        ("network", "network"),
        ("parameters_m", "params (M)"),
        ("backend", "backend"),
        ("threads", "threads"),
        ("latency_ms", "batch-1 ms"),
        ("speedup_vs_eager", "vs eager"),
        ("throughput_per_s", "batch-64 /s"),
        ("agrees", "rms diff"),
        ("first_call_s", "first call s"),
    ]
    print(format_table(rows, columns))
    write_json(
        args.out,
        "inference",
        rows,
        {"quick": args.quick, "threads": args.threads},
        machine=machine_description(["torch", "onnxruntime"]),
    )
    print(f"written: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
