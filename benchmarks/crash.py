"""Crash and stop figures: what a recording holds after each way a run can be ended from outside.

    python benchmarks/crash.py              # 3 runs per way
    python benchmarks/crash.py --runs 5

Each run is a closed loop on the simulated bench, recorded, in a child process that reports
every frame it finishes on a pipe; after a random delay (seeded) past the recording's start
the parent sends SIGKILL, SIGTERM, SIGHUP or SIGINT. Then the file is read back: frames the
loop finished (the last one it reported, + 1) against frames recovered (telemetry read back),
whether the file was finalised (footer and end state) and the end state's frame count, the
child's exit status. SIGKILL cannot be handled: the recording is cut short and holds what
the writer process had been handed, up to its last complete chunk; the three stop signals end
the run at a frame boundary with nothing lost. JSON: benchmarks/results/crash.json.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, write_json

CHILD = r"""
import os, sys
from benchctl.closed_loop_session import LoopRequest, run_session

report = os.fdopen(int(sys.argv[1]), "w", buffering=1)
# The 3 λ/D twin: its loop holds at r0 = 10 cm (the non-modulated one is opened by the safety
# within ~50 frames of closing, and every way would read "diverged" before the signal came).
run_session(LoopRequest(r0_550_m=0.1, config="sim-modulated", frames=100000, close_at=20,
                        out=__import__("pathlib").Path(sys.argv[2])),
            log=lambda *a: None, on_frame=lambda k, t: report.write(f"{k}\n"))
"""
WAYS = ("SIGKILL", "SIGTERM", "SIGHUP", "SIGINT")


def one_run(folder: Path, way: str, delay_frames: int) -> dict:
    from sessions.reader import SessionReader

    path = folder / f"{way}-{delay_frames}.mcap"
    read_end, write_end = os.pipe()
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(write_end), str(path)],
        pass_fds=(write_end,),
        cwd=folder,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(write_end)
    last = -1
    with os.fdopen(read_end) as frames:
        for line in frames:
            last = int(line)
            if last >= delay_frames:
                child.send_signal(getattr(signal, way))
                break
        for line in frames:  # what it finishes after the signal (a stop signal ends at a frame boundary)
            last = int(line)
    status = child.wait()
    # After a SIGKILL the writer process (its own session) still writes what it was handed.
    size, stable_since = -1, time.monotonic()
    while time.monotonic() - stable_since < 2.0:
        time.sleep(0.2)
        if path.stat().st_size != size:
            size, stable_since = path.stat().st_size, time.monotonic()
    with SessionReader(path) as reader:
        recovered = sum(1 for _ in reader.messages(["/loop/telemetry"]))
        end = reader.end_state
        truncated = reader.truncated
    path.unlink()
    return {
        "way": way,
        "frames_finished": last + 1,
        "frames_recovered": recovered,
        "lost": last + 1 - recovered,
        "finalised": not truncated,
        "end_state_frames": end["frames_run"] if end else None,
        "end_state": end["state"] if end else None,
        "exit_status": status,
    }


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3, help="runs per way of ending")
    parser.add_argument("--seed", type=int, default=2)
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "crash.json")
    args = parser.parse_args(argv)
    machine = machine_description()
    rng = np.random.default_rng(args.seed)
    rows = []
    with tempfile.TemporaryDirectory(prefix="benchctl-crash-") as name:
        folder = Path(name)
        from benchctl.calibration_store import calibrate_bench
        from benchctl.config import load_config

        here = Path.cwd()
        os.chdir(folder)
        try:
            calibrate_bench(load_config("sim-modulated"), plots=False, log=lambda *a: None)
        finally:
            os.chdir(here)
        started = time.perf_counter()
        for _ in range(args.runs):
            for way in WAYS:
                rows.append(one_run(folder, way, int(rng.integers(30, 400))))
                print(rows[-1])
    print(
        format_table(
            rows,
            [
                ("way", "ended by"),
                ("frames_finished", "frames run"),
                ("frames_recovered", "recovered"),
                ("lost", "lost"),
                ("finalised", "finalised"),
                ("end_state", "end state"),
                ("exit_status", "exit"),
            ],
        )
    )
    write_json(
        args.out,
        "crash",
        rows,
        settings={"runs": args.runs, "seed": args.seed, "wall_s": time.perf_counter() - started},
        machine=machine,
    )
    print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
