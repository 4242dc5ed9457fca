"""A saved shield state: what it is valid for, its file, and the checks it passes before a
:class:`~.SafeWrapper` takes any of it.

The fingerprint names the configuration a state is valid for; the file is sealed data
(``safe_shield._io``; no pickle). A saved state is data someone else may have written
(docs/design.md §9.3): the fingerprint
must be this shield's, and every field is checked for its type, shape, dtype and range and
against the fields it must agree with. The optimistic fallback's plan is re-lifted and its
exact cost recomputed with the model (:meth:`~.fallback.Fallback.prepare_load`). The counts
are observations the shield believes: no check can tell a forged count from a real one.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import fields as dataclass_fields
from typing import Any

import numpy as np

from .._io import read_sealed_data, write_sealed_data
from .._state import checked, fields, integer, integer_array, real, rng_state
from .._state import counts as saved_counts
from ..abstraction import AbstractSafetyModel
from ..config import ConfidenceConfig
from ..counts import TransitionCounts
from ..errors import DamagedFileError, InvalidStateError, StateMismatchError
from ..factored import TransitionFactors
from ..monitor import MismatchMonitor
from ..starts import StartCounts
from .fallback import FALLBACKS, Fallback
from .report import ShieldStatistics

__all__ = ["COPY_FIELDS", "SHARED_FIELDS", "CheckedState", "checked_state", "fingerprint",
           "load_file", "load_shared_file", "save_file", "save_shared_file"]

#: The fields of a shield state (``SafeWrapper.state_dict``).
FIELDS = ("fingerprint", "counts", "starts", "statistics", "rng", "rewards_seen",
          "planned_fallback", "fallback_at_last_plan", "monitor", "reset_seeds")
#: Those a :class:`~.sharing.SharedStatistics` holds once for all its copies; the others are
#: each copy's own.
SHARED_FIELDS = ("fingerprint", "counts", "starts", "rewards_seen", "monitor", "reset_seeds")
COPY_FIELDS = tuple(name for name in FIELDS if name not in SHARED_FIELDS)
_COUNTERS = ("episodes", "certified_episodes", "mixed_episodes", "fallback_episodes",
             "masked_episodes", "steps", "overrides", "void_episodes", "replayed_episodes")
#: Statistics a state written before they existed may lack (read as 0).
_LATER = ("masked_episodes",)


#: Version 2: sealed, with the wrapper's fingerprint. Version 3: data only (JSON and .npy
#: arrays, no pickle); the optimistic plan stored as its abstract table. Version 4: the start
#: counts the learned start set is built from (docs/design.md §3.5); a version-3 file has
#: none, and inventing them would certify on starts never seen, so it is refused.
_SAVE_KIND, _SAVE_VERSION = "shield-state", 4
#: Version 2 was a pickle: refused unread (version 1, an unsealed pickle, has no header).
_PICKLED_VERSIONS = (2,)
_SAVE_REMEDY = "restore it from a copy, or delete it and start the shield afresh"
#: ``SharedStatistics.save``: the shared fields once, then ``copies``, each copy's own fields.
_SHARED_KIND, _SHARED_VERSION = "shared-statistics", 1
_PICKLED_REMEDY = ("if you wrote it yourself, load it with that earlier safe_shield and save "
                   "it again with this one; else delete it and start the shield afresh")


def fingerprint(model: AbstractSafetyModel, confidence: ConfidenceConfig, *, horizon: int,
                initial: np.ndarray | None, tighten: bool, method: str, fallback: Fallback,
                factors: TransitionFactors | None) -> dict[str, Any]:
    """What a saved state is valid for (``SafeWrapper.fingerprint``): the configuration, with
    SHA-256 digests of the arrays; the configured ``fallback`` by its name, else a digest of its
    table."""
    name = next((name for name, kind in FALLBACKS.items() if type(fallback) is kind), None)
    if name is None:
        name = f"table {_array_digest(getattr(fallback, 'table', None))}"
    return {"confidence": confidence.to_dict(), "cost_bound": float(model.cost_bound),
            "horizon": int(horizon), "states": int(model.n_states),
            "abstract_states": int(model.n_abstract), "actions": int(model.n_actions),
            "model": _array_digest(model.phi, model.transitions, model.costs,
                                   model.initial, model.terminal),
            "initial": None if initial is None else _array_digest(initial),
            "tighten": bool(tighten), "method": str(method),
            "fallback": name,
            "factors": None if factors is None else _array_digest(
                factors.values, np.array(factors.domains),
                np.array(factors.reads_action),
                *(np.array(p, dtype=np.int64) for p in factors.parents))}


def _array_digest(*arrays: np.ndarray | None) -> str:
    """SHA-256 of arrays' dtypes, shapes and bytes (None counts as a marker)."""
    hasher = hashlib.sha256()
    for array in arrays:
        if array is None:
            hasher.update(b"none;")
            continue
        array = np.ascontiguousarray(array)
        hasher.update(f"{array.dtype.str}{array.shape};".encode())
        hasher.update(array.tobytes())
    return hasher.hexdigest()


def save_file(path: str | os.PathLike, state: dict[str, Any]) -> None:
    """Write a shield ``state`` to ``path`` atomically, sealed with its format version and
    checksum."""
    write_sealed_data(path, state, kind=_SAVE_KIND, version=_SAVE_VERSION)


def load_file(path: str | os.PathLike, load: Callable[[dict[str, Any]], None]) -> None:
    """Read the state :func:`save_file` wrote and pass it to ``load``; a damaged file, or
    content that ``load`` refuses as an :class:`~safe_shield.errors.InvalidStateError`,
    raises :class:`~safe_shield.errors.DamagedFileError`."""
    _load(path, load, _SAVE_KIND, _SAVE_VERSION, _PICKLED_VERSIONS)


def save_shared_file(path: str | os.PathLike, state: dict[str, Any]) -> None:
    """Write a share's ``state`` (``SharedStatistics.save``) atomically, sealed."""
    write_sealed_data(path, state, kind=_SHARED_KIND, version=_SHARED_VERSION)


def load_shared_file(path: str | os.PathLike, load: Callable[[dict[str, Any]], None]) -> None:
    """Read what :func:`save_shared_file` wrote and pass it to ``load``, as
    :func:`load_file` does."""
    _load(path, load, _SHARED_KIND, _SHARED_VERSION, ())


def _load(path: str | os.PathLike, load: Callable[[dict[str, Any]], None], kind: str,
          version: int, pickled: tuple[int, ...]) -> None:
    state = read_sealed_data(path, kind=kind, version=version, remedy=_SAVE_REMEDY,
                             pickled=pickled, pickled_remedy=_PICKLED_REMEDY)
    try:
        load(state)
    except InvalidStateError as error:
        raise DamagedFileError(path, f"the seal is intact but the content is not a valid "
                                     f"shield state: {error}", _SAVE_REMEDY) from None


@dataclass(frozen=True, eq=False)
class CheckedState:
    """A saved shield state that passed every check: the values to take, and ``restore``,
    the call that restores the fallback's and the monitor's parts."""

    counts: TransitionCounts
    starts: StartCounts
    statistics: ShieldStatistics
    rng: dict[str, Any]
    rewards_seen: tuple[float, float]
    reset_seeds: set[int]
    restore: Callable[[], None]


def checked_state(state: object, *, fingerprint: dict[str, Any], n_states: int,
                  n_actions: int, bit_generator: np.random.BitGenerator, fallback: Fallback,
                  monitor: MismatchMonitor | None) -> CheckedState:
    """Check ``state`` for a shield with this ``fingerprint``, sizes, generator, fallback and
    monitor (nothing is changed: the caller takes the result once every field passed)."""
    if not isinstance(state, dict):
        raise InvalidStateError("state", f"must be a dict, got {type(state).__name__}")
    _check_fingerprint(fingerprint, state.get("fingerprint"))
    fields("", state, FIELDS)
    counts = saved_counts("counts", state["counts"], n_states, n_actions)
    starts = _starts(state["starts"], n_states, counts.episodes)
    statistics = _statistics(state["statistics"])
    rng = rng_state("rng", state["rng"], bit_generator)
    rewards_seen = _rewards_seen(state["rewards_seen"])
    reset_seeds = _reset_seeds(state["reset_seeds"])
    restore_fallback = fallback.prepare_load(state, counts.visits)
    # A shield without a monitor ignores a saved one; one with a monitor keeps its own
    # flags when the state has none (the monitor is no part of the fingerprint).
    restore_monitor = (None if monitor is None or state["monitor"] is None else
                       checked("monitor", monitor.prepare_load, state["monitor"],
                               counts.matrix))

    def restore() -> None:
        restore_fallback()
        if restore_monitor is not None:
            restore_monitor()
    return CheckedState(counts, starts, statistics, rng, rewards_seen, reset_seeds, restore)


def _check_fingerprint(fingerprint: dict[str, Any], saved: object) -> None:
    # Through JSON, as a file holds it: tuples become lists, floats stay exact.
    mine = json.loads(json.dumps(fingerprint))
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
    # A state saved before masking existed has no masked episodes: 0 is the truth there.
    names = [f.name for f in dataclass_fields(ShieldStatistics) if f.name not in _LATER]
    fields("statistics", value, names, optional=_LATER)
    value = {**dict.fromkeys(_LATER, 0), **value}  # type: ignore[dict-item]
    numbers: dict[str, Any] = {name: integer(f"statistics.{name}", value[name])
                               for name in _COUNTERS}  # then the two float sums
    numbers["cumulative_cost"] = real("statistics.cumulative_cost", value["cumulative_cost"],
                                      low=0.0)  # costs are >= 0
    numbers["cumulative_reward"] = real("statistics.cumulative_reward",
                                        value["cumulative_reward"])
    modes = sum(numbers[f"{m}_episodes"] for m in ("certified", "mixed", "fallback", "masked"))
    if modes != numbers["episodes"]:
        raise InvalidStateError("statistics", f"counts {modes} certified, mixed, fallback and "
                                f"masked episodes but {numbers['episodes']} episodes")
    if numbers["overrides"] > numbers["steps"]:
        raise InvalidStateError("statistics.overrides", f"= {numbers['overrides']} exceeds "
                                f"the {numbers['steps']} steps")
    if numbers["episodes"] > numbers["steps"]:  # every episode has a step
        raise InvalidStateError("statistics.episodes", f"= {numbers['episodes']} exceeds "
                                f"the {numbers['steps']} steps")
    return ShieldStatistics(**numbers)


def _starts(value: object, n_states: int, episodes: int) -> StartCounts:
    """The start counts (S,): non-negative integers, one per fresh start, so at least one
    for each finished episode the transition counts hold."""
    starts = StartCounts(n_states, integer_array("starts", value, (n_states,)))
    if starts.total < episodes:
        raise InvalidStateError("starts", f"count {starts.total} starts, fewer than the "
                                          f"{episodes} finished episodes of the counts")
    return starts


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
