"""Turbulence sequences: time per frame and memory against the sequence's length.

    python benchmarks/turbulence.py            # timings + memory at 1 000 / 10 000 / 100 000 frames (~3 min)
    python benchmarks/turbulence.py --quick    # memory up to 10 000 frames only

What is measured (benchctl.turbulence.TurbulenceSequence, the loop's interface, 128 px screens
across D = 1.5 m onto the loop's 128 px command grid, r0 = 10 cm, L0 = 25 m, 250 Hz):

* time per frame, frames in order as the loop asks for them, past the first 1100 frames (by
  then every layer's extrusion has its full stencil): the paper's wind (5 m/s at 0°, 10 m/s at
  90°) and one layer at 10 m/s, 30° (the rotated window is the widest: 1.37× the pupil).
  CPU time (process_time) beside wall time, since this 2-core machine is shared.
* HCIPy's InfiniteAtmosphericLayer on the same grid and wind (its extrusion along x and y;
  with its default order-5 spline sub-pixel shift, and without: whole-pixel steps),
  evolve_until + phase_for per frame, for the choice between a library and our own code.
* memory: the peak of traced allocations (tracemalloc) over a run of 1 000, 10 000 and
  100 000 frames of the paper's wind, and the screens' own buffers; they stay flat.

JSON: benchmarks/results/turbulence.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, write_json

N_PX, R0_M, D_M = 128, 0.10, 1.5
PAPER_WIND = ((5.0, 0.0), (10.0, 90.0))
OBLIQUE_WIND = ((10.0, 30.0),)


def _sequence(wind, frames: int, seed: int = 0):
    from benchctl.turbulence import TurbulenceSequence, TurbulenceSpec

    return TurbulenceSequence(
        TurbulenceSpec(
            R0_M,
            550e-9,
            D_M,
            tuple(v for v, _ in wind),
            tuple(d for _, d in wind),
            frames=frames,
            seed=seed,
            screen_px_across=N_PX,
        )
    )


def time_ours(wind, frames: int) -> dict:
    t0 = time.perf_counter()
    seq = _sequence(wind, frames + 1100)
    seq.phase(0, N_PX)
    init_s = time.perf_counter() - t0
    for k in range(1, 1100):
        seq.phase(k, N_PX)
    c0, w0 = time.process_time(), time.perf_counter()
    for k in range(1100, 1100 + frames):
        seq.phase(k, N_PX)
    return {
        "code": "benchctl",
        "wind": _label(wind),
        "first_frame_s": init_s,
        "cpu_ms_per_frame": 1e3 * (time.process_time() - c0) / frames,
        "wall_ms_per_frame": 1e3 * (time.perf_counter() - w0) / frames,
    }


def time_hcipy(wind, frames: int, interpolation: bool) -> dict | None:
    try:
        import hcipy
        import numpy as np
    except ImportError:
        return None
    grid = hcipy.make_pupil_grid(N_PX, D_M)
    cn2 = hcipy.Cn_squared_from_fried_parameter(R0_M, 550e-9)
    layers = []
    t0 = time.perf_counter()
    for v, direction in wind:
        velocity = v * np.array([np.cos(np.deg2rad(direction)), np.sin(np.deg2rad(direction))])
        layers.append(
            hcipy.InfiniteAtmosphericLayer(
                grid, cn2 / len(wind), 25.0, velocity, use_interpolation=interpolation, seed=1
            )
        )
    init_s = time.perf_counter() - t0
    for k in range(200):  # warm up
        for layer in layers:
            layer.t = k / 250
            layer.phase_for(550e-9)
    c0, w0 = time.process_time(), time.perf_counter()
    for k in range(200, 200 + frames):
        total = 0
        for layer in layers:
            layer.evolve_until(k / 250)
            total = total + layer.phase_for(550e-9)
    return {
        "code": f"HCIPy {hcipy.__version__}" + (" (order-5 shift)" if interpolation else " (whole px)"),
        "wind": _label(wind),
        "first_frame_s": init_s,
        "cpu_ms_per_frame": 1e3 * (time.process_time() - c0) / frames,
        "wall_ms_per_frame": 1e3 * (time.perf_counter() - w0) / frames,
    }


def memory(frames: int) -> dict:
    seq = _sequence(PAPER_WIND, frames, seed=3)
    seq.phase(0, N_PX)  # the extrusion matrices are made (and cached) before tracing
    tracemalloc.start()
    c0 = time.process_time()
    for k in range(frames):
        seq.phase(k, N_PX)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    buffers = sum(screen._buffer.nbytes for *_, screen in seq._flow._screens)
    return {
        "frames": frames,
        "traced_peak_mib": peak / 2**20,
        "screen_buffers_mib": buffers / 2**20,
        "cpu_s": time.process_time() - c0,
    }


def _label(wind) -> str:
    return " + ".join(f"{v:g} m/s @ {d:g}°" for v, d in wind)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="memory up to 10 000 frames only")
    parser.add_argument("--frames", type=int, default=1000, help="frames per timing (default 1000)")
    parser.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1, as the loop runs)")
    args = parser.parse_args()
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = str(args.threads)
    machine = machine_description(extra_packages=("hcipy", "cv2"))

    timings = [time_ours(PAPER_WIND, args.frames), time_ours(OBLIQUE_WIND, args.frames)]
    for interpolation in (True, False):
        row = time_hcipy(PAPER_WIND, max(100, args.frames // 5), interpolation)
        if row is not None:
            timings.append(row)
    print(
        format_table(
            timings,
            [
                ("code", "code"),
                ("wind", "wind"),
                ("first_frame_s", "first frame s"),
                ("cpu_ms_per_frame", "CPU ms/frame"),
                ("wall_ms_per_frame", "wall ms/frame"),
            ],
        )
    )
    lengths = (1000, 10_000) if args.quick else (1000, 10_000, 100_000)
    mem = [memory(n) for n in lengths]
    print()
    print(
        format_table(
            mem,
            [
                ("frames", "frames"),
                ("traced_peak_mib", "traced peak MiB"),
                ("screen_buffers_mib", "screen buffers MiB"),
                ("cpu_s", "CPU s"),
            ],
        )
    )
    path = write_json(
        RESULTS_DIR / "turbulence.json",
        "turbulence",
        {"timings": timings, "memory": mem},
        settings={
            "n_px": N_PX,
            "r0_m": R0_M,
            "diameter_m": D_M,
            "L0_m": 25.0,
            "rate_hz": 250.0,
            "timing_frames": args.frames,
        },
        machine=machine,
    )
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
