"""Errors of a launch file: each problem names the file, line, entity and attribute."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

_T = TypeVar("_T")


@dataclass(frozen=True, slots=True, kw_only=True)
class Problem:
    """One thing wrong with a launch file, located as precisely as the parser knows."""

    file: str                   # the launch file, as given or resolved
    line: int                   # 1-based line, 0 when unknown
    entity: str                 # e.g. "node 'streamer'", "arg 'clip'", "launch"
    attribute: str              # e.g. "respawn_delay"; "" when the entity as a whole is wrong
    message: str

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}" if self.line else self.file
        what = f"{self.entity}: attribute '{self.attribute}'" if self.attribute else self.entity
        return f"{where}: {what}: {self.message}"


class LaunchError(ValueError):
    """A launch file (or its command-line arguments) is wrong; lists every problem found."""

    def __init__(self, problems: list[Problem] | tuple[Problem, ...]) -> None:
        if not problems:
            raise ValueError("LaunchError needs at least one problem")
        self.problems = tuple(problems)
        super().__init__("\n".join(str(problem) for problem in self.problems))


class LaunchLimitError(LaunchError):
    """A launch description exceeds one of the documented limits (``limits``); resolution
    stops at once instead of collecting more problems."""


class Collector:
    """Gathers the problems of several checks so that each is reported, not only the first."""

    def __init__(self) -> None:
        self.problems: list[Problem] = []

    def attempt(self, check: Callable[[], _T]) -> _T | None:
        """``check()``, or ``None`` with its problems kept if it raises ``LaunchError``."""
        try:
            return check()
        except LaunchLimitError:
            raise
        except LaunchError as error:
            self.problems.extend(error.problems)
            return None

    def add(self, error: LaunchError) -> None:
        """Keep the problems of ``error``."""
        self.problems.extend(error.problems)

    def raise_if_any(self) -> None:
        """Raise one ``LaunchError`` with everything gathered, if anything was."""
        if self.problems:
            raise LaunchError(self.problems)
