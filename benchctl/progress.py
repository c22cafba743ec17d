"""Progress of a long run, shaped for where it goes.

On a terminal: a tqdm bar redrawn in place. In a log file or a pipe, where carriage-return
redraws pile up as one unreadable line, a plain line every ``interval_s`` seconds (and one at
the end) instead.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO


class Progress:
    """``update(n=1, **fields)`` after each step (tqdm's call, so code written for a tqdm bar
    takes one); ``close()`` at the end (or use ``with``).

    ``fields`` (e.g. state, SR) are shown beside the count. ``initial``: steps already done
    (a resumed run; its rate and ETA count this run's steps only). ``stream`` defaults to
    stderr; ``tty`` overrides the stream's own ``isatty()``; ``clock`` returns seconds (monotonic).
    """

    def __init__(
        self,
        total: int,
        desc: str,
        unit: str = "frame",
        initial: int = 0,
        stream: TextIO | None = None,
        tty: bool | None = None,
        interval_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.total, self.desc, self.unit = total, desc, unit
        self._stream = stream if stream is not None else sys.stderr
        self._tty = tty if tty is not None else _isatty(self._stream)
        self._interval_s, self._clock = interval_s, clock
        self._bar = None
        self._initial = self._done = initial
        self._fields: dict[str, object] = {}
        self._start = self._last = None
        self._at_start = initial
        self._printed = 0

    def update(self, step: int = 1, **fields: object) -> None:
        """``step`` more steps done."""
        now = self._clock()
        self._done += step
        if self._start is None:
            # The first update's steps ended at ``now``, when they began is unknown: the rate
            # counts the steps after it.
            self._start = self._last = now
            self._at_start = self._done
        self._fields.update(fields)
        if self._tty:
            if self._bar is None:
                from tqdm import tqdm

                self._bar = tqdm(
                    total=self.total,
                    desc=self.desc,
                    unit=self.unit,
                    initial=self._initial,
                    dynamic_ncols=True,
                    file=self._stream,
                    mininterval=0.5,
                )
            self._bar.update(step)
            if fields:
                self._bar.set_postfix({k: _text(v) for k, v in self._fields.items()}, refresh=False)
        elif now - self._last >= self._interval_s:
            self._last = now
            self._line(now)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif not self._tty and self._start is not None:
            if self._printed != self._done:  # the count the last line showed
                self._line(self._clock())
            self._start = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _line(self, now: float) -> None:
        self._printed = self._done
        elapsed, since_start = now - self._start, self._done - self._at_start
        rate = ""
        if elapsed > 0 and since_start > 0:
            per_s = since_start / elapsed
            rate = f", {per_s:.3g} {self.unit}s/s"
            if self.total > self._done:
                rate += f", ETA {_duration((self.total - self._done) / per_s)}"
        extra = "".join(f", {k} {_text(v)}" for k, v in self._fields.items())
        percent = f" ({100 * self._done / self.total:.0f} %)" if self.total else ""
        print(
            f"{self.desc}: {self.unit} {self._done}/{self.total}{percent}{rate}{extra}", file=self._stream, flush=True
        )


def _isatty(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def _duration(seconds: float) -> str:
    minutes, s = divmod(round(seconds), 60)
    hours, m = divmod(minutes, 60)
    return f"{hours}:{m:02d}:{s:02d}" if hours else f"{m}:{s:02d}"


def _text(value: object) -> str:
    return f"{value:.3f}" if isinstance(value, float) else str(value)
