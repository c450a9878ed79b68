"""SIGINT / SIGTERM as a request to stop at the next safe point (``StopRequest``).

Training reads it at step boundaries (after a checkpoint), recording demos between episodes (the
partial file keeps every finished demo). ``StopNow`` is for work without such a point (`spread
eval`, whose file keeps every finished task): the signal raises where the code is.
"""

from __future__ import annotations

import signal
import sys
import threading


class StoppedBySignal(Exception):
    """A run or a recording stopped on SIGINT / SIGTERM at a safe point; the same command resumes."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum
        self.exit_status = 128 + signum  # the shell's convention for a process ended by a signal

    def __reduce__(self):  # crosses from a worker process intact
        return (type(self), (str(self), self.signum))


class StopRequest:
    """SIGINT / SIGTERM become a flag the loop reads at step boundaries; a second signal stops at once.

    Installed only in the main thread (signal handlers cannot be set elsewhere); the previous
    handlers come back on exit.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, when: str = "at the next step boundary after a checkpoint"):
        self.when = when  # what the stop waits for, in the message a signal prints
        self.signum: int | None = None
        self._previous: dict = {}

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:  # asked twice: stop now (what was written last stays intact)
            self.__exit__()
            raise KeyboardInterrupt
        self.signum = signum
        print(
            f"{signal.Signals(signum).name}: stopping {self.when}; send it again to stop at once",
            file=sys.stderr,
            flush=True,
        )


class StopNow:
    """SIGINT / SIGTERM raise ``StoppedBySignal`` where the code is, so ``finally`` blocks run (worker
    pools closed, locks released) and the message says what was kept. Main thread only, as above."""

    def __init__(self, kept: str, signals: tuple = StopRequest.SIGNALS):
        self.kept, self.signals = kept, signals
        self._previous: dict = {}

    def __enter__(self) -> StopNow:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.signals}
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}

    def _handle(self, signum, frame) -> None:
        self.__exit__()  # a second signal during the clean-up takes the default way
        raise StoppedBySignal(f"stopped by {signal.Signals(signum).name}; {self.kept}", signum)
