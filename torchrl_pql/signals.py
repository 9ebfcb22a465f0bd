"""Stopping a run at a signal with its checkpoint: torchrl's ``StopOnSignal`` with a window for the
copies a signal to a process group brings (``tests/test_hooks.py`` shows torchrl's alone)."""
from __future__ import annotations

import signal
import time

from torchrl.checkpoint import StopOnSignal as _StopOnSignal


class Interrupted(RuntimeError):
    """SIGINT or SIGTERM (or another stop signal) arrived; a checkpoint was written. ``signals``:
    the names of every stop signal that arrived, copies included, first first."""

    def __init__(self, message: str, signals=()) -> None:
        super().__init__(message)
        self.signals = tuple(signals)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)  # torchrl's defaults; the only ones that ever mean "now"


class StopOnSignal(_StopOnSignal):
    """torchrl's ``StopOnSignal`` (the first signal requests a stop at the next loop boundary, a second one interrupts
    at once), except that a signal within ``copy_window_s`` of the first is taken as a copy of it. A signal to a local
    sweep's process group reaches a run more than once within milliseconds: directly, and through submitit's local
    controller, which forwards a SIGTERM and answers a SIGINT with one of its own, and a SIGTERM the sweep forwards
    reaches it once more through the controller, more than a second after the first on a loaded 2-core machine (hence
    5 s). torchrl would take a copy as "interrupt now" and lose the checkpoint the first signal asked for; who means
    "now" signals again after the window.
    Only SIGINT and SIGTERM (a person's, or a scheduler's last word) ever mean "now": another stop signal, such as a
    scheduler's pre-emption warning that may follow a SIGTERM seconds later, only adds its name to :attr:`received`.

    Nested in another one (a sweep's job around a run's trainer), it starts with the stop that the outer one has already
    been asked for: a signal while a run's data loaded stops its training before its first step, not at its end.
    """

    def __init__(self, signals=STOP_SIGNALS, *, on_request=None, copy_window_s: float = 5.0) -> None:
        super().__init__(signals, on_request=on_request)
        self.copy_window_s = copy_window_s
        self.first_at: float | None = None
        self.received: list[str] = []  # every signal, copies included

    def __enter__(self) -> StopOnSignal:
        outer = next((h for h in map(signal.getsignal, self.signals) if isinstance(h, _StopOnSignal) and h.requested), None)
        super().__enter__()
        if outer is not None and not self.requested:
            self(signal.Signals[outer.signal_name], None)
        return self

    def __call__(self, signal_number: int, frame) -> None:
        self.received.append(signal.Signals(signal_number).name)
        if self.first_at is None:
            self.first_at = time.monotonic()
        elif time.monotonic() - self.first_at < self.copy_window_s or signal_number not in STOP_SIGNALS:
            return
        super().__call__(signal_number, frame)


__all__ = ["Interrupted", "STOP_SIGNALS", "StopOnSignal"]
