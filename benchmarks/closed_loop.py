"""Closed loop on the simulated bench: the paper's linear-reconstructor comparison, and the
loop's rate and per-stage latency with and without recording.

    python benchmarks/closed_loop.py                 # paper table (1000 frames) + timings
    python benchmarks/closed_loop.py --frames 300    # shorter sequences
    python benchmarks/closed_loop.py --timings-only  # loop rate and latency only

Paper comparison (Weinberger et al. 2024, sec. 4): two frozen-flow layers at 5 and 10 m/s
sampled at 250 Hz, D/r0 = 15 and 150 (r0 = 10 cm and 1 cm at 550 nm, D = 1.5 m), PyWFS
modulation 0, 3, 5, 12 λ/D, WFS SNR 9.04, 1.41, 0.57 (the paper's definition; the source
magnitude that gives it is solved for), gain 0.5, loop closed at frame 100, compact preset,
linear reconstructor from a noiseless push-pull calibration of each modulation, integrator
leak 0.01 (the sim default; see sim.yaml) and the paper's one-frame loop delay. Columns:
mean Strehl and mean residual over frames 100 … end (a run the divergence safety opens is
averaged up to where it stopped, and says so). PNG: benchmarks/results/closed_loop_strehl.png.

Timings (--timings-only keeps the last paper comparison in the JSON): 800 frames of the
default two-layer turbulence at D/r0 = 3 (weak enough that the non-modulated loop stays
closed for every frame; the work per frame does not depend on r0), no noise, non-modulated,
each preset, recording off and on, run as adjacent pairs (order alternating) five times; loop
rate (frames / wall time, past the first 50), the recording cost of each pair (1 - rate on /
rate off; the median pair is reported, so a neighbour's load on this shared VM hits both
runs of a pair alike), p50/p99 of each stage's time per frame from the loop's own telemetry,
and the writer process's CPU time per frame. JSON: benchmarks/results/closed_loop.json.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, write_json

D_M = 1.5
D_OVER_R0 = (15, 150)
MODULATIONS = (0.0, 3.0, 5.0, 12.0)
SNRS = (9.04, 1.41, 0.57)
STAGES = ("grab", "preprocess", "estimate", "control", "slm_write", "science", "record")


def _config(folder: Path, preset: str = "compact", modulation: float = 0.0) -> Path:
    from importlib.resources import files

    import yaml

    config = yaml.safe_load((files("benchctl") / "configs" / "sim.yaml").read_text())
    config["preset"] = preset
    config["simulation"]["modulation_lambda_over_d"] = modulation
    path = folder / f"sim-{preset}-mod{modulation:g}.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def paper_case(folder: Path, d_over_r0: float, modulation: float, snr: float, frames: int) -> dict:
    import numpy as np

    from benchctl.closed_loop_session import LoopRequest, run_session

    request = LoopRequest(
        r0_550_m=D_M / d_over_r0,
        config=_config(folder, modulation=modulation),
        frames=frames,
        close_at=100,
        gain=0.5,
        snr=snr,
        record=False,
    )
    outcome = run_session(request, log=lambda *a: None)
    r = outcome.result
    closed = slice(100, r.frames_run)
    return {
        "d_over_r0": d_over_r0,
        "modulation": modulation,
        "snr": snr,
        "frames_run": r.frames_run,
        "state": r.state,
        "strehl_mean": float(np.mean(r.strehl[closed])) if r.frames_run > 100 else None,
        "residual_nm_mean": float(np.mean(r.residual_nm[closed])) if r.frames_run > 100 else None,
        "open_loop_nm": r.open_loop_residual_nm,
        "fitting_nm": r.fitting_residual_nm,
        "strehl": [float(x) for x in r.strehl],
    }


TIMING_R0_M = 0.5  # D/r0 = 3


def timing_case(folder: Path, preset: str, record: bool, frames: int) -> dict:
    import resource

    import numpy as np

    from benchctl.closed_loop_session import LoopRequest, run_session

    stages: dict[str, list[float]] = {name: [] for name in (*STAGES, "latency")}

    def on_frame(k, telemetry):
        if k >= 50:  # past the first frames' caches and allocations
            for name in STAGES:
                stages[name].append(telemetry["timings_ms"].get(name, 0.0))
            stages["latency"].append(telemetry["latency_ms"])

    request = LoopRequest(
        r0_550_m=TIMING_R0_M,
        config=_config(folder, preset=preset),
        frames=frames,
        close_at=100,
        record=record,
        out=folder / f"{preset}-{time.time_ns()}.mcap" if record else None,
    )
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    outcome = run_session(request, log=lambda *a: None, on_frame=on_frame)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    times = np.asarray(outcome.result.frame_times_s)
    frames_run = outcome.result.frames_run
    # The whole writer process, its start-up included, over the frames it recorded.
    writer_s = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    row = {
        "preset": preset,
        "recording": record,
        "frames": frames_run,
        "state": outcome.result.state,
        "rate_hz": float((len(times) - 51) / (times[-1] - times[50])),
        "writer_cpu_ms_per_frame": 1e3 * writer_s / frames_run if record else None,
    }
    for name, values in stages.items():
        row[f"{name}_p50_ms"] = float(np.percentile(values, 50))
        row[f"{name}_p99_ms"] = float(np.percentile(values, 99))
    return row


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        len(D_OVER_R0), len(SNRS), figsize=(4 * len(SNRS), 3.2 * len(D_OVER_R0)), sharex=True, squeeze=False
    )
    for i, d in enumerate(D_OVER_R0):
        for j, snr in enumerate(SNRS):
            ax = axes[i][j]
            for row in rows:
                if row["d_over_r0"] == d and row["snr"] == snr:
                    ax.plot(row["strehl"], label=f"{row['modulation']:g} λ/D", lw=1)
            ax.axvline(100, color="0.6", ls=":", lw=1)
            ax.set_title(f"D/r0 = {d}, SNR = {snr}", fontsize=9)
            ax.set_yscale("log")
            if j == 0:
                ax.set_ylabel("Strehl (science camera)")
            if i == len(D_OVER_R0) - 1:
                ax.set_xlabel("frame")
    axes[0][0].legend(fontsize=8, title="linear, modulation", title_fontsize=8)
    fig.suptitle("Linear reconstructor, closed at frame 100, gain 0.5 (compact preset, sim bench)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000, help="frames per paper-comparison run (default 1000)")
    parser.add_argument("--timing-frames", type=int, default=800, help="frames per timing run (default 800)")
    parser.add_argument("--timings-only", action="store_true", help="skip the paper comparison")
    parser.add_argument(
        "--timing-repeats",
        type=int,
        default=5,
        help="recording off/on pairs per preset; the median run and pair are kept (default 5)",
    )
    args = parser.parse_args()
    machine = machine_description()
    work = Path(tempfile.mkdtemp(prefix="benchctl-bench-"))
    os.chdir(work)  # calibrations and recordings go under this run's own benchctl-data/
    paper_rows: list[dict] = []
    if not args.timings_only:
        cases = [(d, m, s) for d in D_OVER_R0 for m in MODULATIONS for s in SNRS]
        start = time.perf_counter()
        for n, (d, m, s) in enumerate(cases, 1):
            paper_rows.append(paper_case(work, d, m, s, args.frames))
            row = paper_rows[-1]
            print(
                f"  [{n}/{len(cases)}] D/r0 {d} mod {m:g} SNR {s}: SR {row['strehl_mean']}, "
                f"{row['state']} ({time.perf_counter() - start:.0f} s)",
                flush=True,
            )
        plot(paper_rows, RESULTS_DIR / "closed_loop_strehl.png")
        print("\nPaper comparison, linear reconstructor (mean over frames 100 … end)\n")
        print(
            format_table(
                paper_rows,
                [
                    ("d_over_r0", "D/r0"),
                    ("modulation", "mod λ/D"),
                    ("snr", "SNR"),
                    ("strehl_mean", "SR"),
                    ("residual_nm_mean", "residual nm"),
                    ("open_loop_nm", "open nm"),
                    ("fitting_nm", "fit nm"),
                    ("state", "state"),
                    ("frames_run", "frames"),
                ],
            )
        )
    # Recording off and on as adjacent pairs, the order alternating: on a shared 2-core VM one
    # run can lose a third of its rate to a neighbour (seen here), and a pair's ratio is what
    # the recording costs.
    runs: dict[tuple[str, bool], list[dict]] = {}
    costs: dict[str, list[float]] = {}
    for repeat in range(args.timing_repeats):
        for preset in ("compact", "paper"):
            pair = {}
            for record in (False, True) if repeat % 2 == 0 else (True, False):
                pair[record] = timing_case(work, preset, record, args.timing_frames)
                runs.setdefault((preset, record), []).append(pair[record])
            costs.setdefault(preset, []).append(1 - pair[True]["rate_hz"] / pair[False]["rate_hz"])
    timing_rows = []
    for (preset, record), rows in runs.items():
        median = sorted(rows, key=lambda r: r["rate_hz"])[len(rows) // 2]
        row = {**median, "rate_hz_runs": [r["rate_hz"] for r in rows]}
        if record:
            row["recording_cost"] = statistics.median(costs[preset])
            row["recording_cost_runs"] = costs[preset]
        timing_rows.append(row)
    print(f"\nLoop rate and latency ({machine['cpu_model']}, {machine['usable_cores']} cores)\n")
    columns = [
        ("preset", "preset"),
        ("recording", "rec"),
        ("rate_hz", "rate Hz"),
        ("recording_cost", "rec cost"),
        ("writer_cpu_ms_per_frame", "writer CPU ms"),
    ]
    columns += [(f"{name}_{q}_ms", f"{name} {q}") for name in (*STAGES, "latency") for q in ("p50", "p99")]
    print(format_table(timing_rows, columns))
    if args.timings_only and (RESULTS_DIR / "closed_loop.json").exists():  # keep the last paper comparison
        import json

        previous = json.loads((RESULTS_DIR / "closed_loop.json").read_text())["results"]
        paper_rows = [
            {**r, "strehl": previous["strehl_curves"][f"{r['d_over_r0']}/{r['modulation']:g}/{r['snr']}"]}
            for r in previous["paper_comparison"]
        ]
    results = {
        "paper_comparison": [{k: v for k, v in r.items() if k != "strehl"} for r in paper_rows],
        "strehl_curves": {f"{r['d_over_r0']}/{r['modulation']:g}/{r['snr']}": r["strehl"] for r in paper_rows},
        "timings": timing_rows,
    }
    path = write_json(RESULTS_DIR / "closed_loop.json", "closed_loop", results, vars(args), machine=machine)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
