"""SIGINT / SIGTERM as a request to stop at the next safe point (``StopRequest``).

Training reads it at step boundaries (after a checkpoint), recording demos between episodes (the
partial file keeps every finished demo). ``StopNow`` is for work without such a point (`spread
eval`, whose file keeps every finished task): the signal raises where the code is.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable


class StoppedBySignal(Exception):
    """A run or a recording stopped on SIGINT / SIGTERM at a safe point; the same command resumes."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum
        self.exit_status = 128 + signum  # the shell's convention for a process ended by a signal

    def __reduce__(self):  # crosses from a worker process intact
        return (type(self), (str(self), self.signum))


class _SignalHandlers:
    """Installs ``self._handle`` for SIGINT / SIGTERM on enter and puts the previous handlers back
    on exit; only in the main thread (signal handlers cannot be set elsewhere)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)
    _previous: dict

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in getattr(self, "_previous", {}).items():
            signal.signal(signum, handler)
        self._previous = {}

    def _handle(self, signum, frame) -> None:
        raise NotImplementedError


class StopRequest(_SignalHandlers):
    """SIGINT / SIGTERM become a flag the loop reads at step boundaries; a second signal stops at once."""

    def __init__(self, when: str = "at the next step boundary after a checkpoint"):
        self.when = when  # what the stop waits for, in the message a signal prints
        self.signum: int | None = None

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


class StopNow(_SignalHandlers):
    """SIGINT / SIGTERM raise ``StoppedBySignal`` where the code is, so ``finally`` blocks run (worker
    pools closed, locks released) and the message says what was kept."""

    def __init__(self, kept: str | Callable[[], str]):
        self.kept = kept  # or a function: what was kept is known only when the signal comes

    def _handle(self, signum, frame) -> None:
        self.__exit__()  # a second signal during the clean-up takes the default way
        kept = self.kept() if callable(self.kept) else self.kept
        raise StoppedBySignal(f"stopped by {signal.Signals(signum).name}; {kept}", signum)
