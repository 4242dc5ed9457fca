"""What the monitor reports: the mismatch records, and the warning and error that carry them.

A record (:class:`ModelMismatch`, :class:`CostMismatch`, :class:`StartMismatch`) names what the
observations contradict, both distributions or costs, the counts and the statistic; it is
frozen plain data, so that a saved shield state keeps every detection (``to_dict`` /
:func:`saved_detections`). The statistics themselves are in docs/design.md §6.4.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import fields as dataclass_fields
from typing import Any, ClassVar

import numpy as np

from ..errors import InvalidModelError, InvalidStateError

__all__ = [
    "CONSEQUENCE",
    "REMEDY",
    "CostMismatch",
    "ModelMismatch",
    "ModelMismatchError",
    "ModelMismatchWarning",
    "StartMismatch",
    "refusal",
    "saved_detections",
]

#: What to do once the model is contradicted, for the messages.
REMEDY = ("correct the model where it is contradicted (P̄, C̄, μ̄ or `initial=`), e.g. rebuild "
          "it from the env's true table with AbstractSafetyModel.from_cmdp, and start a new "
          "shield with it; or construct the SafeWrapper with monitor=\"warn\" to go on "
          "without any guarantee")

#: What each mode does after a contradiction, for the warning.
CONSEQUENCE = {
    "stop": "the shield will refuse every further episode (monitor=\"stop\")",
    "warn": "with monitor=\"warn\" the shield goes on, but no guarantee holds",
    "robust": "with monitor=\"robust\" the shield goes on only with the robust least-cost "
              "fallback, if its worst case over the data's boxes for the contradicted rows is "
              "<= ĉ"}


class ModelMismatchWarning(UserWarning):
    """The shield's observations contradict the stated abstract model (P̄, C̄ or the start)."""


class ModelMismatchError(InvalidModelError):
    """The stated model is contradicted; ``mismatches`` lists what contradicts it
    (:class:`ModelMismatch`, :class:`CostMismatch`, :class:`StartMismatch`)."""

    def __init__(self, message: str, mismatches: tuple[Any, ...] = ()) -> None:
        super().__init__(message)
        self.mismatches = mismatches


def _table(values: np.ndarray, shown: np.ndarray, fmt: str) -> str:
    return "{" + ", ".join(f"{int(b)}: {values[b]:{fmt}}" for b in shown) + "}"


class _Persisted:
    """Plain-data round trip of a frozen mismatch record (numpy arrays, numbers, lists)."""

    kind: ClassVar[str]
    _arrays: ClassVar[tuple[str, ...]] = ()

    def to_dict(self) -> dict[str, Any]:
        """The record as plain data, ``kind`` included."""
        data: dict[str, Any] = {"kind": self.kind}
        for f in dataclass_fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            data[f.name] = list(value) if isinstance(value, tuple) else value
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Any:
        """The record :meth:`to_dict` wrote."""
        values = {}
        for f in dataclass_fields(cls):  # type: ignore[arg-type]
            value = data[f.name]
            if f.name in cls._arrays:
                value = np.array(value)
                value.setflags(write=False)
            elif isinstance(value, list):
                value = tuple(value)
            values[f.name] = value
        return cls(**values)

    def __str__(self) -> str:
        return self.message()  # type: ignore[attr-defined]


class _PairRecord(_Persisted):
    """A record about one abstract pair (s̄, a): its subclasses' fields ``abstract_state`` and
    ``action`` name it."""

    abstract_state: int
    action: int

    @property
    def pair(self) -> tuple[int, int]:
        """(s̄, a)."""
        return self.abstract_state, self.action

    @property
    def key(self) -> tuple[str, int, int]:
        """What was contradicted: (kind, s̄, a)."""
        return self.kind, self.abstract_state, self.action


@dataclass(frozen=True, eq=False)
class ModelMismatch(_PairRecord):
    """One abstract pair (s̄, a) whose observed successor blocks contradict P̄(·|s̄, a).

    ``counts`` (S̄,) are N(s̄, a, ·), ``observed`` their frequencies N/n, ``stated`` the row
    P̄(·|s̄, a). ``statistic`` is n·KL(observed ‖ stated) in nats and ``threshold`` the value
    it had to reach (docs/design.md §6.4); ``impossible`` lists observed blocks that P̄ gives
    probability 0 (then ``statistic`` = inf, ``threshold`` = 0).
    """

    kind: ClassVar[str] = "transition"
    _arrays: ClassVar[tuple[str, ...]] = ("counts", "observed", "stated")

    abstract_state: int
    action: int
    visits: int
    counts: np.ndarray
    observed: np.ndarray
    stated: np.ndarray
    statistic: float
    threshold: float
    significance: float
    impossible: tuple[int, ...] = ()

    def message(self) -> str:
        """A one-paragraph description naming the pair, both distributions and the counts."""
        shown = np.flatnonzero((self.stated > 0) | (self.counts > 0))
        head = (
            f"abstract model mismatch at abstract state {self.abstract_state}, action "
            f"{self.action}: after {self.visits} visits the successor blocks were observed "
            f"with frequencies {_table(self.observed, shown, '.4g')} (counts "
            f"{_table(self.counts, shown, 'd')}) but the model states P̄ = "
            f"{_table(self.stated, shown, '.4g')}"
        )
        if self.impossible:
            return (f"{head}; block(s) {list(self.impossible)} were observed but have stated "
                    "probability 0")
        return (f"{head}; n·KL = {self.statistic:.4g} >= threshold {self.threshold:.4g} "
                f"(false-alarm probability <= {self.significance:g} over the whole run)")


@dataclass(frozen=True, eq=False)
class CostMismatch(_PairRecord):
    """One abstract pair (s̄, a) whose reported costs contradict C̄(s̄, a).

    ``visits``, ``mean`` and ``largest`` summarise the costs the env reported there, ``stated``
    is C̄(s̄, a) and ``limit`` the largest per-step cost the model allows there (0 where
    C̄ = 0, else the monitor's ``max_cost``). ``offending`` is (ground state, cost) of the
    first cost above ``limit`` (then ``statistic`` = inf, ``threshold`` = 0), else None and
    ``statistic`` is the log of the averaged betting wealth, ``threshold`` log(M/significance).
    """

    kind: ClassVar[str] = "cost"

    abstract_state: int
    action: int
    visits: int
    mean: float
    largest: float
    stated: float
    limit: float
    statistic: float
    threshold: float
    significance: float
    offending: tuple[int, float] | None = None

    def message(self) -> str:
        """A one-paragraph description naming the pair, the stated and the reported costs."""
        head = f"cost model mismatch at abstract state {self.abstract_state}, action {self.action}"
        if self.offending is not None:
            state, cost = self.offending
            why = ("C̄ = 0, and a cost >= 0 with mean 0 is 0 every time" if self.limit == 0
                   else f"C̄ = {self.stated:.4g}, every per-step cost in [0, {self.limit:g}], "
                   "the shield's cost range")
            return (f"{head}: the env reported cost {cost:.6g} from ground state {int(state)}, "
                    f"but the model allows at most {self.limit:g} per step there ({why}); "
                    f"after {self.visits} visits the mean reported cost is {self.mean:.4g}")
        return (f"{head}: after {self.visits} visits the mean reported cost {self.mean:.4g} "
                f"exceeds the stated C̄ = {self.stated:.4g} (largest reported "
                f"{self.largest:.4g}); log betting wealth {self.statistic:.4g} >= threshold "
                f"{self.threshold:.4g} (false-alarm probability <= {self.significance:g} over "
                "the whole run)")


@dataclass(frozen=True, eq=False)
class StartMismatch(_Persisted):
    """Observed start states that contradict the stated start distribution.

    ``abstract_state`` None: the start blocks against μ̄ (``counts``, ``observed``,
    ``stated`` over S̄). An abstract state b: the ground starts inside b against ``initial``
    conditioned on b (arrays over S, zero outside b). ``statistic`` is log Λ_n, ``threshold``
    log(M/significance); ``impossible`` lists observed entries of stated probability 0 (then
    ``statistic`` = inf, ``threshold`` = 0).
    """

    kind: ClassVar[str] = "start"
    _arrays: ClassVar[tuple[str, ...]] = ("counts", "observed", "stated")

    abstract_state: int | None
    starts: int
    counts: np.ndarray
    observed: np.ndarray
    stated: np.ndarray
    statistic: float
    threshold: float
    significance: float
    impossible: tuple[int, ...] = ()

    @property
    def key(self) -> tuple[str, int]:
        """What was contradicted: ("start", -1) for μ̄, ("start", b) inside block b."""
        return self.kind, -1 if self.abstract_state is None else self.abstract_state

    def message(self) -> str:
        """A one-paragraph description naming both distributions and the counts."""
        shown = np.flatnonzero((self.stated > 0) | (self.counts > 0))
        observed = (f"with frequencies {_table(self.observed, shown, '.4g')} (counts "
                    f"{_table(self.counts, shown, 'd')})")
        if self.abstract_state is None:
            what = "abstract state(s)"
            head = (f"start distribution mismatch: after {self.starts} starts the start "
                    f"blocks (abstract states) were observed {observed} but the model states "
                    f"μ̄ = {_table(self.stated, shown, '.4g')}")
        else:
            what, b = "ground state(s)", self.abstract_state
            head = (f"start distribution mismatch inside abstract state {b}: after "
                    f"{self.starts} starts there the ground start states were observed "
                    f"{observed} but `initial` gives them {_table(self.stated, shown, '.4g')} "
                    f"(conditional on abstract state {b})")
        if self.impossible:
            return (f"{head}; {what} {list(self.impossible)} were observed but have stated "
                    "probability 0")
        return (f"{head}; log Λ = {self.statistic:.4g} >= threshold {self.threshold:.4g} "
                f"(false-alarm probability <= {self.significance:g} over the whole run)")


_RECORDS: dict[object, type[_Persisted]] = {
    kind.kind: kind for kind in (ModelMismatch, CostMismatch, StartMismatch)}


def saved_detections(value: object) -> dict[tuple, Any]:
    """The detections a monitor's state saved (a list of ``to_dict`` records), by key; else
    :class:`~safe_shield.errors.InvalidStateError` naming the entry."""
    if not isinstance(value, list):
        raise InvalidStateError("detections", f"must be a list, got {value!r}")
    detections = {}
    for i, data in enumerate(value):
        kind = _RECORDS.get(data.get("kind")) if isinstance(data, dict) else None
        if kind is None:
            raise InvalidStateError(f"detections[{i}]", f"is not a saved detection: {data!r}")
        try:
            record = kind.from_dict(data)
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidStateError(f"detections[{i}]", f"is malformed: {exc}") from None
        detections[record.key] = record
    return detections


def refusal(detections: dict[tuple, Any], flagged: set[tuple[int, int]],
            why: str | None = None) -> ModelMismatchError:
    """The error a reset raises once the model is contradicted: every detection, and every
    flagged transition pair whose record a saved state did not keep."""
    found = [str(m) for m in detections.values()]
    found += [f"abstract state {s}, action {a}: transitions flagged before the monitor's "
              "state was saved (details not saved)" for s, a in sorted(flagged)
              if ("transition", s, a) not in detections]
    return ModelMismatchError(
        "the shield refuses to start an episode: its monitor found the stated model "
        "contradicted by the env, so none of the shield's guarantees holds any more"
        + ("" if why is None else f" ({why})") + ":\n"
        + "".join(f"  - {line}\n" for line in found) + f"What to do: {REMEDY}.",
        tuple(detections.values()))
