"""``benchctl replay FILE``: the summary of a recorded session, recomputed from its images;
with ``--reconstructor`` its WFS frames are estimated again by that reconstructor; with
``--plots DIR`` the figures ``close-loop`` draws, from the same series."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchctl.networks.symmetry import SYMMETRY_SETS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="an .mcap session written by 'benchctl close-loop'")
    parser.add_argument(
        "--reconstructor",
        metavar="NAME",
        help="estimate the recorded WFS frames again with this installed reconstructor",
    )
    parser.add_argument("--checkpoint", type=Path, metavar="FILE", help="model file of that reconstructor")
    parser.add_argument(
        "--symmetry-average",
        type=int,
        choices=tuple(SYMMETRY_SETS),
        metavar="K",
        help="network reconstructor: average over K of the pyramid's symmetries (1, 2, 4 or 8; default: "
        "as the recorded loop did where it ran the same reconstructor, else 1)",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.add_argument(
        "--plots",
        type=Path,
        metavar="DIR",
        help="draw the session's figures (PNG) and save their series (series.npz) into DIR",
    )


def run(args: argparse.Namespace) -> int:
    from benchctl.files import not_a_file
    from benchctl.report import format_summary, strict_json
    from sessions.reader import SessionReader
    from sessions.series import read_series
    from sessions.summary import summary_of

    problem = not_a_file(args.file, "session file")
    if problem is not None:
        raise (FileNotFoundError if not args.file.exists() else ValueError)(problem)
    if args.reconstructor is None and (args.checkpoint is not None or args.symmetry_average is not None):
        option = "--checkpoint" if args.checkpoint is not None else "--symmetry-average"
        raise ValueError(f"{option} needs --reconstructor NAME (the reconstructor that reads it)")
    with SessionReader(args.file) as reader:
        series = read_series(reader)
        summary = summary_of(series, reader)
        if args.reconstructor is not None:
            from benchctl.reestimation import reestimation_summary

            summary["reestimation"] = reestimation_summary(
                reader, args.reconstructor, args.checkpoint, args.symmetry_average
            )
    recovered = recovery_warning(args.file, summary, reader)
    if recovered:
        print(f"benchctl: warning: {recovered}", file=sys.stderr)
    print(strict_json(summary) if args.json else format_summary(summary))
    if args.plots is not None:
        from sessions.plots import title_of, write_session_plots

        written = write_session_plots(series, args.plots, title_of(reader.metadata, args.file))
        print(
            f"plots: {args.plots}/ ({', '.join(p.name for p in written if p.suffix == '.png')})",
            file=sys.stderr if args.json else sys.stdout,
        )
    return 0


def recovery_warning(path: Path, summary: dict, reader) -> str | None:
    """One line saying what of a damaged or cut-short recording was recovered, or None."""
    if summary["damage"] is None and not reader.truncated:
        return None
    run = (reader.end_state or {}).get("frames_run")
    of = f" of the {run} the loop ran" if run is not None else ""
    why = summary["damage"] or "it was cut short (no footer); read up to its last complete chunk"
    return f"{path}: {why}; {summary['frames']} frames recovered{of}"
