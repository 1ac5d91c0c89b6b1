"""How a node process ends: `exit_quickly` does what a normal exit does for the user
(exit handlers, logs, buffered output) and skips the interpreter's teardown."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]

ENDING = textwrap.dedent('''
    import atexit
    import logging
    import os
    import sys

    from protocol.logs import configure_logging
    from protocol.process import exit_quickly


    class Teardown:
        def __del__(self):
            os.write(2, b"torn down\\n")


    kept = Teardown()                   # freed only by the interpreter's teardown
    configure_logging()
    atexit.register(print, "exit handler ran")
    print("buffered output", end="")    # stdout is a pipe: block-buffered
    logging.getLogger("node.ending").info("counters logged")
    exit_quickly(3)
''')


def test_exit_quickly_runs_the_exit_handlers_flushes_and_skips_the_teardown() -> None:
    ended = subprocess.run([sys.executable, "-c", ENDING], cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
    assert ended.returncode == 3, ended.stderr
    assert ended.stdout == "buffered outputexit handler ran\n"
    assert "INFO node.ending: counters logged" in ended.stderr
    assert "torn down" not in ended.stderr
