"""Sums and orders over blocks of successors, the arithmetic the interval store is built on.

A row's successors fall into blocks (one block when only Σ p = 1 is known, the abstraction's
blocks when each block's mass is fixed): :func:`block_sums` adds a row up per block, and
:func:`fill_order` is the order in which the greedy fill visits the successors.
"""

from __future__ import annotations

import numpy as np

__all__ = ["block_sums", "concat_ranges", "fill_order", "float_bincount", "narrow_groups"]


def block_sums(x: np.ndarray, groups: np.ndarray, n_groups: int) -> np.ndarray:
    """``Σ_{j: groups[j] = g} x[..., j]`` for every g: (..., n_groups), in O(x.size).

    (The same as ``x @ np.eye(n_groups)[groups]``, which costs O(x.size · n_groups).)
    """
    groups = np.asarray(groups, dtype=np.int64)
    flat = np.asarray(x).reshape(-1, groups.size)
    sizes = np.bincount(groups, minlength=n_groups)
    present = np.flatnonzero(sizes)
    starts = np.concatenate(([0], np.cumsum(sizes)))[present]
    if groups.size > 1 and np.any(groups[1:] < groups[:-1]):
        flat = flat[:, np.argsort(groups, kind="stable")]
    out = np.zeros((flat.shape[0], n_groups))
    if flat.size:
        out[:, present] = np.add.reduceat(flat, starts, axis=1)
    return out.reshape(*np.shape(x)[:-1], n_groups)


def fill_order(values: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """The greedy fill order: successors by block, each block in decreasing ``values``, ties
    by index (``np.lexsort((-values, groups))``, done as two stable sorts, which is faster;
    pass ``groups`` as :func:`narrow_groups` gives them for the faster second sort)."""
    order = np.argsort(-values, kind="stable")
    if groups.size and groups.max() > 0:
        order = order[np.argsort(groups[order], kind="stable")]
    return order


def narrow_groups(groups: np.ndarray) -> np.ndarray:
    """``groups`` as int16 when they fit: numpy's stable sort of 16-bit integers is a radix
    sort (12x faster than int64's at 10,000 successors; the same permutation)."""
    groups = np.asarray(groups)
    if groups.size and 0 <= groups.min() and groups.max() < np.iinfo(np.int16).max:
        return groups.astype(np.int16)
    return groups



def float_bincount(index: np.ndarray, weights: np.ndarray, size: int) -> np.ndarray:
    """``np.bincount`` with weights, as floats even when ``index`` is empty."""
    return np.bincount(index, weights, minlength=size).astype(np.float64, copy=False)


def concat_ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenated ``arange(start, start + count)`` for every (start, count)."""
    counts = np.asarray(counts, dtype=np.int64)
    return (np.repeat(np.asarray(starts, dtype=np.int64) - np.cumsum(counts) + counts, counts)
            + np.arange(counts.sum()))
