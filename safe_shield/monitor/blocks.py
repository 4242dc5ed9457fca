"""The blocks of φ for the monitor: each block's ground states, and ground transition counts
summed into block counts N(s̄, a, b) = Σ_{s ∈ φ⁻¹(s̄)} Σ_{s' ∈ φ⁻¹(b)} n(s, a, s')."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..abstraction import AbstractSafetyModel
from ..counts import count_entries
from ..errors import InvalidModelError

__all__ = ["Blocks", "checked_counts"]


class Blocks:
    """The ground states of each block of ``model.phi`` and block sums of ground counts."""

    def __init__(self, model: AbstractSafetyModel) -> None:
        self.model = model
        # Ground states sorted by block, for the segment sums.
        self._order = np.argsort(model.phi, kind="stable")
        self._starts = np.searchsorted(model.phi[self._order], np.arange(model.n_abstract))
        self._ends = np.append(self._starts[1:], model.n_states)

    def members(self, block: int) -> np.ndarray:
        """The ground states φ⁻¹(``block``), in increasing order."""
        return self._order[self._starts[block]:self._ends[block]]

    def counts(self, counts: np.ndarray | sp.spmatrix) -> np.ndarray:
        """N(s̄, a, b) (S̄, A, S̄) from ground counts n(s, a, s'), validated: an (S, A, S)
        array, or an (S·A, S) sparse matrix (row s·A + a, as ``TransitionCounts.matrix``)."""
        model = self.model
        if sp.issparse(counts):
            return self._sparse_counts(counts)
        n = checked_counts(counts, (model.n_states, model.n_actions, model.n_states))
        # φ is onto, so every segment is non-empty and reduceat sums exactly its block.
        to_blocks = np.add.reduceat(n[:, :, self._order], self._starts, axis=2)
        return np.add.reduceat(to_blocks[self._order], self._starts, axis=0)

    def _sparse_counts(self, counts: sp.spmatrix) -> np.ndarray:
        """:meth:`counts` of an (S·A, S) sparse matrix, in its stored entries."""
        n_a = self.model.n_actions
        rows, cols, values = count_entries(counts, self.model.n_states, n_a)
        phi = self.model.phi
        out = np.zeros((self.model.n_abstract, n_a, self.model.n_abstract), dtype=np.int64)
        np.add.at(out, (phi[rows // n_a], rows % n_a, phi[cols]), values)
        return out


def checked_counts(counts: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """``counts`` as int64 if it is an array of whole numbers >= 0 of ``shape`` (S, A, S), else
    :class:`~safe_shield.errors.InvalidModelError` naming the first bad entry."""
    arr = np.asarray(counts)
    if arr.shape != shape:
        raise InvalidModelError(f"`counts` must have shape {shape} (S, A, S), got {arr.shape}")
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer)
                                 or np.issubdtype(arr.dtype, np.floating)):
        raise InvalidModelError(f"`counts` must hold integer counts, got dtype {arr.dtype}")
    bad = arr < 0
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidModelError(f"`counts`{list(idx)} is negative: {arr[idx].item()!r}")
    if np.issubdtype(arr.dtype, np.floating):
        bad = ~np.isfinite(arr) | (arr != np.round(arr))
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise InvalidModelError(
                f"`counts`{list(idx)} is not a whole number: {arr[idx].item()!r}"
            )
    return arr.astype(np.int64)
