"""The shield's decision at ``reset``: which policy the episode executes (``docs/design.md §6``),
its :class:`EpisodeMode`.

:func:`decide` is pure: given the provider's proposal and its certificate, the fallback π_A
with its exact cost, the bound ĉ and whether mixing is on, it returns the frozen
:class:`EpisodePlan`; its only randomness is one draw from the ``rng`` it is given, for the
mixing lottery.

- No proposal: the episode runs π_A.
- Certified proposal (worst case W <= ĉ over Ξ, up to the cost slack): it runs the proposal.
- Uncertified, without mixing, or with a fallback that has no slack (c_A >= ĉ): π_A.
- Uncertified with mixing and c_A < ĉ: the proposal with probability
  λ = (ĉ − c_A)/(W − c_A), else π_A.

Episode-level mixing (beyond the paper). λ is the largest weight with λW + (1 − λ)c_A <= ĉ.
Why this is safe: the coin is flipped at reset, before anything of the episode is seen, so
the episode follows the mixed policy "π with probability λ, else π_A". The expected cost of a
mixture of policies chosen up front is the same mixture of their expected costs:
E[C] = λ·V_C^π(μ) + (1 − λ)·V_C^{π_A}(μ). On any model in Ξ (so, when Ξ holds the true model,
on the true one), V_C^π(μ) <= W by the definition of the worst case, and V_C^{π_A}(μ) = c_A on
every model by cost-model irrelevance (paper Theorem 4.1). Hence E[C] <= λW + (1 − λ)c_A = ĉ.
The constraint is on the expected cost of an episode (paper §2.1), which is exactly what this
bounds. The reported ``worst_case_cost`` of a mixed episode is W (the proposal's).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import Enum

import numpy as np

from ..certify import Certificate
from ..cmdp import TabularCMDP
from ..evaluation import EvaluationCache
from .masks import ActionSets, project

__all__ = ["EpisodeMode", "EpisodePlan", "decide", "evaluate_mixture", "masked",
           "mixture_components"]


class EpisodeMode(str, Enum):
    """Which policy an episode executes; compares equal to its value (``"certified"`` ...)."""

    #: The provider's policy, certified: worst case <= ĉ over Ξ.
    CERTIFIED = "certified"
    #: The fallback π_A (the provider's policy was not certified, or there was none).
    FALLBACK = "fallback"
    #: The uncertified provider policy, drawn by the mixing lottery (``mixing=True``, the
    #: default).
    MIXED = "mixed"
    #: The uncertified provider policy kept to certified action sets (``masking=True``): the
    #: caller's action runs where its cell's set holds it, else the cell's default.
    MASKED = "masked"

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True, eq=False)
class EpisodePlan:
    """What an episode executes and why.

    ``policy`` is the executed (H, S, A) policy; ``proposal`` the provider's (None if it
    offered none) with its ``certificate``; ``fallback`` / ``fallback_cost`` the π_A this
    episode had (executed or not) and its exact cost. ``worst_case_cost`` is the certified
    worst case of the executed policy (π_A's exact cost when falling back; the proposal's W
    when mixed); ``mixing_weight`` is λ (1 when certified, 0 without mixing).

    ``trust`` (H, S) is the probability with which the shield follows the caller's proposal
    in each cell (coupling it with the provider's stated distribution); otherwise it draws
    the executed action from ``policy`` itself. ``caller_worst_case_cost`` bounds the
    executed policy's expected cost whatever the caller proposes
    (:mod:`~safe_shield.shield.trust`). None until the wrapper has chosen them: the shield
    then draws every action itself.

    ``action_sets`` (a masked plan only) are the certified sets the caller's actions are kept
    to; ``policy`` is then the proposal projected onto them, what an honest caller runs.
    """

    policy: np.ndarray
    proposal: np.ndarray | None
    mode: EpisodeMode
    worst_case_cost: float
    mixing_weight: float
    certificate: Certificate | None
    fallback: np.ndarray
    fallback_cost: float
    trust: np.ndarray | None = None
    caller_worst_case_cost: float | None = None
    action_sets: ActionSets | None = None

    def components(self) -> tuple[tuple[float, np.ndarray], ...]:
        """The episode's policy as (weight, policy) pairs (:func:`mixture_components`)."""
        return mixture_components(self.policy, self.mixing_weight, self.proposal,
                                  self.fallback)

    def expected(self, cmdp: TabularCMDP) -> tuple[float, float]:
        """The exact (expected cost, expected return) of the episode's policy on ``cmdp``
        from its initial distribution (:func:`evaluate_mixture`)."""
        return evaluate_mixture(cmdp, self.components())


def mixture_components(policy: np.ndarray, weight: float, proposal: np.ndarray | None,
                       fallback: np.ndarray | None) -> tuple[tuple[float, np.ndarray], ...]:
    """An episode's policy as (weight, policy) pairs: ``((λ, proposal), (1 − λ, fallback))``
    for a mixed plan (0 < λ = ``weight`` < 1, whichever policy the lottery drew), else
    ``((1, policy),)`` for the executed ``policy``."""
    if 0.0 < weight < 1.0:
        if proposal is None or fallback is None:
            raise ValueError(f"a mixed episode (λ = {weight!r}) needs both its proposal and "
                             "its fallback")
        return ((weight, proposal), (1.0 - weight, fallback))
    return ((1.0, policy),)


def evaluate_mixture(cmdp: TabularCMDP, components: tuple[tuple[float, np.ndarray], ...], *,
                     exact: Callable[[np.ndarray], tuple[float, float]] | None = None
                     ) -> tuple[float, float]:
    """The exact (expected cost, expected return) on ``cmdp`` of "policy i with probability
    w_i", drawn before the episode: expectations from the start mix linearly in the w_i.
    ``exact(policy)`` gives one policy's (cost, return) (default: :func:`evaluate` on
    ``cmdp``; an :class:`~safe_shield.evaluation.EvaluationCache` of it reuses evaluations)."""
    exact = exact or EvaluationCache(cmdp)
    cost = value = 0.0
    for weight, policy in components:
        c, v = exact(policy)
        cost += weight * c
        value += weight * v
    return cost, value


def decide(proposal: np.ndarray | None, certificate: Certificate | None, fallback: np.ndarray,
           fallback_cost: float, bound: float, *, mixing: bool,
           rng: np.random.Generator) -> EpisodePlan:
    """The episode's plan (see the module docstring); ``rng`` is drawn only for mixing."""
    if (proposal is None) != (certificate is None):
        raise ValueError("a proposal needs its certificate and a certificate its proposal, got "
                         f"proposal={'None' if proposal is None else 'a policy'}, "
                         f"certificate={certificate!r}")

    def plan(policy: np.ndarray, mode: EpisodeMode, worst: float, weight: float) -> EpisodePlan:
        return EpisodePlan(policy, proposal, mode, worst, weight, certificate, fallback,
                           fallback_cost)

    if certificate is None or proposal is None:  # both or neither (checked above)
        return plan(fallback, EpisodeMode.FALLBACK, fallback_cost, 0.0)
    worst = certificate.worst_case_cost
    if certificate.certified:
        return plan(proposal, EpisodeMode.CERTIFIED, worst, 1.0)
    if not (mixing and fallback_cost < bound):
        return plan(fallback, EpisodeMode.FALLBACK, fallback_cost, 0.0)
    # Uncertified means W > ĉ + slack > c_A: the weight is well defined and in (0, 1).
    weight = (bound - fallback_cost) / (worst - fallback_cost)
    if rng.random() < weight:
        return plan(proposal, EpisodeMode.MIXED, worst, weight)
    return plan(fallback, EpisodeMode.FALLBACK, fallback_cost, weight)


def masked(plan: EpisodePlan, sets: ActionSets) -> EpisodePlan:
    """``plan``'s proposal kept to the certified ``sets``: the caller's action runs wherever
    its cell's set holds it, so every caller is covered by the sets' worst case
    (:mod:`~safe_shield.shield.masks`) and the trust is 1 everywhere.

    A refused proposal is replaced by the fallback's likeliest action where the set holds it,
    else by the set's least-cost default: which action of the set runs does not touch the
    bound, and a reward-seeking π_A (``fallback="optimistic"``) then steers the episode."""
    if plan.proposal is None:
        raise ValueError("a masked episode needs a proposal")
    preferred = plan.fallback.argmax(axis=-1)
    h, s = np.indices(preferred.shape)
    sets = replace(sets, default=np.where(sets.allowed[h, s, preferred], preferred,
                                          sets.default))
    worst = sets.worst_case_cost
    return EpisodePlan(project(plan.proposal, sets), plan.proposal, EpisodeMode.MASKED, worst,
                       1.0, plan.certificate, plan.fallback, plan.fallback_cost,
                       trust=np.ones(sets.default.shape), caller_worst_case_cost=worst,
                       action_sets=sets)
