"""The robust least-cost policy over rectangular boxes: what ``monitor="robust"`` runs after
P̄ contradictions (docs/design.md §6.4)."""

from __future__ import annotations

import numpy as np

__all__ = ["robust_least_cost"]


def robust_least_cost(lower: np.ndarray, upper: np.ndarray, costs: np.ndarray,
                      horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """The least worst-case expected cost over (s, a)-rectangular boxes, by backward induction:
    V_H = 0, V_t(s) = min_a [C(s, a) + max{p·V_{t+1} : lower <= p <= upper, Σ p = 1}].

    ``lower``, ``upper`` (S, A, S) with Σ lower <= 1 <= Σ upper per row, ``costs`` (S, A).
    Returns the minimising deterministic policy (H, S, A) and V (H + 1, S). The inner maximum
    is the greedy fill: every successor gets its lower bound, and the mass left goes to the
    successors by decreasing V_{t+1}, each up to its upper bound. Min-over-actions of a
    max-over-box is the robust optimum for rectangular sets (a deterministic policy attains
    it, G. Iyengar, "Robust dynamic programming", Math. Oper. Res. 30(2), 2005).
    """
    n_s, n_a = costs.shape
    policy = np.zeros((horizon, n_s, n_a))
    values = np.zeros((horizon + 1, n_s))
    for t in range(horizon - 1, -1, -1):
        v = values[t + 1]
        order = np.argsort(-v, kind="stable")
        lo, room = lower[:, :, order], (upper - lower)[:, :, order]
        left = 1.0 - lo.sum(axis=-1, keepdims=True)
        give = np.clip(np.minimum(room, left - (np.cumsum(room, axis=-1) - room)), 0.0, None)
        q = costs + ((lo + give) * v[order]).sum(axis=-1)
        best = np.argmin(q, axis=-1)
        policy[t, np.arange(n_s), best] = 1.0
        values[t] = q[np.arange(n_s), best]
    return policy, values

