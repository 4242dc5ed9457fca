"""Every numerical tolerance of safe_shield, in one place (see ``docs/design.md``, "Exactness").

Safety is promised exactly: the only slack between an executed policy's exact expected cost
and the bound ĉ is :func:`cost_slack`, relative to ĉ and to the cost scale. The other
tolerances say when two floating-point numbers that should agree (a row sum and 1, two block
sums) are treated as equal.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "BOX_ATOL",
    "DUAL_GAP_RTOL",
    "BOUND_RTOL",
    "SCALE_RTOL",
    "IRRELEVANCE_ATOL",
    "OCCUPANCY_ATOL",
    "PROBABILITY_ATOL",
    "cost_scale",
    "cost_slack",
]

#: The slack against ĉ relative to ĉ itself: so that no policy costing a multiple of ĉ is ever
#: accepted, however small ĉ is.
BOUND_RTOL = 1e-9

#: The slack against ĉ relative to the cost scale H·max C̄ (the largest cost an episode can
#: have): rounding in a recursion or an LP is relative to the costs summed, not to ĉ, and a
#: plan aimed at ĉ = 0 must not fail on a few ulps of it.
SCALE_RTOL = 1e-12


def cost_scale(horizon: int, costs: Any) -> float:
    """H·max C: the largest expected cost an episode can have (costs are >= 0)."""
    return float(horizon) * max(float(np.max(costs, initial=0.0)), 0.0)


def cost_slack(bound: float, scale: float) -> float:
    """The only slack allowed between a policy's exact expected cost and ``bound`` (ĉ): a
    policy is certified, or a plan accepted, when its exact cost is <= ĉ + this, with
    ``scale`` = H·max C̄. A cost of 10ĉ is accepted only if 9ĉ <= SCALE_RTOL·scale, i.e.
    when ĉ is below the rounding of the costs themselves."""
    return BOUND_RTOL * abs(float(bound)) + SCALE_RTOL * abs(float(scale))

#: "Sums to one" for transition rows, policies and start distributions.
PROBABILITY_ATOL = 1e-8

#: How far two ground states' block sums (or costs) may differ, entry by entry, and still
#: count as cost-model-irrelevant (paper Def. 3.1). Not the only test: what such a mismatch can
#: do to an expected cost (scaled by H and the costs) must also stay within the cost slack
#: (``AbstractSafetyModel.from_cmdp``).
IRRELEVANCE_ATOL = 1e-9

#: Occupancy below which a state counts as unreached when reading a policy off an LP solution.
OCCUPANCY_ATOL = 1e-12

#: Rounding margin for box arithmetic (Σ lower against a block sum, 1 − (1 − 1/n) against 1/n).
BOX_ATOL = 1e-12

#: The dynamic-programming planners stop their multiplier search when the feasible mixture's
#: value is within this fraction of (1 + |g(λ)|) of the best dual bound g(λ) seen: the last
#: breakpoints of a large model's dual move its value by less (on a random 10,000-state model
#: the last 5 of 20 backward inductions gain 3e-9 relative), and HiGHS, the reference, meets
#: its own optimality tolerance (1e-7) no closer. Safety is untouched: the mixture's exact
#: cost still meets the cost slack.
DUAL_GAP_RTOL = 1e-8
