"""Every way a closed-loop run ends (issue: reliability): SIGINT, SIGTERM and SIGHUP alike,
at set-up or in the loop, with a second signal during shut-down; sensor faults reported with
their frame numbers; the end state recorded and replayed; a lost SLM that cannot be
flattened; concurrent runs on one default name. The SLM is checked on the twin itself."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_closed_loop import PRE_LOOP_WFS_GRABS, bench_config

import benchctl.closed_loop_session as session_module
from benchctl.closed_loop_session import LoopRequest, run_session
from sessions.reader import SessionReader
from sessions.summary import summarize

FRAMES, CLOSE_AT = 40, 10


@pytest.fixture
def made_once(sim_calibration) -> Path:
    """One calibration of the fault-free default twin: the test session's (a calibration is
    most of a short run's time)."""
    return sim_calibration


@pytest.fixture
def workdir(tmp_path, monkeypatch, made_once):
    """A working directory whose calibration store holds the module's calibration."""
    monkeypatch.chdir(tmp_path)
    store = tmp_path / "benchctl-data" / "calibrations"
    store.mkdir(parents=True)
    (store / made_once.name).write_bytes(made_once.read_bytes())
    return tmp_path


def calibration_of_clean_bench(workdir: Path) -> Path:
    """The fault-free bench's calibration: a faulty device must fail the loop, not its calibration."""
    return next((workdir / "benchctl-data" / "calibrations").glob("*.npz"))


@pytest.fixture
def benches(monkeypatch):
    """Every bench run_session builds, to look at its SLM after the run."""
    built = []

    def capture(loaded):
        bench = real_open_bench(loaded)
        built.append(bench)
        return bench

    real_open_bench = session_module.open_bench
    monkeypatch.setattr(session_module, "open_bench", capture)
    return built


def slm_is_flat(bench) -> bool:
    return bool((bench.slm.levels == bench.slm.flat_level).all())


def signal_at_frame(frame: int, signum: int):
    def on_frame(k, telemetry):
        if k == frame:
            os.kill(os.getpid(), signum)

    return on_frame


def run(**changes):
    lines = []
    request = LoopRequest(**{"r0_550_m": 0.1, "frames": FRAMES, "close_at": CLOSE_AT, **changes})
    return run_session(request, log=lines.append), lines


# -- signals ------------------------------------------------------------------------------------


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_each_stop_signal_ends_the_run_at_a_frame_with_the_slm_flat_and_the_end_state_recorded(
    workdir, benches, signum
):
    before = signal.getsignal(signum)
    outcome, _ = run_with_frame_hook(signal_at_frame(15, signum))
    assert signal.getsignal(signum) == before  # the session's handler is gone with it
    name = signal.Signals(signum).name
    assert outcome.result.state == "interrupted" and outcome.result.signal == name
    assert outcome.result.frames_run == 16  # the handler runs after frame 15; the loop stops before 16
    assert slm_is_flat(benches[-1])
    assert outcome.summary["state"] == "interrupted"
    with SessionReader(outcome.path) as reader:
        assert not reader.truncated
        end = reader.end_state
        replayed = summarize(reader)
    assert end["state"] == "interrupted" and end["signal"] == name and end["frames_run"] == 16
    assert end["closed_at"] == CLOSE_AT
    assert replayed["frames"] == 16 and replayed["state"] == "interrupted" and replayed["closed_at"] == CLOSE_AT


def run_with_frame_hook(on_frame, **changes):
    lines = []
    request = LoopRequest(**{"r0_550_m": 0.1, "frames": FRAMES, "close_at": CLOSE_AT, **changes})
    return run_session(request, log=lines.append, on_frame=on_frame), lines


def test_a_second_signal_during_shutdown_cannot_skip_the_slm_flattening(workdir, benches, monkeypatch):
    from drivers.sim.slm import SimSLM

    flattened = []
    real_safe_state = SimSLM.safe_state

    def safe_state_hit_by_a_signal(self):
        if self.is_open and not flattened:
            os.kill(os.getpid(), signal.SIGINT)  # lands before the flat frame is sent
        real_safe_state(self)
        flattened.append(self.is_open)

    stopping = []

    def on_frame(k, telemetry):
        if k == 12:
            stopping.append(True)
            monkeypatch.setattr(SimSLM, "safe_state", safe_state_hit_by_a_signal)
            os.kill(os.getpid(), signal.SIGTERM)

    outcome, lines = run_with_frame_hook(on_frame)
    assert outcome.result.state == "interrupted" and outcome.result.signal == "SIGTERM"
    assert flattened and flattened[0] is True  # the executor's own flattening ran to the end
    assert any("SIGINT received while shutting down: ignored" in line for line in lines)
    assert slm_is_flat(benches[-1])
    with SessionReader(outcome.path) as reader:
        assert reader.end_state["signal"] == "SIGTERM"


def test_a_signal_before_the_first_frame_leaves_no_stub_recording(workdir, monkeypatch):
    import sessions.writer

    real_attach = sessions.writer.SessionWriter.attach

    def attach_then_ctrl_c(self, name, *args):
        if name == "psf_reference.npy":
            os.kill(os.getpid(), signal.SIGINT)
        return real_attach(self, name, *args)

    monkeypatch.setattr(sessions.writer.SessionWriter, "attach", attach_then_ctrl_c)
    outcome, lines = run()
    assert outcome.result.state == "interrupted" and outcome.result.frames_run == 0
    assert outcome.path is None and not list((workdir / "benchctl-data" / "recordings").glob("*.mcap"))
    assert any("no frame was run" in line for line in lines)


def cli(*args, cwd, **kwargs):
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONWARNINGS": "ignore"}
    return subprocess.Popen(
        [sys.executable, "-m", "benchctl", *args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def wait_for_recording(folder: Path, child: subprocess.Popen, size_bytes: int) -> Path:
    deadline = time.monotonic() + 480  # generous: a loaded CI machine starts slowly
    while time.monotonic() < deadline and child.poll() is None:
        files = list(folder.glob("*.mcap")) if folder.is_dir() else []
        if files and files[0].stat().st_size > size_bytes:
            return files[0]
        time.sleep(0.1)
    child.kill()
    raise AssertionError(f"no recording grew past {size_bytes} bytes: {child.communicate()}")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_close_loop_stopped_by_a_signal_prints_its_summary_and_exits_128_plus_the_signal(workdir, signum):
    child = cli("close-loop", "--r0", "10cm", "--frames", "20000", "--close-at", "10", cwd=workdir)
    # Past the attachments (the calibration file and the PSF): the first chunk of frames is on disk.
    attachments = calibration_of_clean_bench(workdir).stat().st_size + 128 * 128 * 8 + 4096
    recording = wait_for_recording(workdir / "benchctl-data" / "recordings", child, attachments)
    child.send_signal(signum)
    out, err = child.communicate(timeout=120)
    assert child.returncode == 128 + signum, err
    assert "Traceback" not in err
    name = signal.Signals(signum).name
    # The summary on stdout, the ending (an error: the run did not complete) on stderr.
    assert f"loop interrupted: {name} received" in err and "the SLM was left flat" in err
    summary = dict(line.split(None, 1) for line in out.splitlines() if len(line.split(None, 1)) == 2)
    assert summary["recording"] == str(recording) and "strehl_mean_closed" in summary
    with SessionReader(recording) as reader:
        assert not reader.truncated and reader.end_state["signal"] == name


@pytest.mark.parametrize("command", ["close-loop", "calibrate"])
def test_a_signal_during_setup_ends_with_its_status_and_nothing_written(tmp_path, command):
    workdir = tmp_path
    args = (
        ("close-loop", "--r0", "10cm", "--frames", "50", "--close-at", "10")
        if command == "close-loop"
        else ("calibrate",)
    )
    child = cli(*args, cwd=workdir)
    deadline = time.monotonic() + 300
    line = ""
    while "registration:" not in line and time.monotonic() < deadline:  # the calibration has begun
        line = child.stdout.readline()
        assert line or child.poll() is None, child.communicate()
    child.send_signal(signal.SIGTERM)  # the push-pull is under way
    _, err = child.communicate(timeout=120)
    assert child.returncode == 143
    assert err.strip().splitlines()[-1] == "benchctl: stopped by SIGTERM; nothing was written"
    assert "Traceback" not in err
    data = workdir / "benchctl-data"
    assert not list(data.rglob("*.mcap")) and not list(data.rglob("*.npz"))


# -- faults and the end state ----------------------------------------------------------------------


def test_stuck_wfs_frames_are_reported_with_their_frame_and_not_integrated(workdir):
    stuck_frame = 17
    config = bench_config(workdir, wfs_camera={"faults": {"stuck_at_frames": [PRE_LOOP_WFS_GRABS + stuck_frame + 1]}})
    outcome, _ = run(config=config, calibration=calibration_of_clean_bench(workdir))
    assert outcome.result.state == "completed"
    stuck = [f for f in outcome.result.faults if f["kind"] == "stuck"]
    assert [(f["frame"], f["device"]) for f in stuck] == [(stuck_frame, "wfs_camera")]
    assert outcome.summary["faults"] == {"wfs_camera stuck": 1}
    with SessionReader(outcome.path) as reader:
        estimates = [m.data["frame"] for m in reader.messages(["/loop/estimate"])]
        end = reader.end_state
    assert stuck_frame not in estimates and len(estimates) == FRAMES - 1
    assert end["fault_counts"] == {"wfs_camera stuck": 1} and end["faults"][0]["frame"] == stuck_frame


def test_a_noiseless_twin_repeating_its_image_on_a_frozen_bench_is_not_stuck(workdir):
    # Frozen turbulence and an open loop: the SLM shows the same phase every frame, so the
    # noiseless twin's identical frames are the truth, not a fault.
    outcome, _ = run(wind_m_s=[0.0, 0.0], close_at=FRAMES - 1)
    assert outcome.result.faults == []


def test_a_science_camera_timeout_is_survived_like_a_wfs_one(workdir):
    frame = 12  # the loop's science grabs are its first: grab n is frame n - 1
    config = bench_config(workdir, science_camera={"faults": {"timeout_at_frames": [frame + 1]}})
    outcome, _ = run(config=config, calibration=calibration_of_clean_bench(workdir))
    assert outcome.result.state == "completed" and outcome.result.frames_run == FRAMES
    assert [(f["frame"], f["device"], f["kind"]) for f in outcome.result.faults] == [
        (frame, "science_camera", "timeout")
    ]
    with SessionReader(outcome.path) as reader:
        science = [int(m.frame_id) for m in reader.messages(["/science/image"])]
    assert frame not in science and len(science) == FRAMES - 1


def test_a_run_ended_by_timeouts_replays_the_live_dropped_count_and_its_faults(workdir):
    grabs = [PRE_LOOP_WFS_GRABS + 20 + i for i in range(7)]  # 6 in a row end the run (5 tolerated)
    config = bench_config(workdir, wfs_camera={"faults": {"timeout_at_frames": grabs, "drop_every": 9}})
    outcome, _ = run(config=config, calibration=calibration_of_clean_bench(workdir))
    assert outcome.result.state == "fault" and "6 in a row" in outcome.result.reason
    kinds = {f["kind"] for f in outcome.result.faults}
    assert kinds == {"timeout", "dropped"}
    with SessionReader(outcome.path) as reader:
        replayed = summarize(reader)
    assert replayed["dropped_frames"] == outcome.summary["dropped_frames"]
    assert replayed["state"] == "fault" and replayed["faults"] == outcome.summary["faults"]
    assert outcome.summary["faults"]["wfs_camera timeout"] == 6


def test_replay_says_a_loop_stopped_before_its_close_frame_never_closed(workdir):
    outcome, _ = run_with_frame_hook(signal_at_frame(5, signal.SIGTERM), close_at=30)
    assert outcome.result.closed_at is None
    with SessionReader(outcome.path) as reader:
        replayed = summarize(reader)
    assert replayed["closed_at"] is None and replayed["strehl_mean_closed"] is None
    assert reader.metadata["close_frame"] == 30  # planned, and reported as planned only


def test_a_loop_that_would_never_close_is_refused_before_any_work(workdir):
    with pytest.raises(ValueError, match="would never close"):
        run(frames=50, close_at=100)
    assert not list((workdir / "benchctl-data").rglob("*.mcap"))


def test_a_lost_slm_keeps_the_summary_and_the_recording(workdir):
    # SLM writes: open (0), registration check (1), first turbulence (2), one per frame.
    config = bench_config(workdir, slm={"faults": {"disconnect_at_write": 2 + 20}})
    outcome, _ = run(config=config, calibration=calibration_of_clean_bench(workdir))
    assert outcome.result.state == "fault" and outcome.path is not None
    assert "close_error" in outcome.summary and "disconnected" in outcome.summary["close_error"]
    assert outcome.result.faults[0]["device"] == "slm" and outcome.result.faults[0]["kind"] == "disconnected"
    with SessionReader(outcome.path) as reader:
        assert reader.end_state["state"] == "fault" and not reader.truncated


def test_concurrent_runs_in_one_second_get_two_recordings(workdir, monkeypatch):
    from datetime import datetime, timezone

    class Frozen(datetime):
        @classmethod
        def now(cls, tz=None):
            return datetime(2026, 1, 2, 3, 4, 5, tzinfo=timezone.utc)

    monkeypatch.setattr(session_module, "datetime", Frozen)
    first, _ = run(frames=12, close_at=5)
    second, _ = run(frames=12, close_at=5)
    assert first.path.name == "20260102T030405Z-r0-10cm-gcvit.mcap"  # the sim bench's reconstructor
    assert second.path.name == "20260102T030405Z-r0-10cm-gcvit-2.mcap"


def test_an_existing_out_is_refused_before_any_work_and_replaced_with_force(workdir):
    existing = workdir / "old.mcap"
    existing.write_bytes(b"precious")
    with pytest.raises(FileExistsError, match="pass --force"):
        run(out=existing)
    assert existing.read_bytes() == b"precious" and not (workdir / "benchctl-data" / "recordings").exists()
    outcome, _ = run(out=existing, force=True, frames=12, close_at=5)
    with SessionReader(existing) as reader:
        assert reader.end_state["state"] == "completed"
    assert outcome.path == existing and not list(workdir.glob(".old.mcap.*"))


def test_an_explicit_calibration_of_another_sensor_is_refused(workdir):
    from benchctl.config import load_config
    from calib.calibration_file import CalibrationError, load_calibration

    # The default bench's calibration, relabelled as one of the 3 lambda/D twin: the check
    # reads what the file says it was made with.
    cal = load_calibration(calibration_of_clean_bench(workdir))
    cal.metadata.update(template_modulation_lambda_over_d=3.0, config_hash=load_config("sim-modulated").hash)
    modulated = cal.save(workdir / "modulated.npz")
    with pytest.raises(CalibrationError, match="3 lambda/D modulated sensor, this bench's is 0 lambda/D"):
        run(calibration=modulated)
    lines = run(calibration=calibration_of_clean_bench(workdir), frames=12, close_at=5)[1]
    assert not any("another bench config" in line for line in lines)
