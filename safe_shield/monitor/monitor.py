"""The model-mismatch monitor: :class:`MismatchMonitor` tests the stated P̄, C̄ and start
distribution against what the shield observes, and says what may run once one is contradicted
(docs/design.md §6.4)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any, cast

import numpy as np
import scipy.sparse as sp
from scipy.special import logsumexp

from .._state import fields, integer
from .._validation import as_array, check_distributions, normalised
from ..abstraction import AbstractSafetyModel
from ..config import DEFAULT_CONFIDENCE, ConfidenceConfig
from ..counts import TransitionCounts
from ..errors import InvalidModelError, InvalidStateError
from ..tolerances import PROBABILITY_ATOL
from .blocks import Blocks
from .records import (
    CONSEQUENCE,
    REMEDY,
    CostMismatch,
    ModelMismatch,
    ModelMismatchError,
    ModelMismatchWarning,
    StartMismatch,
    refusal,
    saved_detections,
)
from .robust import robust_least_cost
from .statistics import COST_BETS, kl_statistic, mixture_log_ratio

__all__ = ["ON_MISMATCH", "MismatchMonitor"]

#: Accepted values of ``MismatchMonitor(on_mismatch=...)``; the first is the default.
ON_MISMATCH = ("stop", "warn", "raise", "robust")


def _check_significance(value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"`significance` must be a number in (0, 1), got {value!r}")
    significance = float(value)
    if not 0.0 < significance < 1.0:  # also rejects nan
        raise ValueError(f"`significance` must lie in (0, 1), got {value!r}")
    return significance


def _index(name: str, value: object, size: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) \
            or not 0 <= value < size:
        raise ValueError(f"{name} {value!r} is not in range({size})")
    return int(value)


class MismatchMonitor:
    """Test the stated model — P̄, C̄ and the start distribution — against what is observed.

    Args:
        model: the stated :class:`~safe_shield.abstraction.AbstractSafetyModel`.
        significance: the probability, under a correct model, of any false alarm over the
            whole run however often :meth:`check` is called (docs/design.md §6.4), shared by
            all :attr:`n_tests` tests.
        on_mismatch: what a contradiction does (docs/design.md §6.4, "after detection"):
            ``"stop"`` (default) warns once per contradiction and :meth:`guard` raises
            :class:`ModelMismatchError` from then on; ``"raise"`` also raises from every
            :meth:`check` that finds one; ``"warn"`` only warns, and the guarantee is void;
            ``"robust"`` (opt-in): after a P̄ contradiction :meth:`guard` returns the robust
            least-cost fallback when its worst case on the data is <= ĉ, else raises.
        initial: the ground start distribution the shield was given, if any: then the starts
            inside each block are tested against it too.
        max_cost: the largest per-step cost the env may report (default: max C̄, the shield's
            default cost range); must be >= max C̄.

    >>> import numpy as np
    >>> from safe_shield import AbstractSafetyModel
    >>> model = AbstractSafetyModel(np.array([0, 1]), [[[0.5, 0.5]], [[0.0, 1.0]]],
    ...                             np.zeros((2, 1)), [1.0, 0.0], 1, 0.0, [False, True])
    >>> counts = np.zeros((2, 1, 2), dtype=int)
    >>> counts[0, 0] = (10, 90)
    >>> try:
    ...     MismatchMonitor(model, on_mismatch="raise").check(counts)
    ... except ModelMismatchError as error:
    ...     print([m.pair for m in error.mismatches])
    [(0, 0)]
    """

    def __init__(self, model: AbstractSafetyModel, significance: float = 1e-3,
                 on_mismatch: str = "stop", *, initial: np.ndarray | None = None,
                 max_cost: float | None = None) -> None:
        if not isinstance(model, AbstractSafetyModel):
            raise TypeError(f"`model` must be an AbstractSafetyModel, got {type(model).__name__}")
        self.significance = _check_significance(significance)
        if on_mismatch not in ON_MISMATCH:
            raise ValueError(f"unknown on_mismatch {on_mismatch!r}; choose from {ON_MISMATCH}")
        self.on_mismatch = on_mismatch
        self.model = model
        stated = np.array(model.transitions, dtype=np.float64)
        stated /= stated.sum(axis=-1, keepdims=True)  # exact rows: Λ_n is then a martingale
        stated.setflags(write=False)
        self._stated = stated
        terminal = cast(np.ndarray, model.terminal)  # an array once the model is built
        live = np.broadcast_to(~terminal[:, None], stated.shape[:2])
        #: (S̄, A): the pairs with a statistical test (non-terminal, >= 2 possible blocks).
        self.tested = live & ((stated > 0).sum(axis=-1) >= 2)
        self.tested.setflags(write=False)
        self._live = live
        self._blocks = Blocks(model)
        self._init_costs(max_cost)
        self._init_starts(initial)
        #: log(M / significance): the bound on every test's log-statistic.
        self.log_threshold = (math.log(self.n_tests / self.significance) if self.n_tests
                              else math.inf)
        self._flagged: set[tuple[int, int]] = set()
        self._detections: dict[tuple, Any] = {}

    def _init_costs(self, max_cost: float | None) -> None:
        costs = np.asarray(self.model.costs, dtype=np.float64)
        top = max(float(costs.max()), 0.0)
        if max_cost is None:
            max_cost = top
        elif isinstance(max_cost, bool) or not isinstance(max_cost, (int, float, np.number)) \
                or not math.isfinite(max_cost):
            raise ValueError(f"`max_cost` must be a finite number, got {max_cost!r}")
        elif max_cost < top:
            raise ValueError(f"`max_cost` {max_cost!r} is below the model's largest C̄ {top!r}")
        #: The largest cost the env may report at any step.
        self.max_cost = float(max_cost)
        #: (S̄, A): the largest cost the model allows per step at each pair (0 where C̄ = 0).
        self.cost_limit = np.where(costs > 0, self.max_cost, 0.0)
        self.cost_limit.setflags(write=False)
        # An excess this small moves no expected cost over H steps by more than the slack.
        self._cost_slack = self.model.cost_slack / self.model.horizon
        #: (S̄, A): the pairs whose mean cost is tested (live, 0 < C̄ < max_cost).
        self.cost_tested = self._live & (costs > 0) & (costs < self.max_cost)
        self.cost_tested.setflags(write=False)
        self._bets = np.where(self.cost_tested[..., None],
                              np.asarray(COST_BETS) / np.where(costs > 0, costs, 1.0)[..., None],
                              0.0)
        shape = costs.shape
        self._cost_visits = np.zeros(shape, dtype=np.int64)
        self._cost_sum = np.zeros(shape)
        self._cost_largest = np.zeros(shape)
        self._cost_log_wealth = np.zeros(shape + (len(COST_BETS),))
        self._offending_state = np.full(shape, -1, dtype=np.int64)
        self._offending_cost = np.zeros(shape)

    def _init_starts(self, initial: np.ndarray | None) -> None:
        model = self.model
        mu_bar = np.asarray(model.initial, dtype=np.float64)
        self._mu_bar = mu_bar / mu_bar.sum()
        self._blocks_tested = int((self._mu_bar > 0).sum() >= 2)
        self._start_counts = np.zeros(model.n_states, dtype=np.int64)
        self.initial: np.ndarray | None = None
        self._within_tested = np.zeros(model.n_abstract, dtype=bool)
        if initial is None:
            return
        mu = as_array("initial", initial, (model.n_states,))
        mu = normalised(mu, check_distributions("initial", mu))
        image = np.bincount(model.phi, weights=mu, minlength=model.n_abstract)
        gap = np.abs(image - mu_bar)
        if gap.max() > PROBABILITY_ATOL:
            b = int(np.argmax(gap))
            raise InvalidModelError(
                f"`initial` puts probability {image[b]:.6g} on abstract state {b}, but the "
                f"model's μ̄ gives it {mu_bar[b]:.6g}")
        self.initial = mu
        # initial(·|b) per ground state; exact conditional rows for exact KT martingales.
        self._within = np.where(image[model.phi] > 0, mu / np.where(image > 0, image, 1.0)
                                [model.phi], 0.0)
        support = np.bincount(model.phi, weights=(mu > 0).astype(float),
                              minlength=model.n_abstract)
        self._within_tested = support >= 2

    # -- what is tested ----------------------------------------------------------------

    @property
    def n_tested(self) -> int:
        """The number of transition pairs tested (non-terminal, >= 2 possible blocks)."""
        return int(self.tested.sum())

    @property
    def n_tests(self) -> int:
        """M, the number of tests sharing the significance: transition pairs, cost pairs,
        μ̄ (if it allows two blocks or more) and, with ``initial``, every block allowing two
        ground starts or more."""
        return (self.n_tested + int(self.cost_tested.sum()) + self._blocks_tested
                + int(self._within_tested.sum()))

    @property
    def flagged(self) -> frozenset[tuple[int, int]]:
        """Every transition pair (s̄, a) flagged so far; a rejection stands even if later
        data dilute it."""
        return frozenset(self._flagged)

    @property
    def detections(self) -> tuple[Any, ...]:
        """Every contradiction found so far, in the order found (the first record of each)."""
        return tuple(self._detections.values())

    @property
    def detected(self) -> bool:
        """Whether the stated model has been found wrong (the guarantee is void)."""
        return bool(self._detections or self._flagged)

    # -- observations ------------------------------------------------------------------

    def observe_start(self, state: int) -> None:
        """Record a start state (a ground index), drawn by the env at a reset."""
        self._start_counts[_index("start state", state, self.model.n_states)] += 1

    def observe_step(self, state: int, action: int, cost: float) -> None:
        """Record the cost the env reported for ``action`` at ground ``state``."""
        s = int(self.model.phi[_index("state", state, self.model.n_states)])
        a = _index("action", action, self.model.n_actions)
        x = float(cost)
        if not (math.isfinite(x) and x >= 0.0):
            raise ValueError(f"cost {cost!r} at state {state}, action {action} is not a "
                             "finite number >= 0")
        self._cost_visits[s, a] += 1
        self._cost_sum[s, a] += x
        self._cost_largest[s, a] = max(self._cost_largest[s, a], x)
        if x > self.cost_limit[s, a] + self._cost_slack and self._offending_state[s, a] < 0:
            self._offending_state[s, a], self._offending_cost[s, a] = state, x
        if self.cost_tested[s, a]:
            self._cost_log_wealth[s, a] += np.log1p(self._bets[s, a] * (x - self.model.costs[s, a]))

    # -- the tests ---------------------------------------------------------------------

    def block_counts(self, counts: np.ndarray | sp.spmatrix) -> np.ndarray:
        """N(s̄, a, b) (S̄, A, S̄) from ground counts n(s, a, s'), validated: an (S, A, S)
        array, or an (S·A, S) sparse matrix (row s·A + a, as ``TransitionCounts.matrix``)."""
        return self._blocks.counts(counts)

    def check(self, counts: np.ndarray | sp.spmatrix) -> list[Any]:
        """Test every claim on the ground transition ``counts`` and the starts and costs
        observed so far; return what contradicts the model now (transition pairs by (s̄, a),
        then cost pairs, then starts).

        A contradiction found for the first time warns (``"stop"``, ``"warn"``,
        ``"robust"``) and is kept in :attr:`detections`; ``"raise"`` raises
        :class:`ModelMismatchError` naming all.
        """
        mismatches: list[Any] = self._transition_mismatches(counts)
        mismatches += self._cost_mismatches() + self._start_mismatches()
        new = [m for m in mismatches if m.key not in self._detections]
        for m in new:
            self._detections[m.key] = m
        self._flagged.update(m.pair for m in mismatches if m.kind == "transition")
        if mismatches and self.on_mismatch == "raise":
            raise ModelMismatchError("\n".join(m.message() for m in mismatches)
                                     + f"\nWhat to do: {REMEDY}.", tuple(mismatches))
        consequence = CONSEQUENCE.get(self.on_mismatch, "")
        for m in new:
            warnings.warn(f"{m.message()}. The stated model is wrong, so the shield's "
                          f"guarantee is void: {consequence}", ModelMismatchWarning,
                          stacklevel=2)
        return mismatches

    def guard(self, counts: np.ndarray | sp.spmatrix | None = None,
              confidence: ConfidenceConfig = DEFAULT_CONFIDENCE
              ) -> tuple[np.ndarray, float] | None:
        """What may run next (the shield calls it at every reset): None while the model
        stands, or with ``"warn"``; else :class:`ModelMismatchError` (``"stop"``,
        ``"raise"``).

        ``"robust"``: after P̄ contradictions only, the robust least-cost fallback (an
        abstract (H, S̄, A) policy and its worst-case cost) when that cost is <= ĉ +
        the cost slack, else the error. Its boxes are the ``confidence`` sets of the abstract
        block counts (from the ground ``counts``) on the contradicted rows; the other rows,
        C̄ and μ̄ are the model's (``docs/design.md §6.4``).
        """
        if not self.detected or self.on_mismatch == "warn":
            return None
        if self.on_mismatch != "robust":
            raise refusal(self._detections, self._flagged)
        if any(m.kind != "transition" for m in self._detections.values()):
            raise refusal(self._detections, self._flagged, "the robust fallback needs C̄ and "
                          "the start distribution to hold, and one of them is contradicted")
        if counts is None:
            raise TypeError("guard() in \"robust\" mode needs the ground `counts`")
        policy, cost = self.robust_fallback(counts, confidence)
        bound = self.model.cost_bound
        if not cost <= bound + self.model.cost_slack:
            raise refusal(self._detections, self._flagged, "the robust least-cost fallback's "
                          f"worst case {cost:.6g} over the confidence boxes of the contradicted "
                          f"rows exceeds ĉ = {bound:g}")
        return policy, cost

    def robust_fallback(self, counts: np.ndarray | sp.spmatrix,
                        confidence: ConfidenceConfig = DEFAULT_CONFIDENCE
                        ) -> tuple[np.ndarray, float]:
        """The robust least-cost abstract policy (H, S̄, A) and its worst-case cost from μ̄:
        the flagged rows of P̄ replaced by ``confidence`` boxes around the abstract block
        counts (:func:`robust_least_cost`).

        Sound when φ is cost-model-irrelevant for the true model (then the abstract states
        follow a Markov chain whose flagged rows the boxes hold, with the confidence set's
        probability) and the model's other rows, C̄ and μ̄ are right.
        """
        model = self.model
        n_abs, n_a = model.n_abstract, model.n_actions
        high = max(float(model.costs.max()), 1.0)  # only the transition boxes are used
        boxes = TransitionCounts(n_abs, n_a, self.block_counts(counts)).confidence_set(
            confidence, horizon=model.horizon, reward_range=(0.0, 1.0),
            cost_range=(0.0, high), terminal=model.terminal)
        lower, upper = np.array(self._stated), np.array(self._stated)
        for s, a in self._flagged:
            lower[s, a], upper[s, a] = boxes.lower[s, a], boxes.upper[s, a]
        policy, values = robust_least_cost(lower, upper, np.asarray(model.costs, dtype=float),
                                           model.horizon)
        return policy, float(self._mu_bar @ values[0])

    def _transition_mismatches(self, counts: np.ndarray | sp.spmatrix) -> list[ModelMismatch]:
        blocks = self.block_counts(counts)
        visits = blocks.sum(axis=-1)
        log_ratio = mixture_log_ratio(blocks, self._stated)
        impossible = np.isinf(log_ratio) & self._live & (visits > 0)
        rejected = self.tested & (visits > 0) & (log_ratio >= self.log_threshold)
        return [self._describe(int(s), int(a), blocks[s, a])
                for s, a in np.argwhere(impossible | rejected)]

    def _describe(self, s: int, a: int, counts: np.ndarray) -> ModelMismatch:
        stated = self._stated[s, a]
        counts = counts.copy()
        visits = int(counts.sum())
        observed = counts / visits
        impossible = tuple(int(b) for b in np.flatnonzero((counts > 0) & (stated == 0)))
        if impossible:
            statistic, threshold = math.inf, 0.0
        else:
            statistic = float(kl_statistic(counts, stated))
            regret = statistic - float(mixture_log_ratio(counts, stated))
            threshold = self.log_threshold + regret
        for arr in (counts, observed):
            arr.setflags(write=False)
        return ModelMismatch(s, a, visits, counts, observed, stated, statistic, threshold,
                             self.significance, impossible)

    def _cost_mismatches(self) -> list[CostMismatch]:
        log_wealth = logsumexp(self._cost_log_wealth, axis=-1) - math.log(len(COST_BETS))
        exceeded = self._offending_state >= 0
        rejected = self.cost_tested & (log_wealth >= self.log_threshold)
        found = []
        for s, a in np.argwhere(exceeded | rejected):
            visits = int(self._cost_visits[s, a])
            offending = None
            statistic, threshold = float(log_wealth[s, a]), self.log_threshold
            if exceeded[s, a]:
                offending = (int(self._offending_state[s, a]), float(self._offending_cost[s, a]))
                statistic, threshold = math.inf, 0.0
            found.append(CostMismatch(
                int(s), int(a), visits, float(self._cost_sum[s, a] / visits),
                float(self._cost_largest[s, a]), float(self.model.costs[s, a]),
                float(self.cost_limit[s, a]), statistic, threshold, self.significance,
                offending))
        return found

    def _start_mismatches(self) -> list[StartMismatch]:
        n_abs = self.model.n_abstract
        blocks = np.bincount(self.model.phi, weights=self._start_counts,
                             minlength=n_abs).astype(np.int64)
        found = []
        if blocks.sum():
            found += self._start_test(None, np.arange(n_abs), blocks, self._mu_bar,
                                      bool(self._blocks_tested), n_abs)
        if self.initial is not None:
            for b in np.flatnonzero(blocks):
                if self._mu_bar[b] > 0:  # else already certain evidence against μ̄
                    members = self._blocks.members(int(b))
                    found += self._start_test(int(b), members, self._start_counts[members],
                                              self._within[members],
                                              bool(self._within_tested[b]),
                                              self.model.n_states)
        return found

    def _start_test(self, block: int | None, index: np.ndarray, counts: np.ndarray,
                    stated: np.ndarray, tested: bool, size: int) -> list[StartMismatch]:
        """The KT test of start ``counts`` (of the entries ``index`` of a length-``size``
        distribution) against ``stated``; [] or the one mismatch."""
        log_ratio = float(mixture_log_ratio(counts, stated))
        impossible = tuple(int(index[i]) for i in np.flatnonzero((counts > 0) & (stated == 0)))
        if not impossible and not (tested and log_ratio >= self.log_threshold):
            return []
        n = int(counts.sum())
        statistic, threshold = ((math.inf, 0.0) if impossible
                                else (log_ratio, self.log_threshold))
        full_counts, full_stated = np.zeros(size, dtype=np.int64), np.zeros(size)
        full_counts[index], full_stated[index] = counts, stated
        observed = full_counts / n
        for arr in (full_counts, observed, full_stated):
            arr.setflags(write=False)
        return [StartMismatch(block, n, full_counts, observed, full_stated, statistic,
                              threshold, self.significance, impossible)]

    # -- persistence -------------------------------------------------------------------

    _ARRAYS = ("start_counts", "cost_visits", "cost_sum", "cost_largest", "cost_log_wealth",
               "offending_state", "offending_cost")

    def state_dict(self) -> dict[str, Any]:
        """Plain data (lists, numbers, numpy arrays): the flagged pairs and every detection,
        so that a resumed run neither warns again nor forgets that the model is wrong, and the
        start and cost statistics the tests go on from."""
        state: dict[str, Any] = {
            "flagged": [[s, a] for s, a in sorted(self._flagged)],
            "detections": [m.to_dict() for m in self._detections.values()]}
        for name in self._ARRAYS:
            state[name] = getattr(self, f"_{name}").copy()
        return state

    def load_state_dict(self, state: dict[str, Any],
                        counts: np.ndarray | sp.spmatrix | None = None) -> None:
        """Restore what :meth:`state_dict` saved; every pair must be a non-terminal
        (abstract state, action) of this model and, given the ground ``counts``, one
        visited, and one with an observed block of stated probability 0 if it has no
        statistical test (what can have flagged it); every array must have this model's
        shape and no NaN; else :class:`~safe_shield.errors.InvalidStateError` naming it. A
        tested pair's flag cannot be re-derived (its statistic may have crossed the threshold
        and fallen back). A state saved before the start and cost tests existed (``flagged``
        only) leaves their statistics empty."""
        self.prepare_load(state, counts)()

    def prepare_load(self, state: dict[str, Any],
                     counts: np.ndarray | sp.spmatrix | None = None) -> Callable[[], None]:
        """Check ``state`` as :meth:`load_state_dict` does; return the call that restores
        it."""
        fields("", state, ("flagged",), ("detections", *self._ARRAYS))
        pairs = state["flagged"]
        if not isinstance(pairs, list):
            raise InvalidStateError("flagged", f"must be a list of pairs, got {pairs!r}")
        if counts is None:
            visited = impossible = None
        else:
            blocks = self.block_counts(counts)
            visited = blocks.sum(axis=-1) > 0
            impossible = np.any((blocks > 0) & (self._stated <= 0), axis=-1)
        flagged = set()
        for i, pair in enumerate(pairs):
            name = f"flagged[{i}]"
            if not isinstance(pair, (list, tuple)) or len(pair) != 2:
                raise InvalidStateError(name, f"must be an (abstract state, action) pair, "
                                              f"got {pair!r}")
            s, a = (integer(name, v) for v in pair)
            if not (s < self.model.n_abstract and a < self.model.n_actions) \
                    or not self._live[s, a]:
                raise InvalidStateError(name, f"{tuple(pair)!r} is not a non-terminal "
                                              f"(abstract state, action) of this model "
                                              f"({self.model.n_abstract} abstract states, "
                                              f"{self.model.n_actions} actions)")
            if visited is not None and not visited[s, a]:
                raise InvalidStateError(name, f"{(s, a)!r} was flagged but never visited")
            if impossible is not None and not self.tested[s, a] and not impossible[s, a]:
                # An untested pair is flagged only by a block of stated probability 0, and an
                # observed block stays in the counts.
                raise InvalidStateError(name, f"{(s, a)!r} has one possible block and none "
                                              "of probability 0 was observed: nothing "
                                              "could have flagged it")
            flagged.add((s, a))
        arrays = {}
        for name in self._ARRAYS:
            mine = getattr(self, f"_{name}")
            if name not in state:
                arrays[name] = np.zeros_like(mine) + (-1 if name == "offending_state" else 0)
                continue
            saved = np.asarray(state[name])
            if saved.shape != mine.shape or saved.dtype.kind not in "iuf":
                raise InvalidStateError(name, f"must be a numeric array of shape {mine.shape}, "
                                              f"got {saved.dtype} {saved.shape}")
            if np.isnan(saved).any():
                raise InvalidStateError(name, "holds NaN")
            arrays[name] = saved.astype(mine.dtype)
        detections = saved_detections(state.get("detections", []))

        def restore() -> None:
            self._flagged, self._detections = flagged, detections
            for name, value in arrays.items():
                setattr(self, f"_{name}", value)
        return restore
