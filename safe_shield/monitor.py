"""Model-mismatch monitor: test the stated abstract model P̄ against the shield's own counts.

Every guarantee of the shield rests on the abstract model being right (paper Theorem 4.1):
a wrong P̄ voids them silently. :class:`MismatchMonitor` turns that silent failure into a
warning (or an error) as soon as the observed transitions contradict P̄, while a correct model
raises a false alarm with probability at most ``significance`` over the whole, unbounded run.

**What is observed.** From the ground counts n(s, a, s') the monitor forms, per abstract pair,
N(s̄, a, b) = Σ_{s ∈ φ⁻¹(s̄)} Σ_{s' ∈ φ⁻¹(b)} n(s, a, s'), with n(s̄, a) = Σ_b N(s̄, a, b).

**Why N(s̄, a, ·) is an i.i.d. sample of P̄(·|s̄, a) under a correct model.** If φ is
cost-model-irrelevant (paper Def. 3.1, docs/design.md §5) and P̄ is the true abstract model,
then whatever ground state s ∈ φ⁻¹(s̄) is current and whatever happened before, the next
state falls in block b with probability P̄(b|s̄, a). So the block outcomes of the successive
visits to (s̄, a) are distributed as reading a fixed stack of i.i.d. draws X_1, X_2, ... ~
P̄(·|s̄, a) from the top, one per visit, however the visits are chosen (the "stack of
samples" view of an adaptively explored Markov chain). Every event below is an event about
these stacks, one per pair.

**The test (a mixture likelihood ratio, time-uniform by Ville's inequality).** Let p be the
stated row P̄(·|s̄, a), restricted to its support of k blocks, and give the block frequencies
a Dirichlet(½, ..., ½) prior (the Krichevsky–Trofimov mixture). After n visits with block
counts N_b,

    Λ_n = [ Γ(k/2) / Γ(n + k/2) · Π_b Γ(N_b + ½) / Γ(½) ] / Π_b p_b^{N_b}

is the mixture's probability of the observed sequence over the stated model's. Under the
stated model Λ_n is a non-negative martingale with Λ_0 = 1 (a mixture of the likelihood-ratio
martingales Π_i q(X_i)/p(X_i)), so Ville's maximal inequality gives
P(∃ n ≥ 1: Λ_n ≥ 1/α) ≤ α for every α ∈ (0, 1) — uniformly over all n, so the monitor may be
checked after every episode, forever, at times chosen by the data (J. Ville, *Étude critique
de la notion de collectif*, 1939; H. Robbins, "Statistical methods related to the law of the
iterated logarithm", Ann. Math. Statist. 41, 1970). Each tested pair (s̄, a), s̄ non-terminal
with k >= 2, is one of the M tests below, each at level α = significance / M; a union bound
over the M tests gives P(any false alarm, ever) <= significance. The flag rule in closed form:

    log Λ_n >= log(M / significance)
    ⇔  n·KL(p̂_n ‖ p) >= log(M / significance) + R(N)

where p̂_n = N/n and R(N) = Σ_b N_b log(N_b/n) − log[Γ(k/2)/Γ(n + k/2) · Π_b Γ(N_b + ½)/Γ(½)]
>= 0 is the mixture's regret against the best single distribution, which grows like
((k−1)/2)·log n + O(1) (R. Krichevsky, V. Trofimov, "The performance of universal encoding",
IEEE Trans. Inf. Theory 27(2), 1981). So the threshold on KL(p̂_n ‖ p) is
ε_n = [log(M / significance) + R(N)] / n. :class:`ModelMismatch` reports
``statistic`` = n·KL(p̂_n ‖ p) and ``threshold`` = log(M / significance) + R(N).

(The method-of-types bound P(KL(p̂_n ‖ p) >= ε) <= C(n+k−1, k−1)·e^{−nε} <= (n+1)^{k−1}e^{−nε}
— at most that many types, each of probability <= e^{−n·KL} (T. Cover, J. Thomas, *Elements
of Information Theory*, 2nd ed., Thms 11.1.1 and 11.1.4) — made time-uniform by a union over
n with weights α/(n(n+1)) is also valid, but its threshold grows like (k+1)·log n instead of
((k−1)/2)·log n, so it needs two to three times as many visits to flag a model off by 0.1.)

A block with P̄(b|s̄, a) = 0 that was observed is certain evidence (probability 0 under the
stated model, so flagging it costs no false-alarm probability); it is reported with
``statistic`` = inf, ``threshold`` = 0 and the blocks in ``impossible``. Terminal abstract
states are skipped: their rows are self-loops by definition.

**The costs C̄.** ``costs[s, a]`` is an *expected* cost (docs/design.md §1), so the env may
report a random cost whose conditional mean, given the past, is C(s, a) = C̄(φ(s), a) (Def. 3.1)
and which lies in [0, ``max_cost``] (the shield's cost range, by default (0, max C̄)). Two
rules, fed by :meth:`MismatchMonitor.observe_step`:

- *at once*: a reported cost above the largest the model allows at the pair — ``max_cost``,
  or 0 where C̄ = 0 (a cost >= 0 with mean 0 is 0 surely) — is certain evidence; an excess of
  at most slack / H is rounding (it moves no expected cost by more than the cost slack);
- *the mean*, for live pairs with 0 < C̄ < ``max_cost``: one-sided, since a cost below C̄ only
  makes every guarantee conservative (costs enter the certificate and π_A's cost as upper
  bounds). For a bet λ in [0, 1/C̄], W_n(λ) = Π_i (1 + λ(X_i − C̄)) is a non-negative
  supermartingale whenever the costs X_i are >= 0 with conditional mean <= C̄ (no upper
  bound on X is needed); the monitor averages the bets λ_g = f_g / C̄ for the fractions f_g
  of :data:`COST_BETS` and flags when log of the average reaches log(M / significance), by
  Ville's inequality again (the betting martingales of R. Waudby-Smith, A. Ramdas,
  "Estimating means of bounded random variables by betting", JRSS B 86(1), 2024).
  :class:`CostMismatch` reports that log as ``statistic``.

**The start distribution.** μ̄ is a claim, and so is ``initial`` when the shield is given one.
The start states (:meth:`MismatchMonitor.observe_start`) are i.i.d. draws of the env's start
distribution, so their blocks are tested against μ̄ with the KT mixture above (one test,
when μ̄ allows >= 2 blocks), and, with ``initial``, the ground starts inside each block b are
tested against initial(·|b) = initial restricted to φ⁻¹(b), renormalised (one test per block
allowing >= 2 ground starts): the starts that fall in b are i.i.d. draws of initial(·|b),
by the same stack-of-samples argument. A start that the model gives probability 0 is certain
evidence. Starts must be random draws: a shield reset with one seed every time sees one start
over and over, which contradicts any μ̄ with two possible blocks (rightly: those starts are
not distributed as μ̄, and the guarantee is an expectation over μ̄).

**The false-alarm budget.** M counts every test: the transition pairs, the cost pairs and
the start tests (:attr:`MismatchMonitor.n_tests`); each gets significance / M, the union bound
over all M gives P(any false alarm over the whole run) <= significance. Certain evidence costs
nothing.

**After detection** (``on_mismatch``): the guarantee rests on the model, so a contradicted
model voids it. ``"stop"`` (the default) warns and makes :meth:`MismatchMonitor.guard` raise
:class:`ModelMismatchError` from then on (the shield calls it at every reset); ``"raise"``
also raises from the :meth:`MismatchMonitor.check` that finds it; ``"warn"`` only warns, once
per contradiction, and the run goes on without a guarantee. ``"robust"`` (opt-in) goes on
after P̄ contradictions only with :meth:`MismatchMonitor.robust_fallback`, the robust
least-cost abstract policy over confidence boxes for the contradicted rows (estimated from the
shield's own block counts; the other rows stay the model's), and only while its worst-case
cost is <= ĉ; otherwise, and after a C̄ or start contradiction, it stops as ``"stop"`` does.

What the monitor cannot see: a φ that is not cost-model-irrelevant for the true model while
the block probabilities (and mean costs) averaged over the visited ground states still match
the model, and costs below C̄. Stated rows are renormalised to sum to exactly 1 (they are
validated to within PROBABILITY_ATOL), so that Λ_n is an exact martingale.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import fields as dataclass_fields
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp
from scipy.special import gammaln, logsumexp

from ._state import fields, integer
from ._validation import as_array, check_distributions, normalised
from .abstraction import AbstractSafetyModel
from .confidence import TransitionCounts, count_entries
from .config import DEFAULT_CONFIDENCE, ConfidenceConfig
from .errors import InvalidModelError, InvalidStateError
from .tolerances import PROBABILITY_ATOL

__all__ = [
    "COST_BETS",
    "ON_MISMATCH",
    "CostMismatch",
    "MismatchMonitor",
    "ModelMismatch",
    "ModelMismatchError",
    "ModelMismatchWarning",
    "StartMismatch",
    "kl_statistic",
    "mixture_log_ratio",
    "robust_least_cost",
]

#: Accepted values of ``MismatchMonitor(on_mismatch=...)``; the first is the default.
ON_MISMATCH = ("stop", "warn", "raise", "robust")

#: The fractions f of the largest bet 1/C̄ that the cost test averages (module docstring):
#: halving steps, so that some bet is within a factor 2 of the growth-optimal one for a mean
#: excess down to about C̄/256 of the spread; a fraction < 1 keeps every factor >= 1 − f > 0.
COST_BETS = tuple(2.0 ** -g for g in range(1, 9))

#: The Krichevsky–Trofimov prior weight of each block in the stated row's support.
_PRIOR = 0.5

#: What to do once the model is contradicted, for the messages.
_REMEDY = ("correct the model where it is contradicted (P̄, C̄, μ̄ or `initial=`), e.g. rebuild "
           "it from the env's true table with AbstractSafetyModel.from_cmdp, and start a new "
           "shield with it; or construct the SafeWrapper with monitor=\"warn\" to go on "
           "without any guarantee")


#: What each mode does after a contradiction, for the warning.
_CONSEQUENCE = {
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
    it had to reach (module docstring); ``impossible`` lists observed blocks that P̄ gives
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


_RECORDS = {kind.kind: kind for kind in (ModelMismatch, CostMismatch, StartMismatch)}


def kl_statistic(counts: np.ndarray, stated: np.ndarray) -> np.ndarray:
    """n·KL(N/n ‖ p) in nats over the last axis (0 where n = 0; inf where N_b > 0 = p_b).

    ``counts`` N (..., K) and ``stated`` p (..., K) broadcast against each other.
    """
    n_b = np.asarray(counts, dtype=np.float64)
    p = np.asarray(stated, dtype=np.float64)
    n_b, p = np.broadcast_arrays(n_b, p)
    n = n_b.sum(axis=-1, keepdims=True)
    seen = n_b > 0
    log_p = np.log(np.where(p > 0, p, 1.0))
    terms = np.where(seen, n_b * (np.log(np.where(seen, n_b, 1.0))
                                  - np.log(np.maximum(n, 1.0)) - log_p), 0.0)
    impossible = np.any(seen & (p <= 0), axis=-1)
    return np.where(impossible, np.inf, terms.sum(axis=-1))


def mixture_log_ratio(counts: np.ndarray, stated: np.ndarray) -> np.ndarray:
    """log Λ_n of the module docstring over the last axis: the Dirichlet(½) mixture over p's
    support against the stated p; inf where a block with p_b = 0 was observed.

    ``counts`` N (..., K) and ``stated`` p (..., K) broadcast; rows of p should sum to 1.
    """
    n_b = np.asarray(counts, dtype=np.float64)
    p = np.asarray(stated, dtype=np.float64)
    n_b, p = np.broadcast_arrays(n_b, p)
    support = p > 0
    impossible = np.any((n_b > 0) & ~support, axis=-1)
    k = support.sum(axis=-1)
    n = np.where(support, n_b, 0.0).sum(axis=-1)
    half = np.where(support, _PRIOR, 1.0)  # off-support terms cancel to 0 below
    log_mixture = (np.where(support, gammaln(n_b + half) - gammaln(half), 0.0).sum(axis=-1)
                   - gammaln(n + _PRIOR * k) + gammaln(_PRIOR * np.maximum(k, 1)))
    log_stated = np.where(support & (n_b > 0),
                          n_b * np.log(np.where(support, p, 1.0)), 0.0).sum(axis=-1)
    return np.where(impossible, np.inf, log_mixture - log_stated)


def robust_least_cost(lower: np.ndarray, upper: np.ndarray, costs: np.ndarray,
                      horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """The least worst-case expected cost over (s, a)-rectangular boxes, by backward induction:
    V_H = 0, V_t(s) = min_a [C(s, a) + max{p·V_{t+1} : lower <= p <= upper, Σ p = 1}].

    ``lower``, ``upper`` (S, A, S) with Σ lower <= 1 <= Σ upper per row, ``costs`` (S, A).
    Returns the minimising deterministic policy (H, S, A) and V (H + 1, S). The inner maximum
    is the greedy fill: every successor gets its lower bound, and the mass left goes to the
    successors by decreasing V_{t+1}, each up to its upper bound. Min-over-actions of a
    max-over-box is the robust optimum for rectangular sets (a deterministic policy attains
    it, G. Iyengar, "Robust dynamic programming", Math. Oper. Res. 30(2), 2005).
    """
    n_s, n_a = costs.shape
    policy = np.zeros((horizon, n_s, n_a))
    values = np.zeros((horizon + 1, n_s))
    for t in range(horizon - 1, -1, -1):
        v = values[t + 1]
        order = np.argsort(-v, kind="stable")
        lo, room = lower[:, :, order], (upper - lower)[:, :, order]
        left = 1.0 - lo.sum(axis=-1, keepdims=True)
        give = np.clip(np.minimum(room, left - (np.cumsum(room, axis=-1) - room)), 0.0, None)
        q = costs + ((lo + give) * v[order]).sum(axis=-1)
        best = np.argmin(q, axis=-1)
        policy[t, np.arange(n_s), best] = 1.0
        values[t] = q[np.arange(n_s), best]
    return policy, values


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
            whole run however often :meth:`check` is called (module docstring), shared by
            all :attr:`n_tests` tests.
        on_mismatch: what a contradiction does (the module docstring's "After detection"):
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
        live = np.broadcast_to(~model.terminal[:, None], stated.shape[:2])
        #: (S̄, A): the pairs with a statistical test (non-terminal, >= 2 possible blocks).
        self.tested = live & ((stated > 0).sum(axis=-1) >= 2)
        self.tested.setflags(write=False)
        self._live = live
        # Blocks sorted by φ, for the segment sums in block_counts().
        self._order = np.argsort(model.phi, kind="stable")
        self._starts = np.searchsorted(model.phi[self._order], np.arange(model.n_abstract))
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
        if sp.issparse(counts):
            return self._sparse_block_counts(counts)
        n = self._validate(counts)
        # φ is onto, so every segment is non-empty and reduceat sums exactly its block.
        to_blocks = np.add.reduceat(n[:, :, self._order], self._starts, axis=2)
        return np.add.reduceat(to_blocks[self._order], self._starts, axis=0)

    def _sparse_block_counts(self, counts: sp.spmatrix) -> np.ndarray:
        """:meth:`block_counts` of an (S·A, S) sparse matrix, in its stored entries."""
        n_a = self.model.n_actions
        rows, cols, values = count_entries(counts, self.model.n_states, n_a)
        phi = self.model.phi
        out = np.zeros((self.model.n_abstract, n_a, self.model.n_abstract), dtype=np.int64)
        np.add.at(out, (phi[rows // n_a], rows % n_a, phi[cols]), values)
        return out

    def check(self, counts: np.ndarray | sp.spmatrix) -> list[Any]:
        """Test every claim on the ground transition ``counts`` and the starts and costs
        observed so far; return what contradicts the model now (transition pairs by (s̄, a),
        then cost pairs, then starts).

        A contradiction found for the first time warns (``"stop"``, ``"warn"``,
        ``"robust"``) and is kept in :attr:`detections`; ``"raise"`` raises
        :class:`ModelMismatchError` naming all.
        """
        mismatches = self._transition_mismatches(counts)
        mismatches += self._cost_mismatches() + self._start_mismatches()
        new = [m for m in mismatches if m.key not in self._detections]
        for m in new:
            self._detections[m.key] = m
        self._flagged.update(m.pair for m in mismatches if m.kind == "transition")
        if mismatches and self.on_mismatch == "raise":
            raise ModelMismatchError("\n".join(m.message() for m in mismatches)
                                     + f"\nWhat to do: {_REMEDY}.", tuple(mismatches))
        consequence = _CONSEQUENCE.get(self.on_mismatch, "")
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
            raise self._refusal()
        if any(m.kind != "transition" for m in self._detections.values()):
            raise self._refusal("the robust fallback needs C̄ and the start distribution to "
                                "hold, and one of them is contradicted")
        if counts is None:
            raise TypeError("guard() in \"robust\" mode needs the ground `counts`")
        policy, cost = self.robust_fallback(counts, confidence)
        bound = self.model.cost_bound
        if not cost <= bound + self.model.cost_slack:
            raise self._refusal(f"the robust least-cost fallback's worst case {cost:.6g} over "
                                "the confidence boxes of the contradicted rows exceeds "
                                f"ĉ = {bound:g}")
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

    def _refusal(self, why: str | None = None) -> ModelMismatchError:
        found = [str(m) for m in self._detections.values()]
        found += [f"abstract state {s}, action {a}: transitions flagged before the monitor's "
                  "state was saved (details not saved)" for s, a in sorted(self._flagged)
                  if ("transition", s, a) not in self._detections]
        return ModelMismatchError(
            "the shield refuses to start an episode: its monitor found the stated model "
            "contradicted by the env, so none of the shield's guarantees holds any more"
            + ("" if why is None else f" ({why})") + ":\n"
            + "".join(f"  - {line}\n" for line in found) + f"What to do: {_REMEDY}.",
            tuple(self._detections.values()))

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
        n_s, n_abs = self.model.n_states, self.model.n_abstract
        blocks = np.bincount(self.model.phi, weights=self._start_counts,
                             minlength=n_abs).astype(np.int64)
        found = []
        if blocks.sum():
            found += self._start_test(None, np.arange(n_abs), blocks, self._mu_bar,
                                      bool(self._blocks_tested), n_abs)
        if self.initial is not None:
            ends = np.append(self._starts[1:], n_s)
            for b in np.flatnonzero(blocks):
                if self._mu_bar[b] > 0:  # else already certain evidence against μ̄
                    members = self._order[self._starts[b]:ends[b]]
                    found += self._start_test(int(b), members, self._start_counts[members],
                                              self._within[members],
                                              bool(self._within_tested[b]), n_s)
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

    def _validate(self, counts: np.ndarray) -> np.ndarray:
        shape = (self.model.n_states, self.model.n_actions, self.model.n_states)
        arr = np.asarray(counts)
        if arr.shape != shape:
            raise InvalidModelError(f"`counts` must have shape {shape} (S, A, S), got {arr.shape}")
        if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer)
                                     or np.issubdtype(arr.dtype, np.floating)):
            raise InvalidModelError(f"`counts` must hold integer counts, got dtype {arr.dtype}")
        bad = arr < 0
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise InvalidModelError(f"`counts`{list(idx)} is negative: {arr[idx].item()!r}")
        if np.issubdtype(arr.dtype, np.floating):
            bad = ~np.isfinite(arr) | (arr != np.round(arr))
            if bad.any():
                idx = tuple(int(i) for i in np.argwhere(bad)[0])
                raise InvalidModelError(
                    f"`counts`{list(idx)} is not a whole number: {arr[idx].item()!r}"
                )
        return arr.astype(np.int64)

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
        detections = {}
        saved_detections = state.get("detections", [])
        if not isinstance(saved_detections, list):
            raise InvalidStateError("detections", f"must be a list, got {saved_detections!r}")
        for i, data in enumerate(saved_detections):
            kind = _RECORDS.get(data.get("kind")) if isinstance(data, dict) else None
            if kind is None:
                raise InvalidStateError(f"detections[{i}]", f"is not a saved detection: {data!r}")
            try:
                record = kind.from_dict(data)
            except (KeyError, TypeError, ValueError) as exc:
                raise InvalidStateError(f"detections[{i}]", f"is malformed: {exc}") from None
            detections[record.key] = record

        def restore() -> None:
            self._flagged, self._detections = flagged, detections
            for name, value in arrays.items():
                setattr(self, f"_{name}", value)
        return restore
