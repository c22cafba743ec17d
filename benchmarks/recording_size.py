"""Recording size per 1000 frames for each preset and recording mode, measured.

    python benchmarks/recording_size.py               # 200 frames per case
    python benchmarks/recording_size.py --frames 400

Each case runs ``close-loop`` on the simulated bench (r0 = 10 cm, 3 λ/D modulation, the paper's
two layers at 5 and 10 m/s, 250 Hz, loop closed at frame 50, no noise; compact and paper presets) with
recording on in one mode, and reports the file's size and each topic's share of it (the
uncompressed message bytes by topic, from the file's own index), scaled to 1000 frames.
Modes: ``full`` (every topic every frame, /slm/phase every 10: the default), ``decimated``
(images and estimates every 10th frame), ``no-images`` (telemetry, estimate and command
only). The per-frame size does not depend on the run's length past the fixed part (metadata
and attachments: the calibration file, ~0.1-0.3 MB, counted in ``fixed_mb``).
JSON: benchmarks/results/recording_size.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, write_json

DECIMATED = {
    "/wfs/image": 10,
    "/science/image": 10,
    "/sim/truth/turbulence": 10,
    "/sim/truth/residual": 10,
    "/sim/truth/weight": 10,
    "/loop/estimate": 10,
    "/slm/phase": 10,
}
MODES = {"full": {}, "decimated": {"record_every": DECIMATED}, "no-images": {"record_images": False}}


def _config(folder: Path, preset: str) -> Path:
    from benchctl.config import write_sim_variant

    # the 3 λ/D linear loop: a loop that stays closed with wind (README table)
    return write_sim_variant(
        folder / f"sim-{preset}.yaml",
        {"preset": preset, "simulation.modulation_lambda_over_d": 3, "loop.reconstructor.name": "linear"},
    )


def _topic_bytes(path: Path) -> dict[str, int]:
    """Uncompressed message bytes per topic (message records, from the file's chunk index)."""
    from mcap.reader import make_reader

    totals: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _, channel, message in reader.iter_messages():
            totals[channel.topic] = totals.get(channel.topic, 0) + len(message.data)
    return totals


def case(folder: Path, preset: str, mode: str, frames: int) -> dict:
    from benchctl.closed_loop_session import LoopRequest, run_session

    out = folder / f"{preset}-{mode}.mcap"
    request = LoopRequest(
        r0_550_m=0.10, config=_config(folder, preset), frames=frames, close_at=50, out=out, **MODES[mode]
    )
    outcome = run_session(request, log=lambda *a: None)
    size = out.stat().st_size
    attachments = sum(len(v) for v in _attachments(out).values())
    per_frame = (size - attachments) / outcome.result.frames_run
    topics = _topic_bytes(out)
    total = sum(topics.values())
    return {
        "preset": preset,
        "mode": mode,
        "frames": outcome.result.frames_run,
        "state": outcome.result.state,
        "file_mb": size / 1e6,
        "fixed_mb": attachments / 1e6,
        "mb_per_1000_frames": per_frame * 1000 / 1e6,
        "compression_ratio": total / (size - attachments),
        "uncompressed_mb_per_1000_frames_by_topic": {
            t: b / outcome.result.frames_run * 1000 / 1e6 for t, b in sorted(topics.items())
        },
    }


def _attachments(path: Path) -> dict[str, bytes]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return {a.name: a.data for a in make_reader(f).iter_attachments()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200, help="frames per case (default 200)")
    parser.add_argument("--presets", default="compact,paper", help="comma-separated presets")
    args = parser.parse_args()
    machine = machine_description(["mcap", "zstandard"])
    work = Path(tempfile.mkdtemp(prefix="benchctl-recsize-"))
    os.chdir(work)  # calibrations and recordings under this run's own benchctl-data/
    rows = []
    for preset in args.presets.split(","):
        for mode in MODES:
            rows.append(case(work, preset, mode, args.frames))
            print(f"{preset} {mode}: {rows[-1]['mb_per_1000_frames']:.1f} MB per 1000 frames", file=sys.stderr)
    print(
        format_table(
            rows,
            [
                ("preset", "preset"),
                ("mode", "mode"),
                ("frames", "frames"),
                ("mb_per_1000_frames", "MB / 1000 frames"),
                ("compression_ratio", "zstd ratio"),
                ("fixed_mb", "fixed MB"),
            ],
        )
    )
    path = write_json(
        RESULTS_DIR / "recording_size.json",
        "recording_size",
        rows,
        settings={
            "frames": args.frames,
            "r0_m": 0.10,
            "wind_m_s": [5, 10],
            "rate_hz": 250,
            "close_at": 50,
            "modes": {
                k: {kk: (dict(vv) if isinstance(vv, dict) else vv) for kk, vv in v.items()} for k, v in MODES.items()
            },
        },
        machine=machine,
    )
    print(f"wrote {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
