"""The README's example session figures: the README's first command, run and replayed.

    python benchmarks/session_plots.py

Runs ``benchctl close-loop --r0 6cm`` (the packaged sim bench: its GCViT, the paper's wind,
1000 frames closed at frame 100) in a scratch folder, then ``benchctl replay <recording> --plots
benchmarks/results/session_plots`` and a comparison with the same run at gain 0.3
(``sessions compare``, the overlay PNG beside them). The figures in the README are these
files; the JSON holds both summaries. JSON: benchmarks/results/session_plots.json.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, machine_description, write_json

OUT = RESULTS_DIR / "session_plots"


def _benchctl(*args: str) -> str:
    from benchctl.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        status = main(list(args))
    if status != 0:
        raise SystemExit(f"benchctl {' '.join(args)} exited {status}:\n{out.getvalue()}")
    return out.getvalue()


def main() -> None:
    machine = machine_description(["matplotlib"])
    work = Path(tempfile.mkdtemp(prefix="benchctl-plots-"))
    os.chdir(work)
    runs = {}
    for gain in ("0.5", "0.3"):
        recording = work / f"r0-6cm-gain{gain}.mcap"
        _benchctl(
            "close-loop",
            "--r0",
            "6cm",
            "--gain",
            gain,
            "--out",
            str(recording),
            "--no-plots",
        )
        runs[gain] = recording
    _benchctl("replay", str(runs["0.5"]), "--plots", str(OUT))
    (OUT / "series.npz").unlink()  # the figures' numbers: the recording's, not kept in the repository
    rows = json.loads(
        _benchctl("sessions", "compare", *map(str, runs.values()), "--json", "--plot", str(OUT / "compare_strehl.png"))
    )
    for row in rows:
        print(row, file=sys.stderr)
    path = write_json(
        RESULTS_DIR / "session_plots.json",
        "session_plots",
        rows,
        settings={"command": "close-loop --r0 6cm --gain G", "gains": list(runs)},
        machine=machine,
    )
    print(f"wrote {OUT}/ and {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
