"""Progress output: a redrawn bar on a terminal, plain timed lines in a log or a pipe."""

from __future__ import annotations

import io

from benchctl.progress import Progress


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_a_pipe_gets_one_plain_line_every_interval_and_one_at_the_end():
    stream, clock = io.StringIO(), Clock()
    with Progress(1000, "close-loop", stream=stream, tty=False, interval_s=5.0, clock=clock) as progress:
        for k in range(1000):  # 100 frames/s of the fake clock: 10 s
            clock.t += 0.01
            progress.update(state="closed" if k >= 100 else "open", SR=0.25)
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue()
    # The first update is at 0.01 s, the last at 10.00 s: one line 5 s in, none at 10.01 s, and the final one.
    assert len(lines) == 2
    # 499 frames left at 100 frames/s: 5 s.
    assert lines[0].startswith("close-loop: frame 501/1000 (50 %), 100 frames/s, ETA 0:05, state closed, SR 0.250")
    assert lines[-1].startswith("close-loop: frame 1000/1000 (100 %)") and "ETA" not in lines[-1]


def test_a_resumed_run_counts_its_own_steps_for_rate_and_eta():
    stream, clock = io.StringIO(), Clock()
    with Progress(100_011, "train", unit="step", initial=40_000, stream=stream, tty=False, clock=clock) as progress:
        for _ in range(601):  # 2 steps/s of the fake clock
            clock.t += 0.5
            progress.update()
    first = stream.getvalue().splitlines()[0]
    # 10 steps in the 5 s after this run's first (not 40 011): 2 steps/s, 60 000 left -> 8 h 20 min.
    assert first.startswith("train: step 40011/100011 (40 %), 2 steps/s, ETA 8:20:00"), first


def test_a_terminal_gets_a_bar_redrawn_in_place():
    stream = io.StringIO()
    with Progress(50, "close-loop", stream=stream, tty=True) as progress:
        for _ in range(50):
            progress.update(SR=0.5)
    text = stream.getvalue()
    assert "\r" in text and "50/50" in text and "SR=0.500" in text


def test_calibration_gets_the_same_progress():
    # calib.procedure.calibrate takes progress(total) -> a tqdm-like bar: the calibration store gives it one.
    from benchctl.calibration_store import progress_bar

    assert isinstance(progress_bar(209, "push-pull"), Progress)


def test_a_stream_that_is_not_a_terminal_is_detected():
    # StringIO.isatty() is False: the default for a captured or redirected stream.
    stream = io.StringIO()
    with Progress(3, "x", stream=stream, interval_s=0.0) as progress:
        progress.update()
    assert "\r" not in stream.getvalue() and stream.getvalue().startswith("x: frame 1/3")
