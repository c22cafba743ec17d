"""Soak: many thousand recorded closed-loop frames on the simulated bench with every fault the
twins can inject, and nothing lost beyond the faults.

    python benchmarks/soak.py                    # 20 000 frames (sessions of 2500)
    python benchmarks/soak.py --frames 600 --session-frames 300 --out /tmp/soak.json   # the CI form

Faults are drawn from a seeded generator at configured rates per loop frame: WFS timeouts,
WFS stuck frames, science timeouts, WFS device frame drops (every n-th frame id), SLM write
errors, SLM disconnects. A write error or a disconnect ends the session ("fault", SLM flat,
recording finalised), and the next session opens the devices again: the reconnect. Each
session records an MCAP file, read back afterwards. The turbulence is r0 = 10 cm at 550 nm
(D/r0 = 15) with the paper's wind on the twin with a 3 λ/D modulated PyWFS, whose linear
loop holds there (README, closed-loop table): on the default non-modulated twin that loop
is opened by the divergence safety within about fifty frames of closing, and a soak of
100-frame sessions would not exercise a long one.

Per session and in total: frames produced (the loop's) against frames recorded (telemetry
messages and WFS images read back from the file), faults injected (from the drawn schedule,
counted over the frames the session reached) against faults reported (the end-state record
in the recording), messages the recorder dropped. Over time: loop rate and latency p99 per
window of frames, and the resident memory of every process (the loop's, the recording
writer's) sampled as the run goes. Nothing here is asserted; ``tests/test_soak.py`` runs the
short form and asserts the accounting. JSON: benchmarks/results/soak.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, write_json

# Grabs and writes the twins count before loop frame 0 (drivers.sim.faults numbers them from
# open()): the registration check takes 1 settle + 10 reference WFS frames and writes one
# flat; the SLM's write 0 is open()'s flat, write 2 the first turbulence frame. So loop frame
# k is WFS grab k + 12, science grab k + 1, and ends with SLM write k + 3.
PRE_LOOP_WFS_GRABS = 11
PRE_LOOP_SLM_WRITES = 3

DEFAULT_RATES = {  # per loop frame
    "wfs_timeout": 2e-3,
    "wfs_stuck": 2e-3,
    "science_timeout": 1e-3,
    "slm_write_error": 3e-4,
    "slm_disconnect": 2e-4,  # about ten sessions ended by the SLM in 20 000 frames: the reconnect, exercised
}
DROP_EVERY = 997  # the WFS twin skips every n-th device frame id
# The 3 λ/D linear loop without a leak: a loop that holds at D/r0 = 15.
SOAK_BENCH = {"simulation.modulation_lambda_over_d": 3.0, "loop.reconstructor.name": "linear", "loop.leak": 0.0}


def schedule(rng: np.random.Generator, frames: int, rates: dict[str, float]) -> dict[str, list[int]]:
    """Loop frames at which each fault fires (sorted, at most one fault per frame and device)."""
    drawn = {kind: sorted(int(k) for k in np.flatnonzero(rng.random(frames) < rate)) for kind, rate in rates.items()}
    # One WFS fault per frame (a stuck grab that also times out is one fault, not two), and none
    # stuck before frame 2: the loop tells a stuck frame by the two SLM writes before it.
    drawn["wfs_stuck"] = [k for k in drawn["wfs_stuck"] if k not in set(drawn["wfs_timeout"]) and k > 1]
    return drawn


def session_config(folder: Path, index: int, faults: dict[str, list[int]], drop_every: int) -> Path:
    from benchctl.config import write_sim_variant

    slm_writes = [k + PRE_LOOP_SLM_WRITES for k in faults["slm_write_error"]]
    disconnects = [k + PRE_LOOP_SLM_WRITES for k in faults["slm_disconnect"]]
    return write_sim_variant(
        folder / f"soak-{index}.yaml",
        {
            **SOAK_BENCH,
            "slm.settings.faults": {
                "write_error_at_writes": slm_writes,
                "disconnect_at_write": disconnects[0] if disconnects else None,
            },
            "wfs_camera.settings.faults": {
                "timeout_at_frames": [k + PRE_LOOP_WFS_GRABS + 1 for k in faults["wfs_timeout"]],
                "stuck_at_frames": [k + PRE_LOOP_WFS_GRABS + 1 for k in faults["wfs_stuck"]],
                "drop_every": drop_every,
            },
            "science_camera.settings.faults": {"timeout_at_frames": [k + 1 for k in faults["science_timeout"]]},
        },
    )


def expected_drops(delivered_before: int, delivered_total: int, every: int) -> int:
    """Device frame ids the WFS twin skips while delivering frames delivered_before+1 ...
    delivered_total: it skips id n·every, so ids run one ahead per skip (independent count)."""

    def skipped(delivered: int) -> int:
        frame_id, skips = 0, 0
        for _ in range(delivered):
            frame_id += 1
            if frame_id % every == 0:
                frame_id += 1
                skips += 1
        return skips

    return skipped(delivered_total) - skipped(delivered_before)


def rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def children(pid: int) -> list[int]:
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def injected_counts(faults: dict[str, list[int]], frames_run: int) -> dict[str, int]:
    """Faults of the schedule that fired within the frames a session ran. An SLM fault ends
    the session during the frame it fires in, so that frame is not finished but counted."""
    reached = frames_run + 1
    counts = {
        "wfs_camera timeout": sum(k < reached for k in faults["wfs_timeout"]),
        "wfs_camera stuck": sum(k < reached for k in faults["wfs_stuck"]),
        "science_camera timeout": sum(k < reached for k in faults["science_timeout"]),
        "slm error": sum(k < reached for k in faults["slm_write_error"]),
        "slm disconnected": int(any(k < reached for k in faults["slm_disconnect"][:1])),
    }
    return {key: n for key, n in counts.items() if n}


def run_soak(
    total_frames: int,
    session_frames: int,
    rates: dict[str, float],
    seed: int,
    window: int,
    folder: Path,
    drop_every: int = DROP_EVERY,
    log=print,
    after_session=None,
) -> dict:
    """Sessions until ``total_frames`` loop frames have run; ``after_session(results)`` gets
    the results so far after each (the full soak takes long: partial figures are kept)."""
    from benchctl.calibration_store import calibrate_bench
    from benchctl.closed_loop_session import LoopRequest, run_session
    from benchctl.config import load_config, write_sim_variant
    from sessions.reader import SessionReader

    os.chdir(folder)
    bench = write_sim_variant(folder / "soak-bench.yaml", SOAK_BENCH)
    calibration = calibrate_bench(load_config(bench), plots=False, log=lambda *a: None)
    rng = np.random.default_rng(seed)
    sessions, samples, windows = [], [], []
    done, started = 0, time.perf_counter()
    while done < total_frames:
        frames = min(session_frames, total_frames - done)
        faults = schedule(rng, frames, rates)
        config = session_config(folder, len(sessions), faults, drop_every)
        sampler = _Sampler(done, window, windows, samples)
        lines: list[str] = []
        outcome = run_session(
            LoopRequest(
                r0_550_m=0.1, config=config, calibration=calibration, frames=frames, close_at=min(50, frames - 1)
            ),
            log=lines.append,
            on_frame=sampler,
        )
        result = outcome.result
        with SessionReader(outcome.path) as reader:
            counts = {topic: n for topic, (_, n) in reader.topics().items()}
            reported = dict(reader.end_state["fault_counts"])
        delivered_before = PRE_LOOP_WFS_GRABS
        grabs_run = result.frames_run + (1 if result.state == "fault" else 0)
        wfs_timeouts = sum(k < grabs_run for k in faults["wfs_timeout"])
        delivered = PRE_LOOP_WFS_GRABS + grabs_run - wfs_timeouts
        injected = injected_counts(faults, result.frames_run)
        drops = expected_drops(delivered_before, delivered, drop_every)
        if drops:
            injected["wfs_camera dropped"] = drops
        dropped_reported = sum(int(f["detail"].split()[0]) for f in result.faults if f["kind"] == "dropped")
        # A lost SLM also fails the executor's flattening: a consequence, not a fault injected.
        reported_by_kind = {k: v for k, v in reported.items() if k not in ("wfs_camera dropped", "slm flatten_failed")}
        if dropped_reported:
            reported_by_kind["wfs_camera dropped"] = dropped_reported
        recording_lost = [line for line in lines if "dropped" in line and "recording" in line]
        sessions.append(
            {
                "session": len(sessions),
                "state": result.state,
                "frames_produced": result.frames_run,
                "telemetry_recorded": counts.get("/loop/telemetry", 0),
                "wfs_images_recorded": counts.get("/wfs/image", 0),
                "wfs_images_expected": result.frames_run
                - injected.get("wfs_camera timeout", 0)
                - injected.get("wfs_camera stuck", 0),
                "faults_injected": injected,
                "faults_reported": reported_by_kind,
                "recorder_dropped_messages": len(recording_lost),
                "file_mib": outcome.path.stat().st_size / 2**20,
            }
        )
        log(
            f"session {len(sessions) - 1}: {result.state} after {result.frames_run} frames; injected {injected}, "
            f"reported {reported_by_kind}"
        )
        outcome.path.unlink()  # ~1 GB per 2500 frames: read back, then freed
        done += max(result.frames_run, 1)
        if after_session is not None:
            after_session(_results(sessions, windows, samples, time.perf_counter() - started))
    return _results(sessions, windows, samples, time.perf_counter() - started)


def _results(sessions: list, windows: list, samples: list, elapsed: float) -> dict:
    totals = {
        "frames_produced": sum(s["frames_produced"] for s in sessions),
        "telemetry_recorded": sum(s["telemetry_recorded"] for s in sessions),
        "wfs_images_recorded": sum(s["wfs_images_recorded"] for s in sessions),
        "wfs_images_expected": sum(s["wfs_images_expected"] for s in sessions),
        "faults_injected": _sum_counts(s["faults_injected"] for s in sessions),
        "faults_reported": _sum_counts(s["faults_reported"] for s in sessions),
        "sessions": len(sessions),
        "sessions_ended_by_slm_fault": sum(s["state"] == "fault" for s in sessions),
        "recorder_dropped_messages": sum(s["recorder_dropped_messages"] for s in sessions),
        "wall_s": elapsed,
    }
    return {"totals": totals, "sessions": sessions, "windows": windows, "memory": samples}


class _Sampler:
    """The loop's ``on_frame``: loop rate and latency p99 per ``window`` frames, and the
    resident memory of the loop process and its children (the recording writer)."""

    def __init__(self, offset: int, window: int, windows: list, samples: list):
        self.offset, self.window, self.windows, self.samples = offset, window, windows, samples
        self.times: list[float] = []
        self.latency: list[float] = []

    def __call__(self, k: int, telemetry: dict) -> None:
        self.times.append(time.perf_counter())
        self.latency.append(telemetry["latency_ms"])
        if len(self.times) == self.window:
            span = self.times[-1] - self.times[0]
            self.windows.append(
                {
                    "frame": self.offset + k + 1,
                    "rate_hz": (self.window - 1) / span if span > 0 else None,
                    "latency_ms_p99": float(np.percentile(self.latency, 99)),
                }
            )
            self.times.clear()
            self.latency.clear()
        if k % self.window == 0:
            loop_pid = os.getpid()
            writers = [rss_mib(pid) for pid in children(loop_pid)]
            self.samples.append(
                {
                    "frame": self.offset + k,
                    "loop_rss_mib": rss_mib(loop_pid),
                    "writer_rss_mib": sum(filter(None, writers)) or None,
                }
            )


def _sum_counts(counts) -> dict[str, int]:
    total: dict[str, int] = {}
    for c in counts:
        for key, n in c.items():
            total[key] = total.get(key, 0) + n
    return dict(sorted(total.items()))


def growth(samples: list[dict], key: str) -> float | None:
    """Resident memory of the last quarter of samples minus that of the second, MiB (the first
    quarter holds the start-up: imports, the first calibration's caches)."""
    values = [s[key] for s in samples if s.get(key) is not None]
    if len(values) < 8:
        return None
    quarter = len(values) // 4
    return float(np.median(values[-quarter:]) - np.median(values[quarter : 2 * quarter]))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--session-frames", type=int, default=2500)
    parser.add_argument("--window", type=int, default=250, help="frames per rate/latency/memory sample")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument(
        "--drop-every",
        type=int,
        default=DROP_EVERY,
        help=f"the WFS twin skips every n-th frame id (default {DROP_EVERY})",
    )
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "soak.json")
    for kind, rate in DEFAULT_RATES.items():
        parser.add_argument(
            f"--{kind.replace('_', '-')}-rate",
            type=float,
            default=rate,
            dest=kind,
            help=f"{kind} per loop frame (default {rate:g})",
        )
    args = parser.parse_args(argv)
    rates = {kind: getattr(args, kind) for kind in DEFAULT_RATES}
    machine = machine_description()
    settings = {
        "frames": args.frames,
        "session_frames": args.session_frames,
        "rates_per_frame": rates,
        "drop_every": args.drop_every,
        "seed": args.seed,
        "window": args.window,
    }

    def save(results: dict, complete: bool) -> None:
        results["memory_growth_mib"] = {
            "loop": growth(results["memory"], "loop_rss_mib"),
            "writer": growth(results["memory"], "writer_rss_mib"),
        }
        results["complete"] = complete  # False while the soak runs: the frames so far
        write_json(args.out, "soak", results, settings=settings, machine=machine)

    with tempfile.TemporaryDirectory(prefix="benchctl-soak-") as folder:
        here = Path.cwd()
        try:
            results = run_soak(
                args.frames,
                args.session_frames,
                rates,
                args.seed,
                args.window,
                Path(folder),
                args.drop_every,
                after_session=lambda partial: save(partial, complete=False),
            )
        finally:
            os.chdir(here)
    save(results, complete=True)
    totals = results["totals"]
    print(
        format_table(
            [totals],
            [
                ("frames_produced", "frames"),
                ("telemetry_recorded", "telemetry rec."),
                ("wfs_images_recorded", "WFS images rec."),
                ("wfs_images_expected", "expected"),
                ("sessions", "sessions"),
                ("sessions_ended_by_slm_fault", "ended by SLM"),
                ("recorder_dropped_messages", "rec. drops"),
                ("wall_s", "wall s"),
            ],
        )
    )
    kinds = sorted(set(totals["faults_injected"]) | set(totals["faults_reported"]))
    print(
        format_table(
            [
                {
                    "kind": k,
                    "injected": totals["faults_injected"].get(k, 0),
                    "reported": totals["faults_reported"].get(k, 0),
                }
                for k in kinds
            ],
            [("kind", "fault"), ("injected", "injected"), ("reported", "reported")],
        )
    )
    print(
        format_table(
            results["windows"][:: max(1, len(results["windows"]) // 10)],
            [("frame", "frame"), ("rate_hz", "frames/s"), ("latency_ms_p99", "latency p99 ms")],
        )
    )
    print(
        f"memory growth (second to last quarter): loop {results['memory_growth_mib']['loop']} MiB, "
        f"writer {results['memory_growth_mib']['writer']} MiB"
    )
    print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
