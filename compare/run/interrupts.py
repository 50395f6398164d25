"""SIGINT and SIGTERM as one kind of interrupt: :class:`Interrupt` and :func:`catch_signals`.

Python turns SIGINT (Ctrl-C) into :class:`KeyboardInterrupt` but leaves SIGTERM
(``kill``, a batch system's time limit) to end the process at once, so a sweep
stopped that way kept no report and printed no resume command. Inside
:func:`catch_signals` both raise :class:`Interrupt`, a ``KeyboardInterrupt`` that
carries the signal's number, so every path that handles Ctrl-C handles SIGTERM
the same way and the command exits with ``128 + signal number`` (130, 143).

:func:`signal_count` counts the signals received. Some libraries turn a
``KeyboardInterrupt`` raised inside their C code into another error (matplotlib
drawing a figure reports "Invalid affine transformation matrix"); a caller that
compares the count before and after a call can tell such an error from a real one.
:func:`deferred` holds a signal back over a short step that must not be cut in half.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = ["Interrupt", "catch_signals", "deferred", "signal_count", "last_signal",
           "exit_status_of", "signal_name"]

#: the signals :func:`catch_signals` turns into :class:`Interrupt`
SIGNALS = (signal.SIGINT, signal.SIGTERM)

_received: list[int] = []
_defer_depth = 0
_pending: int | None = None


class Interrupt(KeyboardInterrupt):
    """SIGINT or SIGTERM received (a ``KeyboardInterrupt``).

    Attributes
    ----------
    signum : int
        The signal's number.
    """

    def __init__(self, signum: int = signal.SIGINT) -> None:
        super().__init__(f"interrupted by {signal_name(signum)}")
        self.signum = int(signum)


def signal_name(signum: int) -> str:
    """``"SIGINT"``, ``"SIGTERM"``, ... (the number for an unknown signal)."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def exit_status_of(exc: BaseException) -> int:
    """``128 + signal number`` of an interrupt (130 for a plain ``KeyboardInterrupt``)."""
    return 128 + int(getattr(exc, "signum", signal.SIGINT))


def signal_count() -> int:
    """Number of signals received inside :func:`catch_signals` since the process started."""
    return len(_received)


def last_signal() -> int | None:
    """The number of the last signal received inside :func:`catch_signals`, or None."""
    return _received[-1] if _received else None


def _raise(signum: int, frame: FrameType | None) -> None:
    global _pending
    _received.append(int(signum))
    if _defer_depth:
        _pending = int(signum)
        return
    raise Interrupt(signum)


@contextmanager
def deferred() -> Iterator[None]:
    """Inside the block a signal caught by :func:`catch_signals` is held back and raised as
    :class:`Interrupt` when the block ends.

    For short steps that must not be cut in half: starting a worker process (interrupted
    between its start and the hand-over of its instructions, the worker dies with a
    traceback on the sweep's stderr).
    """
    global _defer_depth, _pending
    _defer_depth += 1
    try:
        yield
    finally:
        _defer_depth -= 1
        if not _defer_depth and _pending is not None:
            signum, _pending = _pending, None
            raise Interrupt(signum)


@contextmanager
def catch_signals() -> Iterator[None]:
    """Inside the block SIGINT and SIGTERM raise :class:`Interrupt` in the main thread.

    The previous handlers are restored on exit. A signal the process was started with
    ignored (``nohup``, a background job of a non-interactive shell) stays ignored; outside
    the main thread (where Python cannot set handlers) the block runs unchanged.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in SIGNALS}
    try:
        for s in SIGNALS:
            if old[s] is not signal.SIG_IGN:
                signal.signal(s, _raise)
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
