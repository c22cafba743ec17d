"""``benchctl sessions list [DIR]`` and ``benchctl sessions compare A B ...``: one table of the
recorded sessions' summaries (Markdown, or ``--json``); ``compare`` also draws their Strehl
curves on one figure.

Every summary is recomputed from its recording (``sessions.summary``), about a second per
thousand frames; a file that cannot be read is listed as unreadable, with the reason on
stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import datetime, timezone
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    listing = actions.add_parser(
        "list",
        help="the sessions recorded in a folder, one summary row each",
        description="Summaries of every .mcap session in DIR, oldest first.",
    )
    listing.add_argument(
        "dir",
        metavar="DIR",
        type=Path,
        nargs="?",
        help="folder of recordings (default: <data_dir>/recordings of --config)",
    )
    listing.add_argument("--config", metavar="FILE", help="bench config whose data_dir holds the recordings")
    compare = actions.add_parser(
        "compare",
        help="several sessions side by side, with their Strehl curves",
        description="Summaries of the given sessions in one table and their Strehl curves on one figure.",
    )
    compare.add_argument("files", metavar="FILE", type=Path, nargs="+", help=".mcap sessions")
    compare.add_argument(
        "--plot",
        metavar="PNG",
        type=Path,
        help="overlay figure (default: benchctl-data/comparisons/<UTC time>-strehl.png)",
    )
    for sub in (listing, compare):
        sub.add_argument("--json", action="store_true", help="print the rows as one JSON list")


def run(args: argparse.Namespace) -> int:
    if args.action == "list":
        folder = args.dir if args.dir is not None else _recordings_dir(args.config)
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder}: no such folder of recordings")
        files = sorted(folder.glob("*.mcap"))
        if not files:
            print(f"{folder}: no .mcap sessions", file=sys.stderr)
    else:
        missing = [str(f) for f in args.files if not f.is_file()]
        if missing:
            raise FileNotFoundError(f"no such session file: {', '.join(missing)}")
        files = args.files
    rows, curves = _read(files)
    from sessions.compare import markdown_table

    print(json.dumps(rows) if args.json else markdown_table(rows))
    if args.action == "compare" and curves:
        from sessions.plots import plot_strehl_overlay

        path = (
            args.plot
            or Path("benchctl-data") / "comparisons" / f"{datetime.now(timezone.utc):%Y%m%dT%H%M%SZ}-strehl.png"
        )
        plot_strehl_overlay(curves, path)
        print(f"plot: {path}", file=sys.stderr if args.json else sys.stdout)
    return 0


def _read(files: list[Path]) -> tuple[list[dict], list[tuple]]:
    from sessions.compare import row_of
    from sessions.reader import SessionReader, SessionReadError
    from sessions.series import read_series
    from sessions.summary import summary_of

    rows, curves = [], []
    for path in files:
        try:
            with SessionReader(path) as reader:
                series = read_series(reader)
                rows.append(row_of(path.stem, summary_of(series, reader), reader.metadata))
        except SessionReadError as exc:
            print(f"benchctl: warning: {exc}", file=sys.stderr)
            rows.append({"session": path.stem, "state": "unreadable"})
            continue
        curves.append((path.stem, series))
    return rows, curves


def _recordings_dir(config: str | None) -> Path:
    from benchctl.calibration_store import data_dir
    from benchctl.config import load_config

    return data_dir(load_config(config)) / "recordings"
