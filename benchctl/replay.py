"""``benchctl replay FILE``: the summary of a recorded session, recomputed from its images."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="an .mcap session written by 'benchctl close-loop'")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    from benchctl.close_loop import format_summary
    from sessions.reader import SessionReader
    from sessions.summary import summarize

    if not args.file.is_file():
        raise FileNotFoundError(f"{args.file}: no such session file")
    with SessionReader(args.file) as reader:
        summary = summarize(reader)
    print(json.dumps(summary) if args.json else format_summary(summary))
    return 0
