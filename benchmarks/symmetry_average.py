"""What averaging the GCViT over the pyramid's symmetries costs: network time and loop rate.

    python benchmarks/symmetry_average.py             # latency K = 1, 2, 4, 8; loop rate K = 1, 2, 4
    python benchmarks/symmetry_average.py --pairs 1   # one loop run per K

``latency``: the shipped network's batch-1 estimate through the loop's estimator
(``NetworkEstimator``, one thread) averaged over K symmetries, on ONNX Runtime (the loop's
backend) and eager torch, median of repeated calls on one fixed frame. ``loop``: the plain
``benchctl close-loop --r0 6cm`` (the sim bench, its wind, 1000 frames, recording on) at
``--symmetry-average K``, the K in turn and in reverse order on the next pass, so a machine that
slows down during the run does not favour one K: frames/s, dropped frames, residual and Strehl
over the closed frames. What K buys in correction: ``main_command.py``'s ``symmetries`` rows
and ``benchctl evaluate --symmetry-average``. JSON: benchmarks/results/symmetry_average.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, time_call, write_json


def latency(ks: list[int]) -> list[dict]:
    from benchctl.gcvit_reconstructor import packaged_model
    from benchctl.networks.inference import NetworkEstimator, averaged_network, best_backend, load_network

    net, meta = load_network(packaged_model("compact", 0.0))
    frame_px = meta["input"]["frame_px"]
    frame = (np.random.default_rng(0).standard_normal((frame_px, frame_px)) * 1e-3).astype(np.float32)
    rows = []
    for backend in dict.fromkeys([best_backend(), "eager"]):
        for k in ks:
            estimator = NetworkEstimator(averaged_network(net, meta, k), meta, backend=backend)
            estimator.warm_up()
            t = time_call(lambda e=estimator: e.estimate(frame), repeats=30, min_time_s=1.0)
            rows.append({"part": "latency", "backend": backend, "symmetries": k, "latency_ms": 1e3 * t["median_s"]})
            print(f"  latency {backend} K={k}: {rows[-1]['latency_ms']:.2f} ms", flush=True)
    return rows


def loop(ks: list[int], pairs: int, frames: int) -> list[dict]:
    from benchctl.closed_loop_session import LoopRequest, run_session

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)  # the calibration and recordings go under this run's own benchctl-data/
        for i in range(pairs):
            for k in ks if i % 2 == 0 else ks[::-1]:
                request = LoopRequest(
                    r0_550_m=0.06, symmetry_average=k, frames=frames, out=Path(tmp) / f"k{k}-{i}.mcap", force=True
                )
                s = run_session(request, log=lambda *a: None).summary
                rows.append(
                    {
                        "part": "loop",
                        "symmetries": k,
                        "pass": i,
                        "state": s["state"],
                        "frames": s["frames"],
                        "loop_rate_hz": s["loop_rate_hz"],
                        "latency_ms_p50": s["latency_ms_p50"],
                        "dropped_frames": s["dropped_frames"],
                        "residual_nm": s["residual_rms_nm_mean_closed"],
                        "strehl": s["strehl_mean_closed"],
                    }
                )
                print(f"  loop K={k} pass {i}: {s['loop_rate_hz']:.1f} frames/s", flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=2, help="loop runs per K (default 2)")
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "symmetry_average.json")
    args = parser.parse_args(argv)
    out = args.out.resolve()
    machine = machine_description(["torch", "onnxruntime"])
    rows = latency([1, 2, 4, 8]) + loop([1, 2, 4], args.pairs, args.frames)
    columns = [
        ("part", "part"),
        ("backend", "backend"),
        ("symmetries", "K"),
        ("latency_ms", "batch-1 ms"),
        ("loop_rate_hz", "frames/s"),
        ("dropped_frames", "dropped"),
        ("residual_nm", "residual nm"),
        ("strehl", "SR"),
    ]
    print(format_table(rows, columns))
    write_json(out, "symmetry_average", rows, {"pairs": args.pairs, "frames": args.frames}, machine=machine)
    print(f"written: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
