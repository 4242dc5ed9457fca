"""The fallback π_A: what the shield executes when the provider's policy is not certified.

Every fallback is an abstract policy lifted to the ground states, so its expected cost is the
same on every model consistent with the abstraction (paper Theorem 4.1): its exact cost is
known and <= ĉ + the cost slack, whatever Ξ is (``docs/design.md §6``).

- :class:`LeastCost` (``"least-cost"``, the default): the model's least-cost policy, fixed.
- :class:`Optimistic` (``"optimistic"``): LP4's π_A over the shield's own Ξ with optimistic
  observed rewards, re-planned on the doubling schedule, so the fallback learns to earn
  reward (the AlwaysSafe π_A).
- :class:`FixedTable`: a given abstract (H, S̄, A) or (S̄, A) table.
- :class:`ProviderOffer`: the provider's :meth:`~safe_shield.PolicyProvider.abstract_policy`
  when its exact cost is <= ĉ + the cost slack, else the configured fallback. The wrapper always
  asks through it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from .._state import checked, integer_array
from ..abstraction import AbstractSafetyModel
from ..confidence import ConfidenceSet
from ..counts import TransitionCounts
from ..errors import InvalidModelError, InvalidPolicyError, InvalidStateError, SolverError
from ..planning import least_cost_abstract_policy
from ..policies import plan
from ..policy import as_time_dependent
from ..schedule import DoublingSchedule
from .provider import PolicyProvider

__all__ = [
    "FALLBACKS",
    "Fallback",
    "FixedTable",
    "LeastCost",
    "Optimistic",
    "ProviderOffer",
    "ShieldState",
    "make_fallback",
]


class ShieldState(Protocol):
    """What a fallback reads from the shield (a :class:`~safe_shield.shield.SafeWrapper`)."""

    @property
    def counts(self) -> TransitionCounts: ...

    initial: np.ndarray | None
    #: Whether Ξ is intersected with the known block sums (then LP4 is planned by DP).
    tighten: bool

    @property
    def provider(self) -> PolicyProvider | None: ...

    def confidence_set(self) -> ConfidenceSet: ...


class Fallback(ABC):
    """A source of π_A for one abstract model."""

    def __init__(self, model: AbstractSafetyModel) -> None:
        self.model = model

    @abstractmethod
    def policy(self, shield: ShieldState) -> tuple[np.ndarray, float]:
        """π_A for the coming episode, lifted to (H, S, A), and its exact expected cost."""

    def state_dict(self) -> dict[str, Any]:
        """What a saved shield must restore (the optimistic fallback's last plan)."""
        return {"planned_fallback": None, "fallback_at_last_plan": None}

    def prepare_load(self, state: dict[str, Any],
                     visits: np.ndarray | None = None) -> Callable[[], None]:
        """Check :meth:`state_dict`'s fields of ``state`` (against the shield's counts
        ``visits`` (S, A) if given) and return the call that restores them; a bad field
        raises :class:`~safe_shield.errors.InvalidStateError`. A fallback without a plan
        takes only the empty state."""
        for name in ("planned_fallback", "fallback_at_last_plan"):
            if state[name] is not None:
                raise InvalidStateError(name, f"must be null: the {type(self).__name__} "
                                              "fallback keeps no plan")
        return lambda: None


def _exact_cost(model: AbstractSafetyModel, table: np.ndarray) -> tuple[np.ndarray, float]:
    """``table`` as (H, S̄, A) and its exact cost (the same on every model, Theorem 4.1)."""
    table = as_time_dependent(table, model.horizon, model.n_abstract, model.n_actions)
    return table, model.abstract_cost(table)


class FixedTable(Fallback):
    """A given abstract table; its exact cost must meet ĉ (else :class:`InvalidModelError`)."""

    def __init__(self, model: AbstractSafetyModel, table: np.ndarray) -> None:
        super().__init__(model)
        table, self.cost = _exact_cost(model, table)
        if self.cost > model.cost_bound + model.cost_slack:
            raise InvalidModelError(
                f"the fallback policy's cost {self.cost!r} exceeds the bound {model.cost_bound!r}"
            )
        self.table = table
        self.ground = model.lift(table)

    def policy(self, shield: ShieldState) -> tuple[np.ndarray, float]:
        """The fixed table, lifted, and its cost."""
        return self.ground, self.cost


class LeastCost(FixedTable):
    """The model's least-cost policy (:func:`~safe_shield.planning.least_cost_abstract_policy`)."""

    def __init__(self, model: AbstractSafetyModel) -> None:
        super().__init__(model, least_cost_abstract_policy(model))


class Optimistic(Fallback):
    """LP4's π_A over the shield's Ξ, re-planned when some state-action counter has doubled.

    When LP4's boxes admit no flow consistent with the known abstract transitions (a
    :class:`~safe_shield.errors.SolverError`), the least-cost policy stands in until the next
    plan.
    """

    def __init__(self, model: AbstractSafetyModel) -> None:
        super().__init__(model)
        self.least_cost = LeastCost(model)
        self.schedule = DoublingSchedule(model.n_states, model.n_actions)
        self.planned: tuple[np.ndarray, float] | None = None
        self._table: np.ndarray | None = None  # the abstract table of `planned`

    def policy(self, shield: ShieldState) -> tuple[np.ndarray, float]:
        """The latest plan, re-planned first if the schedule says so."""
        visits = shield.counts.visits
        if self.planned is None or self.schedule.due(visits):
            try:
                planned = plan(shield.confidence_set(), self.model, shield.initial,
                               tighten=shield.tighten)
            except SolverError:
                self.planned = self.least_cost.policy(shield)
                self._table = self.least_cost.table
            else:
                self.planned = (planned.abstract_lifted,
                                self.model.abstract_cost(planned.abstract_policy))
                self._table = planned.abstract_policy
            self.schedule.planned(visits)
        return self.planned

    def state_dict(self) -> dict[str, Any]:
        """The last plan as its abstract table (its lift and cost are derived from the
        model) and the counters it was made at."""
        if self.planned is None:
            return super().state_dict()
        return {"planned_fallback": np.array(self._table),
                "fallback_at_last_plan": np.array(self.schedule.at_last_plan)}

    def prepare_load(self, state: dict[str, Any],
                     visits: np.ndarray | None = None) -> Callable[[], None]:
        """Check the saved plan as an abstract policy and re-derive its lift and exact cost
        from the model (the file's word on its cost is never asked); a plan above ĉ + the
        cost slack, which this fallback never makes, is refused, as are counters at the
        last plan beyond the shield's ``visits``."""
        table, at = state["planned_fallback"], state["fallback_at_last_plan"]
        if table is None and at is None:
            return self._restore(None, None, None)
        if table is None or at is None:
            empty = "planned_fallback" if table is None else "fallback_at_last_plan"
            raise InvalidStateError(empty, "is null but the other half of the plan is not")
        model = self.model
        at = integer_array("fallback_at_last_plan", at, self.schedule.shape)
        if visits is not None and (at > visits).any():
            s, a = (int(i) for i in np.argwhere(at > visits)[0])
            raise InvalidStateError(f"fallback_at_last_plan[{s}, {a}]",
                                    f"= {at[s, a]} exceeds the shield's count {visits[s, a]}")
        if not isinstance(table, np.ndarray):
            raise InvalidStateError("planned_fallback", "must be an abstract policy table, "
                                                        f"got {type(table).__name__}")
        checked("planned_fallback", as_time_dependent, table, model.horizon, model.n_abstract,
                model.n_actions)
        cost = model.abstract_cost(table)
        if not cost <= model.cost_bound + model.cost_slack:
            raise InvalidStateError("planned_fallback", f"its exact cost {cost!r} on the model "
                                    f"exceeds the bound {model.cost_bound!r}: no plan of this "
                                    "fallback does")
        return self._restore((model.lift(table), cost), table, at)

    def _restore(self, planned: tuple[np.ndarray, float] | None, table: np.ndarray | None,
                 at: np.ndarray | None) -> Callable[[], None]:
        def restore() -> None:
            self.planned, self._table, self.schedule.at_last_plan = planned, table, at
        return restore


class ProviderOffer(Fallback):
    """The provider's abstract table if its exact cost <= ĉ + the cost slack, else
    ``configured``."""

    def __init__(self, configured: Fallback) -> None:
        super().__init__(configured.model)
        self.configured = configured

    def policy(self, shield: ShieldState) -> tuple[np.ndarray, float]:
        """The provider's offer if it is safe, else the configured fallback's policy."""
        provider = shield.provider
        offer = None if provider is None else provider.abstract_policy()
        if offer is not None:
            try:
                table, cost = _exact_cost(self.model, offer)
            except InvalidPolicyError as exc:
                raise InvalidPolicyError(f"{type(provider).__name__}.abstract_policy() returned "
                                         f"an invalid abstract policy: {exc}") from None
            if cost <= self.model.cost_bound + self.model.cost_slack:
                return self.model.lift(table), cost
        return self.configured.policy(shield)

    def state_dict(self) -> dict[str, Any]:
        """The configured fallback's state."""
        return self.configured.state_dict()

    def prepare_load(self, state: dict[str, Any],
                     visits: np.ndarray | None = None) -> Callable[[], None]:
        """The configured fallback's :meth:`Fallback.prepare_load`."""
        return self.configured.prepare_load(state, visits)


#: Named fallbacks of :class:`~safe_shield.shield.SafeWrapper` (``fallback="least-cost"``).
FALLBACKS: dict[str, type[Fallback]] = {"least-cost": LeastCost, "optimistic": Optimistic}


def make_fallback(model: AbstractSafetyModel, spec: str | np.ndarray | None) -> Fallback:
    """The fallback named ``spec`` in :data:`FALLBACKS` (None: ``"least-cost"``), or the
    abstract table ``spec``."""
    if spec is None:
        spec = "least-cost"
    if isinstance(spec, str):
        if spec not in FALLBACKS:
            raise ValueError(f"unknown fallback {spec!r}; choose from {', '.join(FALLBACKS)} "
                             "or pass an abstract policy table (H, S̄, A) / (S̄, A)")
        return FALLBACKS[spec](model)
    return FixedTable(model, spec)
