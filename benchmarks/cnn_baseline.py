"""The paper's claim that the transformer beats a CNN and avoids its pupil-border errors, tested
on the compact preset with the same command and budget.

    python benchmarks/cnn_baseline.py --run gcvit-narrow=training-runs/compact-gcvit-narrow \\
        --run resnet=training-runs/compact-resnet+training-runs/compact-resnet-full --samples 100000 175000 \\
        --model resnet=training-runs/compact-resnet/model.safetensors \\
        --model gcvit-narrow=benchctl/models/compact-mod0-gcvit.safetensors

Two parts. (1) Equal budget: each run's validation rows (``log.csv``: the trainer's fixed,
noiseless, full-range validation batch, the same for every architecture), the runs trained by
``benchctl train`` with the same recipe stages and learning rates (a run continued with
``--init-from`` is given as its chain, ``DIR+DIR``); for each budget of ``--samples`` the table
compares each run's last row at or below it (an exact stage end where the budget is one).
(2) The held-out set (``benchctl dataset``), noiseless: each ``--model``'s per-mode error per
D/r0 bin and where in the pupil its error falls (rms over the border r > 0.9 R against the
inner pupil, ``benchctl.training.evaluation``), with the per-pixel error maps as a PNG. The
models of part 2 need not have the same budget (their ``samples_seen`` is in the table);
part 1 is the equal-budget comparison.

JSON: benchmarks/results/cnn_baseline.json; PNGs beside it.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, write_json

BIN_KEYS = ("val_error_nm_dr0_7.5_15", "val_error_nm_dr0_15_30", "val_error_nm_dr0_30_75", "val_error_nm_dr0_75_150.1")


def validation_rows(run_dirs: list[Path]) -> list[dict[str, float]]:
    """The validation rows (samples seen, overall and binned nm) of a training run's log.csv,
    or of a chain of runs each initialised from the one before (``--init-from``: its samples
    count from 0, so each is offset by the samples its predecessors had seen)."""
    rows: list[dict[str, float]] = []
    offset = 0
    for run_dir in run_dirs:
        last = 0
        with open(run_dir / "log.csv", newline="") as file:
            for row in csv.DictReader(file):
                last = int(row["samples_seen"])
                if row.get("val_error_nm"):
                    errors = {k: float(row[k]) for k in ("val_error_nm", *BIN_KEYS)}
                    rows.append({"samples_seen": offset + last, **errors})
        offset += last
    if not rows:
        raise SystemExit(f"{run_dirs[0]}/log.csv has no validation rows: train longer than one checkpoint interval")
    return rows


def pairs(items: list[str], what: str) -> dict[str, str]:
    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep:
            raise SystemExit(f"{what} {item!r}: give NAME=PATH")
        out[name] = path
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--run",
        action="append",
        default=[],
        metavar="NAME=DIR[+DIR...]",
        help="a training run folder, or runs each initialised from the one before, joined by +",
    )
    parser.add_argument("--samples", type=int, nargs="+", default=[100_000], help="the budgets, samples seen")
    parser.add_argument("--model", action="append", default=[], metavar="NAME=FILE", help="a model to evaluate")
    parser.add_argument("--dataset", type=Path, default=Path("benchctl-data/datasets/heldout-compact-mod0"))
    parser.add_argument("--eval-samples", type=int, default=1000)
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "cnn_baseline.json")
    args = parser.parse_args(argv)
    machine = machine_description(["torch"])

    budget = []
    curves = {}
    for name, runs in pairs(args.run, "--run").items():
        rows = curves[name] = validation_rows([Path(p) for p in runs.split("+")])
        for samples in args.samples:
            within = [r for r in rows if r["samples_seen"] <= samples]
            if not within:
                raise SystemExit(f"{runs}: no validation row at or below {samples} samples")
            budget.append(
                {"model": name, "run": runs, "budget": samples, **max(within, key=lambda r: r["samples_seen"])}
            )
    budget.sort(key=lambda r: r["budget"])

    evaluated = []
    maps = {}
    if args.model:
        from benchctl.training.evaluation import evaluate
        from benchctl.training.heldout import read_dataset

        meta, frames, labels, r0 = read_dataset(args.dataset)
        n = args.eval_samples
        models = {name: Path(path) for name, path in pairs(args.model, "--model").items()}
        table, maps = evaluate(meta, frames[:n], labels[:n], r0[:n], models, (), (None,))
        for row in table["rows"]:
            errors = row["errors"]["noiseless"]
            evaluated.append(
                {
                    "model": row["estimator"],
                    "parameters": row["parameters"],
                    "samples_seen": row.get("samples_seen"),
                    "all_nm": errors["all"][0],
                    **{f"dr0_{b}_nm": errors[b][0] for b in table["bins"] if b in errors},
                    **row["pupil_error"],
                }
            )

    print("budgets: each run's last validation row at or below the budget")
    print(
        format_table(
            budget,
            [("budget", "budget"), ("model", "model"), ("samples_seen", "samples"), ("val_error_nm", "all nm")]
            + [(k, k.removeprefix("val_error_nm_")) for k in BIN_KEYS],
        )
    )
    if evaluated:
        print("\nheld-out, noiseless")
        print(
            format_table(
                evaluated,
                [
                    ("model", "model"),
                    ("samples_seen", "samples"),
                    ("all_nm", "all nm"),
                    ("border_nm", "border nm"),
                    ("inner_nm", "inner nm"),
                    ("border_over_inner", "border/inner"),
                ],
            )
        )
    out = write_json(
        args.out,
        "cnn_baseline",
        {"budgets": budget, "heldout": evaluated},
        settings={"samples": args.samples, "runs": args.run, "models": args.model, "eval_samples": args.eval_samples},
        machine=machine,
    )
    _plot(curves, args.samples, out.with_suffix(".png"))
    if maps:
        from benchctl.training.evaluation import plot_error_maps

        plot_error_maps(maps, out.with_name(out.stem + "_maps.png"))
    print(f"\nwritten: {out}")
    return 0


def _plot(curves: dict[str, list[dict[str, float]]], budgets: list[int], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, rows in curves.items():
        samples = np.array([r["samples_seen"] for r in rows])
        axes[0].plot(samples, [r["val_error_nm"] for r in rows], "o-", label=name)
        axes[1].plot(samples, [r[BIN_KEYS[-1]] for r in rows], "o-", label=name)
    for ax, title in zip(axes, ("all D/r0 7.5-150", "D/r0 75-150"), strict=True):
        for budget in budgets:
            ax.axvline(budget, color="k", lw=0.8, ls=":")
        ax.set(xlabel="samples seen", ylabel="per-mode error (nm, validation, noiseless)", title=title, xlim=(0, None))
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
