"""SIGINT and SIGTERM, handled for a stretch of code: ``hmp train``'s start-up and loop, ``hmp sweep``.

Python's own SIGINT handler raises KeyboardInterrupt wherever the main thread is. Inside one of
XLA's callbacks that is printed and ignored, and the signal is lost; elsewhere it unwinds code
that should have checkpointed first. Each stretch here takes the signals itself instead.
"""
from __future__ import annotations

import signal
import threading

HANDLED = (signal.SIGINT, signal.SIGTERM)


class SignalStop(Exception):
    """Raised by a handler here, wherever the main thread is (an environment's step, say): code
    that wraps the errors of the code it calls lets these through."""


class Signals:
    """While active, SIGINT and SIGTERM are appended to ``received`` and passed to ``then``, in
    place of the handlers before, which are put back after. Main thread only (signal handlers live
    there); elsewhere nothing is installed."""

    def __init__(self, then=lambda signum: None):
        self.received, self._then, self._previous = [], then, {}

    def _handle(self, signum, frame):
        self.received.append(signum)
        self._then(signum)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in HANDLED}
        return self

    def __exit__(self, *exc):
        for s, handler in self._previous.items():
            signal.signal(s, handler)

    @staticmethod
    def active() -> Signals | None:
        """The Signals whose handler SIGINT has now, if any."""
        owner = getattr(signal.getsignal(signal.SIGINT), "__self__", None)
        return owner if isinstance(owner, Signals) else None
