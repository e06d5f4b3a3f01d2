"""The worker side of a batch: which failed attempts are worth another try."""

from __future__ import annotations

import pytest

from recon.batch.job import retryable
from recon.errors import CheckpointError, ConfigError, InputError, RunDirError


@pytest.mark.parametrize(
    ("exc", "again"),
    [
        (InputError("seq", "no RGB-D layout"), False),
        (ConfigError("bad key"), False),
        (CheckpointError("corrupt"), False),
        (RunDirError("run: in use by another process"), True),
        (RuntimeError("worker out of memory"), True),
    ],
)
def test_only_failures_another_attempt_could_fix_are_retried(exc: BaseException, again: bool) -> None:
    assert retryable(exc) is again
