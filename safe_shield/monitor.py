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
iterated logarithm", Ann. Math. Statist. 41, 1970). The monitor tests the M pairs (s̄, a) with
s̄ non-terminal and k >= 2 at level α = significance / M each; a union bound over the M pairs
gives P(any false alarm, ever) <= significance. The flag rule in closed form:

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

What the monitor cannot see: a φ that is not cost-model-irrelevant for the true model while
the block probabilities averaged over the visited ground states still match P̄, and wrong
abstract costs C̄. Stated rows are renormalised to sum to exactly 1 (they are validated to
within PROBABILITY_ATOL), so that Λ_n is an exact martingale.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.special import gammaln

from ._state import fields, integer
from .abstraction import AbstractSafetyModel
from .confidence import count_entries
from .errors import InvalidModelError, InvalidStateError

__all__ = [
    "ON_MISMATCH",
    "MismatchMonitor",
    "ModelMismatch",
    "ModelMismatchError",
    "ModelMismatchWarning",
    "kl_statistic",
    "mixture_log_ratio",
]

#: Accepted values of ``MismatchMonitor(on_mismatch=...)``.
ON_MISMATCH = ("warn", "raise")

#: The Krichevsky–Trofimov prior weight of each block in the stated row's support.
_PRIOR = 0.5


class ModelMismatchWarning(UserWarning):
    """The shield's observed transitions contradict the stated abstract model P̄."""


class ModelMismatchError(InvalidModelError):
    """Raised in ``on_mismatch="raise"`` mode; ``mismatches`` lists the flagged pairs."""

    def __init__(self, message: str, mismatches: tuple[ModelMismatch, ...] = ()) -> None:
        super().__init__(message)
        self.mismatches = mismatches


@dataclass(frozen=True, eq=False)
class ModelMismatch:
    """One abstract pair (s̄, a) whose observed successor blocks contradict P̄(·|s̄, a).

    ``counts`` (S̄,) are N(s̄, a, ·), ``observed`` their frequencies N/n, ``stated`` the row
    P̄(·|s̄, a). ``statistic`` is n·KL(observed ‖ stated) in nats and ``threshold`` the value
    it had to reach (module docstring); ``impossible`` lists observed blocks that P̄ gives
    probability 0 (then ``statistic`` = inf, ``threshold`` = 0).
    """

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

    @property
    def pair(self) -> tuple[int, int]:
        """(s̄, a)."""
        return self.abstract_state, self.action

    def message(self) -> str:
        """A one-paragraph description naming the pair, both distributions and the counts."""
        shown = np.flatnonzero((self.stated > 0) | (self.counts > 0))

        def table(values: np.ndarray, fmt: str) -> str:
            return "{" + ", ".join(f"{int(b)}: {values[b]:{fmt}}" for b in shown) + "}"

        head = (
            f"abstract model mismatch at abstract state {self.abstract_state}, action "
            f"{self.action}: after {self.visits} visits the successor blocks were observed "
            f"with frequencies {table(self.observed, '.4g')} (counts {table(self.counts, 'd')}) "
            f"but the model states P̄ = {table(self.stated, '.4g')}"
        )
        if self.impossible:
            return (f"{head}; block(s) {list(self.impossible)} were observed but have stated "
                    "probability 0")
        return (f"{head}; n·KL = {self.statistic:.4g} >= threshold {self.threshold:.4g} "
                f"(false-alarm probability <= {self.significance:g} over the whole run)")

    def __str__(self) -> str:
        return self.message()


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


def _check_significance(value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"`significance` must be a number in (0, 1), got {value!r}")
    significance = float(value)
    if not 0.0 < significance < 1.0:  # also rejects nan
        raise ValueError(f"`significance` must lie in (0, 1), got {value!r}")
    return significance


class MismatchMonitor:
    """Flag abstract pairs (s̄, a) whose observed block frequencies contradict the model's P̄.

    Args:
        model: the stated :class:`~safe_shield.abstraction.AbstractSafetyModel`.
        significance: the probability, under a correct model, of any false alarm over the
            whole run however often :meth:`check` is called (module docstring).
        on_mismatch: ``"warn"`` issues one :class:`ModelMismatchWarning` per flagged pair, the
            first time it is flagged; ``"raise"`` raises :class:`ModelMismatchError` from every
            :meth:`check` that finds a mismatch (the model stays wrong, so a run should not go
            on silently after catching it).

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
                 on_mismatch: str = "warn") -> None:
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
        n_tested = int(self.tested.sum())
        #: log(M / significance): the bound on log Λ_n of each tested pair.
        self.log_threshold = (math.log(n_tested / self.significance) if n_tested
                              else math.inf)
        # Blocks sorted by φ, for the segment sums in block_counts().
        self._order = np.argsort(model.phi, kind="stable")
        self._starts = np.searchsorted(model.phi[self._order], np.arange(model.n_abstract))
        self._flagged: set[tuple[int, int]] = set()

    @property
    def n_tested(self) -> int:
        """M: the number of pairs sharing the significance (non-terminal, >= 2 blocks)."""
        return int(self.tested.sum())

    @property
    def flagged(self) -> frozenset[tuple[int, int]]:
        """Every pair (s̄, a) flagged so far; a rejection stands even if later data dilute it."""
        return frozenset(self._flagged)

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

    def check(self, counts: np.ndarray | sp.spmatrix) -> list[ModelMismatch]:
        """Test every visited non-terminal pair; return the flagged ones, ordered by (s̄, a).

        Warns for pairs flagged for the first time (``"warn"``) or raises
        :class:`ModelMismatchError` naming all of them (``"raise"``).
        """
        blocks = self.block_counts(counts)
        visits = blocks.sum(axis=-1)
        log_ratio = mixture_log_ratio(blocks, self._stated)
        impossible = np.isinf(log_ratio) & self._live & (visits > 0)
        rejected = self.tested & (visits > 0) & (log_ratio >= self.log_threshold)
        mismatches = [self._describe(int(s), int(a), blocks[s, a])
                      for s, a in np.argwhere(impossible | rejected)]
        new = [m for m in mismatches if m.pair not in self._flagged]
        self._flagged.update(m.pair for m in mismatches)
        if mismatches and self.on_mismatch == "raise":
            raise ModelMismatchError("\n".join(m.message() for m in mismatches),
                                     tuple(mismatches))
        for m in new:
            warnings.warn(m.message(), ModelMismatchWarning, stacklevel=2)
        return mismatches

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

    def state_dict(self) -> dict[str, Any]:
        """The pairs already flagged, so that a resumed run does not warn about them again."""
        return {"flagged": sorted(self._flagged)}

    def load_state_dict(self, state: dict[str, Any],
                        counts: np.ndarray | sp.spmatrix | None = None) -> None:
        """Restore what :meth:`state_dict` saved; every pair must be a non-terminal
        (abstract state, action) of this model and, given the ground ``counts``, one
        visited, and one with an observed block of stated probability 0 if it has no
        statistical test (what can have flagged it); else
        :class:`~safe_shield.errors.InvalidStateError` naming it. A tested pair's flag
        cannot be re-derived (its statistic may have crossed the threshold and fallen back)."""
        self.prepare_load(state, counts)()

    def prepare_load(self, state: dict[str, Any],
                     counts: np.ndarray | sp.spmatrix | None = None) -> Callable[[], None]:
        """Check ``state`` as :meth:`load_state_dict` does; return the call that restores
        it."""
        fields("", state, ("flagged",))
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

        def restore() -> None:
            self._flagged = flagged
        return restore
