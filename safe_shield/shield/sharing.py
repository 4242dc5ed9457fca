"""One statistics store for N copies of one env (``docs/design.md §6.8``).

Every :class:`~safe_shield.shield.SafeWrapper` keeps what it learns from data in a
:class:`SharedStatistics`: the transition counts Ξ is built from (with the episode count), the
fresh start states (§3.5), the rewards seen, the reset seeds used, the mismatch monitor, and Ξ
and the start set, each cached until its data change. A wrapper built alone has a store of its
own; wrappers built with ``share=`` the same store (or one another) read and write one store,
so each copy certifies on the data of all.

Why that is sound: the copies step one after another in one process, so their transitions
form one stream in the order they are drawn, and the n-th transition of a pair (s, a) in it is
a fresh draw of P(·|s, a) whatever came before (each copy's env draws from its own random
stream; the store's reset seeds make a seed repeated by any copy count as a replay). The
time-uniform sets of §4 and the monitor's tests (§6.4) hold at every prefix of that stream at
once, so at every copy's reset.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any, Protocol

from .._state import fields
from ..confidence import ConfidenceSet
from ..counts import TransitionCounts
from ..errors import InvalidStateError, StateMismatchError
from ..monitor import MismatchMonitor
from ..starts import StartCounts, StartSet
from .persistence import (
    COPY_FIELDS,
    SHARED_FIELDS,
    CheckedState,
    load_shared_file,
    save_shared_file,
)

__all__ = ["Member", "SharedStatistics"]


class Member(Protocol):
    """What the store needs of a copy (a :class:`~safe_shield.shield.SafeWrapper`)."""

    def copy_state(self) -> dict[str, Any]:
        """The copy's own part of a saved state (statistics, RNG, fallback plan)."""

    def check_state(self, state: dict[str, Any]) -> CheckedState:
        """A full saved state checked for this copy (nothing taken)."""

    def take_state(self, saved: CheckedState) -> None:
        """Take the copy's own part of a checked state."""


class SharedStatistics:
    """What N copies of one env learn from data, in one store: pass it to each copy as
    ``SafeWrapper(env, model, share=shared)`` (or ``share=`` another copy), e.g.
    ``make_vec_env(env_id, n_envs, wrapper_class=SafeWrapper,
    wrapper_kwargs=dict(model=model, share=SharedStatistics()))``.

    Holds the transition :attr:`counts` (and the episode count) every copy's Ξ is built from,
    the rewards seen, the reset seeds used by any copy, and the mismatch :attr:`monitor`. All
    copies must be configured alike (the same :meth:`~safe_shield.SafeWrapper.fingerprint`
    and ``monitor`` argument) and run in one process (``DummyVecEnv``); a store cannot be
    pickled, so ``SubprocVecEnv`` refuses it when it starts its workers. :meth:`save` writes
    the whole share once (the common data and each copy's own state); :meth:`load` restores
    it into all copies.
    """

    def __init__(self) -> None:
        self._members: list[Member] = []
        self._fingerprint: dict[str, Any] | None = None
        self._monitor_argument: object = None
        self._pid = os.getpid()
        #: Whether the store is a lone wrapper's own (never passed by a caller).
        self._private = False
        self.counts: TransitionCounts | None = None
        self.starts: StartCounts | None = None
        self.monitor: MismatchMonitor | None = None
        self.rewards_seen: tuple[float, float] = (math.inf, -math.inf)
        self.reset_seeds: set[int] = set()
        self._xi: ConfidenceSet | None = None
        self._start_set: StartSet | None = None

    @classmethod
    def private(cls) -> SharedStatistics:
        """The store of a wrapper built without ``share=``: it may be pickled with it."""
        store = cls()
        store._private = True
        return store

    @property
    def members(self) -> tuple[Member, ...]:
        """The copies sharing this store, in the order they joined."""
        return tuple(self._members)

    @property
    def shared(self) -> bool:
        """Whether a caller made this store to share it (not a lone wrapper's own)."""
        return not self._private

    def join(self, member: Member, *, fingerprint: dict[str, Any], counts: TransitionCounts,
             starts: StartCounts, monitor_argument: object,
             make_monitor: Callable[[], MismatchMonitor | None]) -> None:
        """Add ``member`` (configured as ``fingerprint`` says, with ``monitor_argument``) as
        copy ``len(members)``. The first member brings the empty ``counts`` and ``starts`` and
        its monitor."""
        if os.getpid() != self._pid:
            raise RuntimeError(
                "this SharedStatistics was created in another process: copies that share one "
                "store must run in the process that created it (use DummyVecEnv, not "
                "SubprocVecEnv; docs/design.md §6.8)")
        if self._fingerprint is None:
            self._fingerprint = fingerprint
            self._monitor_argument = monitor_argument
            self.counts, self.starts, self.monitor = counts, starts, make_monitor()
        else:
            if fingerprint != self._fingerprint:
                differences = "; ".join(
                    f"{key}: {self._fingerprint.get(key)!r} in the share, {fingerprint.get(key)!r}"
                    f" in this copy" for key in dict.fromkeys([*self._fingerprint, *fingerprint])
                    if self._fingerprint.get(key) != fingerprint.get(key))
                raise StateMismatchError(f"a copy sharing statistics must be configured like "
                                         f"the others: {differences}")
            first = self._monitor_argument
            if not (monitor_argument is first or (isinstance(first, str | None)
                                                  and monitor_argument == first)):
                raise ValueError(f"a copy sharing statistics must pass the same `monitor` as "
                                 f"the others: {monitor_argument!r} here, {first!r} in the "
                                 "share (the copies share one monitor)")
        self._members.append(member)

    # -- the data -----------------------------------------------------------------------

    def confidence_set(self, build: Callable[[], ConfidenceSet]) -> ConfidenceSet:
        """Ξ, built by ``build`` once per change of the data (every copy builds the same)."""
        if self._xi is None:
            self._xi = build()
        return self._xi

    def start_set(self, build: Callable[[], StartSet]) -> StartSet:
        """The start set, built by ``build`` once per counted start."""
        if self._start_set is None:
            self._start_set = build()
        return self._start_set

    @property
    def built_start_set(self) -> StartSet | None:
        """The start set if it is built for the starts counted so far, else None."""
        return self._start_set

    def count_start(self, state: int) -> None:
        """Count the fresh start ``state`` of an episode whose plan is made."""
        assert self.starts is not None
        self.starts.update(state)
        self._start_set = None

    def changed(self) -> None:
        """The counts or rewards changed: Ξ must be rebuilt."""
        self._xi = None

    def record_reward(self, reward: float) -> None:
        """Widen the range of rewards seen by ``reward``."""
        low, high = self.rewards_seen
        self.rewards_seen = (min(low, reward), max(high, reward))

    def state_dict(self) -> dict[str, Any]:
        """The common part of a saved shield state (``SafeWrapper.state_dict``'s fields)."""
        assert self.counts is not None and self.starts is not None
        assert self._fingerprint is not None
        return {"fingerprint": self._fingerprint, "counts": self.counts.state_dict(),
                "starts": self.starts.state_dict(),
                "rewards_seen": list(self.rewards_seen),
                "reset_seeds": sorted(self.reset_seeds),
                "monitor": None if self.monitor is None else self.monitor.state_dict()}

    def take(self, saved: CheckedState) -> None:
        """Take the common part of a checked state."""
        self.counts, self.starts = saved.counts, saved.starts
        self.rewards_seen = saved.rewards_seen
        self._start_set = None
        self.reset_seeds.clear()
        self.reset_seeds.update(saved.reset_seeds)
        self.changed()

    # -- persistence --------------------------------------------------------------------

    def save(self, path: str | os.PathLike) -> None:
        """Write the share once, atomically: the common data and each copy's own state
        (statistics, RNG, fallback plan), at any step: an episode in progress goes on in its
        copy, and the loaded copies start with a reset, as ``SafeWrapper.save`` says."""
        if not self._members:
            raise RuntimeError("no SafeWrapper shares these statistics yet: nothing to save")
        save_shared_file(path, {**self.state_dict(),
                                "copies": [m.copy_state() for m in self._members]})

    def load(self, path: str | os.PathLike) -> None:
        """Restore a share written by :meth:`save` into all its copies (as many as saved, in
        the same order, configured alike); every copy's state is checked before any is
        taken, as ``SafeWrapper.load`` checks one (``docs/design.md §9.3``)."""
        load_shared_file(path, self.load_state_dict)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`save` wrote (as a dict); see :meth:`load`. A copy's own field
        is named under ``copies[i]``."""
        fields("", state, (*SHARED_FIELDS, "copies"))
        copies = state["copies"]
        if not isinstance(copies, list):
            raise InvalidStateError("copies", f"must be a list of the copies' states, got "
                                              f"{type(copies).__name__}")
        if len(copies) != len(self._members):
            raise StateMismatchError(
                f"the saved share holds {len(copies)} copies, this one {len(self._members)}: "
                "build as many copies, configured alike, before loading")
        common = {key: state[key] for key in SHARED_FIELDS}
        checked = []
        for i, (member, own) in enumerate(zip(self._members, copies, strict=True)):
            name = f"copies[{i}]"
            fields(name, own, COPY_FIELDS)
            try:
                checked.append(member.check_state({**common, **own}))
            except InvalidStateError as error:
                if error.field.partition(".")[0] in COPY_FIELDS:
                    raise error.within(name) from None
                raise
        self.take(checked[0])
        for member, saved in zip(self._members, checked, strict=True):
            member.take_state(saved)

    def __getstate__(self) -> dict[str, Any]:
        if self._private:
            return self.__dict__
        raise TypeError(
            "SharedStatistics cannot be sent to another process: every copy's certification "
            "reads the data of all copies, so the copies sharing it must run in one process. "
            "Use DummyVecEnv (make_vec_env's default, or shield_vec_env) instead of "
            "SubprocVecEnv; docs/design.md §6.8")
