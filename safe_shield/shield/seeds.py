"""The shield's seeds: its own random stream, and the reset seeds that replay the env's
(``docs/design.md §6.2``)."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from ..errors import ReplayWarning

__all__ = ["ResetSeeds", "wrapper_rng"]

#: Spawn key that separates the wrapper's random stream from an env's seeded with the same
#: number (gymnasium seeds ``np_random`` as ``default_rng(seed)`` does). With the env's stream,
#: the coupling's uniforms would be the env's transition uniforms one step later, so the
#: executed action would depend on the noise that chose the current state.
_RNG_SPAWN_KEY = (0x5AFE,)


def wrapper_rng(seed: int | None, copy: int = 0) -> np.random.Generator:
    """The wrapper's own generator, independent of an env or agent seeded with ``seed``, and
    of the generators of the other ``copy`` numbers (copies sharing statistics, given one
    ``seed``); copy 0 has a lone wrapper's stream."""
    if seed is None:
        return np.random.default_rng()
    key = _RNG_SPAWN_KEY if copy == 0 else (*_RNG_SPAWN_KEY, copy)
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


class ResetSeeds:
    """The seeds passed to reset so far, and whether the current episode replays the env's
    random stream (then its transitions are not counted).

    ``env.reset(seed=s)`` restarts the env's random stream: with a seed already used, the
    episode (and every unseeded one after it) replays transitions the shield has counted.
    Counting them again would shrink Ξ around repeated, not independent, outcomes: the
    confidence sets need fresh draws, and the monitor would call a correct model wrong. So
    those episodes run (certified on the counts so far) but are not counted until a fresh seed
    restarts the stream elsewhere.
    """

    def __init__(self, used: set[int] | None = None) -> None:
        #: Every seed passed to reset so far (saved with the shield's state), by this wrapper
        #: or any copy sharing its statistics (``used``, the share's set): a seed one copy
        #: used replays the same stream in another.
        self.used: set[int] = set() if used is None else used
        #: Whether the current episode replays a stream already counted.
        self.replaying = False
        self._warned = False

    def replays(self, seed: Any) -> bool:
        """Whether an episode reset with ``seed`` replays a counted stream: for None, as the
        current one does; else whether ``seed`` was used before (then warn, once). Records
        the seed; :attr:`replaying` is the caller's to set once the reset has succeeded."""
        if seed is None:
            return self.replaying
        try:
            key = int(seed)
        except (TypeError, ValueError):
            raise TypeError(f"reset(seed=) must be an int or None, got {seed!r}") from None
        seen = key in self.used
        self.used.add(key)
        if seen and not self._warned:
            self._warned = True
            warnings.warn(
                f"reset(seed={key}) repeats a seed: the env replays its random stream, so the "
                "shield does not count this episode's transitions (nor those of the unseeded "
                "episodes after it) as new samples; it learns again after a reset with a "
                "fresh seed or from an unseeded stream that was never replayed",
                ReplayWarning, stacklevel=3)
        return seen
