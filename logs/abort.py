"""A process-wide "discard the outputs" switch for interrupts (no I/O here; :mod:`logs.writer` reads it).

The CLI's SIGINT handler calls :func:`request_abort` before it raises ``KeyboardInterrupt``: a
:class:`~logs.writer.LogWriter` that closes from then on removes its temporary file instead of renaming it to the
output, even where the KeyboardInterrupt never reaches it (raised inside a finaliser, Python only prints it and
carries on). :func:`clear_abort` resets the switch (the CLI does at each command's start and end).
"""

from __future__ import annotations

import threading

_ABORT = threading.Event()


def request_abort() -> None:
    """Every writer closing after this discards its output."""
    _ABORT.set()


def abort_requested() -> bool:
    """Whether :func:`request_abort` was called since the last :func:`clear_abort`."""
    return _ABORT.is_set()


def clear_abort() -> None:
    _ABORT.clear()
