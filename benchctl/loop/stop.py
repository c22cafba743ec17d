"""SIGINT, SIGTERM and SIGHUP end a run the same way: loop opened, SLM flat, recording
finalised, summary printed, exit status 128 + the signal's number (130, 143, 129).

``StopSignals`` installs one handler for the three signals (a Ctrl-C, a ``kill``, a service
or container stop, a closed terminal) and moves through three phases:

1. set-up (calibration, opening devices): the first signal raises ``Stopped``, a
   ``KeyboardInterrupt``, so set-up unwinds as after a Ctrl-C (devices closed, SLM flat);
2. the loop (after ``loop_starts()``): a signal only sets a flag, which the executor reads
   between frames (``requested()``) and ends the run "interrupted" at a frame boundary; a
   second signal before the executor has seen the first (a grab stuck in a driver) raises
   ``Stopped`` where the loop is, which it handles the same way;
3. shut-down (after ``shutting_down()``, which ``requested()`` also enters once it has
   returned a signal): every further signal is only reported, so nothing can cut short the
   SLM flattening or the recording's finalisation.

The previous handlers come back when the ``with`` block ends. Outside the main thread
(where Python delivers signals) nothing is installed and ``requested()`` stays None.
"""

from __future__ import annotations

import signal
import sys
import threading
from types import FrameType

SIGNALS = tuple(s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s is not None)


class Stopped(KeyboardInterrupt):
    """A stop signal during set-up, or a second one while the loop did not answer the first."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def exit_status(signum: int) -> int:
    """The shell's convention for a process ended by a signal: 128 + its number."""
    return 128 + int(signum)


class StopSignals:
    """Context manager; see the module docstring. ``log`` gets the one line said about each
    signal ignored during shut-down."""

    SETUP, LOOP, SHUTDOWN = "setup", "loop", "shutdown"

    def __init__(self, log=None):
        self._log = log or (lambda line: print(line, file=sys.stderr))
        self._phase = self.SETUP
        self._signum: int | None = None
        self._seen = False  # the executor has read the request
        self._previous: dict[int, object] = {}

    # -- what the session and the executor call ---------------------------------------------

    @property
    def signum(self) -> int | None:
        """The first stop signal received, or None."""
        return self._signum

    def loop_starts(self) -> None:
        """From now on a signal asks the loop to stop at the next frame instead of raising."""
        if self._phase == self.SETUP:
            self._phase = self.LOOP

    def requested(self) -> str | None:
        """The name of the signal that asked the run to stop (SIGTERM, ...), or None. Once it
        has returned a name, the run is shutting down: later signals are ignored."""
        if self._signum is None:
            return None
        self._seen = True
        self._phase = self.SHUTDOWN
        return signal.Signals(self._signum).name

    def shutting_down(self) -> None:
        """The loop has ended: from now on signals are reported and ignored."""
        self._phase = self.SHUTDOWN

    # -- the handler --------------------------------------------------------------------------

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        first = self._signum is None
        if first:
            self._signum = signum
        name = signal.Signals(signum).name
        if self._phase == self.SHUTDOWN:
            self._log(
                f"benchctl: {name} received while shutting down: ignored until the SLM is flat and the "
                "recording finalised"
            )
            return
        if self._phase == self.SETUP or (not first and not self._seen):
            self._phase = self.SHUTDOWN
            raise Stopped(self._signum)
        # LOOP, first signal: the executor ends the run at the next frame boundary.

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for signum in SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc_info: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()
