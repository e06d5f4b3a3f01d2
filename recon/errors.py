"""One error hierarchy: the CLI prints ``str(error)`` on one line and exits non-zero."""

from __future__ import annotations


class ReconError(Exception):
    """Base of every error a user can cause and fix (bad input, bad config, missing file)."""

    exit_code = 2


class InputError(ReconError):
    """An input file or folder is missing, unreadable or inconsistent. The message names the file."""

    def __init__(self, path: object, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class ConfigError(ReconError):
    """A configuration file or ``--set`` override is invalid (unknown key, wrong type)."""


class CheckpointError(ReconError):
    """A model checkpoint is corrupt or belongs to another model version."""


class RunDirError(ReconError):
    """A run directory is in use by another process or holds inconsistent results."""
