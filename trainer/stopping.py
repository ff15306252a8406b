"""Stopping on SIGTERM and SIGINT wherever the process is, its child processes included.

Python's default for SIGTERM (what `kill`, `timeout`, systemd and `docker stop` send) ends the
process on the spot, leaving its children running; SIGINT's KeyboardInterrupt can be absorbed
on the way. Under `stop_on_signals` either signal becomes a `Stopped` exception in the main
thread, so the process unwinds through its `finally` blocks, which end its children, from
wherever it was: a training step, a wait for labels, or a retry against a service that does not
answer. A second signal while that unwinding runs is ignored (its waits are bounded), so that it
is not cut short. A section that must not be cut in two, such as writing a checkpoint, holds the
signal until it ends (`signals_held`).

Signal handlers belong to the process, so this state is the module's.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Stopped(BaseException):
    """A handled SIGTERM or SIGINT (a BaseException: `except Exception` must not swallow it)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        return 128 + self.signum  # as a shell reports a process ended by that signal


_installed = False
_stopping = False
_held: list[int] | None = None  # signals that came inside `signals_held`; None outside it


def _handle(signum: int, _frame) -> None:
    global _stopping
    if _stopping:
        return
    if _held is not None:
        _held.append(signum)
        return
    _stopping = True
    raise Stopped(signum)


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """Within this block (main thread only), SIGTERM and SIGINT raise `Stopped`."""
    global _installed, _stopping
    previous = {signum: signal.signal(signum, _handle) for signum in STOP_SIGNALS}
    _installed, _stopping = True, False
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        _installed, _stopping = False, False


@contextmanager
def signals_held() -> Iterator[None]:
    """A stop signal that comes within this block is raised when it ends, not inside it."""
    global _held
    if _held is not None or not _installed:
        yield
        return
    _held = []
    try:
        yield
    finally:
        held, _held = _held, None
        if held:
            _handle(held[0], None)
