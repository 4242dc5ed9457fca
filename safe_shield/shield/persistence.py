"""The checks a saved shield state passes before a :class:`~.SafeWrapper` takes any of it.

A saved state is data someone else may have written (docs/design.md §9.3): the fingerprint
must be this shield's, and every field is checked for its type, shape, dtype and range and
against the fields it must agree with. The optimistic fallback's plan is re-lifted and its
exact cost recomputed with the model (:meth:`~.fallback.Fallback.prepare_load`). The counts
are observations the shield believes: no check can tell a forged count from a real one.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import fields as dataclass_fields
from typing import TYPE_CHECKING

from .._state import checked, fields, integer, real, rng_state
from .._state import counts as saved_counts
from ..errors import InvalidStateError, StateMismatchError
from .report import ShieldStatistics

if TYPE_CHECKING:
    from .wrapper import SafeWrapper

__all__ = ["checked_state"]

#: The fields of a shield state (``SafeWrapper.state_dict``).
FIELDS = ("fingerprint", "counts", "statistics", "rng", "rewards_seen", "planned_fallback",
          "fallback_at_last_plan", "monitor", "reset_seeds")
_COUNTERS = ("episodes", "certified_episodes", "mixed_episodes", "fallback_episodes", "steps",
             "overrides", "void_episodes", "replayed_episodes")


def checked_state(shield: SafeWrapper, state: object) -> Callable[[], None]:
    """Check ``state`` for ``shield``; return the call that restores it (nothing is changed
    before every field passed)."""
    if not isinstance(state, dict):
        raise InvalidStateError("state", f"must be a dict, got {type(state).__name__}")
    _check_fingerprint(shield, state.get("fingerprint"))
    fields("", state, FIELDS)
    counts = saved_counts("counts", state["counts"], shield.counts.n_states,
                          shield.counts.n_actions)
    statistics = _statistics(state["statistics"])
    rng = rng_state("rng", state["rng"], shield.rng.bit_generator)
    rewards_seen = _rewards_seen(state["rewards_seen"])
    reset_seeds = _reset_seeds(state["reset_seeds"])
    restore_fallback = shield._fallback.prepare_load(state, counts.visits)
    # A shield without a monitor ignores a saved one; one with a monitor keeps its own
    # flags when the state has none (the monitor is no part of the fingerprint).
    restore_monitor = (None if shield.monitor is None or state["monitor"] is None else
                       checked("monitor", shield.monitor.prepare_load, state["monitor"],
                               counts.matrix))

    def restore() -> None:
        shield.counts, shield.statistics = counts, statistics
        shield.rng.bit_generator.state = rng
        shield._rewards_seen = rewards_seen
        shield._reset_seeds = reset_seeds
        restore_fallback()
        if restore_monitor is not None:
            restore_monitor()
    return restore


def _check_fingerprint(shield: SafeWrapper, saved: object) -> None:
    # Through JSON, as a file holds it: tuples become lists, floats stay exact.
    mine = json.loads(json.dumps(shield.fingerprint()))
    if saved == mine:
        return
    if not isinstance(saved, dict):
        raise StateMismatchError("the state has no fingerprint (not a SafeWrapper state of "
                                 "this version)")
    differences = "; ".join(
        f"{key}: saved {saved.get(key)!r}, this wrapper {mine.get(key)!r}"
        for key in dict.fromkeys([*mine, *saved]) if saved.get(key) != mine.get(key))
    raise StateMismatchError(f"the state belongs to a differently configured shield: "
                             f"{differences}")


def _statistics(value: object) -> ShieldStatistics:
    names = [f.name for f in dataclass_fields(ShieldStatistics)]
    fields("statistics", value, names)
    numbers = {name: integer(f"statistics.{name}", value[name]) for name in _COUNTERS}
    numbers["cumulative_cost"] = real("statistics.cumulative_cost", value["cumulative_cost"],
                                      low=0.0)  # costs are >= 0
    numbers["cumulative_reward"] = real("statistics.cumulative_reward",
                                        value["cumulative_reward"])
    modes = sum(numbers[f"{m}_episodes"] for m in ("certified", "mixed", "fallback"))
    if modes != numbers["episodes"]:
        raise InvalidStateError("statistics", f"counts {modes} certified, mixed and fallback "
                                f"episodes but {numbers['episodes']} episodes")
    if numbers["overrides"] > numbers["steps"]:
        raise InvalidStateError("statistics.overrides", f"= {numbers['overrides']} exceeds "
                                f"the {numbers['steps']} steps")
    if numbers["episodes"] > numbers["steps"]:  # every episode has a step
        raise InvalidStateError("statistics.episodes", f"= {numbers['episodes']} exceeds "
                                f"the {numbers['steps']} steps")
    return ShieldStatistics(**numbers)


def _reset_seeds(value: object) -> set[int]:
    """The reset seeds used so far: a list of distinct non-negative integers."""
    if not isinstance(value, list):
        raise InvalidStateError("reset_seeds", f"must be a list of seeds, got {value!r}")
    seeds = {integer(f"reset_seeds[{i}]", v) for i, v in enumerate(value)}
    if len(seeds) != len(value):
        raise InvalidStateError("reset_seeds", "lists a seed twice")
    return seeds


def _rewards_seen(value: object) -> tuple[float, float]:
    """(lowest, highest) reward seen: both finite with low <= high, or (inf, -inf) for none."""
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise InvalidStateError("rewards_seen", f"must be a pair (low, high), got {value!r}")
    low, high = (real("rewards_seen", v, finite=False) for v in value)
    if (low, high) == (math.inf, -math.inf):
        return low, high
    if not (math.isfinite(low) and math.isfinite(high) and low <= high):
        raise InvalidStateError("rewards_seen", f"must be finite with low <= high (or "
                                                f"[inf, -inf] for none), got {list(value)}")
    return low, high
