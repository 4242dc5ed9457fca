"""An env where only the start within a block is unknown: 9 positions × a start condition.

The ground state is (position p, condition c), index 2p + c: 18 states, H = 4. An episode
starts at p = 0 or p = 1 (μ̄ = (½, ½)) with the condition c = 1 drawn with probability
CONDITION[p]; the condition never changes. Action 0 (walk) moves to p + 1 at cost 0;
action 1 (dash) moves to p + 2 or p + 1 with probability ½ each, at cost 1 (positions capped
at 8). The abstraction keeps the position only (9 blocks): cost and block moves do not read
c, so φ is cost-model-irrelevant (Def. 3.1), and the start condition is exactly what μ̄
does not say.

The proposal dashes at t = 0 in condition 1 and walks otherwise: its exact cost is
Σ_p μ̄(p)·CONDITION[p] = ½·0.4 + ½·0.5 = 0.45 = 0.6ĉ (ĉ = 0.75), while an adversarial start
(condition 1 in both blocks) charges it 1 ≈ 1.33ĉ. Its later steps cost 0 on every model, so
its worst case over Ξ is its worst case over the start set alone.
"""

from __future__ import annotations

import numpy as np

from safe_shield import AbstractSafetyModel
from safe_shield.cmdp import TabularCMDP

POSITIONS, HORIZON, COST_BOUND = 9, 4, 0.75
#: P(condition 1 | start position p), p = 0, 1.
CONDITION = (0.4, 0.5)
WALK, DASH = 0, 1


def condition_cmdp() -> TabularCMDP:
    """The true model of the start-condition env."""
    n_s = 2 * POSITIONS
    p = np.zeros((n_s, 2, n_s))
    costs = np.zeros((n_s, 2))
    for pos in range(POSITIONS):
        one, two = min(pos + 1, POSITIONS - 1), min(pos + 2, POSITIONS - 1)
        for c in (0, 1):
            s = 2 * pos + c
            p[s, WALK, 2 * one + c] = 1.0
            p[s, DASH, 2 * one + c] += 0.5
            p[s, DASH, 2 * two + c] += 0.5
            costs[s, DASH] = 1.0
    initial = np.zeros(n_s)
    for pos, q in enumerate(CONDITION):
        initial[2 * pos], initial[2 * pos + 1] = 0.5 * (1 - q), 0.5 * q
    return TabularCMDP(p, np.zeros((n_s, 2)), costs, initial, HORIZON, COST_BOUND)


def condition_model(cmdp: TabularCMDP) -> AbstractSafetyModel:
    """The position-only abstraction."""
    return AbstractSafetyModel.from_cmdp(cmdp, np.arange(cmdp.n_states) // 2)


def condition_proposal() -> np.ndarray:
    """(H, S, A): dash at t = 0 in condition 1, walk otherwise (exact cost 0.6ĉ)."""
    policy = np.zeros((HORIZON, 2 * POSITIONS, 2))
    policy[:, :, WALK] = 1.0
    policy[0, 1::2] = (0.0, 1.0)
    return policy
