"""`protocol.logs.configure_logging`: the format, and the libraries' loggers it quiets."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]


def logged(level: str, then: str) -> str:
    """Standard error of a fresh process that configures logging at ``level``, then runs
    ``then``."""
    script = ("import logging\n"
              "from protocol.logs import configure_logging\n"
              f"configure_logging(logging.{level})\n" + then)
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                          text=True, timeout=60, check=False)
    assert done.returncode == 0, done.stderr
    return done.stderr


def test_the_format_names_level_and_logger() -> None:
    assert logged("INFO", "logging.getLogger('a.b').info('hello')") == "INFO a.b: hello\n"


def test_faiss_loads_without_a_word_but_under_verbose() -> None:
    pytest.importorskip("faiss")
    assert logged("INFO", "import faiss") == ""
    assert "faiss.loader" in logged("DEBUG", "import faiss")
    assert "WARNING faiss.loader: w" in logged("INFO", "import logging\n"
                                               "logging.getLogger('faiss.loader').warning('w')")
