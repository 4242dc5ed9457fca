"""Solving a :class:`~safe_shield.lp.formulation.LinearProgram` with HiGHS, directly or via Pyomo.

``"highs"`` hands the whole program to highspy as one sparse matrix (``passModel``); this is
the default because Pyomo's per-constraint hand-over dominates at the paper's sizes
(``docs/design.md §3``). ``"pyomo"`` builds a Pyomo ``ConcreteModel`` whose constraint
components are named as in the paper and solves it with Pyomo's HiGHS interface; it is the
readable form and the test oracle. Pyomo is imported only on that path.

This module needs nothing from :mod:`~safe_shield.lp.formulation` at run time: a solver reads
a program through its public methods (``stacked``, ``column_upper``, ``objective_vector``,
``blocks``, ``groups``), and the formulation dispatches to :data:`SOLVERS`.

Long solves stay under control:

- a time limit, per call (``LinearProgram.solve(time_limit=s)``) or for every solve of the
  process (:func:`set_time_limit`, the :func:`time_limit` context manager; the pool and Ray
  workers of :func:`~safe_shield.experiments.executors.run_jobs` inherit it), ends a solve
  that reaches it with
  :class:`~safe_shield.errors.SolverError` (status ``TIME_LIMIT``) naming the program and its
  size;
- SIGINT (Ctrl-C) and SIGTERM stop a HiGHS solve at its next interrupt check: while it runs
  in the main thread their handlers are replaced by one that asks HiGHS' interrupt callback
  to stop; when HiGHS has returned, the handlers are restored and the signal re-delivered,
  so Ctrl-C still raises ``KeyboardInterrupt`` and SIGTERM still does what its handler says.
  HiGHS checks between simplex and interior-point iterations (at most 0.6 s apart on the
  programs of ``tests/test_solver_limits.py``) but not in presolve and the interior-point
  start, which take 0.2-0.6 s there and about 10 s on an LP4 of 2.7 million columns.
  (Pyomo's HiGHS interface turns Ctrl-C into ``KeyboardInterrupt`` from inside its own
  callback.) This needs highspy >= 1.8 (its callback API); older ones finish the solve.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Mapping
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ..errors import SolverError
from .status import SolverStatus, from_highs, from_pyomo

if TYPE_CHECKING:
    import pyomo.environ
    import scipy.sparse as sp

__all__ = [
    "INTERRUPT_SIGNALS",
    "IPM_COLUMNS",
    "SOLVERS",
    "get_time_limit",
    "highs_options",
    "program_size",
    "require_optimal",
    "set_time_limit",
    "silence_highs_banner",
    "solve_highs",
    "solve_pyomo",
    "time_limit",
    "to_pyomo",
]

#: Above this many columns the interior-point solver without crossover is used: on LP4 for
#: cliff walking 4x6, H = 15 (37,440 columns) dual simplex took 0.8-21 s depending on the data,
#: IPM without crossover 1.2-1.5 s (benchmarks/planning.py); below it simplex is faster and
#: returns a vertex.
IPM_COLUMNS = 5000


def highs_options(n_columns: int) -> dict[str, str]:
    """HiGHS options for a program of ``n_columns`` variables (chosen by measurement)."""
    if n_columns > IPM_COLUMNS:
        return {"solver": "ipm", "run_crossover": "off"}
    return {"solver": "simplex"}


#: The signals that stop a running HiGHS solve (their handlers run once it has returned).
INTERRUPT_SIGNALS: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)

_time_limit: float | None = None


def _checked_seconds(seconds: float | None) -> float | None:
    if seconds is None:
        return None
    try:
        value = float(seconds)
    except (TypeError, ValueError):
        raise ValueError(f"solver time limit must be seconds > 0 or None, got {seconds!r}")\
            from None
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(f"solver time limit must be seconds > 0 or None, got {seconds!r}")
    return value


def set_time_limit(seconds: float | None) -> None:
    """Limit every later LP solve of this process to ``seconds`` of solver time (None: none).

    A solve that reaches it raises :class:`~safe_shield.errors.SolverError` with status
    ``TIME_LIMIT``. An explicit ``LinearProgram.solve(time_limit=...)`` takes precedence.
    """
    global _time_limit
    _time_limit = _checked_seconds(seconds)


def get_time_limit() -> float | None:
    """The time limit :func:`set_time_limit` set (None: no limit)."""
    return _time_limit


@contextlib.contextmanager
def time_limit(seconds: float | None) -> Iterator[None]:
    """``with time_limit(60): ...``: :func:`set_time_limit` inside the block, then the
    previous limit again."""
    previous = _time_limit
    set_time_limit(seconds)
    try:
        yield
    finally:
        set_time_limit(previous)


def _limit_for(time_limit: float | None) -> float | None:
    return _time_limit if time_limit is None else _checked_seconds(time_limit)


class Program(Protocol):
    """What a solve path reads of a linear program.

    :class:`~safe_shield.lp.formulation.LinearProgram` is the implementation; the solvers name
    only this much of it, so that they sit below the formulation that calls them.
    """

    name: str
    sense: str  # "max" or "min"

    @property
    def blocks(self) -> Mapping[str, Any]: ...  # name -> VariableBlock (shape, offset)

    @property
    def groups(self) -> Mapping[str, Any]: ...  # name -> ConstraintGroup (matrix, bounds, ...)

    @property
    def n_columns(self) -> int: ...

    def column_upper(self) -> np.ndarray: ...

    def objective_vector(self) -> np.ndarray: ...

    def stacked(self) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]: ...


def program_size(lp: Program) -> tuple[int, int, int]:
    """(rows, columns, nonzeros) of ``lp``."""
    groups = lp.groups.values()
    return (sum(g.n_rows for g in groups), lp.n_columns, sum(g.matrix.nnz for g in groups))


def require_optimal(status: SolverStatus, lp: Program, raw: object,
                    time_limit: float | None = None) -> None:
    """Raise :class:`SolverError` carrying ``status`` unless it is optimal.

    The message names the program and its size; ``raw`` is the solver's own status, quoted;
    ``time_limit`` is the limit the solve ran under.
    """
    if status is SolverStatus.OPTIMAL:
        return
    rows, columns, nonzeros = program_size(lp)
    size = f"{rows:,} rows, {columns:,} columns, {nonzeros:,} nonzeros"
    if status is SolverStatus.TIME_LIMIT:
        limit = "its" if time_limit is None else f"the solver time limit of {time_limit:g} s"
        raise SolverError(
            f"{lp.name} ({size}) was stopped at {limit}; "
            "raise it (safe_shield.lp.solvers.set_time_limit, or solve(time_limit=...)) or "
            "shrink the model",
            status=status)
    raise SolverError(f"{lp.name}: solver ended with status {status} ({raw}); {size}",
                      status=status)


@contextlib.contextmanager
def _signals_to_interrupt() -> Iterator[list[int] | None]:
    """Collect SIGINT/SIGTERM into the yielded list instead of handling them; afterwards
    restore their handlers and re-deliver what arrived.

    HiGHS runs its interrupt callback (Python) in the calling thread, where the interpreter
    runs pending signal handlers: a handler that raised there would unwind through HiGHS,
    so it only records the signal and the callback asks HiGHS to stop. Yields None outside
    the main thread, where no handler can be set (signals are the main thread's anyway).
    Ignored signals stay ignored.
    """
    if threading.current_thread() is not threading.main_thread():
        yield None
        return
    received: list[int] = []

    def note(signum: int, frame: object) -> None:
        received.append(signum)

    previous = {}
    for signum in INTERRUPT_SIGNALS:
        handler = signal.getsignal(signum)
        if handler is signal.SIG_IGN or handler is None:  # None: a handler set from C
            continue
        previous[signum] = signal.signal(signum, note)
    try:
        yield received
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        for signum in dict.fromkeys(received):
            signal.raise_signal(signum)  # runs the restored handler now


def _stop_when(h: Any, received: list[int]) -> None:
    """Ask HiGHS to stop (status ``kInterrupt``) at its next interrupt check after a signal."""
    if not hasattr(h, "cbSimplexInterrupt"):  # highspy < 1.8
        return

    def interrupt(event: Any) -> None:
        if received:
            event.interrupt()

    h.cbSimplexInterrupt.subscribe(interrupt)
    h.cbIpmInterrupt.subscribe(interrupt)


_banner_silenced = False


def silence_highs_banner() -> None:
    """Swallow the copyright banner HiGHS prints on C stdout at its first ``Highs()``.

    Once per process, so that worker output does not interleave with the progress bar and
    the summary tables. A no-op without highspy or where stdout has no file descriptor.
    """
    global _banner_silenced
    if _banner_silenced:
        return
    _banner_silenced = True
    try:
        import ctypes

        import highspy
    except ImportError:
        return
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        highspy.Highs()
        with contextlib.suppress(Exception):
            ctypes.CDLL(None).fflush(None)  # C stdio may still hold the banner in its buffer
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def solve_highs(lp: Program, *,
                time_limit: float | None = None) -> tuple[np.ndarray, float]:
    """Solve ``lp`` with highspy; returns (solution vector, objective).

    ``time_limit`` (seconds; default :func:`get_time_limit`) bounds the whole call, re-solves
    included; a SIGINT or SIGTERM stops it (module docstring) and then takes effect.
    """
    import highspy

    limit = _limit_for(time_limit)

    silence_highs_banner()
    matrix, lower, upper = lp.stacked()
    csc = matrix.tocsc()
    model = highspy.HighsLp()
    n = lp.n_columns
    model.num_col_ = n
    model.num_row_ = matrix.shape[0]
    sign = -1.0 if lp.sense == "max" else 1.0  # HiGHS minimises
    model.col_cost_ = sign * lp.objective_vector()
    model.col_lower_ = np.zeros(n)
    col_upper = lp.column_upper()
    model.col_upper_ = np.where(np.isinf(col_upper), highspy.kHighsInf, col_upper)
    model.row_lower_ = np.where(np.isinf(lower), -highspy.kHighsInf, lower)
    model.row_upper_ = np.where(np.isinf(upper), highspy.kHighsInf, upper)
    model.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    model.a_matrix_.start_ = csc.indptr.astype(np.int32)
    model.a_matrix_.index_ = csc.indices.astype(np.int32)
    model.a_matrix_.value_ = csc.data
    model.a_matrix_.num_col_ = n
    model.a_matrix_.num_row_ = matrix.shape[0]
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    options = highs_options(n)
    for option, value in options.items():
        h.setOptionValue(option, value)
    if limit is not None:
        # HiGHS measures the limit against the object's total run time: re-runs share it.
        h.setOptionValue("time_limit", limit)
    h.passModel(model)
    with _signals_to_interrupt() as received:
        if received is not None:
            _stop_when(h, received)
        h.run()
        status = from_highs(h.getModelStatus())
        if status is SolverStatus.UNKNOWN and options.get("run_crossover") == "off":
            # IPM without crossover could not confirm optimality: crossover finishes the job.
            h.setOptionValue("run_crossover", "on")
            h.run()
            status = from_highs(h.getModelStatus())
        if status is SolverStatus.INFEASIBLE:
            # HiGHS' presolve can wrongly declare a feasible LP infeasible when a box is a
            # point (C7 and C8 parallel, lower == upper) whose row sums to 1 only up to
            # rounding; confirm with presolve off before reporting infeasibility.
            h.clearSolver()
            h.setOptionValue("presolve", "off")
            h.run()
            status = from_highs(h.getModelStatus())
            if status is SolverStatus.UNKNOWN:
                # Without presolve the simplex can stall on such a degenerate program; the
                # interior point method (with crossover) settles it either way.
                h.clearSolver()
                h.setOptionValue("solver", "ipm")
                h.setOptionValue("run_crossover", "on")
                h.run()
                status = from_highs(h.getModelStatus())
    # A signal that arrived has been handled here (KeyboardInterrupt raised, ...).
    require_optimal(status, lp, h.modelStatusToString(h.getModelStatus()), limit)
    solution = np.asarray(h.getSolution().col_value)
    return solution, sign * float(h.getInfo().objective_function_value)


def to_pyomo(lp: Program) -> pyomo.environ.ConcreteModel:
    """Build a Pyomo ``ConcreteModel``: one ``Var`` per block, one ``Constraint`` per group.

    Constraint ``C7`` is indexed by its rows' index tuples, e.g. ``model.C7[t, s, a, s2]``.
    """
    import pyomo.environ as pyo
    from pyomo.core.expr.numeric_expr import LinearExpression

    model = pyo.ConcreteModel(name=lp.name)
    flat_vars: list = [None] * lp.n_columns
    col_upper = lp.column_upper()
    for name, block in lp.blocks.items():
        index = [tuple(int(i) for i in idx) for idx in np.ndindex(*block.shape)]
        var = pyo.Var(index, domain=pyo.NonNegativeReals)
        model.add_component(name, var)
        for k, idx in enumerate(index):
            flat_vars[block.offset + k] = var[idx]
            if col_upper[block.offset + k] == 0.0:
                var[idx].fix(0.0)
    for name, group in lp.groups.items():
        matrix = group.matrix
        keys = [tuple(int(i) for i in row) for row in group.index]
        exprs = {}
        for i, key in enumerate(keys):
            lo, hi = matrix.indptr[i], matrix.indptr[i + 1]
            exprs[key] = LinearExpression(
                constant=0.0,
                linear_coefs=matrix.data[lo:hi].tolist(),
                linear_vars=[flat_vars[j] for j in matrix.indices[lo:hi]],
            )
        bounds = dict(zip(keys, zip(group.lower, group.upper, strict=True), strict=True))

        def rule(m, *key, _exprs=exprs, _bounds=bounds):
            key = key if len(key) != 1 else (key[0],)
            lo, hi = _bounds[key]
            return (None if np.isinf(lo) else float(lo), _exprs[key],
                    None if np.isinf(hi) else float(hi))

        constraint = pyo.Constraint(keys, rule=rule, doc=group.description)
        model.add_component(name, constraint)
    c = lp.objective_vector()
    nz = np.flatnonzero(c)
    objective = LinearExpression(
        constant=0.0, linear_coefs=c[nz].tolist(), linear_vars=[flat_vars[j] for j in nz]
    )
    sense = pyo.maximize if lp.sense == "max" else pyo.minimize
    model.objective = pyo.Objective(expr=objective, sense=sense)
    model._flat_vars = flat_vars
    return model


def solve_pyomo(lp: Program, *,
                time_limit: float | None = None) -> tuple[np.ndarray, float]:
    """Build the Pyomo model and solve it with Pyomo's HiGHS interface (``appsi_highs``).

    ``time_limit`` (seconds; default :func:`get_time_limit`) bounds each solver call.
    """
    import pyomo.environ as pyo

    limit = _limit_for(time_limit)
    model = to_pyomo(lp)
    solver = pyo.SolverFactory("appsi_highs")
    results = solver.solve(model, load_solutions=False, timelimit=limit)
    condition = results.solver.termination_condition
    if from_pyomo(condition) is SolverStatus.INFEASIBLE:  # confirm as in solve_highs
        results = solver.solve(model, load_solutions=False, timelimit=limit,
                               options={"presolve": "off"})
        condition = results.solver.termination_condition
    require_optimal(from_pyomo(condition), lp, condition, limit)
    model.solutions.load_from(results)
    vector = np.array([pyo.value(v) for v in model._flat_vars], dtype=np.float64)
    return vector, float(pyo.value(model.objective))


#: The solve paths by name: ``fn(program, *, time_limit=None)`` -> (solution vector, objective).
SOLVERS: dict[str, Callable[..., tuple[np.ndarray, float]]] = {
    "highs": solve_highs,
    "pyomo": solve_pyomo,
}
