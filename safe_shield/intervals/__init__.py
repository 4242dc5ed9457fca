"""Ξ stored by its support, and the greedy worst-case fill over it.

One home for the interval store the certifier (:mod:`safe_shield.certify`) and the DP
planners (:mod:`safe_shield.dp`) share, below both and below the confidence sets:

- :mod:`~safe_shield.intervals.table`: :class:`BoxTable`, the boxes as built from counts
  (listed successors, one rest box per (row, block)), their dense views, pinning and the
  tightening to known block sums;
- :mod:`~safe_shield.intervals.fill`: :class:`SparseBoxes`, the same boxes laid out for the
  greedy fill, and :class:`BoxFill`, one fill in one order (its kernels in
  :mod:`~safe_shield.intervals.kernels`);
- :mod:`~safe_shield.intervals.blocks`: sums and orders over blocks of successors.
"""

from .blocks import block_sums, fill_order, narrow_groups
from .fill import BoxFill, SparseBoxes, dense_boxes
from .table import BoxTable, csr_rows

__all__ = [
    "BoxFill",
    "BoxTable",
    "SparseBoxes",
    "block_sums",
    "csr_rows",
    "dense_boxes",
    "fill_order",
    "narrow_groups",
]
