"""What the shield reports: ``info["shield"]`` and the lifetime statistics.

:class:`EpisodeReport` is the one place ``info["shield"]`` is built: at ``reset`` the episode's
keys (``mode``, ``worst_case_cost``, ``caller_worst_case_cost``, ``cost_bound``,
``mixing_weight``), at every ``step`` also
``proposed``, ``executed``, ``overridden``, and on the last step ``episode`` (its steps,
overrides, cost and reward). :class:`ShieldStatistics` accumulates the same steps and episodes
over the wrapper's lifetime (``docs/design.md §6``). Both say when the model-mismatch monitor
has found the stated model wrong (``guarantee_void``, ``void_episodes``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .decision import EpisodeMode, EpisodePlan

__all__ = ["EpisodeReport", "ShieldStatistics", "StepReport"]


@dataclass(frozen=True, slots=True)
class StepReport:
    """One executed step: the proposal, the executed action and what the env returned."""

    proposed: int
    executed: int
    cost: float
    reward: float

    @property
    def overridden(self) -> bool:
        """Whether the shield executed another action than the proposed one."""
        return self.executed != self.proposed


@dataclass(slots=True)
class EpisodeReport:
    """The current episode: its :class:`~safe_shield.shield.EpisodePlan` and running totals."""

    plan: EpisodePlan
    cost_bound: float
    #: Begun with a reset seed already used (its transitions are not counted).
    replayed: bool = False
    steps: int = 0
    overrides: int = 0
    cost: float = 0.0
    reward: float = 0.0
    #: The monitor has found the stated model wrong: no guarantee holds for this episode
    #: (from the step that found it on; only ``monitor="warn"`` runs an episode after that).
    guarantee_void: bool = False

    def record(self, step: StepReport) -> None:
        """Add one executed step to the episode's totals."""
        self.steps += 1
        self.overrides += int(step.overridden)
        self.cost += step.cost
        self.reward += step.reward

    def info(self, step: StepReport | None = None, *, last: bool = False) -> dict[str, Any]:
        """``info["shield"]``: the episode's keys, ``step``'s if given, the summary if ``last``."""
        plan = self.plan
        shield: dict[str, Any] = {"mode": plan.mode, "worst_case_cost": plan.worst_case_cost,
                                  "caller_worst_case_cost": plan.caller_worst_case_cost,
                                  "cost_bound": self.cost_bound,
                                  "mixing_weight": plan.mixing_weight,
                                  "guarantee_void": self.guarantee_void}
        if step is not None:
            shield.update(proposed=step.proposed, executed=step.executed,
                          overridden=step.overridden)
        if last:
            shield["episode"] = {"steps": self.steps, "overrides": self.overrides,
                                 "cost": self.cost, "reward": self.reward}
        return shield


@dataclass
class ShieldStatistics:
    """Lifetime counters of a :class:`~safe_shield.shield.SafeWrapper`."""

    episodes: int = 0
    certified_episodes: int = 0
    mixed_episodes: int = 0
    fallback_episodes: int = 0
    masked_episodes: int = 0
    steps: int = 0
    overrides: int = 0
    cumulative_cost: float = 0.0
    cumulative_reward: float = 0.0
    #: Episodes begun after the monitor had found the stated model wrong, so run without a
    #: guarantee (only with ``monitor="warn"``; the default refuses them).
    void_episodes: int = 0
    #: Episodes begun by ``reset(seed=s)`` with a seed already used: the env replays its
    #: random stream, so their transitions are not fresh samples and are not counted.
    replayed_episodes: int = 0

    def record_step(self, step: StepReport) -> None:
        """Count one executed step."""
        self.steps += 1
        self.overrides += int(step.overridden)
        self.cumulative_cost += step.cost
        self.cumulative_reward += step.reward

    def record(self, report: EpisodeReport) -> None:
        """Count one finished episode by its mode."""
        self.episodes += 1
        mode = report.plan.mode
        self.certified_episodes += mode is EpisodeMode.CERTIFIED
        self.mixed_episodes += mode is EpisodeMode.MIXED
        self.fallback_episodes += mode is EpisodeMode.FALLBACK
        self.masked_episodes += mode is EpisodeMode.MASKED
        # Recorded before the episode's own check: void here means void since its reset.
        self.void_episodes += report.guarantee_void
        self.replayed_episodes += report.replayed
