"""The known abstract model of the safety-relevant dynamics (paper §3).

An :class:`AbstractSafetyModel` holds the abstraction φ: S → S̄ and the abstract CMDP
⟨S̄, A, P̄, C̄, μ̄, ĉ⟩. When φ is cost-model-irrelevant (Def. 3.1), every ground policy whose
abstract occupancy meets the abstract cost bound is safe on the true ground model
(Theorem 4.1), whatever the ground transitions are.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ._validation import check_number
from .cmdp import TabularCMDP
from .errors import InfeasibleBoundError, InvalidModelError
from .evaluation import evaluate, min_expected_cost
from .policy import as_time_dependent
from .tolerances import IRRELEVANCE_ATOL, cost_scale, cost_slack

__all__ = ["AbstractSafetyModel", "cost_ancestors"]


def _check_mismatch_cost(variation: np.ndarray, cost_gap: np.ndarray, rep_of: np.ndarray,
                         phi: np.ndarray, max_cost: float, horizon: int, slack: float) -> None:
    """Raise unless block-sum variation δ (S, A) and cost gaps κ (S, A) against each block's
    representative can change no expected cost by more than the cost ``slack`` (see
    ``from_cmdp``)."""
    steps = horizon * (horizon - 1) / 2.0
    price = horizon * cost_gap + variation * max_cost * steps  # (S, A)
    if price.max() <= slack:
        return
    s2, a = (int(i) for i in np.unravel_index(int(np.argmax(price)), price.shape))
    s1 = int(rep_of[s2])
    raise InvalidModelError(
        f"phi is not cost-model-irrelevant (Def. 3.1) to within the cost slack: ground states "
        f"{s1} and {s2} share abstract state {int(phi[s1])}, but under action {a} their "
        f"abstract successor distributions differ by {variation[s2, a]:.3g} in total "
        f"variation and their costs by {cost_gap[s2, a]:.3g}, which over H = {horizon} steps "
        f"with costs up to {max_cost:.6g} can change an expected cost up to "
        f"{price[s2, a]:.3g} > the cost slack {slack:.3g} (docs/design.md §7)"
    )


def _terminal_hint(cmdp: TabularCMDP, phi: np.ndarray, s1: int, s2: int,
                   action: int) -> str:
    """What terminal states have to do with a failed irrelevance check of states ``s1`` and
    ``s2`` under ``action`` ('' when nothing)."""
    terminal = cmdp.terminal
    if terminal[s1] != terminal[s2]:
        dead, live = (s1, s2) if terminal[s1] else (s2, s1)
        return (f"; state {dead} is terminal (absorbing: the episode ends there, it stays put "
                f"at zero cost) and state {live} is not, so they cannot share an abstract "
                "state: give the terminal states their own abstract state (e.g. "
                "phi[cmdp.terminal] = phi.max() + 1)")
    if terminal[s1]:
        return ""
    rows = [s1 * cmdp.n_actions + action, s2 * cmdp.n_actions + action]
    ends = np.asarray(cmdp.transition_matrix[rows][:, np.flatnonzero(terminal)].sum(axis=1)
                      ).ravel()
    if abs(ends[0] - ends[1]) <= IRRELEVANCE_ATOL:
        return ""
    return (f"; under action {action} the episode ends (a terminal state is entered) with "
            f"probability {ends[0]:.6g} from state {s1} and {ends[1]:.6g} from state {s2}, so "
            "where and whether an episode ends must be part of the abstract state. If ending "
            "the episode is the only difference, an abstract model built from the same "
            "CMDP without episode ends is still safe (costs are non-negative, so a terminal "
            "state only stops cost): see safe_shield/experiments/toy_text.py, continuing_cmdp")


def cost_ancestors(cost_parents: Sequence[str], transition_parents: dict[str, Sequence[str]],
                   order: Sequence[str]) -> tuple[str, ...]:
    """Anc(Pa(C)) (paper §3.2, eq. 4): the cost's variables closed under "is a parent of"."""
    keep = set(cost_parents)
    frontier = list(keep)
    while frontier:
        for parent in transition_parents.get(frontier.pop(), ()):
            if parent not in keep:
                keep.add(parent)
                frontier.append(parent)
    return tuple(v for v in order if v in keep)


@dataclass(frozen=True, eq=False)
class AbstractSafetyModel:
    """φ (S,) int with the abstract ``transitions`` (S̄, A, S̄), ``costs`` (S̄, A), ``initial``.

    ``terminal`` (S̄,) marks absorbing abstract states; ``features`` names the kept variables
    of a factored env (set by :meth:`from_env`). Validated like :class:`TabularCMDP`,
    plus: φ's values lie in range and every abstract state has a ground state (φ is onto).
    """

    phi: np.ndarray
    transitions: np.ndarray
    costs: np.ndarray
    initial: np.ndarray
    horizon: int
    cost_bound: float
    terminal: np.ndarray | None = None
    features: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        # The abstract CMDP validates P̄, C̄, μ̄, H and ĉ; it carries no reward (zeros of the
        # (S̄, A) shape P̄ implies, so that a malformed C̄ is reported as `costs`).
        try:
            rewards = np.zeros(np.shape(self.transitions)[:2])
        except ValueError:  # ragged: TabularCMDP reports `transitions`
            rewards = np.zeros((0, 0))
        cmdp = TabularCMDP(self.transitions, rewards, self.costs, self.initial, self.horizon,
                           self.cost_bound, self.terminal)
        phi = np.array(self.phi, copy=True)
        if phi.ndim != 1 or phi.size == 0 or not np.issubdtype(phi.dtype, np.integer):
            raise InvalidModelError(
                f"`phi` must be a 1-d integer array, got {phi.dtype} of shape {phi.shape}"
            )
        bad = (phi < 0) | (phi >= cmdp.n_states)
        if bad.any():
            s = int(np.flatnonzero(bad)[0])
            raise InvalidModelError(
                f"`phi`[{s}] = {phi[s]} is not an abstract state (0..{cmdp.n_states - 1})"
            )
        missing = np.setdiff1d(np.arange(cmdp.n_states), phi)
        if missing.size:
            raise InvalidModelError(
                f"`phi` is not onto: abstract state {int(missing[0])} has no ground state"
            )
        phi = phi.astype(np.int64)
        phi.setflags(write=False)
        object.__setattr__(self, "phi", phi)
        object.__setattr__(self, "_cmdp", cmdp)
        for name in ("transitions", "costs", "initial", "terminal"):
            object.__setattr__(self, name, getattr(cmdp, name))
        object.__setattr__(self, "horizon", cmdp.horizon)
        object.__setattr__(self, "cost_bound", cmdp.cost_bound)

    @property
    def cmdp(self) -> TabularCMDP:
        """The abstract CMDP (zero rewards)."""
        return self._cmdp  # type: ignore[attr-defined]

    @property
    def n_states(self) -> int:
        """Number of ground states S."""
        return self.phi.size

    @property
    def n_abstract(self) -> int:
        """Number of abstract states S̄."""
        return self.transitions.shape[0]

    @property
    def n_actions(self) -> int:
        """Number of actions A."""
        return self.transitions.shape[1]

    @property
    def cost_scale(self) -> float:
        """H·max C̄: the largest expected cost an episode can have."""
        return cost_scale(self.horizon, self.costs)

    @property
    def cost_slack(self) -> float:
        """How far above ĉ an exact cost may be and still meet it (:func:`cost_slack`)."""
        return cost_slack(self.cost_bound, self.cost_scale)

    @property
    def ground_costs(self) -> np.ndarray:
        """C̄(φ(s), a) as a ground (S, A) table."""
        return self.costs[self.phi]

    def lift(self, abstract_policy: np.ndarray) -> np.ndarray:
        """The ground policy π(a|s,t) = π̄(a|φ(s),t) of an abstract (H, S̄, A) policy."""
        pi = as_time_dependent(abstract_policy, self.horizon, self.n_abstract, self.n_actions)
        return pi[:, self.phi, :]

    def abstract_cost(self, abstract_policy: np.ndarray) -> float:
        """Exact expected cost of an abstract policy; equals the ground cost of its lift."""
        return evaluate(self.cmdp, abstract_policy).cost

    def min_cost(self) -> float:
        """The minimum expected cost any policy achieves in the abstract model."""
        return min_expected_cost(self.cmdp)

    def check_bound(self, cost_bound: float | None = None) -> None:
        """Raise :class:`InfeasibleBoundError` if no abstract policy meets the bound."""
        bound = self.cost_bound if cost_bound is None else cost_bound
        min_cost = self.min_cost()
        if min_cost > bound + cost_slack(bound, self.cost_scale):
            raise InfeasibleBoundError.below_minimum("abstract model", min_cost, bound)

    def with_bound(self, cost_bound: float) -> AbstractSafetyModel:
        """The same model with another cost bound (e.g. βĉ)."""
        return dataclasses.replace(self, cost_bound=cost_bound)

    @classmethod
    def from_cmdp(cls, cmdp: TabularCMDP, phi: np.ndarray,
                  atol: float = IRRELEVANCE_ATOL) -> AbstractSafetyModel:
        """The exact abstract model of ``cmdp`` under ``phi``, checking Def. 3.1 (eq. 3).

        Ground states sharing an abstract state must reach every abstract state with the same
        probability and cost the same, each to within ``atol``. A mismatch within ``atol`` is
        still a model error whose price grows with the costs: block sums that differ by δ in
        total variation (costs by κ) can change an expected cost over H steps by up to

            H·κ + δ·max C̄·H(H − 1)/2

        (the cost-to-go after step t spans at most (H − t − 1)·max C̄), and that must stay
        within the cost slack, the only slack against ĉ (``docs/design.md §7``). Raises
        :class:`InvalidModelError` naming two ground states, the action and the abstract
        successor (or the cost) where φ is not cost-model-irrelevant.
        """
        atol = check_number("atol", atol, nonnegative=True)
        phi = np.asarray(phi)
        if phi.shape != (cmdp.n_states,):
            raise InvalidModelError(
                f"`phi` must have shape ({cmdp.n_states},) for this CMDP, got {phi.shape}"
            )
        if not np.issubdtype(phi.dtype, np.integer):
            raise InvalidModelError(f"`phi` must be a 1-d integer array, got {phi.dtype}")
        if phi.min() < 0:
            raise InvalidModelError(f"`phi` has a negative entry: {int(phi.min())}")
        n_s = cmdp.n_states
        if phi.max() >= n_s:  # more abstract states than ground ones: some block is empty
            raise InvalidModelError(
                f"`phi` is not onto: it names abstract state {int(phi.max())}, but the "
                f"{n_s} ground states can cover at most abstract states 0..{n_s - 1}"
            )
        n_abs = int(phi.max()) + 1
        representative = np.full(n_abs, -1)
        representative[phi[::-1]] = np.arange(n_s)[::-1]  # first member of each block
        if np.any(representative < 0):
            b = int(np.flatnonzero(representative < 0)[0])
            raise InvalidModelError(f"`phi` is not onto: abstract state {b} has no ground state")
        rep_of = representative[phi]
        n_a = cmdp.n_actions
        if cmdp.is_sparse:  # block sums of the stored successors only: (S·A, S̄) sparse
            onehot = sp.csr_matrix((np.ones(n_s), (np.arange(n_s), phi)), shape=(n_s, n_abs))
            sums = sp.csr_matrix(cmdp.transition_matrix @ onehot)
            rep_rows = (rep_of[:, None] * n_a + np.arange(n_a)).ravel()
            delta = abs(sums - sums[rep_rows]).tocoo()
            wrong = delta.data > atol
            first: tuple[int, ...] | None = None
            if wrong.any():
                at = np.lexsort((delta.col[wrong], delta.row[wrong]))[0]
                row, b = int(delta.row[wrong][at]), int(delta.col[wrong][at])
                first = (row // n_a, row % n_a, b)
            variation = 0.5 * np.asarray(delta.sum(axis=1)).reshape(n_s, n_a)

            def block_sum(s: int, a: int, b: int) -> float:
                return float(sums[s * n_a + a, b])

            transitions = sums[(representative[:, None] * n_a + np.arange(n_a)).ravel()
                               ].toarray().reshape(n_abs, n_a, n_abs)
        else:
            # Σ_{s' ∈ φ⁻¹(b)} P(s'|s,a) (S, A, S̄), summing each block's columns in one pass.
            order = np.argsort(phi, kind="stable")
            starts = np.searchsorted(phi[order], np.arange(n_abs))
            block_sums = np.add.reduceat(cmdp.transitions[:, :, order], starts, axis=-1)
            diff = np.abs(block_sums - block_sums[rep_of])
            first = (tuple(int(i) for i in np.argwhere(diff > atol)[0])
                     if np.any(diff > atol) else None)
            variation = 0.5 * diff.sum(axis=-1)

            def block_sum(s: int, a: int, b: int) -> float:
                return float(block_sums[s, a, b])

            transitions = block_sums[representative]
        if first is not None:
            s2, a, b = first
            s1 = int(rep_of[s2])
            raise InvalidModelError(
                f"phi is not cost-model-irrelevant (Def. 3.1): ground states {s1} and {s2} "
                f"share abstract state {int(phi[s1])}, but under action {a} they reach abstract "
                f"state {b} with probability {block_sum(s1, a, b):.6g} and "
                f"{block_sum(s2, a, b):.6g}{_terminal_hint(cmdp, phi, s1, s2, a)}"
            )
        cdiff = np.abs(cmdp.costs - cmdp.costs[rep_of])
        if np.any(cdiff > atol):
            s2, a = (int(i) for i in np.argwhere(cdiff > atol)[0])
            s1 = int(rep_of[s2])
            raise InvalidModelError(
                f"phi is not cost-model-irrelevant (Def. 3.1): ground states {s1} and {s2} "
                f"share abstract state {int(phi[s1])}, but action {a} costs "
                f"{cmdp.costs[s1, a]:.6g} and {cmdp.costs[s2, a]:.6g}"
                f"{_terminal_hint(cmdp, phi, s1, s2, a)}"
            )
        _check_mismatch_cost(variation, cdiff, rep_of, phi, float(cmdp.costs.max()),
                             cmdp.horizon, cmdp.cost_slack)
        # Keep the abstract rows exact distributions despite float sums.
        transitions = transitions / transitions.sum(axis=-1, keepdims=True)
        initial = np.bincount(phi, weights=cmdp.initial, minlength=n_abs)
        # A block is terminal when all its ground states are.
        terminal = np.bincount(phi, weights=~cmdp.terminal, minlength=n_abs) == 0
        return cls(phi, transitions, cmdp.costs[representative], initial, cmdp.horizon,
                   cmdp.cost_bound, terminal)

    @classmethod
    def from_env(cls, env: object, features: Sequence[str] | None = None) -> AbstractSafetyModel:
        """The abstract model of a factored env (``env.unwrapped.structure`` and ``.cmdp``).

        Keeps the named ``features``; with ``None`` keeps Anc(Pa(C)) (paper §3.2, eq. 4).
        """
        unwrapped = getattr(env, "unwrapped", env)
        structure = getattr(unwrapped, "structure", None)
        cmdp = getattr(unwrapped, "cmdp", None)
        if structure is None or cmdp is None:
            raise InvalidModelError(
                f"{type(unwrapped).__name__} exposes no factored `structure` and `cmdp`"
            )
        variables = tuple(structure.variables)
        if features is None:
            features = cost_ancestors(structure.cost_parents, structure.transition_parents,
                                      variables)
        unknown = [f for f in features if f not in variables]
        if unknown:
            raise InvalidModelError(f"unknown features {unknown}; the env has {list(variables)}")
        kept = [v for v in variables if v in set(features)]
        domains = dict(zip(variables, structure.domains, strict=True))
        phi = np.zeros(cmdp.n_states, dtype=np.int64)
        for s in range(cmdp.n_states):
            values = structure.decode(s)
            index = 0
            for v in kept:
                index = index * domains[v] + int(values[v])
            phi[s] = index
        return dataclasses.replace(cls.from_cmdp(cmdp, phi), features=tuple(kept))
