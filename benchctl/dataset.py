"""``benchctl dataset``: the fixed, seeded held-out set in shards (resumable: rerun to complete it)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=("compact", "paper"), default="compact")
    parser.add_argument("--modulation", type=float, default=0.0, metavar="LAMBDA/D", help="PyWFS modulation, λ/D")
    parser.add_argument("--samples", type=int, default=2000, help="samples (default 2000)")
    parser.add_argument("--shard-size", type=int, default=500)
    parser.add_argument("--out", type=Path, help="folder (default benchctl-data/datasets/heldout-<preset>-mod<M>)")


def run(args: argparse.Namespace) -> int:
    from benchctl.networks.optics_spec import OpticsSpec
    from benchctl.progress import Progress
    from benchctl.training.heldout import write_dataset

    if args.samples < 1 or args.shard_size < 1:
        raise ValueError("--samples and --shard-size must be positive")
    spec = OpticsSpec(preset=args.preset, modulation_lambda_over_d=args.modulation)
    out = args.out or Path.cwd() / "benchctl-data" / "datasets" / f"heldout-{args.preset}-mod{args.modulation:g}"
    write_dataset(
        out,
        spec,
        args.samples,
        args.shard_size,
        progress=lambda n: Progress(n, "dataset", unit="shard"),
    )
    print(f"held-out set: {out} ({args.samples} samples, optics {spec.optics_hash()})")
    return 0
