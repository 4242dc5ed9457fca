"""Solver outcomes as one enum, mapped once from HiGHS' and Pyomo's own statuses.

Nothing downstream compares status strings: a :class:`~safe_shield.errors.SolverError`
carries a :class:`SolverStatus`.
"""

from __future__ import annotations

from enum import Enum

__all__ = ["SolverStatus", "from_highs", "from_pyomo"]


class SolverStatus(Enum):
    """What an LP solve ended with."""

    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    UNBOUNDED = "unbounded"
    TIME_LIMIT = "time limit"
    INTERRUPTED = "interrupted"
    #: Neither optimal nor proven otherwise (IPM without crossover, iteration limit, ...).
    UNKNOWN = "unknown"
    #: The solver said optimal, but the policy read off the solution still exceeds the bound
    #: after the exactness rule's tightened re-solves.
    INEXACT = "inexact"

    def __str__(self) -> str:
        return self.value


def from_highs(status: object) -> SolverStatus:
    """Map a ``highspy.HighsModelStatus`` to a :class:`SolverStatus`."""
    import highspy

    s = highspy.HighsModelStatus
    table = {
        s.kOptimal: SolverStatus.OPTIMAL,
        s.kInfeasible: SolverStatus.INFEASIBLE,
        s.kUnbounded: SolverStatus.UNBOUNDED,
        s.kUnboundedOrInfeasible: SolverStatus.INFEASIBLE,
        s.kTimeLimit: SolverStatus.TIME_LIMIT,
        s.kInterrupt: SolverStatus.INTERRUPTED,
        s.kHighsInterrupt: SolverStatus.INTERRUPTED,  # type: ignore[attr-defined]  # not in the stub
    }
    return table.get(status, SolverStatus.UNKNOWN)


def from_pyomo(condition: object) -> SolverStatus:
    """Map a Pyomo ``TerminationCondition`` (legacy or ``contrib.solver``) to a status."""
    name = getattr(condition, "name", str(condition)).lower()
    table = {
        "optimal": SolverStatus.OPTIMAL,
        "globallyoptimal": SolverStatus.OPTIMAL,
        "convergencecriteriasatisfied": SolverStatus.OPTIMAL,
        "infeasible": SolverStatus.INFEASIBLE,
        "proveninfeasible": SolverStatus.INFEASIBLE,
        "locallyinfeasible": SolverStatus.INFEASIBLE,
        "infeasibleorunbounded": SolverStatus.INFEASIBLE,
        "unbounded": SolverStatus.UNBOUNDED,
        "maxtimelimit": SolverStatus.TIME_LIMIT,
        "interrupted": SolverStatus.INTERRUPTED,
        "userinterrupt": SolverStatus.INTERRUPTED,
        "resourceinterrupt": SolverStatus.INTERRUPTED,
    }
    return table.get(name, SolverStatus.UNKNOWN)
