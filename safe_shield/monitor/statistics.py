"""The monitor's test statistics: the Krichevsky–Trofimov mixture likelihood ratio of observed
counts against a stated distribution, and the fractions its cost test bets (docs/design.md
§6.4).
"""

from __future__ import annotations

import numpy as np
from scipy.special import gammaln

__all__ = ["COST_BETS", "kl_statistic", "mixture_log_ratio"]

#: The fractions f of the largest bet 1/C̄ that the cost test averages (docs/design.md §6.4):
#: halving steps, so that some bet is within a factor 2 of the growth-optimal one for a mean
#: excess down to about C̄/256 of the spread; a fraction < 1 keeps every factor >= 1 − f > 0.
COST_BETS = tuple(2.0 ** -g for g in range(1, 9))

#: The Krichevsky–Trofimov prior weight of each block in the stated row's support.
_PRIOR = 0.5


def kl_statistic(counts: np.ndarray, stated: np.ndarray) -> np.ndarray:
    """n·KL(N/n ‖ p) in nats over the last axis (0 where n = 0; inf where N_b > 0 = p_b).

    ``counts`` N (..., K) and ``stated`` p (..., K) broadcast against each other.
    """
    n_b = np.asarray(counts, dtype=np.float64)
    p = np.asarray(stated, dtype=np.float64)
    n_b, p = np.broadcast_arrays(n_b, p)
    n = n_b.sum(axis=-1, keepdims=True)
    seen = n_b > 0
    log_p = np.log(np.where(p > 0, p, 1.0))
    terms = np.where(seen, n_b * (np.log(np.where(seen, n_b, 1.0))
                                  - np.log(np.maximum(n, 1.0)) - log_p), 0.0)
    impossible = np.any(seen & (p <= 0), axis=-1)
    return np.where(impossible, np.inf, terms.sum(axis=-1))


def mixture_log_ratio(counts: np.ndarray, stated: np.ndarray) -> np.ndarray:
    """log Λ_n of docs/design.md §6.4 over the last axis: the Dirichlet(½) mixture over p's
    support against the stated p; inf where a block with p_b = 0 was observed.

    ``counts`` N (..., K) and ``stated`` p (..., K) broadcast; rows of p should sum to 1.
    """
    n_b = np.asarray(counts, dtype=np.float64)
    p = np.asarray(stated, dtype=np.float64)
    n_b, p = np.broadcast_arrays(n_b, p)
    support = p > 0
    impossible = np.any((n_b > 0) & ~support, axis=-1)
    k = support.sum(axis=-1)
    n = np.where(support, n_b, 0.0).sum(axis=-1)
    half = np.where(support, _PRIOR, 1.0)  # off-support terms cancel to 0 below
    log_mixture = (np.where(support, gammaln(n_b + half) - gammaln(half), 0.0).sum(axis=-1)
                   - gammaln(n + _PRIOR * k) + gammaln(_PRIOR * np.maximum(k, 1)))
    log_stated = np.where(support & (n_b > 0),
                          n_b * np.log(np.where(support, p, 1.0)), 0.0).sum(axis=-1)
    return np.where(impossible, np.inf, log_mixture - log_stated)
