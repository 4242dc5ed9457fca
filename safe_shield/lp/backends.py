"""Solving a :class:`~safe_shield.lp.formulation.LinearProgram` with HiGHS, directly or via Pyomo.

``"highs"`` hands the whole program to highspy as one sparse matrix (``passModel``); this is
the default because Pyomo's per-constraint hand-over dominates at the paper's sizes (DESIGN §3).
``"pyomo"`` builds a Pyomo ``ConcreteModel`` whose constraint components are named as in the
paper and solves it with Pyomo's HiGHS interface; it is the readable form and the test oracle.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable

import numpy as np

from .formulation import LinearProgram, check_status

__all__ = ["BACKENDS", "silence_highs_banner", "solve_highs", "solve_pyomo", "to_pyomo"]

_INF = float("inf")


#: Above this many columns the interior-point solver without crossover is used: on LP4 for
#: cliff walking 4x6, H = 15 (37,440 columns) dual simplex took 0.8-21 s depending on the data,
#: IPM without crossover 1.2-1.5 s (benchmarks/planning.py); below it simplex is faster and
#: returns a vertex.
IPM_COLUMNS = 5000


def highs_options(n_columns: int) -> dict[str, object]:
    """HiGHS options for a program of ``n_columns`` variables (chosen by measurement)."""
    if n_columns > IPM_COLUMNS:
        return {"solver": "ipm", "run_crossover": "off"}
    return {"solver": "simplex"}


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


def solve_highs(lp: LinearProgram) -> tuple[np.ndarray, float]:
    """Solve ``lp`` with highspy; returns (solution vector, objective)."""
    import highspy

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
    model.col_upper_ = np.where(np.isinf(col_upper := lp.column_upper()), highspy.kHighsInf,
                                col_upper)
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
    for option, value in highs_options(n).items():
        h.setOptionValue(option, value)
    h.passModel(model)
    h.run()
    status = h.modelStatusToString(h.getModelStatus())
    if status == "Unknown":  # IPM without crossover could not confirm optimality
        h.setOptionValue("run_crossover", "on")
        h.run()
        status = h.modelStatusToString(h.getModelStatus())
    if status.lower() == "infeasible":
        # HiGHS' presolve can wrongly declare a feasible LP infeasible when a box is a point
        # (C7 and C8 parallel, lower == upper) whose row sums to 1 only up to rounding;
        # confirm with presolve off before reporting infeasibility.
        h.clearSolver()
        h.setOptionValue("presolve", "off")
        h.run()
        status = h.modelStatusToString(h.getModelStatus())
    check_status(status, lp.name)
    solution = np.asarray(h.getSolution().col_value)
    return solution, sign * float(h.getInfo().objective_function_value)


def to_pyomo(lp: LinearProgram):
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


def solve_pyomo(lp: LinearProgram) -> tuple[np.ndarray, float]:
    """Build the Pyomo model and solve it with Pyomo's HiGHS interface (``appsi_highs``)."""
    import pyomo.environ as pyo

    model = to_pyomo(lp)
    solver = pyo.SolverFactory("appsi_highs")
    results = solver.solve(model, load_solutions=False)
    status = str(results.solver.termination_condition)
    if status.lower() == "infeasible":  # confirm without presolve, as in solve_highs
        results = solver.solve(model, load_solutions=False, options={"presolve": "off"})
        status = str(results.solver.termination_condition)
    check_status(status, lp.name)
    model.solutions.load_from(results)
    vector = np.array([pyo.value(v) for v in model._flat_vars], dtype=np.float64)
    return vector, float(pyo.value(model.objective))


BACKENDS: dict[str, Callable[[LinearProgram], tuple[np.ndarray, float]]] = {
    "highs": solve_highs,
    "pyomo": solve_pyomo,
}
