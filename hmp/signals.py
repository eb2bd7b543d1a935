"""SIGINT and SIGTERM, handled for a stretch of code: ``hmp train``'s start-up and loop, ``hmp sweep``.

Python's own SIGINT handler raises KeyboardInterrupt wherever the main thread is. Inside one of
XLA's callbacks that is printed and ignored, and the signal is lost; elsewhere it unwinds code
that should have checkpointed first. Each stretch here takes the signals itself instead.

The training loop's (hmp/loop.py): while it runs, the first SIGINT or SIGTERM asks for a
checkpoint at the next moment one can be written (``StopOnSignal``), after which the loop stops
with ``Interrupted`` (exit status 128 + the signal number); a second stops at once and keeps the
previous checkpoint. A signal during start-up (``signals_while_starting``) counts as the loop's first.
"""

from __future__ import annotations

import os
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


class Interrupted(SignalStop):
    """A signal stopped the run; ``status`` is the exit status, 128 + the signal number."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.status = 128 + signum


def signals_while_starting() -> Signals:
    """The handling of SIGINT and SIGTERM while a training run starts up (configs, environments, the
    first compilations), before the loop's StopOnSignal: the first is kept, and StopOnSignal,
    entered over it, takes it as its own (the run checkpoints as its loop starts and exits with
    128 + the signal number); a second raises KeyboardInterrupt."""

    def then(signum):
        if len(starting.received) > 1:
            raise KeyboardInterrupt
        os.write(
            2,
            f"\nhmp: {signal.Signals(signum).name} while starting up: the run checkpoints as its loop "
            f"starts (send it again to stop at once)\n".encode(),
        )

    starting = Signals(then)
    return starting


class StopOnSignal(Signals):
    """While active, SIGINT and SIGTERM set ``signum`` (the loop then checkpoints at the next
    moment it can and raises ``interrupted()``); a second signal raises Interrupted at once. A
    signal kept by ``signals_while_starting``, active when this is entered, counts as the first.

    ``counters``: the loop's (checkpoint.Counters: its env step and where it last saved);
    ``resume_command``: the command that continues the run, for the messages."""

    def __init__(self, counters, resume_command: str):
        super().__init__(self._then_stop)
        self.counters, self.resume_command = counters, resume_command

    def __enter__(self):
        starting = Signals.active()
        super().__enter__()
        if starting is not None:
            self.received = starting.received[:1]
        return self

    @property
    def signum(self) -> int | None:
        return self.received[0] if self.received else None

    def _then_stop(self, signum):
        name = signal.Signals(signum).name
        if len(self.received) > 1:
            saved_at = self.counters.saved_at
            kept = (
                f"the checkpoint at env step {saved_at} is kept: {self.resume_command}"
                if saved_at is not None
                else "no checkpoint was written yet; start again with --overwrite"
            )
            raise Interrupted(f"stopped by a second {name} before the next checkpoint; {kept}", signum)
        # os.write, not print: a handler may run while the main thread is printing (tqdm).
        os.write(
            2,
            f"\nhmp: {name}: writing a checkpoint at the next step that allows one (send it again to "
            f"stop at once)\n".encode(),
        )

    def finishing(self) -> None:
        """A signal that came in the last episode: the run has done its steps, so it evaluates and
        finishes (a second signal still stops at once, keeping the checkpoint just written)."""
        name = signal.Signals(self.signum).name
        os.write(
            2,
            f"hmp: {name} came during the last episode: the run finished its steps, so it evaluates "
            f"the final policy and finishes instead of stopping\n".encode(),
        )

    def interrupted(self) -> Interrupted:
        name = signal.Signals(self.signum).name
        return Interrupted(
            f"stopped by {name} at env step {self.counters.env_steps}, checkpoint written; "
            f"continue with: {self.resume_command}",
            self.signum,
        )
