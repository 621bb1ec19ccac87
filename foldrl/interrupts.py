"""Ctrl-C and SIGTERM at safe points.

:class:`StepBoundary` turns SIGINT and SIGTERM into a request that the loop reads between steps, so
a step (a gradient update, a trial) is never cut in half: the loop saves what it has and raises
:class:`KeyboardInterrupt` there, and a resumed run continues exactly where it stopped. A second
signal interrupts at once (the loop then keeps its last save). Outside the main thread, where
Python cannot install signal handlers, it does nothing.
"""

from __future__ import annotations

import signal
import threading

__all__ = ["StepBoundary", "terminate_as_interrupt"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StepBoundary:
    """``with StepBoundary() as stop: ... if stop.requested: save(); raise KeyboardInterrupt``."""

    def __init__(self) -> None:
        self.requested: str | None = None  # the signal's name once one arrived
        self._previous: dict = {}

    def _handle(self, signum, frame) -> None:
        if self.requested is not None:
            raise KeyboardInterrupt
        self.requested = signal.Signals(signum).name

    def __enter__(self) -> "StepBoundary":
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in _SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}

    def check(self) -> None:
        """Raise :class:`KeyboardInterrupt` if a signal arrived since entering."""
        if self.requested is not None:
            raise KeyboardInterrupt(self.requested)


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def terminate_as_interrupt() -> None:
    """Make SIGTERM raise :class:`KeyboardInterrupt`, as Ctrl-C does (main thread only), so that
    every stage's saving and resuming on Ctrl-C also serves a ``kill`` or a scheduler's stop."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_interrupt)
