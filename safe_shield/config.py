"""Configuration objects that travel through every layer: one home, one default each.

:class:`ConfidenceConfig` says how the confidence set Ξ is built from counts; the shield, the
learners, the experiment runner and the comparison all take one, so that a preset, δ or planned
number of episodes is written once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum
from typing import Any

__all__ = ["DEFAULT_CONFIDENCE", "ConfidenceConfig", "Preset"]


class Preset(str, Enum):
    """How wide the per-(s, a, s') boxes of Ξ are (``docs/design.md``, "Confidence sets").

    - ``PAPER``: the widths of the paper's experiments, ``sqrt(P̂(1−P̂)/n) + 1/n``; about one
      standard deviation, so the true model is often outside: **not** a valid confidence set.
    - ``BERNSTEIN``: empirical Bernstein, valid with probability 1 − δ over the planned run,
      but wide: a shield built on it rarely certifies a learned policy.
    - ``KL`` (the default): per-(s, a, s') binomial KL (Chernoff) intervals at a time-uniform
      level, valid with probability 1 − δ over the whole run, whatever its length; about three
      times narrower than ``BERNSTEIN`` on the same counts (:mod:`safe_shield.bounds`).
    """

    PAPER = "paper"
    BERNSTEIN = "bernstein"
    KL = "kl"

    def __str__(self) -> str:
        return self.value

    @classmethod
    def parse(cls, value: str | Preset) -> Preset:
        """The preset named ``value``; an unknown name raises with the choices."""
        try:
            return cls(value)
        except ValueError:
            choices = ", ".join(p.value for p in cls)
            raise ValueError(
                f"unknown confidence preset {value!r}; choose from {choices}"
            ) from None


def _check_range(name: str, value: tuple[float, float] | None) -> tuple[float, float] | None:
    if value is None:
        return None
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be a pair (min, max) of numbers, got {value!r}") from None
    if not (math.isfinite(low) and math.isfinite(high)) or low > high:
        raise ValueError(f"`{name}` must be a finite (min, max) with min <= max, got {value!r}")
    return (low, high)


@dataclass(frozen=True)
class ConfidenceConfig:
    """How Ξ is built: the preset, its failure probability δ over ``planned_episodes`` episodes,
    and the reward and cost ranges that scale the reward/cost widths (paper §5).

    ``reward_range`` / ``cost_range`` of ``None`` mean "derive": a learner takes the ranges of
    the CMDP it is told about, the shield the rewards it has observed and the model's costs.
    """

    preset: Preset = Preset.KL
    delta: float = 0.05
    planned_episodes: int = 100_000
    reward_range: tuple[float, float] | None = None
    cost_range: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "preset", Preset.parse(self.preset))
        delta = self.delta
        if isinstance(delta, bool) or not isinstance(delta, (int, float)) or not 0 < delta < 1:
            raise ValueError(f"`delta` must lie in (0, 1), got {delta!r}")
        episodes = self.planned_episodes
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ValueError(f"`planned_episodes` must be an integer >= 1, got {episodes!r}")
        object.__setattr__(self, "reward_range", _check_range("reward_range", self.reward_range))
        object.__setattr__(self, "cost_range", _check_range("cost_range", self.cost_range))

    def replace(self, **changes: Any) -> ConfidenceConfig:
        """A copy with ``changes`` applied (validated again)."""
        return replace(self, **changes)

    def to_dict(self) -> dict[str, object]:
        """Plain JSON-able fields (the preset by name)."""
        return {"preset": self.preset.value, "delta": self.delta,
                "planned_episodes": self.planned_episodes,
                "reward_range": None if self.reward_range is None else list(self.reward_range),
                "cost_range": None if self.cost_range is None else list(self.cost_range)}

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> ConfidenceConfig:
        """Inverse of :meth:`to_dict`."""
        ranges: dict[str, Any] = {
            k: None if data.get(k) is None else tuple(data[k])  # type: ignore[arg-type]
            for k in ("reward_range", "cost_range")}
        return cls(preset=data["preset"], delta=data["delta"],  # type: ignore[arg-type]
                   planned_episodes=data["planned_episodes"], **ranges)  # type: ignore[arg-type]


#: The one default, used wherever no configuration is given: valid KL boxes, δ = 0.05.
DEFAULT_CONFIDENCE = ConfidenceConfig()
