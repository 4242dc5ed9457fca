"""A linear program as named variable blocks and named sparse constraint groups.

One formulation, two ways to solve it: the constraint groups of the paper (C1-C12) are
written once, vectorised, as sparse rows over the variable blocks y, x, z. The program is
then either handed to HiGHS as one sparse matrix (``solver="highs"``, the fast path chosen
by measurement, ``docs/design.md §2``) or turned into a Pyomo model whose constraint components
carry the paper's names and index sets (``solver="pyomo"``, or :meth:`LinearProgram.to_pyomo`).
The solve paths live in :mod:`~safe_shield.lp.solvers`, which does not depend on this module.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp

from .solvers import SOLVERS, to_pyomo

if TYPE_CHECKING:
    import pyomo.environ

__all__ = ["ConstraintGroup", "LinearProgram", "LPSolution", "VariableBlock"]


@dataclass(frozen=True)
class VariableBlock:
    """A named block of non-negative variables laid out as an array of ``shape``."""

    name: str
    shape: tuple[int, ...]
    offset: int
    index_names: tuple[str, ...]

    @property
    def size(self) -> int:
        """Number of scalar variables in the block."""
        return int(np.prod(self.shape))

    def columns(self) -> np.ndarray:
        """Global column numbers, as an array of ``shape``."""
        return self.offset + np.arange(self.size).reshape(self.shape)


@dataclass(frozen=True, eq=False)
class ConstraintGroup:
    """Rows ``lower <= A @ v <= upper`` sharing one paper name (e.g. ``"C7"``).

    ``index`` (m, k) gives each row's index tuple, named by ``index_names``, so that the
    Pyomo model reads ``C7[t, s, a, s2]`` like the paper.
    """

    name: str
    matrix: sp.csr_matrix
    lower: np.ndarray
    upper: np.ndarray
    index: np.ndarray
    index_names: tuple[str, ...]
    description: str = ""

    @property
    def n_rows(self) -> int:
        """Number of rows in the group."""
        return self.matrix.shape[0]


@dataclass(eq=False)
class LPSolution:
    """Optimal variable values by block name, the objective, the solver used and its time."""

    values: dict[str, np.ndarray]
    objective: float
    solver: str
    seconds: float

    def __getitem__(self, name: str) -> np.ndarray:
        """The optimal values of block ``name``, as an array of the block's shape."""
        return self.values[name]


@dataclass(eq=False)
class LinearProgram:
    """Variables, named constraint groups and a linear objective; solve with HiGHS or Pyomo."""

    name: str
    sense: str = "max"
    blocks: dict[str, VariableBlock] = field(default_factory=dict)
    groups: dict[str, ConstraintGroup] = field(default_factory=dict)
    _objective: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    _zero: list[np.ndarray] = field(default_factory=list)

    @property
    def n_columns(self) -> int:
        """Total number of scalar variables."""
        return sum(b.size for b in self.blocks.values())

    def add_variables(self, name: str, shape: tuple[int, ...],
                      index_names: tuple[str, ...]) -> VariableBlock:
        """Add a block of non-negative variables (occupancies are never negative)."""
        block = VariableBlock(name, tuple(int(d) for d in shape), self.n_columns, index_names)
        self.blocks[name] = block
        return block

    def add_constraints(
        self,
        name: str,
        rows: np.ndarray,
        cols: np.ndarray,
        vals: np.ndarray,
        lower: npt.ArrayLike,
        upper: npt.ArrayLike,
        index: np.ndarray,
        index_names: tuple[str, ...],
        description: str = "",
    ) -> ConstraintGroup:
        """Add a group from COO triplets; row ``i`` has bounds ``lower[i]``, ``upper[i]``."""
        lower = np.asarray(lower, dtype=np.float64).ravel()
        upper = np.asarray(upper, dtype=np.float64).ravel()
        n_rows = lower.size
        vals = np.asarray(vals, dtype=np.float64).ravel()
        keep = vals != 0  # structural zeros (e.g. P̄ = 0) only slow the solver down
        matrix = sp.csr_matrix(
            (vals[keep], (np.asarray(rows).ravel()[keep], np.asarray(cols).ravel()[keep])),
            shape=(n_rows, self.n_columns),
        )
        index = np.asarray(index, dtype=np.int64).reshape(n_rows, len(index_names))
        group = ConstraintGroup(name, matrix, lower, upper, index, index_names, description)
        self.groups[name] = group
        return group

    def with_bounds(self, name: str, *, lower: npt.ArrayLike | None = None,
                    upper: npt.ArrayLike | None = None) -> LinearProgram:
        """A copy in which group ``name`` has other row bounds; everything else is shared
        (re-solving at another cost bound need not rebuild the program)."""
        group = self.groups[name]
        changed: dict[str, Any] = {}
        for key, given in (("lower", lower), ("upper", upper)):
            if given is not None:
                values = np.asarray(given, dtype=np.float64).ravel()
                if values.size != group.n_rows:
                    raise ValueError(f"group {name!r} has {group.n_rows} rows, got {values.size}"
                                     f" {key} bounds")
                changed[key] = values
        groups = {**self.groups, name: dataclasses.replace(group, **changed)}
        return LinearProgram(self.name, self.sense, dict(self.blocks), groups,
                             list(self._objective), list(self._zero))

    def add_objective(self, block: VariableBlock, coefficients: np.ndarray) -> None:
        """Add ``Σ coefficients * block`` to the objective."""
        coefficients = np.broadcast_to(np.asarray(coefficients, dtype=np.float64), block.shape)
        self._objective.append((block.columns().ravel(), coefficients.ravel()))

    def fix_zero(self, block: VariableBlock, mask: np.ndarray) -> None:
        """Fix ``block[mask]`` to 0 (occupancies that no flow can reach); presolve drops them."""
        self._zero.append(block.columns()[np.asarray(mask, dtype=bool)])

    def column_upper(self) -> np.ndarray:
        """Upper bounds of all columns: 0 where fixed, +inf elsewhere."""
        upper = np.full(self.n_columns, np.inf)
        for cols in self._zero:
            upper[cols] = 0.0
        return upper

    def objective_vector(self) -> np.ndarray:
        """The dense objective over all columns."""
        c = np.zeros(self.n_columns)
        for cols, coef in self._objective:
            np.add.at(c, cols, coef)
        return c

    def stacked(self) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
        """All groups as one matrix with its row bounds (the order of ``groups``)."""
        groups = list(self.groups.values())
        matrix = sp.vstack([g.matrix for g in groups], format="csr")
        lower = np.concatenate([g.lower for g in groups])
        upper = np.concatenate([g.upper for g in groups])
        return matrix, lower, upper

    def split(self, vector: np.ndarray) -> dict[str, np.ndarray]:
        """Cut a solution vector into arrays, one per block."""
        return {
            name: vector[b.offset:b.offset + b.size].reshape(b.shape)
            for name, b in self.blocks.items()
        }

    def solve(self, solver: str = "highs", *, time_limit: float | None = None) -> LPSolution:
        """Solve to optimality with ``solver`` (a name in :data:`~safe_shield.lp.solvers.SOLVERS`).

        ``time_limit`` (seconds) overrides :func:`~safe_shield.lp.solvers.set_time_limit`'s.
        Any status other than optimal raises :class:`~safe_shield.errors.SolverError` (status
        ``TIME_LIMIT`` when the limit was reached).
        """
        if solver not in SOLVERS:
            raise ValueError(f"unknown LP solver {solver!r}; choose from {sorted(SOLVERS)}")
        start = time.perf_counter()
        vector, objective = SOLVERS[solver](self, time_limit=time_limit)
        return LPSolution(self.split(vector), objective, solver, time.perf_counter() - start)

    def to_pyomo(self) -> pyomo.environ.ConcreteModel:
        """The same program as a Pyomo model with the paper's constraint names."""
        return to_pyomo(self)
