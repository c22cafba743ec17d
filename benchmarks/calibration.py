"""Calibration wall time on the simulated bench, both presets, and frames per second through
the driver layer.

    python benchmarks/calibration.py               # both presets, averages 1 and 4
    python benchmarks/calibration.py --quick       # compact, averages 1

Each row is one full ``calib.procedure.calibrate`` (dark skipped on the twin, reference,
registration, push-pull over 209 modes with one settle frame after each write, inversion) on
a bench built from the packaged ``sim.yaml`` through the driver registry, exactly as
``benchctl calibrate`` does. ``push-pull frames`` = 209 × 2 × (settle + averages) WFS grabs;
``fps`` is every WFS frame the calibration grabbed over its wall time. ``driver fps`` is a
bare SLM write + WFS grab cycle on the same bench (no calibration arithmetic), the ceiling
the procedure can reach. JSON: benchmarks/results/calibration.json.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, write_json


def _loaded(preset: str):
    from benchctl.config import load_config, write_sim_variant

    folder = Path(tempfile.mkdtemp(prefix="benchctl-calibration-"))
    return load_config(write_sim_variant(folder / f"sim-{preset}.yaml", {"preset": preset}))


def driver_fps(bench, frames: int = 100) -> float:
    import numpy as np

    rows, cols = bench.slm.pupil_slices
    phase = np.zeros((rows.stop - rows.start, cols.stop - cols.start), np.float32)
    start = time.perf_counter()
    for k in range(frames):
        phase[0, 0] = 0.01 * k  # a different image every time: nothing cached
        bench.slm.write(phase)
        bench.wfs_camera.grab()
    return frames / (time.perf_counter() - start)


def run_one(preset: str, averages: int) -> dict:
    from benchctl.calibration_store import plan_from_config
    from benchctl.config import open_bench
    from calib.procedure import calibrate

    loaded = _loaded(preset)
    plan = plan_from_config(loaded, averages=averages)
    with open_bench(loaded) as bench:
        grabbed_before = bench.wfs_camera.stats.frames
        start = time.perf_counter()
        cal = calibrate(bench, plan, log=lambda *a: None)
        wall = time.perf_counter() - start
        frames = bench.wfs_camera.stats.frames - grabbed_before
        fps = driver_fps(bench)
    return {
        "preset": preset,
        "averages": averages,
        "modes": plan.n_modes,
        "push_pull_frames": plan.n_modes * 2 * (plan.settle_frames + averages),
        "wfs_frames": frames,
        "wall_s": wall,
        "fps": frames / wall,
        "driver_fps": fps,
        "condition_number": cal.metadata["condition_number"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="compact preset, averages 1 only")
    args = parser.parse_args()
    machine = machine_description()
    cases = [("compact", 1)] if args.quick else [("compact", 1), ("compact", 4), ("paper", 1), ("paper", 4)]
    # One untimed run first: the Zernike basis, FFT plans and imports are built once per
    # process, and the first row should not carry them.
    run_one("compact", 1)
    rows = []
    for preset, averages in cases:
        rows.append(run_one(preset, averages))
        print(f"  {preset} averages {averages}: {rows[-1]['wall_s']:.1f} s", flush=True)
    table = format_table(
        rows,
        [
            ("preset", "preset"),
            ("averages", "averages"),
            ("push_pull_frames", "push-pull frames"),
            ("wfs_frames", "WFS frames"),
            ("wall_s", "wall s"),
            ("fps", "fps"),
            ("driver_fps", "driver fps"),
            ("condition_number", "cond"),
        ],
    )
    print(f"\nCalibration on the simulated bench ({machine['cpu_model']}, {machine['usable_cores']} cores)\n")
    print(table)
    path = write_json(RESULTS_DIR / "calibration.json", "calibration", rows, {"cases": cases}, machine=machine)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
