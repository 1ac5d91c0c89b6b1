"""SIGINT and SIGTERM stop a command, installed explicitly.

A process started with SIGINT ignored (a background job of a script, ``nohup``) inherits
the ignoring and Python then never raises ``KeyboardInterrupt``; so the ``torquematch``
entry point installs its own handlers. Commands that must finish a file first (``bag
record``) or stop children (``launch``) install theirs on top.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def interrupted_by_signals() -> Iterator[None]:
    """In the block, SIGINT and SIGTERM raise ``KeyboardInterrupt`` (main thread only;
    elsewhere signals cannot be handled and the block runs unchanged)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, signal.default_int_handler) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
