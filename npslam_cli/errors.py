"""The project's own exceptions; the CLI is the only place that turns them into messages."""

from __future__ import annotations

from pathlib import Path


class NpslamError(Exception):
    """Base class of every error npslam reports as one line and exit code 1."""


class InputError(NpslamError):
    """A file that is missing, unreadable or does not match its schema."""

    def __init__(self, path: Path | str, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class OutputExistsError(NpslamError):
    """An output folder that already holds a result (pass --force to replace it)."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        super().__init__(f"{self.path}: output already exists (use --force to replace it)")


class ConfigError(NpslamError):
    """A configuration file or option that is not valid."""


class MethodError(NpslamError):
    """A method that cannot run on the given input (e.g. the oracle without ground truth)."""
