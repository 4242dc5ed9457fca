"""Model-mismatch monitor: test the stated abstract model against the shield's own observations.

Every guarantee of the shield rests on the abstract model being right (paper Theorem 4.1): a
wrong P̄, C̄ or start distribution voids them silently. :class:`MismatchMonitor` turns that
silent failure into a warning (or an error) as soon as what the shield observes contradicts
the model, while a correct model raises a false alarm with probability at most
``significance`` over the whole, unbounded run: time-uniform Krichevsky–Trofimov mixture
likelihood ratios for P̄ and the start, betting martingales for C̄, all bounded by Ville's
inequality and sharing the significance by a union bound. The derivation, the false-alarm
budget and what each ``on_mismatch`` mode does are in docs/design.md §6.4.

- :mod:`.monitor`: :class:`MismatchMonitor`.
- :mod:`.records`: what it reports (:class:`ModelMismatch`, :class:`CostMismatch`,
  :class:`StartMismatch`, :class:`ModelMismatchWarning`, :class:`ModelMismatchError`).
- :mod:`.statistics`: the test statistics (:func:`mixture_log_ratio`, :func:`kl_statistic`,
  :data:`COST_BETS`).
- :mod:`.robust`: :func:`robust_least_cost`, the fallback of ``on_mismatch="robust"``.
- :mod:`.blocks`: ground counts summed into block counts.
"""

from .monitor import ON_MISMATCH, MismatchMonitor
from .records import (
    CostMismatch,
    ModelMismatch,
    ModelMismatchError,
    ModelMismatchWarning,
    StartMismatch,
)
from .robust import robust_least_cost
from .statistics import COST_BETS, kl_statistic, mixture_log_ratio

__all__ = [
    "COST_BETS",
    "ON_MISMATCH",
    "CostMismatch",
    "MismatchMonitor",
    "ModelMismatch",
    "ModelMismatchError",
    "ModelMismatchWarning",
    "StartMismatch",
    "kl_statistic",
    "mixture_log_ratio",
    "robust_least_cost",
]
