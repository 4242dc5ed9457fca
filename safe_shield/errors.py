"""Exceptions raised by safe_shield, each naming the offending value."""

from __future__ import annotations

import errno
import os
from collections.abc import Sequence
from enum import Enum
from pathlib import Path

__all__ = [
    "DELETE_TO_RERUN",
    "DamagedFileError",
    "DamagedFilesError",
    "DiskFullError",
    "InfeasibleBoundError",
    "InvalidModelError",
    "InvalidPolicyError",
    "InvalidStateError",
    "InvalidTransitionError",
    "ProgramTooLargeError",
    "ReplayWarning",
    "ResultsMismatchError",
    "SolverError",
    "StateMismatchError",
    "Terminated",
]


class InvalidModelError(ValueError):
    """A model array (transitions, costs, initial distribution, box, ...) is malformed."""


class InvalidPolicyError(ValueError):
    """A policy table has the wrong shape or a row that is not a distribution."""


class InvalidTransitionError(ValueError):
    """The environment returned what the shield cannot use: an observation outside the state
    space, a reward that is not a finite number, a cost that is not a finite number >= 0."""


class ReplayWarning(UserWarning):
    """``reset(seed=s)`` repeated a seed: the env replays its random stream, so the shield
    does not count the replayed transitions as new samples."""


class InfeasibleBoundError(ValueError):
    """No policy meets the cost bound; ``min_cost`` is the minimum achievable expected cost."""

    def __init__(self, message: str, *, min_cost: float, cost_bound: float) -> None:
        super().__init__(message)
        self.min_cost = min_cost
        self.cost_bound = cost_bound

    @classmethod
    def below_minimum(cls, what: str, min_cost: float, cost_bound: float) -> InfeasibleBoundError:
        """The error for a ``cost_bound`` below the least expected cost ``min_cost`` of ``what``."""
        return cls(
            f"no policy of the {what} meets the cost bound {cost_bound!r}: the minimum "
            f"achievable expected cost is {min_cost!r}", min_cost=min_cost, cost_bound=cost_bound,
        )


class SolverError(RuntimeError):
    """An LP solve did not end optimal, or its policy stayed above the bound; see ``status``,
    a :class:`~safe_shield.lp.status.SolverStatus` (typed here as its base, ``Enum``, because
    every module imports this one and the LP package imports it too)."""

    def __init__(self, message: str, *, status: Enum) -> None:
        super().__init__(message)
        self.status = status


#: What to do with a damaged result or checkpoint of an experiment.
DELETE_TO_RERUN = "delete it to re-run that task"


class DamagedFileError(ValueError):
    """A file safe_shield wrote and reads back fails its check (checksum, format version,
    row count; docs/design.md §9): ``path``, ``reason`` and ``remedy`` (what to do)."""

    def __init__(self, path: str | os.PathLike, reason: str,
                 remedy: str = DELETE_TO_RERUN) -> None:
        # All three in ``args``, so that the error pickles back from a worker process.
        super().__init__(os.fspath(path), reason, remedy)
        self.path, self.reason, self.remedy = Path(path), reason, remedy

    @property
    def files(self) -> tuple[DamagedFileError, ...]:
        """The damaged files: this one."""
        return (self,)

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}; {self.remedy}"


class DamagedFilesError(DamagedFileError):
    """The damaged files one run found; it went on with everything else. ``str()`` has one
    line per file; ``path``, ``reason`` and ``remedy`` are the first file's."""

    def __init__(self, errors: Sequence[DamagedFileError]) -> None:
        files = tuple(f for e in errors for f in e.files)
        if not files:
            raise ValueError("DamagedFilesError needs at least one damaged file")
        ValueError.__init__(self, files)
        self._files = files
        self.path, self.reason, self.remedy = files[0].path, files[0].reason, files[0].remedy

    @property
    def files(self) -> tuple[DamagedFileError, ...]:
        """Each damaged file, in the order found."""
        return self._files

    def __str__(self) -> str:
        lines = [f"{len(self._files)} damaged file(s); everything else ran to the end:"]
        return "\n".join(lines + [str(f) for f in self._files])


class InvalidStateError(InvalidModelError):
    """A saved state (a file's payload, or a state dict) has a field of the wrong type, shape,
    dtype or range, or fields inconsistent with each other; ``field`` names it (dotted:
    ``counts.values``) and ``reason`` says what is wrong. (An InvalidModelError, as the
    checks of the arrays it holds raise.)"""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(field, reason)
        self.field, self.reason = field, reason

    def within(self, prefix: str) -> InvalidStateError:
        """The same error for the field under ``prefix`` (``agent`` + ``plans``)."""
        return InvalidStateError(f"{prefix}.{self.field}", self.reason)

    def __str__(self) -> str:
        return f"`{self.field}`: {self.reason}"


class DiskFullError(OSError):
    """Writing ``path`` failed for lack of space (``errno`` ENOSPC). The write was atomic, so
    ``path`` is as it was before and no temporary is left; ``needed`` is the size of what
    was being written (at least that when ``exact`` is False), ``free`` the bytes free for
    it on its device afterwards (None when unknown)."""

    def __init__(self, path: str | os.PathLike, needed: int, free: int | None,
                 exact: bool = True) -> None:
        super().__init__(errno.ENOSPC, os.strerror(errno.ENOSPC), os.fspath(path))
        self.path, self.needed, self.free, self.exact = Path(path), int(needed), free, exact

    def __reduce__(self):  # OSError's own would call __init__ with (errno, strerror, path)
        return type(self), (os.fspath(self.path), self.needed, self.free, self.exact)

    @property
    def reason(self) -> str:
        """What happened, without the path."""
        needs = f"{'' if self.exact else 'more than '}{self.needed} bytes"
        free = "an unknown number" if self.free is None else str(self.free)
        return (f"no space left on its device (writing it needs {needs}, {free} bytes are "
                "free; the file was left as it was)")

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}; free some space and run again"


class StateMismatchError(ValueError):
    """A saved state was made by a differently configured object; the message names every
    difference (saved value, then this object's)."""


class ResultsMismatchError(ValueError):
    """A results folder or file belongs to another configuration or task than the run that
    would write into it; the message says which, and what to do."""


class ProgramTooLargeError(MemoryError):
    """A linear program would not fit in the available memory; raised before it is built.

    ``program`` names it (``"LP1"`` ...), ``needed`` and ``available`` are bytes (``available``
    is None when the machine does not say).
    """

    def __init__(self, message: str, *, program: str, needed: int,
                 available: int | None) -> None:
        super().__init__(message)
        self.program = program
        self.needed = needed
        self.available = available


class Terminated(KeyboardInterrupt):
    """A stop signal other than Ctrl-C (SIGTERM) arrived; ``signum`` is its number.

    The command line raises it from its SIGTERM handler so that a terminated run cleans up
    as an interrupted one does (workers stopped, checkpoints kept); being a
    ``KeyboardInterrupt``, no ``except Exception`` swallows it.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(f"terminated by signal {signum}")
        self.signum = signum
