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


class OutputError(NpslamError):
    """An output folder that cannot be written where it was asked for (inside an input, under a file, ...)."""

    def __init__(self, path: Path | str, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class OutputBusyError(NpslamError):
    """An output folder that another npslam process is writing at this moment."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        super().__init__(f"{self.path}: another npslam process is writing this output right now "
                         "(wait for it to finish, or choose another output)")


class UsageError(NpslamError, TypeError):
    """A Python API call with an argument of the wrong type (a TypeError too)."""


class StaleInputError(InputError):
    """An artifact made from inputs that have changed since (pass --allow-stale to use it anyway)."""


class SolverError(MethodError):
    """The factor graph cannot be solved (a pose or object that its factors do not determine)."""


class NpslamWarning(UserWarning):
    """Base class of the warnings the CLI prints as one line each (the run goes on)."""


class SolverWarning(NpslamWarning):
    """A variable gtsam found indeterminate, held with a weak prior so that the run could go on (it names it)."""


class StaleInputWarning(NpslamWarning):
    """What StaleInputError says, when the user allowed stale inputs (--allow-stale); the CLI prints it."""


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread like Ctrl-C so every temporary output is removed."""

    def __init__(self, signum: int) -> None:
        import signal

        self.signum = signum
        super().__init__(signal.Signals(signum).name)
