"""Closed loop on the simulated bench: the paper's linear-reconstructor comparison, and the
loop's rate and per-stage latency with and without recording.

    python benchmarks/closed_loop.py                 # paper table (1000 frames) + timings
    python benchmarks/closed_loop.py --frames 300    # shorter sequences
    python benchmarks/closed_loop.py --timings-only  # loop rate and latency only
    python benchmarks/closed_loop.py --paper-only    # the paper table only (the JSON keeps the timings)
    python benchmarks/closed_loop.py --error-budget  # the error budget (parts: --budget-parts)
    python benchmarks/closed_loop.py --live-only     # the live view's cost to the loop

Paper comparison (Weinberger et al. 2024, sec. 4): two frozen-flow layers at 5 and 10 m/s
sampled at 250 Hz, D/r0 = 15 and 150 (r0 = 10 cm and 1 cm at 550 nm, D = 1.5 m), PyWFS
modulation 0, 3, 5, 12 λ/D, WFS SNR 9.04, 1.41, 0.57 (the paper's definition; the source
magnitude that gives it is solved for), gain 0.5, loop closed at frame 100, compact preset,
linear reconstructor from a noiseless push-pull calibration of each modulation, no integrator
leak (the sim bench's is for its GCViT) and the paper's one-frame loop delay. Columns:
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

Error budget (--error-budget; JSON: benchmarks/results/error_budget.json): at D/r0 = 7.5, 15,
25 and 150, runs of --budget-frames frames (default 300, closed at frame 100: the closed frames
are the paper's integration window; means over them; fewer frames than the paper table's 1000
so that the 54 runs fit in minutes on a 2-core machine), no leak, each term the
quadrature difference of two runs' mean residuals (σ_term² = σ_run² − σ_reference²):
  fitting     the truth reconstructor (the 209-mode projection of the true residual at the WFS
              frame's time, through the same delay, controller and SLM) on frozen turbulence;
  servo-lag   truth with the paper's wind (5 and 10 m/s, one 250 Hz step per loop frame), gain
              0.5 and 0.3, sim latency 0 and 1 frame, against the frozen run;
  noise       linear at 5 λ/D (the best linear baseline) at SNR 9.04 / 1.41 / 0.57 against the
              same noiseless (the truth reconstructor reads no frame: noise cannot reach it);
  estimation  linear at 0 / 3 / 5 / 12 λ/D, noiseless, against truth at the same wind and gain;
  bench       truth at gain 0.3 at r0 = 6 / 10 / 20 cm, SR of the PSF integrated over frames
              100-300, beside the paper's bench figures (GCViT: 0.28 / 0.56 / 0.77), with the
              wind advanced by 1, 0.25 and 0.1 of a 250 Hz step per loop frame.

Live view (--live-only; JSON: benchmarks/results/closed_loop_live.json): compact preset, recording on,
``--live`` off and on with a Foxglove client (``sessions.live_client``, in its own process as
the app is) on loopback subscribed to every channel, as adjacent pairs in alternating order; the live cost is
1 - rate on / rate off of the median pair.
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

from _common import RESULTS_DIR, format_table, invocation, machine_description, write_json

D_M = 1.5
D_OVER_R0 = (15, 150)
MODULATIONS = (0.0, 3.0, 5.0, 12.0)
SNRS = (9.04, 1.41, 0.57)
STAGES = ("grab", "preprocess", "estimate", "control", "slm_write", "science", "record")


def _config(folder: Path, preset: str = "compact", modulation: float = 0.0, latency_frames: int = 0) -> Path:
    from benchctl.config import write_sim_variant

    return write_sim_variant(
        folder / f"sim-{preset}-mod{modulation:g}-lat{latency_frames}.yaml",
        {
            "preset": preset,
            "simulation.modulation_lambda_over_d": modulation,
            "simulation.latency_frames": latency_frames,
            # the linear loop's benchmark (the GCViT's: gcvit_closed_loop.py), no leak
            "loop.reconstructor.name": "linear",
            "loop.leak": 0.0,
        },
    )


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


def live_client_process(port: int, stop, counts) -> None:
    """A Foxglove client of the live view until ``stop`` is set; puts topic -> messages received."""
    from sessions.live_client import LiveClient

    client = LiveClient("127.0.0.1", port, timeout_s=600, keep_payloads=False)
    client.start()
    stop.wait()
    client.stop()
    client.join(10)
    counts.put({topic: client.counts.get(topic, 0) for topic in sorted(client.advertised)})


def timing_case(folder: Path, preset: str, record: bool, frames: int, live: bool = False) -> dict:
    import resource

    import numpy as np

    from benchctl.closed_loop_session import LoopRequest, run_session

    stages: dict[str, list[float]] = {name: [] for name in (*STAGES, "latency")}

    def on_frame(k, telemetry):
        if k >= 50:  # past the first frames' caches and allocations
            for name in STAGES:
                stages[name].append(telemetry["timings_ms"].get(name, 0.0))
            stages["latency"].append(telemetry["latency_ms"])

    import multiprocessing

    spawn = multiprocessing.get_context("spawn")
    stop, counts = spawn.Event(), spawn.Queue()
    clients = []

    def log(line: str) -> None:
        # The live view with a Foxglove client subscribed to every channel, as the app would be,
        # in its own process as the app is (a client thread here would take the loop's GIL).
        if line.startswith("live view: ws://127.0.0.1:"):
            port = int(line.split("ws://127.0.0.1:", 1)[1].split()[0])
            clients.append(spawn.Process(target=live_client_process, args=(port, stop, counts), daemon=True))
            clients[0].start()

    request = LoopRequest(
        r0_550_m=TIMING_R0_M,
        config=_config(folder, preset=preset),
        frames=frames,
        close_at=100,
        record=record,
        out=folder / f"{preset}-{time.time_ns()}.mcap" if record else None,
        live=("127.0.0.1", 0) if live else None,
    )
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    outcome = run_session(request, log=log, on_frame=on_frame)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    received = None
    if clients:
        stop.set()
        received = counts.get(timeout=60)
        clients[0].join(10)
    times = np.asarray(outcome.result.frame_times_s)
    frames_run = outcome.result.frames_run
    # The whole writer process, its start-up included, over the frames it recorded.
    writer_s = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    row = {
        "preset": preset,
        "recording": record,
        "live": live,
        "live_messages_received": received,
        "frames": frames_run,
        "state": outcome.result.state,
        "rate_hz": float((len(times) - 51) / (times[-1] - times[50])),
        "writer_cpu_ms_per_frame": 1e3 * writer_s / frames_run if record else None,
    }
    for name, values in stages.items():
        row[f"{name}_p50_ms"] = float(np.percentile(values, 50))
        row[f"{name}_p99_ms"] = float(np.percentile(values, 99))
    return row


# -- error budget -----------------------------------------------------------------------------

BUDGET_D_OVER_R0 = (7.5, 15, 25, 150)
BUDGET_PARTS = ("fitting", "servo", "noise", "estimation", "bench")
# The paper's bench (sec. 5): GCViT, gain 0.3, SR of the PSF integrated over frames 100-300.
PAPER_BENCH_SR = {0.20: 0.77, 0.10: 0.56, 0.06: 0.28}
NOISE_MODULATION = 5.0  # the best linear baseline: the loop closes where noise is added to it
WIND_SCALES = (1.0, 0.25, 0.1)  # bench part: the paper's wind advanced by this many 250 Hz steps a frame
BUDGET_CLOSE_AT = 100
BUDGET_DEFAULTS = {"gain": 0.5, "latency_frames": 0, "modulation": 0.0, "snr": None, "wind_scale": 1.0}


def budget_case(
    folder: Path,
    d_over_r0: float,
    reconstructor: str,
    frames: int,
    *,
    gain: float = 0.5,
    latency_frames: int = 0,
    modulation: float = 0.0,
    snr: float | None = None,
    wind_scale: float = 1.0,
) -> dict:
    """One closed-loop run for the error budget; wind_scale 0 is frozen turbulence."""
    import numpy as np

    from benchctl.closed_loop_session import LoopRequest, run_session

    wind = [5.0 * wind_scale, 10.0 * wind_scale] if wind_scale else [0.0]
    request = LoopRequest(
        r0_550_m=D_M / d_over_r0,
        config=_config(folder, modulation=modulation, latency_frames=latency_frames),
        reconstructor=reconstructor,
        frames=frames,
        close_at=BUDGET_CLOSE_AT,
        gain=gain,
        snr=snr,
        wind_m_s=wind,
        record=False,
    )
    outcome = run_session(request, log=lambda *a: None)
    r = outcome.result
    closed = slice(BUDGET_CLOSE_AT, r.frames_run)
    ran = r.frames_run > BUDGET_CLOSE_AT
    return {
        "d_over_r0": d_over_r0,
        "reconstructor": reconstructor,
        "gain": gain,
        "latency_frames": latency_frames,
        "modulation": modulation,
        "snr": snr,
        "wind_scale": wind_scale,
        "frames_run": r.frames_run,
        "state": r.state,
        "strehl_mean": float(np.mean(r.strehl[closed])) if ran else None,
        "residual_nm_mean": float(np.mean(r.residual_nm[closed])) if ran else None,
        "strehl_integrated": outcome.summary.get("strehl_integrated"),
        "fitting_nm": r.fitting_residual_nm,
        "open_loop_nm": r.open_loop_residual_nm,
    }


def budget_cases(parts: tuple[str, ...], d_values: tuple[float, ...]) -> list[dict]:
    """The runs each part needs, as keyword sets for ``budget_case`` (shared runs listed once)."""
    cases = []
    for d in d_values:
        if {"fitting", "servo"} & set(parts):
            cases.append(dict(d_over_r0=d, reconstructor="truth", wind_scale=0.0))
        if "estimation" in parts:
            cases.append(dict(d_over_r0=d, reconstructor="truth"))
        if "servo" in parts:
            cases += [
                dict(d_over_r0=d, reconstructor="truth", gain=g, latency_frames=lat)
                for g in (0.5, 0.3)
                for lat in (0, 1)
            ]
        if {"noise", "estimation"} & set(parts):
            cases += [dict(d_over_r0=d, reconstructor="linear", modulation=m) for m in MODULATIONS]
        if "noise" in parts:
            cases += [dict(d_over_r0=d, reconstructor="linear", modulation=NOISE_MODULATION, snr=s) for s in SNRS]
    if "bench" in parts:
        cases += [
            dict(d_over_r0=D_M / r0, reconstructor="truth", gain=0.3, wind_scale=w)
            for r0 in PAPER_BENCH_SR
            for w in WIND_SCALES
        ]
    unique: list[dict] = []
    for case in cases:
        full = {**BUDGET_DEFAULTS, **case}
        if full not in unique:
            unique.append(full)
    return unique


def _find(rows: list[dict], **keys) -> dict | None:
    want = {**BUDGET_DEFAULTS, **keys}
    for row in rows:
        if all(row[k] == v for k, v in want.items()):
            return row
    return None


def _quadrature(total: dict | None, reference: dict | None) -> float | None:
    """sqrt(σ_total² − σ_reference²) of two runs' mean residuals: the term the first adds."""
    if total is None or reference is None or total["residual_nm_mean"] is None or reference["residual_nm_mean"] is None:
        return None
    return max(total["residual_nm_mean"] ** 2 - reference["residual_nm_mean"] ** 2, 0.0) ** 0.5


def budget_terms(rows: list[dict], d_values: tuple[float, ...]) -> list[dict]:
    """Per D/r0: each term in nm (added in quadrature to the run it is measured against) and the
    mean SR of the run that carries it; '(d)' marks a run the divergence safety opened."""
    out = []
    for d in d_values:
        frozen = _find(rows, d_over_r0=d, reconstructor="truth", wind_scale=0.0)
        truth = _find(rows, d_over_r0=d, reconstructor="truth")
        noiseless = _find(rows, d_over_r0=d, reconstructor="linear", modulation=NOISE_MODULATION)
        terms = []
        if frozen:
            terms.append(("fitting (truth, frozen)", frozen["residual_nm_mean"], frozen))
        for g in (0.5, 0.3):
            for lat in (0, 1):
                run = _find(rows, d_over_r0=d, reconstructor="truth", gain=g, latency_frames=lat)
                if run:
                    terms.append((f"servo-lag (truth, gain {g}, latency {lat})", _quadrature(run, frozen), run))
        for snr in SNRS:
            run = _find(rows, d_over_r0=d, reconstructor="linear", modulation=NOISE_MODULATION, snr=snr)
            if run:
                terms.append((f"noise (linear {NOISE_MODULATION:g} λ/D, SNR {snr})", _quadrature(run, noiseless), run))
        for m in MODULATIONS:
            run = _find(rows, d_over_r0=d, reconstructor="linear", modulation=m)
            if run and truth:
                terms.append((f"estimation (linear {m:g} λ/D vs truth)", _quadrature(run, truth), run))
        for name, nm, run in terms:
            out.append(
                {
                    "d_over_r0": d,
                    "term": name,
                    "term_nm": nm,
                    "run_residual_nm": run["residual_nm_mean"],
                    "run_strehl": run["strehl_mean"],
                    "state": run["state"],
                }
            )
    return out


def bench_comparison(rows: list[dict]) -> list[dict]:
    out = []
    for r0, paper in PAPER_BENCH_SR.items():
        row = {"r0_cm": r0 * 100, "d_over_r0": D_M / r0, "paper_gcvit_sr": paper}
        for w in WIND_SCALES:
            run = _find(rows, d_over_r0=D_M / r0, reconstructor="truth", gain=0.3, wind_scale=w)
            row[f"truth_sr_x{w:g}"] = run["strehl_integrated"] if run else None
        out.append(row)
    return out


def _merge_budget(rows: list[dict], machine: dict, args) -> tuple[list[dict], list[dict], list[dict]]:
    """Merge ``rows`` into benchmarks/results/error_budget.json (runs of other parts or other
    invocations are kept unless ``rows`` has the same case again) and rewrite it atomically, so
    parts run one after the other or side by side add up; returns (runs, terms, bench)."""
    import json

    path = RESULTS_DIR / "error_budget.json"
    keys = ("d_over_r0", "reconstructor", *BUDGET_DEFAULTS)
    fresh = {tuple(r[k] for k in keys) for r in rows}
    previous = json.loads(path.read_text())["results"]["runs"] if path.exists() else []
    runs = [r for r in previous if tuple(r[k] for k in keys) not in fresh] + rows
    terms = budget_terms(runs, tuple(d for d in BUDGET_D_OVER_R0 if any(r["d_over_r0"] == d for r in runs)))
    bench = bench_comparison(runs)
    tmp = write_json(
        path.with_suffix(f".{os.getpid()}.tmp"),
        "error_budget",
        {"runs": runs, "terms": terms, "bench": bench},
        vars(args),
        machine=machine,
    )
    os.replace(tmp, path)
    return runs, terms, bench


def run_error_budget(
    work: Path, parts: tuple[str, ...], d_values: tuple[float, ...], frames: int, machine: dict, args
) -> None:
    cases = budget_cases(parts, d_values)
    rows: list[dict] = []
    start = time.perf_counter()
    for n, case in enumerate(cases, 1):
        rows.append(budget_case(work, frames=frames, **case))
        r = rows[-1]
        print(
            f"  [{n}/{len(cases)}] {case}: residual {r['residual_nm_mean']} nm, SR {r['strehl_mean']}, {r['state']} "
            f"({time.perf_counter() - start:.0f} s)",
            flush=True,
        )
        # Written after every run: an interrupted budget keeps what it measured.
        runs, terms, bench = _merge_budget(rows, machine, args)
    print(
        f"\nError budget ({frames} frames, closed at {BUDGET_CLOSE_AT}, means over the closed frames; "
        "each term added in quadrature to the run it is compared with)\n"
    )
    columns = [
        ("d_over_r0", "D/r0"),
        ("term", "term"),
        ("term_nm", "term nm"),
        ("run_residual_nm", "run residual nm"),
        ("run_strehl", "run SR"),
        ("state", "state"),
    ]
    print(format_table(terms, columns))
    print(
        "\nThe paper's bench (GCViT, gain 0.3, PSF integrated over frames 100-300) beside the truth "
        "reconstructor's ceiling (gain 0.3, same integration), the wind advanced by × 250 Hz steps a frame\n"
    )
    headers = [("r0_cm", "r0 cm"), ("d_over_r0", "D/r0"), ("paper_gcvit_sr", "paper GCViT SR")]
    print(format_table(bench, headers + [(f"truth_sr_x{w:g}", f"truth ×{w:g}") for w in WIND_SCALES]))
    print(f"wrote {RESULTS_DIR / 'error_budget.json'} ({len(runs)} runs in all)")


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
    only = parser.add_mutually_exclusive_group()
    only.add_argument("--timings-only", action="store_true", help="skip the paper comparison")
    only.add_argument(
        "--paper-only", action="store_true", help="skip the timings (the JSON keeps the last ones); for a busy machine"
    )
    parser.add_argument(
        "--live-only",
        action="store_true",
        help="only the live view's cost (recording with and without --live, a client "
        "subscribed to every channel), into closed_loop_live.json",
    )
    parser.add_argument(
        "--error-budget",
        action="store_true",
        help="run the error budget only (fitting, servo-lag, noise, estimation, the paper's bench)",
    )
    parser.add_argument(
        "--budget-parts",
        default=",".join(BUDGET_PARTS),
        help=f"comma-separated parts of the error budget (default: all: {','.join(BUDGET_PARTS)})",
    )
    parser.add_argument(
        "--budget-d-over-r0",
        default=",".join(f"{d:g}" for d in BUDGET_D_OVER_R0),
        help="comma-separated D/r0 of the error budget (default 7.5,15,25,150)",
    )
    parser.add_argument(
        "--work-dir",
        type=Path,
        help="folder for the runs' configs and calibrations (default: a new temporary one); parts run at "
        "the same time with one --work-dir share their calibrations",
    )
    parser.add_argument(
        "--budget-frames",
        type=int,
        default=300,
        help="frames per error-budget run, closed at 100 (default 300: the closed frames are the paper's "
        "integration window, 100-300)",
    )
    parser.add_argument(
        "--timing-repeats",
        type=int,
        default=5,
        help="recording off/on pairs per preset; the median run and pair are kept (default 5)",
    )
    args = parser.parse_args()
    machine = machine_description()
    work = args.work_dir.resolve() if args.work_dir else Path(tempfile.mkdtemp(prefix="benchctl-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    os.chdir(work)  # calibrations and recordings go under this run's own benchctl-data/
    if args.error_budget:
        parts = tuple(p.strip() for p in args.budget_parts.split(",") if p.strip())
        unknown = set(parts) - set(BUDGET_PARTS)
        if unknown:
            parser.error(f"unknown --budget-parts {', '.join(sorted(unknown))}; choose from {', '.join(BUDGET_PARTS)}")
        d_values = tuple(float(d) for d in args.budget_d_over_r0.split(","))
        run_error_budget(work, parts, d_values, args.budget_frames, machine, args)
        return
    if args.live_only:
        live_cost(work, args, machine)
        return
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
    for repeat in range(0 if args.paper_only else args.timing_repeats):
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
    previous = _previous_parts()
    this_run = _part_source(machine, args)
    timings_source = this_run
    if args.paper_only and previous:  # keep the last timings
        timing_rows, timings_source = previous["timings"], previous["timings_source"]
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
    paper_source = this_run
    if args.timings_only and previous:  # keep the last paper comparison
        paper_rows = [
            {**r, "strehl": previous["strehl_curves"][f"{r['d_over_r0']}/{r['modulation']:g}/{r['snr']}"]}
            for r in previous["paper_comparison"]
        ]
        paper_source = previous["paper_source"]
    results = {
        "paper_comparison": [{k: v for k, v in r.items() if k != "strehl"} for r in paper_rows],
        "strehl_curves": {f"{r['d_over_r0']}/{r['modulation']:g}/{r['snr']}": r["strehl"] for r in paper_rows},
        "paper_source": paper_source,
        "timings": timing_rows,
        "timings_source": timings_source,
    }
    path = write_json(RESULTS_DIR / "closed_loop.json", "closed_loop", results, vars(args), machine=machine)
    print(f"wrote {path}")


def _part_source(machine: dict, args) -> dict:
    """Where one part of closed_loop.json comes from: a part kept from an earlier run keeps its own."""
    return {
        **invocation(),
        "cpu_model": machine.get("cpu_model"),
        "timing_repeats": args.timing_repeats,
    }


def _previous_parts() -> dict | None:
    """The last closed_loop.json's results, each part with its source (files written before the
    parts carried one: the file's own command and date)."""
    import json

    path = RESULTS_DIR / "closed_loop.json"
    if not path.exists():
        return None
    payload = json.loads(path.read_text())
    results = payload["results"]
    whole = {
        "command": payload["command"],
        "date": payload["date"],
        "cpu_model": payload["machine"].get("cpu_model"),
        "timing_repeats": payload["settings"].get("timing_repeats"),
    }
    results.setdefault("paper_source", whole)
    results.setdefault("timings_source", whole)
    return results


def live_cost(work: Path, args, machine: dict) -> None:
    """Recording with the live view off and on (a client subscribed to every channel), compact
    preset, as adjacent pairs in alternating order; the median pair's rate ratio is the cost."""

    runs: dict[bool, list[dict]] = {False: [], True: []}
    costs = []
    for repeat in range(args.timing_repeats):
        pair = {}
        for live in (False, True) if repeat % 2 == 0 else (True, False):
            pair[live] = timing_case(work, "compact", True, args.timing_frames, live=live)
            runs[live].append(pair[live])
        costs.append(1 - pair[True]["rate_hz"] / pair[False]["rate_hz"])
    rows = []
    for live, case_rows in runs.items():
        median = sorted(case_rows, key=lambda r: r["rate_hz"])[len(case_rows) // 2]
        rows.append(
            {
                **median,
                "rate_hz_runs": [r["rate_hz"] for r in case_rows],
                **({"live_cost": statistics.median(costs), "live_cost_runs": costs} if live else {}),
            }
        )
    print(f"\nLive view cost, compact preset, recording on ({machine['cpu_model']}, {machine['usable_cores']} cores)\n")
    print(
        format_table(
            rows,
            [
                ("live", "live"),
                ("rate_hz", "rate Hz"),
                ("live_cost", "live cost"),
                ("writer_cpu_ms_per_frame", "writer CPU ms"),
                ("record_p50_ms", "record p50"),
                ("latency_p50_ms", "latency p50"),
                ("latency_p99_ms", "latency p99"),
            ],
        )
    )
    path = write_json(RESULTS_DIR / "closed_loop_live.json", "closed_loop_live", rows, vars(args), machine=machine)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
