"""The paper's closed-loop comparisons with the GCViT (Weinberger et al. 2024, sec. 4), compact preset.

    python benchmarks/gcvit_closed_loop.py --part frozen      # D/r0 = 75 frozen, no noise: residual vs frame
    python benchmarks/gcvit_closed_loop.py --part sequences   # D/r0 15/25/150, SNR 9.04/1.41/0.57, wind
    python benchmarks/gcvit_closed_loop.py --part rate        # loop rate, GCViT vs linear, recording on

``frozen``: GCViT, linear non-modulated and truth reconstructor (the 209-mode ceiling) on one
frozen screen at D/r0 = 75, gain 0.5, closed at frame 20; residual (nm, inner pupil) against
frame beside the fitting residual. ``sequences``: the paper's two layers (5 and 10 m/s at
250 Hz), gain 0.5, closed at frame 100: GCViT non-modulated against linear at 0/3/5/12 λ/D and
the truth reconstructor, mean SR and residual over the closed frames. ``rate``: frames/s of
the compact loop with recording (D/r0 = 10, frozen), GCViT and linear non-modulated,
alternating in pairs in one run. Other network checkpoints given with ``--network LABEL=FILE``
(repeatable) join the frozen comparison and the sequences under their label: a CNN (the
paper's "CNNs err at the pupil border") or another training of the GCViT. ``--leak L`` gives
every frozen and sequence run the same integrator leak (default 0, the paper's loop), on the
radial orders from ``--leak-from-order N`` up (default 1: every mode). JSON:
benchmarks/results/gcvit_closed_loop.json; PNG beside it.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, write_json

D_M = 1.5


def _config(folder: Path, modulation: float, leak: float, leak_from_order: int) -> Path:
    from benchctl.config import write_sim_variant

    path = folder / f"sim-mod{modulation:g}-leak{leak:g}-from{leak_from_order}.yaml"
    # Every estimator with the same leak, by default none (the paper's; the sim bench's is for
    # its GCViT): the comparison is of the estimators, not of the leak.
    overrides = {
        "simulation.modulation_lambda_over_d": modulation,
        "loop.leak": leak,
        "loop.leak_from_order": leak_from_order,
    }
    return write_sim_variant(path, overrides)


def run_case(
    folder: Path,
    d_over_r0: float,
    reconstructor: str,
    frames: int,
    close_at: int,
    *,
    modulation=0.0,
    snr=None,
    wind=None,
    checkpoint=None,
    record=False,
    seed=1,
    leak=0.0,
    leak_from_order=1,
) -> dict:
    from benchctl.closed_loop_session import LoopRequest, run_session

    request = LoopRequest(
        r0_550_m=D_M / d_over_r0,
        config=_config(folder, modulation, leak, leak_from_order),
        reconstructor=reconstructor,
        checkpoint=checkpoint,
        frames=frames,
        close_at=close_at,
        gain=0.5,
        snr=snr,
        wind_m_s=wind,
        record=record,
        out=folder / f"{time.time_ns()}.mcap" if record else None,
        seed=seed,
    )
    started = time.perf_counter()
    outcome = run_session(request, log=lambda *a: None)
    wall = time.perf_counter() - started
    r, s = outcome.result, outcome.summary
    closed = slice(close_at, r.frames_run)
    residual = [x for x in r.residual_nm[closed] if x is not None]
    return {
        "d_over_r0": d_over_r0,
        "reconstructor": reconstructor,
        "modulation": modulation,
        "snr": snr,
        "wind": wind,
        "leak": leak,
        "leak_from_order": leak_from_order,
        "symmetry_average": s["symmetry_average"],  # the run's own: the sim config's for the GCViT, None else
        "state": r.state,
        "frames_run": r.frames_run,
        "strehl_mean": float(np.mean(r.strehl[closed])) if r.frames_run > close_at else None,
        "residual_nm_mean": float(np.mean(residual)) if residual else None,
        "residual_nm_last50": float(np.mean(residual[-50:])) if residual else None,
        "residual_inner_nm_mean": s.get("residual_inner_rms_nm_mean_closed"),
        "fitting_nm": r.fitting_residual_nm,
        "open_loop_nm": r.open_loop_residual_nm,
        "loop_rate_hz": s.get("loop_rate_hz"),
        "wall_s": wall,
        "residual_nm": [None if x is None else float(x) for x in r.residual_nm],
    }


def frozen(
    folder: Path, frames: int, networks: dict[str, Path], leak: float = 0.0, leak_from_order: int = 1
) -> list[dict]:
    cases = [("gcvit", "gcvit", None), ("linear", "linear", None), ("truth", "truth", None)]
    cases += [(label, "gcvit", path) for label, path in networks.items()]
    rows = []
    for label, name, checkpoint in cases:
        row = run_case(
            folder,
            75.0,
            name,
            frames,
            20,
            wind=[0.0],
            checkpoint=checkpoint,
            leak=leak,
            leak_from_order=leak_from_order,
        )
        row["label"] = label
        rows.append(row)
        print(
            f"  frozen D/r0 75 {row['label']}: {row['state']}, last-50 residual {row['residual_nm_last50']}", flush=True
        )
    return rows


def sequences(
    folder: Path, frames: int, d_values, snrs, networks: dict[str, Path], leak: float = 0.0, leak_from_order: int = 1
) -> list[dict]:
    estimators = [("gcvit", "gcvit", 0.0, None)]
    estimators += [(label, "gcvit", 0.0, path) for label, path in networks.items()]
    estimators += [(f"linear {m:g} λ/D", "linear", m, None) for m in (0.0, 3.0, 5.0, 12.0)]
    estimators += [("truth", "truth", 0.0, None)]
    rows = []
    for d in d_values:
        for snr in snrs:
            for label, name, m, checkpoint in estimators:
                row = run_case(
                    folder,
                    d,
                    name,
                    frames,
                    100,
                    modulation=m,
                    snr=snr,
                    checkpoint=checkpoint,
                    leak=leak,
                    leak_from_order=leak_from_order,
                )
                row["label"] = label
                rows.append(row)
                print(f"  D/r0 {d:g} SNR {snr:g} {row['label']}: SR {row['strehl_mean']}", flush=True)
    return rows


def rate(folder: Path, frames: int, pairs: int) -> list[dict]:
    rows = []
    for i in range(pairs):
        for name in ("gcvit", "linear") if i % 2 == 0 else ("linear", "gcvit"):
            # D/r0 = 10, frozen, inside the network's training range (7.5-150): the rate does not
            # depend on the correction, but a run the safety opens would stop early.
            row = run_case(folder, 10.0, name, frames, 0, wind=[0.0], record=True)
            row["label"], row["pair"] = name, i
            rows.append(row)
            print(f"  rate pair {i} {name}: {row['loop_rate_hz']:.1f} frames/s", flush=True)
    return rows


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frozen_rows = [r for r in rows if r.get("part") == "frozen"]
    if not frozen_rows:
        return
    first = frozen_rows[0]
    leak = f"{first.get('leak', 0.0):g}"
    if first.get("leak_from_order", 1) > 1:
        leak += f" from radial order {first['leak_from_order']}"
    fig, ax = plt.subplots(figsize=(7, 4))
    for r in frozen_rows:
        ax.plot([np.nan if x is None else x for x in r["residual_nm"]], label=r["label"])
    fit = np.mean([r["fitting_nm"] for r in frozen_rows if r["fitting_nm"]])
    ax.axhline(fit, color="k", ls="--", label="209-mode fitting residual")
    ax.axvline(20, color="grey", ls=":", label="loop closed")
    ax.set(
        yscale="log",
        xlabel="frame",
        ylabel="residual (nm rms, full pupil)",
        title=f"frozen turbulence, D/r0 = 75, no noise, leak {leak}\ncompact preset, non-modulated PyWFS",
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--part", nargs="+", choices=("frozen", "sequences", "rate"), default=["frozen", "sequences", "rate"]
    )
    parser.add_argument("--frames", type=int, default=400, help="frames per run (default 400; the paper runs 1000)")
    parser.add_argument("--d-over-r0", type=float, nargs="+", default=[15.0, 25.0, 150.0])
    parser.add_argument("--snr", type=float, nargs="+", default=[9.04, 1.41, 0.57])
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument(
        "--leak",
        type=float,
        default=0.0,
        help="integrator leak of every frozen and sequence run (default 0: the paper's)",
    )
    parser.add_argument(
        "--leak-from-order",
        type=int,
        default=1,
        metavar="N",
        help="the leak acts on radial orders N and above (default 1: every mode)",
    )
    parser.add_argument(
        "--network",
        action="append",
        default=[],
        metavar="LABEL=FILE",
        help="another network checkpoint for the frozen and sequence comparisons (repeatable)",
    )
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "gcvit_closed_loop.json")
    args = parser.parse_args(argv)
    if not 0 <= args.leak < 1:
        parser.error(f"--leak {args.leak:g}: give an integrator leak per frame in [0, 1)")
    if args.leak_from_order < 1:
        parser.error(f"--leak-from-order {args.leak_from_order}: give a radial order >= 1 (1: tip/tilt)")
    networks = {}
    for item in args.network:
        label, sep, path = item.partition("=")
        if not sep or not label or not Path(path).is_file():
            parser.error(f"--network {item!r}: give LABEL=FILE with an existing checkpoint file")
        networks[label] = Path(path)
    machine = machine_description(["torch"])
    previous = json.loads(args.out.read_text())["results"] if args.out.exists() else []
    rows = [r for r in previous if r.get("part") not in args.part]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for part in args.part:
            new = {
                "frozen": lambda: frozen(folder, args.frames, networks, args.leak, args.leak_from_order),
                "sequences": lambda: sequences(
                    folder, args.frames, args.d_over_r0, args.snr, networks, args.leak, args.leak_from_order
                ),
                "rate": lambda: rate(folder, args.frames, args.pairs),
            }[part]()
            command = " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])
            rows += [{**r, "part": part, "command": command} for r in new]
    columns = [
        ("part", "part"),
        ("d_over_r0", "D/r0"),
        ("label", "estimator"),
        ("snr", "SNR"),
        ("state", "end"),
        ("strehl_mean", "SR closed"),
        ("residual_nm_mean", "residual nm"),
        ("residual_nm_last50", "last 50"),
        ("fitting_nm", "fitting nm"),
        ("loop_rate_hz", "frames/s"),
    ]
    print(format_table(rows, columns))
    write_json(args.out, "gcvit_closed_loop", rows, {"frames": args.frames, "parts": args.part}, machine=machine)
    plot(rows, args.out.with_suffix(".png"))
    print(f"written: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
