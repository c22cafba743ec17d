"""The closed loop and its MCAP session, end to end on the simulated bench: the recording
reads back with the mcap library with every topic, replay recomputes the loop's own summary,
a killed run stays readable, device faults are survived or end cleanly, divergence opens
the loop, and nothing is lost."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from benchctl.closed_loop_session import LoopRequest, run_session
from benchctl.config import load_config
from sessions.reader import SessionReader
from sessions.summary import summarize

CONFIGS = Path(__file__).resolve().parents[1] / "benchctl" / "configs"
FRAMES, CLOSE_AT = 40, 10
PRE_LOOP_WFS_GRABS = 11  # the registration check before the loop: 1 settle + 10 reference frames


def bench_config(tmp_path: Path, **device_settings) -> Path:
    """sim.yaml with extra settings merged into devices (e.g. wfs_camera={"faults": ...})."""
    config = yaml.safe_load((CONFIGS / "sim.yaml").read_text())
    for role, settings in device_settings.items():
        config[role].setdefault("settings", {}).update(settings)
    path = tmp_path / "bench.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def calibration_of_clean_bench(workdir) -> Path:
    """A calibration of the fault-free twin: a faulty device must fail the loop, not its calibration."""
    from benchctl.calibrate import calibrate_bench

    return calibrate_bench(load_config(None), plots=False, log=lambda *a: None)


def run(workdir, **changes):
    request = LoopRequest(**{"r0_550_m": 0.1, "frames": FRAMES, "close_at": CLOSE_AT, **changes})
    return run_session(request, log=lambda *a: None)


def test_recording_has_every_topic_with_its_schema_and_count(workdir):
    outcome = run(workdir)
    assert outcome.result.state == "completed"
    with open(outcome.path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        schemas = {c.topic: summary.schemas[c.schema_id] for c in channels.values()}
        counts = {
            channels_by_id.topic: n
            for channels_by_id, n in (
                (summary.channels[cid], n) for cid, n in summary.statistics.channel_message_counts.items()
            )
        }
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    images = [
        "/wfs/image",
        "/science/image",
        "/slm/phase",
        "/sim/truth/turbulence",
        "/sim/truth/residual",
        "/sim/truth/weight",
    ]
    for topic in images:
        assert schemas[topic].name == "foxglove.RawImage" and channels[topic].message_encoding == "protobuf"
    for topic in ("/loop/estimate", "/loop/command", "/loop/telemetry"):
        assert channels[topic].message_encoding == "json" and schemas[topic].encoding == "jsonschema"
    for topic in (
        "/wfs/image",
        "/science/image",
        "/loop/estimate",
        "/loop/command",
        "/loop/telemetry",
        "/sim/truth/turbulence",
        "/sim/truth/residual",
        "/sim/truth/weight",
    ):
        assert counts[topic] == FRAMES, topic
    assert counts["/slm/phase"] == len(range(0, FRAMES, 10))  # decimated by 10
    session = {k: json.loads(v) for k, v in metadata["benchctl.session"].items()}
    assert session["close_frame"] == CLOSE_AT and session["r0_m"] == 0.1 and session["reconstructor"] == "gcvit"
    assert session["calibration_id"] == outcome.calibration_path.stem
    loop = load_config(None).config.loop  # the run's config: the packaged sim bench
    assert (session["leak"], session["leak_from_order"]) == (loop.leak, loop.leak_from_order)
    assert set(attachments) == {"calibration.npz", "psf_reference.npy"}
    assert attachments["calibration.npz"] == outcome.calibration_path.read_bytes()
    with SessionReader(outcome.path) as session_reader:
        wfs = next(m for m in session_reader.messages(["/wfs/image"]))
    assert wfs.array.dtype == np.uint16 and wfs.array.shape == (620, 620)


def test_replay_recomputes_the_summary_the_loop_printed(workdir):
    outcome = run(workdir)
    with SessionReader(outcome.path) as reader:
        replayed = summarize(reader)
    live = outcome.summary
    for key in ("frames", "closed_at", "r0_m", "reconstructor", "gain", "dropped_frames"):
        assert replayed[key] == live[key], key
    for key in (
        "strehl_mean_open",
        "strehl_mean_closed",
        "strehl_integrated",
        "residual_rms_nm_mean_closed",
        "residual_inner_rms_nm_mean_closed",
        "open_loop_residual_nm",
        "latency_ms_p50",
        "latency_ms_p99",
    ):
        assert replayed[key] == pytest.approx(live[key], rel=1e-4), key
    # Host-clock rate of the recorded telemetry vs the loop's own clock: same run, same frames.
    assert replayed["loop_rate_hz"] == pytest.approx(live["loop_rate_hz"], rel=0.2)


def test_cli_close_loop_then_replay_json(workdir):
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchctl",
            "close-loop",
            "--r0",
            "10cm",
            "--frames",
            "30",
            "--close-at",
            "10",
            "--json",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    live = json.loads(done.stdout)  # with --json stdout is the one summary object
    path = live["recording"]
    replay = subprocess.run(
        [sys.executable, "-m", "benchctl", "replay", path, "--json"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert replay.returncode == 0, replay.stderr
    replayed = json.loads(replay.stdout)
    for key in (
        "frames",
        "closed_at",
        "r0_m",
        "reconstructor",
        "gain",
        "strehl_mean_closed",
        "residual_rms_nm_mean_closed",
        "loop_rate_hz",
        "latency_ms_p50",
        "latency_ms_p99",
        "dropped_frames",
        "strehl_integrated",
    ):
        assert key in replayed
    assert replayed["strehl_integrated"] == pytest.approx(live["strehl_integrated"], rel=1e-4)


def test_a_run_killed_mid_recording_replays_its_complete_chunks(workdir):
    script = (
        "from benchctl.closed_loop_session import LoopRequest, run_session\n"
        "run_session(LoopRequest(r0_550_m=0.1, frames=5000, close_at=10), log=lambda *a: None)\n"
    )
    child = subprocess.Popen([sys.executable, "-c", script], cwd=workdir)
    recordings = workdir / "benchctl-data" / "recordings"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        files = list(recordings.glob("*.mcap")) if recordings.is_dir() else []
        if files and files[0].stat().st_size > 8 * 2**20:  # a few chunks written
            break
        time.sleep(0.2)
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert files, "the child never started recording"
    with SessionReader(files[0]) as reader:
        assert reader.truncated
        frames = [int(m.frame_id) for m in reader.messages(["/wfs/image"])]
        summary = summarize(reader)
    assert frames and frames == list(range(len(frames)))
    assert summary["frames"] >= len(frames) - 1 and summary["truncated"]


def test_a_camera_timeout_is_survived_and_counted(workdir):
    timeout_grab = PRE_LOOP_WFS_GRABS + 20
    config = bench_config(workdir, wfs_camera={"faults": {"timeout_at_frames": [timeout_grab]}})
    outcome = run(workdir, config=config, calibration=calibration_of_clean_bench(workdir))
    assert outcome.result.state == "completed"
    assert outcome.summary["dropped_frames"] == 1
    with SessionReader(outcome.path) as reader:
        counts = {topic: n for topic, (_, n) in reader.topics().items()}
        telemetry = [m.data for m in reader.messages(["/loop/telemetry"])]
    assert counts["/loop/telemetry"] == FRAMES and counts["/wfs/image"] == FRAMES - 1  # the lost frame is not invented
    assert telemetry[-1]["dropped_frames"] == 1


def test_messages_the_recording_drops_are_reported(workdir, monkeypatch):
    import sessions.writer

    class SmallRing(sessions.writer.SessionWriter):  # a ring smaller than one 0.77 MB WFS frame
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs, buffer_bytes=600 * 1024)

    monkeypatch.setattr(sessions.writer, "SessionWriter", SmallRing)
    lines = []
    outcome = run_session(LoopRequest(r0_550_m=0.1, frames=FRAMES, close_at=CLOSE_AT), log=lines.append)
    assert outcome.result.state == "completed"
    (warning,) = [line for line in lines if "dropped" in line]
    # Each frame's bundle holds the WFS image, so every one is dropped: 8 messages a frame
    # (WFS, science, 3 truth maps, estimate, command, telemetry), and the calibration attachment
    # (its 5056 x 209 interaction matrix alone is 4 MB); /slm/phase (0.31 MB) is recorded alone.
    assert f"dropped {8 * FRAMES + 1} messages (0 of them the decimated /slm/phase)" in warning
    with SessionReader(outcome.path) as reader:
        assert {topic: n for topic, (_, n) in reader.topics().items()} == {"/slm/phase": FRAMES // 10}


def test_an_slm_write_error_ends_the_run_cleanly_with_nothing_lost(workdir):
    # SLM writes: open's flat (0), the registration check's flat (1), the first turbulence
    # frame (2), then one per loop frame: write 2 + 25 fails during frame 24.
    config = bench_config(workdir, slm={"faults": {"write_error_at_writes": [27]}})
    outcome = run(workdir, config=config, calibration=calibration_of_clean_bench(workdir))
    result = outcome.result
    assert result.state == "fault" and "frame" in result.reason
    with SessionReader(outcome.path) as reader:
        assert not reader.truncated
        frames = [m.data["frame"] for m in reader.messages(["/loop/telemetry"])]
    assert frames == list(range(result.frames_run))  # every frame the loop finished is on disk
    assert 0 < result.frames_run < FRAMES


def close_loop_cli(args: list[str]) -> tuple[subprocess.CompletedProcess, dict]:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    done = subprocess.run(
        [sys.executable, "-m", "benchctl", "close-loop", *args, "--json"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    return done, json.loads(done.stdout, parse_constant=lambda name: pytest.fail(f"stdout holds {name}"))


def test_a_faulted_run_prints_one_json_object(workdir):
    calibration = calibration_of_clean_bench(workdir)
    config = bench_config(workdir, slm={"faults": {"write_error_at_writes": [27]}})
    done, summary = close_loop_cli(
        [
            "--r0",
            "10cm",
            "--frames",
            "40",
            "--close-at",
            "10",
            "--config",
            str(config),
            "--calibration",
            str(calibration),
        ]
    )
    assert done.returncode == 1, done.stderr
    assert summary["state"] == "fault" and "write" in summary["reason"]
    assert summary["strehl_mean_closed"] is not None and summary["recording"].endswith(".mcap")


def test_a_calibration_with_other_settings_is_not_reused(workdir):
    import dataclasses

    from benchctl.calibration_store import find_calibration, plan_from_config
    from benchctl.config import load_config, open_bench
    from calib.procedure import bench_geometry

    loaded = load_config(None)
    made = calibration_of_clean_bench(workdir)
    plan = plan_from_config(loaded)
    geometry = bench_geometry(open_bench(loaded), plan)
    assert find_calibration(loaded, geometry, plan) == made
    assert find_calibration(loaded, geometry, dataclasses.replace(plan, rcond=0.1)) is None
    assert find_calibration(loaded, geometry, dataclasses.replace(plan, amplitude_rad=0.05)) is None


@pytest.mark.parametrize("target", [9.04, 0.57])
def test_snr_is_the_papers_on_the_model_resolution_frame(workdir, target):
    """--snr S picks the magnitude at which the WFS frame, at the model detector's resolution
    (each model pixel the sum of the camera pixels it covers), has σ(I)/σ(I − I_noisy) = S.
    Checked independently of the loop's resampler: noisy frames of the twin at that magnitude,
    binned by exact pixel areas (OpenCV INTER_AREA) from the 2 x 110 px square of the four
    sub-pupils (centred in the 620 px ROI) onto the 80 px model frame. Within 15 %: the
    magnitude is solved on the loop's resampled frame, whose bilinear footprint softens the
    pupil edges and so lowers σ(I) a little (measured: +12 % at both levels here)."""
    import cv2

    from benchctl.config import load_config, open_bench
    from benchctl.simulated_source import magnitude_for_snr, with_source
    from calib.calibration_file import load_calibration

    loaded = load_config(None)
    cal = load_calibration(calibration_of_clean_bench(workdir))
    phase = np.zeros((560, 560), np.float32)
    with open_bench(with_source(loaded, magnitude=None)) as bright:
        magnitude = magnitude_for_snr(bright, loaded, cal, phase, target)

    def model_frames(config, n):
        with open_bench(config) as bench:
            bench.slm.write(phase)
            frames = [bench.wfs_camera.grab().data.astype(np.float32)[200:420, 200:420] for _ in range(n)]
        return [cv2.resize(f, (80, 80), interpolation=cv2.INTER_AREA).astype(np.float64) for f in frames]

    clean = model_frames(with_source(loaded, magnitude=None), 1)[0]
    noisy = model_frames(with_source(loaded, magnitude=magnitude), 4)
    flux = 10 ** (-0.4 * magnitude)  # the noiseless frame is at magnitude 0
    measured = [np.std(clean * flux) / np.std(clean * flux - frame) for frame in noisy]
    assert np.mean(measured) == pytest.approx(target, rel=0.15)
