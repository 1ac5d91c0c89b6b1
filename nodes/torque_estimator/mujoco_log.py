"""MuJoCo's warnings go to Python logging, never to a file or stdout.

By default MuJoCo prints each warning to stdout and appends it to ``MUJOCO_LOG.TXT`` in the
working directory, so any input that provokes warnings would fill a disk. `route_warnings`
replaces that with a callback (``mujoco.set_mju_user_warning``, the hook every supported
MuJoCo version has) that counts them and logs at most one line per `LOG_EVERY_S`; on MuJoCo
versions with ``MjLogConfig`` the default handler's file output is switched off as well.
MuJoCo errors raise Python exceptions in the bindings and write nothing.
"""

from __future__ import annotations

import logging
import time

import mujoco

LOG_EVERY_S = 10.0
"""Shortest interval between two logged MuJoCo warnings (the others are counted)."""

log = logging.getLogger(__name__)


class _Warnings:
    """Counts MuJoCo warnings and logs them, rate-limited."""

    def __init__(self) -> None:
        self.count = 0
        self._last_s = -float("inf")
        self._suppressed = 0

    def __call__(self, text: str) -> None:
        self.count += 1
        now = time.monotonic()
        if now - self._last_s < LOG_EVERY_S:
            self._suppressed += 1
            return
        more = f" ({self._suppressed} more since the last report)" if self._suppressed else ""
        log.warning("MuJoCo: %s%s", text.strip(), more)
        self._last_s, self._suppressed = now, 0


WARNINGS = _Warnings()
"""The installed handler; ``WARNINGS.count`` is the number of MuJoCo warnings so far."""


def route_warnings() -> None:
    """Install `WARNINGS` as MuJoCo's warning handler and turn off its log file (idempotent)."""
    mujoco.set_mju_user_warning(WARNINGS)
    if hasattr(mujoco, "MjLogConfig"):
        config = mujoco.MjLogConfig.get()
        config.logto_file = False
        config.set()
