"""The loop executor at its seams, with a fake bench and fake reconstructors (no twin, no optics).

The fake SLM shows what was last written and the fake WFS camera returns exactly that, so the
estimate a frame reads is the SLM state written at the end of the previous frame: the
one-frame delay of the loop can be checked write by write against an integrator computed here.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from benchctl.loop.executor import LoopExecutor, LoopSettings
from benchctl.loop.safety import DivergenceMonitor
from benchctl.loop.truth import WavefrontTruth
from drivers.protocols import DeviceError, DeviceTimeout

G = 2  # command grid side: 4 "modes", one per grid pixel
N_MODES = G * G


class FakeSLM:
    def __init__(self, fail_at_write: int | None = None):
        self.calls: list[tuple[str, np.ndarray | None]] = []
        self.shown = np.zeros((G, G), np.float32)
        self.fail_at_write = fail_at_write
        self.levels = np.zeros((G, G), np.uint8)
        self.pupil_slices = (slice(0, G), slice(0, G))

    def write(self, phase):
        if self.fail_at_write is not None and len(self.writes) == self.fail_at_write:
            raise DeviceError("fake SLM: write failed")
        self.calls.append(("write", np.array(phase)))
        self.shown = np.array(phase)

    def safe_state(self):
        self.calls.append(("safe_state", None))
        self.shown = np.zeros((G, G), np.float32)

    @property
    def writes(self) -> list[np.ndarray]:
        return [phase for kind, phase in self.calls if kind == "write"]


class FakeWFS:
    """Returns the SLM's current state; raises DeviceTimeout on the grabs listed in ``timeouts``."""

    def __init__(self, slm: FakeSLM, timeouts=()):
        self.slm, self.timeouts, self.grabs = slm, set(timeouts), 0
        self.stats = SimpleNamespace(drops=0)

    def grab(self, timeout_s):
        k, self.grabs = self.grabs, self.grabs + 1
        if k in self.timeouts:
            raise DeviceTimeout(f"fake WFS: no frame {k}")
        return SimpleNamespace(data=self.slm.shown.copy())


class FakeScience:
    """A "Strehl" that falls as the phase the SLM shows grows: 1 / (1 + rms)."""

    def __init__(self, slm: FakeSLM):
        self.slm = slm

    def grab(self, timeout_s):
        rms = float(np.sqrt(np.mean(self.slm.shown.astype(np.float64) ** 2)))
        return SimpleNamespace(data=np.full((4, 4), 1.0 / (1.0 + rms), np.float32))


class FakeModes:
    """Mode i is grid pixel i; the SLM shows the command grid unchanged."""

    n_modes, grid_px = N_MODES, G

    def grid_phase(self, command):
        return np.asarray(command, np.float32).reshape(G, G).copy()

    def to_slm(self, grid):
        return np.asarray(grid, np.float32).copy()

    def nyquist_limit_rad(self):
        return np.full(N_MODES, 1e3, np.float32)  # pixel modes: no slope to alias; far above these tests' commands


class FakePre:
    def __init__(self):
        self.calls = []

    def signal(self, frame):
        self.calls.append("signal")
        return frame.ravel().astype(np.float32)

    def network_input(self, frame):
        self.calls.append("network_input")
        return frame.astype(np.float32)


class EchoReconstructor:
    """Reads the residual straight off the frame (a perfect sensor), times ``sign``."""

    name, n_modes = "echo", N_MODES

    def __init__(self, input_kind="signal", sign=1.0, bad_at=None):
        self.input_kind, self.sign, self.bad_at = input_kind, sign, bad_at
        self.log: list = []

    def warm_up(self):
        self.log.append(("warm_up", None))

    def estimate(self, x):
        self.log.append(("estimate", np.array(x)))
        if self.bad_at is not None and len(self.log) - 1 > self.bad_at:
            return np.zeros(N_MODES + 1, np.float32)
        return self.sign * np.asarray(x, np.float32).ravel()


class Ramp:
    """Turbulence phase(k): pixel i holds k + 10 i (distinct per frame and per pixel)."""

    def phase(self, k, n_px):
        return (k + 10.0 * np.arange(n_px * n_px, dtype=np.float32)).reshape(n_px, n_px)


class FakeRecorder:
    def __init__(self):
        self.frames: list[tuple[list, list]] = []
        self.slm_images: list[str] = []

    def write_messages(self, now, images, messages):
        self.frames.append(([t for t, *_ in images], [(t, m) for t, m in messages]))

    def write_image(self, topic, array, now, frame_id):
        self.slm_images.append(frame_id)


def run(reconstructor, frames=8, close_at=3, gain=0.5, timeouts=(), recorder=None, fail_at_write=None, **settings):
    slm = FakeSLM(fail_at_write)
    bench = SimpleNamespace(slm=slm, wfs_camera=FakeWFS(slm, timeouts), science_camera=FakeScience(slm))
    pre = FakePre()
    loop_settings = LoopSettings(
        frames=frames,
        close_at_frame=close_at,
        gain=gain,
        leak=0.0,
        **settings,
    )
    executor = LoopExecutor(
        bench, pre, reconstructor, FakeModes(), loop_settings, np.ones((4, 4)), turbulence=Ramp(), recorder=recorder
    )
    return executor.run(), slm, pre


def test_one_frame_delay_and_the_integrator_write_by_write():
    rec = EchoReconstructor()
    result, slm, _ = run(rec, frames=8, close_at=3, gain=0.5, clip_rad=10.0)
    assert LoopSettings().clip_rad is None  # by default each mode's SLM limit; an explicit clip here
    assert result.state == "completed" and result.frames_run == 8 and result.closed_at == 3
    estimates = [x for kind, x in rec.log if kind == "estimate"]
    writes = slm.writes  # writes[0]: turbulence 0 before frame 0; writes[k + 1]: end of frame k
    assert len(writes) == 9 and len(estimates) == 8
    command = np.zeros(N_MODES, np.float32)
    for k in range(8):
        # Frame k's WFS saw the state written at the end of frame k - 1 (or the first write).
        np.testing.assert_array_equal(estimates[k], writes[k].ravel())
        if k >= 3:
            command = np.clip(command - 0.5 * estimates[k], -10, 10)  # the configured 10 rad clip per mode
        expected = Ramp().phase(k + 1, G).ravel() + command
        np.testing.assert_allclose(writes[k + 1].ravel(), expected, rtol=0, atol=1e-5)
    assert slm.calls[-1][0] == "safe_state"  # the SLM is left flat at the end of every run


def test_open_loop_frames_write_the_turbulence_alone():
    result, slm, _ = run(EchoReconstructor(), frames=5, close_at=5)
    assert result.closed_at is None
    for k, written in enumerate(slm.writes):
        np.testing.assert_array_equal(written, Ramp().phase(k, G))


def test_warm_up_comes_once_before_the_first_estimate_and_the_input_kind_picks_the_preprocessing():
    for kind, expected in (("signal", "signal"), ("model_frame", "network_input")):
        rec = EchoReconstructor(input_kind=kind)
        _, _, pre = run(rec, frames=4)
        assert [k for k, _ in rec.log] == ["warm_up"] + ["estimate"] * 4
        assert pre.calls == [expected] * 4
        if kind == "model_frame":
            assert rec.log[1][1].shape == (G, G)  # the frame, not a flattened signal


def test_a_wrong_sign_estimator_trips_the_command_safety_and_flattens_the_slm():
    rec = EchoReconstructor(sign=-1.0)  # positive feedback: the command grows as 1.5^k
    result, slm, _ = run(rec, frames=200, close_at=2, gain=0.5, divergence_command_rad=500.0, clip_rad=1e3)
    assert result.state == "diverged" and "command norm" in result.reason
    # |c_k| grows by 1.5 per closed frame from ~|phase| ~ 25: past 500 after 8 closed frames,
    # when the safety starts judging (divergence_window_frames) and the Strehl has fallen.
    assert result.frames_run < 20 and result.open_loop_strehl is not None
    kinds = [kind for kind, _ in slm.calls]
    assert kinds[-2:] == ["safe_state", "safe_state"] and "write" not in kinds[kinds.index("safe_state") :]


def test_a_wfs_timeout_holds_the_command_and_too_many_end_the_run():
    rec = EchoReconstructor()
    recorder = FakeRecorder()
    result, slm, _ = run(rec, frames=8, close_at=0, timeouts={4}, recorder=recorder)
    assert result.state == "completed" and result.dropped_frames == 1
    assert len([k for k, _ in rec.log if k == "estimate"]) == 7
    # Frame 4 had no estimate: its write holds the command of frame 3 on turbulence 5.
    command_3 = slm.writes[4].ravel() - Ramp().phase(4, G).ravel()
    np.testing.assert_allclose(slm.writes[5].ravel() - Ramp().phase(5, G).ravel(), command_3, atol=1e-5)
    # ... and the recording has no /loop/estimate and no /wfs/image for it.
    images, messages = recorder.frames[4]
    assert "/wfs/image" not in images and "/loop/estimate" not in [t for t, _ in messages]
    assert "/wfs/image" in recorder.frames[3][0]

    result, slm, _ = run(EchoReconstructor(), frames=20, timeouts=set(range(5, 20)), max_consecutive_timeouts=3)
    assert result.state == "fault" and "timed out at frame 8" in result.reason
    assert slm.calls[-1][0] == "safe_state"


def test_every_frame_is_recorded_once_and_the_slm_phase_decimated():
    recorder = FakeRecorder()
    run(EchoReconstructor(), frames=25, close_at=5, recorder=recorder)
    assert len(recorder.frames) == 25
    assert recorder.slm_images == ["0", "10", "20"]
    for k, (images, messages) in enumerate(recorder.frames):
        assert images == ["/wfs/image", "/science/image"]  # no truth topics without a simulated bench
        topics = dict(messages)
        assert list(topics) == ["/loop/estimate", "/loop/command", "/loop/telemetry"]
        assert topics["/loop/telemetry"]["frame"] == k and topics["/loop/telemetry"]["loop_closed"] == (k >= 5)
        assert set(topics["/loop/telemetry"]["timings_ms"]) == {
            "grab",
            "preprocess",
            "estimate",
            "control",
            "slm_write",
            "science",
            "record",
        }


def test_an_estimate_of_the_wrong_shape_is_a_fault_with_the_slm_flat():
    result, slm, _ = run(EchoReconstructor(bad_at=3), frames=10)
    assert result.state == "fault" and "returned shape (5,)" in result.reason and result.frames_run == 3
    assert slm.calls[-1][0] == "safe_state"


def test_a_device_fault_ends_the_run_with_the_slm_flat():
    result, slm, _ = run(EchoReconstructor(), frames=10, fail_at_write=4)
    assert result.state == "fault" and "write failed" in result.reason
    assert slm.calls[-1][0] == "safe_state"


class PixelTruth:
    """ModelGridTruth stand-in: the model grid is the command grid, every pixel fully lit."""

    def to_model(self, grid):
        return grid.astype(np.float32), np.ones_like(grid, np.float32)

    def modes(self, phase, weight):
        return phase.ravel().astype(np.float32)

    def prepare(self):
        pass


@pytest.mark.parametrize("latency", [0, 1, 2])
def test_wavefront_truth_sees_the_write_that_the_twin_shows(latency):
    """As the twin's light path: grab n shows the newest write made at least ``latency`` grabs before it."""
    truth = WavefrontTruth(PixelTruth(), latency)
    writes = []
    for k in range(6):
        turbulence, correction = np.full((G, G), float(k)), np.full((G, G), 100.0 * k)
        truth.slm_written(turbulence, correction)
        writes.append(turbulence + correction)
        truth.wfs_grabbed()
        np.testing.assert_array_equal(truth.residual, writes[max(k - latency, 0)])
        np.testing.assert_array_equal(truth.residual_modes(), writes[max(k - latency, 0)].ravel())


def monitor(**kw):
    values = dict(residual_ratio=1.5, strehl_ratio=0.5, command_rad=50.0, min_closed_frames=5, window_frames=5)
    return DivergenceMonitor(**{**values, **kw})


def test_a_loop_at_its_best_strehl_is_never_opened():
    safety = monitor()
    for _ in range(20):
        safety.open_frame(0.1)
    # Strehl rising all along while the command norm and the inner residual are past their bounds.
    for k in range(50):
        assert safety.closed_frame(k, 0.1 + 0.01 * k, 1e3, 10.0, 1e4) == ""


def test_strehl_collapse_below_the_open_loop_level_opens_the_loop():
    safety = monitor()
    for _ in range(20):
        safety.open_frame(0.10)
    strehls = [0.3] * 10 + [0.04] * 20  # a good loop, then the correction wrecks the image
    why = [safety.closed_frame(k, sr, None, None, 1.0) for k, sr in enumerate(strehls)]
    first = next(k for k, w in enumerate(why) if w)
    # The 5-frame mean passes below 0.5 x 0.10 once 4 of its 5 frames are at 0.04: (0.3 + 4 x 0.04) / 5 = 0.092
    # is not enough; 5 of 5 (0.04) is.
    assert first == 14 and "Strehl" in why[first] and "open-loop 0.1" in why[first]
    assert not any(why[:first])


def test_a_loop_worse_than_best_but_better_than_open_loop_stays_closed():
    safety = monitor()
    for _ in range(10):
        safety.open_frame(0.10)
    strehls = [0.6] * 10 + [0.2] * 40  # lost half its Strehl, still twice the open loop
    assert not any(safety.closed_frame(k, sr, 30.0, 100.0, 1.0) for k, sr in enumerate(strehls))


def test_inner_residual_growth_and_command_norm_trip_only_once_past_the_best():
    safety = monitor()
    safety.open_frame(0.1)
    for k in range(5):
        assert safety.closed_frame(k, 0.5, 20.0, 100.0, 1.0) == ""
    assert "inner-pupil residual 160 nm" in safety.closed_frame(5, 0.45, 160.0, 100.0, 1.0)
    assert "command norm 60.0 rad" in safety.closed_frame(6, 0.45, 20.0, 100.0, 60.0)
    assert safety.closed_frame(7, 0.45, 20.0, 100.0, 1.0) == ""
    # Nothing is judged in the first min_closed_frames closed frames, however bad.
    fresh = monitor()
    fresh.open_frame(0.1)
    assert all(fresh.closed_frame(k, 0.5 - 0.1 * k, 1e3, 1.0, 1e3) == "" for k in range(4))
