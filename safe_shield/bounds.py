"""Valid KL (Chernoff) confidence sets Ξ: per-(s, a, s') binomial intervals (docs/design.md §4).

The box of an entry is the set of means the data do not reject in Kullback–Leibler divergence,

    { q ∈ [0, 1] : n · kl(p̂, q) <= L },   kl(p, q) = p log(p/q) + (1 − p) log((1 − p)/(1 − q)),

computed by :func:`kl_interval`. Its half-width tends to ``sqrt(2 L p̂(1 − p̂)/n)`` against
the empirical-Bernstein ``2 sqrt(L p̂(1 − p̂)/n) + 14L/(3n)`` of the "bernstein" preset (at the
same L it lies inside that box on every (p̂, n) the tests check), and it adapts to p̂ near 0
or 1: p̂ = 0 gives [0, 1 − e^(−L/n)].

Why Ξ holds the true model w.p. >= 1 − δ over the whole run ("stack of samples")
--------------------------------------------------------------------------------
Draw, before the run, for every pair (s, a) an i.i.d. sequence X_1, X_2, ... ~ P(·|s, a) and
hand out X_i as the successor of the i-th visit of (s, a). This produces the run with exactly
its law, whatever the (history-dependent) policy, so after n visits the counts of (s, a) are
those of the first n draws of its sequence. For a successor s', the indicators 1{X_i = s'} are
i.i.d. Bernoulli(p), p = P(s'|s, a). If for every (s, a, s') and every n >= 1 the first n
indicators put p inside the box, Ξ holds P at every moment of the run, however the visits
fell. Rewards and costs are handled alike with the observations scaled into [0, 1] by their
ranges, r ↦ (r − r_min)/(r_max − r_min). δ is split evenly: δ/3 for the transitions (shared
by the S²A entries), δ/3 for the rewards and δ/3 for the costs (shared by the SA pairs each).
Two ways to choose the level, both stated per stream with failure probability δ':

``method="mixture"`` (default; valid for ever: no horizon, no planned number of episodes).
    For i.i.d. X_i ∈ [0, 1] of mean p and any q, Π_i (q/p)^X_i ((1 − q)/(1 − p))^(1 − X_i)
    is a nonnegative supermartingale (a martingale for Bernoulli X_i): the factor is convex
    in x, so its mean is at most that of a Bernoulli(p), which is 1 (the convexity step of
    Hoeffding 1963, Thm. 1). So is its mixture M_n over q ~ Beta(½, ½), and Ville's maximal
    inequality (Ville 1939) gives P(∃ n: M_n >= 1/δ') <= δ'. With k = Σ_{i<=n} X_i,
    M_n = J(k, n)/(p^k (1 − p)^(n − k)),
    J(k, n) = B(k + ½, n − k + ½)/B(½, ½) (the Krichevsky–Trofimov mixture), and
    p^k (1 − p)^(n−k) = exp(−n kl(p̂, p)) · p̂^k (1 − p̂)^(n−k), so M_n <= 1/δ' reads

        n · kl(p̂, p) <= L_n = log(1/δ') + log( p̂^k (1 − p̂)^(n − k) / J(k, n) )       (*)

    at every n at once (Robbins 1970's method of mixtures for confidence sequences). The
    second term is the mixture's regret, at most log(2 sqrt(n)) for integer k (Willems,
    Shtarkov & Tjalkens 1995), so L_n <= log(2 sqrt(n)/δ'). δ' = δ/(3 S² A) for transitions
    and δ/(3 S A) for rewards and costs: :func:`mixture_level`.

``method="union"`` (valid over ``planned_episodes`` K episodes of at most ``horizon`` H steps).
    Chernoff's bound in KL form (Hoeffding 1963, Thm. 1; Chernoff 1952): for [0, 1]-valued
    i.i.d. X_i of mean p, P(p̂_n >= q) <= exp(−n kl(q, p)) for q > p, and the same below p.
    kl(·, p) is monotone on either side of p, so P(n kl(p̂_n, p) > L) <= 2 e^(−L) at a fixed n.
    No count exceeds N = H·K, so a union over n ∈ {1, ..., N} and the S² A entries gives

        L_P = log(2 · S² · A · H · K / δ_P) = log(6 S² A H K / δ)                        (**)

    and, as only the optimistic end of a reward (upper) or cost (lower) interval is used, one
    tail per pair: L_R = L_C = log(S A H K / δ_R) = log(3 S A H K / δ): :func:`union_level`.

For the transitions the mixture level, at most log(2 sqrt(n)/δ'), is below the union level
log(2N/δ') at every count n <= N = H·K, so the mixture is the default. Both sets are the KL
confidence regions of KL-UCB (Garivier & Cappé 2011) and KL-UCRL (Filippi, Cappé & Garivier
2010), here with a level that holds over the whole run.

Optimism as in the other presets: reward = upper end of the reward interval, cost = lower end
of the cost interval; unvisited pairs get the box [0, 1], reward r_max and cost c_min.
"""

from __future__ import annotations

import math
from typing import NamedTuple, cast

import numpy as np
import numpy.typing as npt
from scipy.special import betaln, xlogy

from ._validation import as_array, check_nonnegative
from .errors import InvalidModelError

__all__ = [
    "METHODS",
    "KLBoxes",
    "SupportBoxes",
    "kl_bernoulli",
    "kl_boxes",
    "kl_interval",
    "kl_support_boxes",
    "mixture_level",
    "union_level",
]

#: Ways to choose the KL level (module docstring): time-uniform mixture, or union over counts.
METHODS = ("mixture", "union")

# Positive float64s compare like their bit patterns read as int64, so bisecting the integers
# finds an endpoint to one ulp at any scale (1e-300 as well as 0.9) in at most 63 halvings.
_ONE_BITS = np.float64(1.0).view(np.int64)
_MAX_HALVINGS = 64


def _first_bad(name: str, arr: np.ndarray, bad: np.ndarray, need: str) -> None:
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        where = list(idx) if idx else ""
        raise ValueError(f"`{name}`{where} = {float(arr[idx])!r} {need}")


def _as_probability(name: str, value: object) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    _first_bad(name, arr, ~((arr >= 0) & (arr <= 1)), "is not a probability in [0, 1]")
    return arr


def _kl(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """kl(p, q) without checks; 0 log 0 = 0 and kl(p, q) = ∞ when q ∈ {0, 1} differs from p.

    Each log ratio is log1p of a relative difference when the ratio is within a factor 1.5
    of 1 (full relative accuracy for p ≈ q and for tiny p, q) and a difference of logs
    otherwise (no underflow of p/q).
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        near = np.abs(p - q) < 0.5 * q
        log_head = np.where(near, np.log1p((p - q) / q), np.log(p) - np.log(q))
        near = np.abs(q - p) < 0.5 * (1.0 - q)
        log_tail = np.where(near, np.log1p((q - p) / (1.0 - q)), np.log1p(-p) - np.log1p(-q))
        head = np.where(p == 0, 0.0, p * log_head)
        tail = np.where(p == 1, 0.0, (1.0 - p) * log_tail)
    return np.maximum(head + tail, 0.0)


def kl_bernoulli(p: object, q: object) -> np.ndarray:
    """Kullback–Leibler divergence kl(p, q) between Bernoulli(p) and Bernoulli(q), elementwise.

    ``p`` and ``q`` broadcast; 0 log 0 = 0, and the divergence is ``inf`` where q ∈ {0, 1}
    differs from p. Entries outside [0, 1] raise ``ValueError`` naming the first one.
    """
    p_arr, q_arr = _as_probability("p", p), _as_probability("q", q)
    return _kl(*np.broadcast_arrays(p_arr, q_arr))[()]


def kl_interval(p_hat: object, n: object, level: object) -> tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)`` of ``{q ∈ [0, 1] : n · kl(p̂, q) <= level}``, elementwise.

    ``p_hat``, ``n`` (a count, may be fractional) and ``level`` broadcast to any shape. Each
    end is found by bisection over the float64 bit patterns, so it is the float next to the
    exact endpoint on the outside (up to rounding in kl): relative accuracy ~1e-16 at any
    scale. Closed forms: p̂ = 0 gives [0, 1 − e^(−level/n)], p̂ = 1 gives [e^(−level/n), 1]
    (kl(0, q) = −log(1 − q), kl(1, q) = −log q); n = 0 gives [0, 1]. The interval always
    contains p̂.
    """
    return _interval(p_hat, n, level)  # type: ignore[return-value]


def _kl_interior(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """:func:`_kl` for 1-D p in (0, 1), q in [0, 1]: the same formulas, the difference of logs
    computed only where a ratio is far from 1 (few entries once the search has narrowed)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        x = (p - q) / q
        head = np.log1p(x)
        far = np.abs(x) > 0.5
        if far.any():
            head[far] = np.log(p[far]) - np.log(q[far])
        y = (q - p) / (1.0 - q)
        tail = np.log1p(y)
        far = np.abs(y) > 0.5
        if far.any():
            tail[far] = np.log1p(-p[far]) - np.log1p(-q[far])
    return p * head + (1.0 - p) * tail


def _bisect_end(p: np.ndarray, per_sample: np.ndarray, upper: bool) -> np.ndarray:
    """One end of {q : kl(p, q) <= per_sample} for 1-D ``p`` in (0, 1), one ulp outside.

    The lower end lies in [0, p]: kl(p, 0) = ∞ is outside, p itself inside; the upper end in
    [p, 1] mirrors it. ``inside``/``outside`` bracket the end as float64 bit patterns.
    """
    p_bits = p.view(np.int64)
    inside = p_bits.copy()
    outside = np.full_like(p_bits, _ONE_BITS) if upper else np.zeros_like(p_bits)
    for _ in range(_MAX_HALVINGS):
        if not np.any(np.abs(outside - inside) > 1):
            break
        mid = inside + (outside - inside) // 2 if upper else outside + (inside - outside) // 2
        out = _kl_interior(p, mid.view(np.float64)) > per_sample
        outside = np.where(out, mid, outside)
        inside = np.where(out, inside, mid)
    return outside.view(np.float64)


def _interval(p_hat: object, n: object, level: object, *, lower: bool = True,
              upper: bool = True) -> tuple[np.ndarray | None, np.ndarray | None]:
    """:func:`kl_interval`, computing only the ends asked for (the other is ``None``)."""
    p = _as_probability("p_hat", p_hat) + 0.0  # -0.0 -> 0.0: its bit pattern is negative
    n_arr = np.asarray(n, dtype=np.float64)
    lev = np.asarray(level, dtype=np.float64)
    _first_bad("n", n_arr, ~(np.isfinite(n_arr) & (n_arr >= 0)), "must be a finite count >= 0")
    _first_bad("level", lev, ~(lev >= 0), "must be >= 0")
    p, n_arr, lev = np.broadcast_arrays(p, n_arr, lev)
    with np.errstate(divide="ignore", invalid="ignore"):
        per_sample = np.where(n_arr > 0, lev / n_arr, np.inf)  # level 0 with n = 0: [0, 1]
    # Only 0 < p̂ < 1 with a finite level per sample needs a search (counts are sparse).
    interior = (p > 0) & (p < 1) & np.isfinite(per_sample)
    p_in, thr_in = p[interior], per_sample[interior]
    ends: list[np.ndarray | None] = []
    for wanted, is_upper in ((lower, False), (upper, True)):
        if not wanted:
            ends.append(None)
            continue
        # The ends at p̂ ∈ {0, 1}: e^(−level/n) (lower, p̂ = 1) and 1 − e^(−level/n).
        end = (np.where(p == 0, -np.expm1(-per_sample), 1.0) if is_upper
               else np.where(p == 1, np.exp(-per_sample), 0.0))
        end[interior] = _bisect_end(p_in, thr_in, is_upper)
        ends.append(end[()])
    return ends[0], ends[1]


def mixture_level(successes: object, trials: object, delta: float) -> np.ndarray:
    """The time-uniform level L_n of eq. (*) in the module docstring, elementwise.

    ``successes`` k ∈ [0, n] (a count, or a sum of [0, 1]-valued observations) out of
    ``trials`` n; ``delta`` the failure probability δ' of this one stream over all n.
    ``log(1/δ') <= L_n <= log(2 sqrt(n)/δ')`` (the upper bound for integer k).
    """
    if not 0 < delta < 1:
        raise ValueError(f"`delta` must lie in (0, 1), got {delta!r}")
    k = np.asarray(successes, dtype=np.float64)
    n = np.asarray(trials, dtype=np.float64)
    _first_bad("trials", n, ~(np.isfinite(n) & (n >= 0)), "must be a finite count >= 0")
    k, n = np.broadcast_arrays(k, n)
    _first_bad("successes", k, ~((k >= 0) & (k <= n)), "must lie in [0, trials]")
    rest = n - k
    with np.errstate(divide="ignore", invalid="ignore"):
        n_safe = np.where(n > 0, n, 1.0)
        log_ml = xlogy(k, k / n_safe) + xlogy(rest, rest / n_safe)
    log_mixture = betaln(k + 0.5, rest + 0.5) - betaln(0.5, 0.5)
    regret = np.maximum(log_ml - log_mixture, 0.0)  # >= 0 exactly; max() absorbs rounding
    return (math.log(1.0 / delta) + regret)[()]


def union_level(delta: float, max_count: int, *, tails: int = 2) -> float:
    """The level ``log(tails · max_count / δ')`` of eq. (**): one stream, every n <= max_count.

    ``tails=2`` for a two-sided interval (transitions), 1 when only one end is used.
    """
    if not 0 < delta < 1:
        raise ValueError(f"`delta` must lie in (0, 1), got {delta!r}")
    if isinstance(max_count, bool) or not isinstance(max_count, (int, np.integer)) \
            or max_count < 1:
        raise ValueError(f"`max_count` must be an integer >= 1, got {max_count!r}")
    if tails not in (1, 2):
        raise ValueError(f"`tails` must be 1 or 2, got {tails!r}")
    return math.log(tails * int(max_count) / delta)


class KLBoxes(NamedTuple):
    """What :class:`~safe_shield.confidence.ConfidenceSet` needs, plus the levels used.

    ``lower``, ``upper``, ``estimate`` (S, A, S); optimistic ``reward``, ``cost`` (S, A);
    ``level_p`` (S, A, S), ``level_r``, ``level_c`` (S, A): the L of each interval (with
    the same leading batch axes as the counts).
    """

    lower: np.ndarray
    upper: np.ndarray
    estimate: np.ndarray
    reward: np.ndarray
    cost: np.ndarray
    level_p: np.ndarray
    level_r: np.ndarray
    level_c: np.ndarray


def _check_range(name: str, value: tuple[float, float]) -> tuple[float, float]:
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError):
        raise InvalidModelError(f"`{name}` must be a pair (min, max), got {value!r}") from None
    if not (math.isfinite(low) and math.isfinite(high)) or low > high:
        raise InvalidModelError(f"`{name}` must be a finite (min, max), got {value!r}")
    return low, high


def _scaled_sum(name: str, total: np.ndarray, n: np.ndarray,
                value_range: tuple[float, float]) -> np.ndarray:
    """Σ (x − min)/(max − min) over the n observations, clipped to [0, n] against rounding."""
    low, high = value_range
    if high == low:
        return np.zeros_like(total)
    scaled = (total - n * low) / (high - low)
    slack = 1e-9 * np.maximum(n, 1.0)  # relative rounding of a running sum, not a tolerance
    bad = (scaled < -slack) | (scaled > n + slack)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidModelError(
            f"`{name}`{list(idx)} = {float(total[idx])!r} over {int(n[idx])} visits is not a "
            f"sum of values in {value_range}"
        )
    return np.clip(scaled, 0.0, n)


def kl_boxes(
    counts: object,
    reward_sum: object,
    cost_sum: object,
    *,
    delta: float,
    horizon: int | None = None,
    planned_episodes: int | None = None,
    reward_range: tuple[float, float] = (0.0, 1.0),
    cost_range: tuple[float, float] = (0.0, 1.0),
    method: str = "mixture",
) -> KLBoxes:
    """KL boxes, estimate and optimistic reward and cost from raw counts (module docstring).

    ``counts`` (S, A, S) visit counts n(s, a, s'); ``reward_sum``, ``cost_sum`` (S, A) sums of
    the observed values, which must lie in ``reward_range`` / ``cost_range``. With probability
    >= 1 − ``delta`` the true transitions lie in the boxes, the true mean reward is <= the
    reward and the true mean cost >= the cost, at every moment of the run (``"mixture"``), or
    of the first ``planned_episodes`` episodes of at most ``horizon`` steps (``"union"``,
    which needs both). Leading batch axes, counts (..., S, A, S) and sums (..., S, A), give
    a stack of independent sets in one call.
    """
    if method not in METHODS:
        raise ValueError(f"unknown KL level method {method!r}; choose from {METHODS}")
    if isinstance(delta, bool) or not isinstance(delta, (int, float)) or not 0 < delta < 1:
        raise InvalidModelError(f"`delta` must lie in (0, 1), got {delta!r}")
    cnt = np.asarray(counts)
    if cnt.ndim < 3 or cnt.shape[-3] != cnt.shape[-1]:
        raise InvalidModelError(f"`counts` must have shape (..., S, A, S), got {cnt.shape}")
    n_a, n_s = cnt.shape[-2:]
    cnt = as_array("counts", cnt, cnt.shape)
    check_nonnegative("counts", cnt)
    _first_bad("counts", cnt, cnt != np.round(cnt), "is not a whole count")
    r_sum = as_array("reward_sum", reward_sum, cnt.shape[:-1])
    c_sum = as_array("cost_sum", cost_sum, cnt.shape[:-1])
    r_range = _check_range("reward_range", reward_range)
    c_range = _check_range("cost_range", cost_range)

    n = cnt.sum(axis=-1)  # (..., S, A)
    visited = n > 0
    n_safe = np.where(visited, n, 1.0)
    r_k = _scaled_sum("reward_sum", r_sum, n, r_range)
    c_k = _scaled_sum("cost_sum", c_sum, n, c_range)
    part = delta / 3.0  # δ/3 each for transitions, rewards, costs
    if method == "mixture":
        level_p = mixture_level(cnt, n[..., None], part / (n_s * n_s * n_a))
        level_r = mixture_level(r_k, n, part / (n_s * n_a))
        level_c = mixture_level(c_k, n, part / (n_s * n_a))
    else:
        if horizon is None or planned_episodes is None:
            raise InvalidModelError("method 'union' needs `horizon=` and `planned_episodes=`")
        for name, value in (("horizon", horizon), ("planned_episodes", planned_episodes)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise InvalidModelError(f"`{name}` must be an integer >= 1, got {value!r}")
        most = int(horizon) * int(planned_episodes)  # no count exceeds H·K
        level_p = np.full(cnt.shape, union_level(part / (n_s * n_s * n_a), most))
        level_r = np.full(n.shape, union_level(part / (n_s * n_a), most, tails=1))
        level_c = level_r.copy()

    p_hat = np.where(visited[..., None], cnt / n_safe[..., None], 1.0 / n_s)
    lower, upper = kl_interval(p_hat, n[..., None], level_p)
    lower = np.where(visited[..., None], lower, 0.0)
    upper = np.where(visited[..., None], upper, 1.0)
    reward, cost = _optimistic(r_k, c_k, n, level_r, level_c, r_range, c_range)
    return KLBoxes(lower, upper, p_hat, reward, cost, level_p, level_r, level_c)


def _optimistic(r_k: np.ndarray, c_k: np.ndarray, n: np.ndarray, level_r: np.ndarray,
                level_c: np.ndarray, r_range: tuple[float, float],
                c_range: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The optimistic reward (upper end) and cost (lower end) of each pair; r_max and c_min
    where unvisited."""
    visited = n > 0
    n_safe = np.where(visited, n, 1.0)
    _, r_up = _interval(r_k / n_safe, n, level_r, lower=False)
    c_low, _ = _interval(c_k / n_safe, n, level_c, upper=False)
    # Only the ends asked for are None: r_up and c_low are arrays.
    r_up, c_low = cast(np.ndarray, r_up), cast(np.ndarray, c_low)
    reward = np.where(visited, r_range[0] + (r_range[1] - r_range[0]) * r_up, r_range[1])
    cost = np.where(visited, c_range[0] + (c_range[1] - c_range[0]) * c_low, c_range[0])
    return np.minimum(reward, r_range[1]), np.maximum(cost, c_range[0])


class SupportBoxes(NamedTuple):
    """KL boxes by support (:func:`kl_support_boxes`): ``entry_lower``, ``entry_upper`` (E,)
    of the observed entries, ``rest_upper`` (S·A,) the shared upper bound of a pair's
    unobserved successors (their lower bound is 0), optimistic ``reward``, ``cost`` (S, A)."""

    entry_lower: np.ndarray
    entry_upper: np.ndarray
    rest_upper: np.ndarray
    reward: np.ndarray
    cost: np.ndarray


def kl_support_boxes(visits: npt.ArrayLike, entry_row: np.ndarray, entry_count: np.ndarray,
                     reward_sum: object, cost_sum: object, *, n_states: int, delta: float,
                     reward_range: tuple[float, float] = (0.0, 1.0),
                     cost_range: tuple[float, float] = (0.0, 1.0)) -> SupportBoxes:
    """:func:`kl_boxes` (level ``"mixture"``) from the observed entries only.

    ``visits`` (S, A) n(s, a); ``entry_row`` (E,) the row s·A + a and ``entry_count`` (E,)
    the count k >= 1 of each observed (s, a, s'). An unobserved successor of a visited pair
    has k = 0, so its interval [0, 1 − e^(−L/n)] is the same for all of them: it is computed
    once per pair. The same numbers as :func:`kl_boxes` on the dense counts.
    """
    if isinstance(delta, bool) or not isinstance(delta, (int, float)) or not 0 < delta < 1:
        raise InvalidModelError(f"`delta` must lie in (0, 1), got {delta!r}")
    n = as_array("visits", visits, np.shape(visits))
    n_a = n.shape[-1]
    r_sum = as_array("reward_sum", reward_sum, n.shape)
    c_sum = as_array("cost_sum", cost_sum, n.shape)
    r_range = _check_range("reward_range", reward_range)
    c_range = _check_range("cost_range", cost_range)
    r_k = _scaled_sum("reward_sum", r_sum, n, r_range)
    c_k = _scaled_sum("cost_sum", c_sum, n, c_range)
    part = delta / 3.0  # δ/3 each for transitions, rewards, costs
    delta_p = part / (n_states * n_states * n_a)
    flat_n = n.ravel()
    n_entry = flat_n[np.asarray(entry_row, dtype=np.int64)]
    k = np.asarray(entry_count, dtype=np.float64)
    lower, upper = kl_interval(k / n_entry, n_entry, mixture_level(k, n_entry, delta_p))
    visited = flat_n > 0
    n_safe = np.where(visited, flat_n, 1.0)
    _, rest_upper = kl_interval(np.zeros_like(n_safe), n_safe,
                                mixture_level(np.zeros_like(n_safe), n_safe, delta_p))
    reward, cost = _optimistic(r_k, c_k, n, mixture_level(r_k, n, part / (n_states * n_a)),
                               mixture_level(c_k, n, part / (n_states * n_a)), r_range, c_range)
    return SupportBoxes(lower, upper, np.where(visited, rest_upper, 1.0), reward, cost)
