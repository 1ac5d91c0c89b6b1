"""How every torquematch process logs: to standard error as ``LEVEL logger: message``."""

from __future__ import annotations

import logging
import sys

__all__ = ["QUIET_LOGGERS", "configure_logging"]

QUIET_LOGGERS = ("faiss.loader",)
"""Libraries' loggers held at WARNING but under DEBUG (``--verbose``): their INFO lines are
nothing a user acts on (faiss's loader names each CPU build it tries, the failed ones with
a ModuleNotFoundError)."""


def configure_logging(level: int = logging.INFO) -> None:
    """Log to standard error at ``level`` as ``LEVEL logger: message`` (`QUIET_LOGGERS` at
    WARNING unless ``level`` is DEBUG); nothing if the process already has a handler."""
    if logging.getLogger().handlers:
        return
    logging.basicConfig(level=level, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    if level > logging.DEBUG:
        for name in QUIET_LOGGERS:
            logging.getLogger(name).setLevel(logging.WARNING)
