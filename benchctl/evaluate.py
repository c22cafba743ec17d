"""``benchctl evaluate``: the paper's Table 1 on the held-out set, as Markdown, JSON and a PNG."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from benchctl.networks.symmetry import SYMMETRY_SETS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", type=Path, required=True, help="held-out set folder ('benchctl dataset')")
    parser.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="NAME=FILE",
        help="a network checkpoint to evaluate (repeatable); NAME defaults to the file's stem",
    )
    parser.add_argument(
        "--modulations",
        type=float,
        nargs="*",
        default=[0.0, 3.0, 5.0, 12.0],
        help="modulations of the linear reconstructor (λ/D; default 0 3 5 12)",
    )
    parser.add_argument(
        "--snrs",
        nargs="*",
        default=["none", "7", "1.41", "0.7"],
        metavar="SNR",
        help="noise levels: 'none' (noiseless) or the paper's SNR (default none 7 1.41 0.7)",
    )
    parser.add_argument(
        "--symmetry-average",
        type=int,
        nargs="+",
        choices=tuple(SYMMETRY_SETS),
        default=[1],
        metavar="K",
        help="evaluate each network alone (1) and/or averaged over K of the pyramid's symmetries, a row "
        "each (1, 2, 4 or 8; default 1)",
    )
    parser.add_argument("--samples", type=int, help="use only the first N samples")
    parser.add_argument("--out", type=Path, help="output folder (default benchctl-data/evaluation)")
    parser.add_argument("--json", action="store_true", help="print the table as one JSON object")


def run(args: argparse.Namespace) -> int:
    from benchctl.training.evaluation import evaluate, markdown, write
    from benchctl.training.heldout import read_dataset

    meta, frames, labels, r0 = read_dataset(args.dataset)
    if args.samples:
        frames, labels, r0 = frames[: args.samples], labels[: args.samples], r0[: args.samples]
    models = {}
    for item in args.model:
        name, sep, path = item.rpartition("=")
        models[name if sep else Path(path).stem] = Path(path)
    try:
        snrs = tuple(None if s.lower() == "none" else float(s) for s in args.snrs)
    except ValueError:
        raise ValueError(f"--snrs takes 'none' or numbers, got {' '.join(args.snrs)}") from None
    table, maps = evaluate(
        meta,
        frames,
        labels,
        r0,
        models,
        tuple(args.modulations),
        snrs,
        log=lambda line: print(line, file=sys.stderr),
        symmetries=tuple(dict.fromkeys(args.symmetry_average)),
    )
    paths = write(table, maps, args.out or Path.cwd() / "benchctl-data" / "evaluation")
    if args.json:
        print(json.dumps(table, allow_nan=False))
    else:
        print(markdown(table))
        print(f"written: {', '.join(str(p) for p in paths.values())}", file=sys.stderr)
    return 0
