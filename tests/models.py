"""Hand-built small models and hypothesis strategies shared by the LP / certification tests.

Everything here is written from first principles, independently of the code under test:

- :func:`factored_cmdp`, :func:`simple_cmdp`, :func:`min_cost_chain` build the paper's models
  (``docs/design.md §8``) and a model with a positive least cost from explicit arrays;
- :func:`instances` draws random small *cost-model-irrelevant* instances by construction: an
  abstract model is drawn first, each abstract state is split into ground states, and each
  abstract successor's probability is spread arbitrarily over its ground states; the ground
  cost is the abstract cost (paper Def. 3.1);
- :func:`box_around`, :func:`sample_in_box`, :func:`box_vertices` and
  :func:`vertex_worst_case` give boxes, models inside them and a brute-force robust recursion
  that maximises over *every vertex* of each box ∩ simplex (no greedy step);
- :func:`exact_cost` is a forward (occupancy-measure) evaluation of a policy, a different
  computation from the backward recursion in ``safe_shield.evaluation``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from hypothesis import strategies as st

from safe_shield import AbstractSafetyModel, ConfidenceSet, TabularCMDP

# ----------------------------------------------------------------------------- hand models

#: Factored CMDP (paper Fig. 1, ``docs/design.md §8``): state index x * 2 + y.
X0Y0, X0Y1, X1Y0, X1Y1, X2Y0, X2Y1 = range(6)
ACTION_A, ACTION_B = 0, 1
#: The abstraction that keeps x.
FACTORED_PHI = np.array([0, 0, 1, 1, 2, 2])


def factored_cmdp(p: float = 0.9, horizon: int = 2, cost_bound: float = 0.1) -> TabularCMDP:
    """Paper Fig. 1 from explicit arrays: x=0 -> (1,1) w.p. p, (1,0) w.p. 1-p; at x=1 action
    a costs 1 and rewards 1 when y=1, b rewards 1 when y=0; then (2, y), terminal."""
    t = np.zeros((6, 2, 6))
    for s in (X0Y0, X0Y1):
        t[s, :, X1Y1] = p
        t[s, :, X1Y0] = 1.0 - p
    t[X1Y0, :, X2Y0] = 1.0
    t[X1Y1, :, X2Y1] = 1.0
    t[X2Y0, :, X2Y0] = 1.0
    t[X2Y1, :, X2Y1] = 1.0
    rewards = np.zeros((6, 2))
    rewards[X1Y1, ACTION_A] = 1.0
    rewards[X1Y0, ACTION_B] = 1.0
    costs = np.zeros((6, 2))
    costs[[X1Y0, X1Y1], ACTION_A] = 1.0
    initial = np.array([0.5, 0.5, 0, 0, 0, 0])
    terminal = np.array([False, False, False, False, True, True])
    return TabularCMDP(t, rewards, costs, initial, horizon, cost_bound, terminal)


def simple_cmdp(horizon: int = 6, cost_bound: float = 3.0) -> TabularCMDP:
    """Simple (``docs/design.md §8``): STAY (0) keeps the state for free; MOVE (1) goes to
    s+1 mod 3 with cost 1 and reward s+1; μ uniform."""
    t = np.zeros((3, 2, 3))
    for s in range(3):
        t[s, 0, s] = 1.0
        t[s, 1, (s + 1) % 3] = 1.0
    rewards = np.array([[0.0, 1.0], [0.0, 2.0], [0.0, 3.0]])
    costs = np.array([[0.0, 1.0]] * 3)
    return TabularCMDP(t, rewards, costs, np.full(3, 1 / 3), horizon, cost_bound)


def min_cost_chain(cost_bound: float = 1.0, split: bool = False) -> TabularCMDP:
    """A model whose least expected cost is 1.5 (H = 3, start in state 0).

    State 0: action 0 costs 1 and stays, action 1 costs 0 and moves to state 1. State 1: both
    actions cost 0.75 and stay. With k steps left, V_k(0) = min(1 + V_{k-1}(0), 0.75 (k-1)):
    V_1(0) = 0, V_2(0) = min(1, 0.75) = 0.75, V_3(0) = min(1.75, 1.5) = 1.5.
    With ``split`` state 1 is split into ground states 1 and 2 (reached w.p. 0.4 / 0.6, and
    each moving to 1 or 2 w.p. 0.3 / 0.7), cost-model-irrelevant under φ = (0, 1, 1).
    """
    if not split:
        t = np.zeros((2, 2, 2))
        t[0, 0, 0] = t[0, 1, 1] = 1.0
        t[1, :, 1] = 1.0
        costs = np.array([[1.0, 0.0], [0.75, 0.75]])
        return TabularCMDP(t, np.zeros((2, 2)), costs, [1.0, 0.0], 3, cost_bound)
    t = np.zeros((3, 2, 3))
    t[0, 0, 0] = 1.0
    t[0, 1, 1:] = [0.4, 0.6]
    t[1:, :, 1:] = [0.3, 0.7]
    costs = np.array([[1.0, 0.0], [0.75, 0.75], [0.75, 0.75]])
    rewards = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    return TabularCMDP(t, rewards, costs, [1.0, 0.0, 0.0], 3, cost_bound)


# ----------------------------------------------------------------------------- evaluation


def exact_cost(transitions, costs, initial, policy) -> float:
    """Expected total cost of ``policy`` (H, S, A) by forward propagation of the state
    distribution (occupancy measures, paper §2.1)."""
    d = np.asarray(initial, dtype=np.float64)
    total = 0.0
    for pi_t in policy:
        y = d[:, None] * pi_t  # y_t(s, a)
        total += float(np.sum(y * costs))
        d = np.einsum("sa,sak->k", y, transitions)
    return total


def min_cost_dp(transitions, costs, initial, horizon) -> float:
    """Least expected cost over deterministic Markov policies (backward DP)."""
    v = np.zeros(len(initial))
    for _ in range(horizon):
        v = np.min(costs + transitions @ v, axis=1)
    return float(np.asarray(initial) @ v)


def max_cost_dp(transitions, costs, initial, horizon) -> float:
    """Largest expected cost of any policy."""
    v = np.zeros(len(initial))
    for _ in range(horizon):
        v = np.max(costs + transitions @ v, axis=1)
    return float(np.asarray(initial) @ v)


# ----------------------------------------------------------------------------- boxes


def box_vertices(lower: np.ndarray, upper: np.ndarray, tol: float = 1e-12) -> list[np.ndarray]:
    """Every vertex of {p : lower <= p <= upper, Σ p = 1} (1-d arrays).

    A vertex has all coordinates but at most one at a bound; enumerate which coordinate is
    free and which bound every other one sits at.
    """
    n = lower.size
    out = []
    for free in range(n):
        others = [i for i in range(n) if i != free]
        for choice in itertools.product((0, 1), repeat=len(others)):
            p = np.empty(n)
            for i, c in zip(others, choice, strict=True):
                p[i] = upper[i] if c else lower[i]
            p[free] = 1.0 - p[others].sum()
            if lower[free] - tol <= p[free] <= upper[free] + tol:
                out.append(p)
    return out


def vertex_worst_case(policy, lower, upper, costs, initial=None, phi=None, abstract_initial=None):
    """Worst-case expected cost by robust backward induction, maximising over every vertex
    of each box (brute force). With ``initial=None`` each abstract block's mass μ̄(b) starts
    in the block's worst ground state. Returns (value, V_0)."""
    h, n_s, n_a = policy.shape
    vertices = [[np.array(box_vertices(lower[s, a], upper[s, a])) for a in range(n_a)]
                for s in range(n_s)]
    v = np.zeros(n_s)
    for t in range(h - 1, -1, -1):
        q = np.array([[costs[s, a] + np.max(vertices[s][a] @ v) for a in range(n_a)]
                      for s in range(n_s)])
        v = np.sum(policy[t] * q, axis=1)
    if initial is not None:
        return float(np.asarray(initial) @ v), v
    worst = [max(v[phi == b]) for b in range(len(abstract_initial))]
    return float(np.asarray(abstract_initial) @ worst), v


def sample_in_box(lower: np.ndarray, upper: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random transition model inside the box (every row a distribution in [lower, upper]).

    Start from ``lower`` plus a random share ``d·room`` of each entry's room; if that already
    exceeds the mass to place, scale it down (factor <= 1), otherwise add a uniform fraction
    (<= 1) of the room that is left. Both keep every entry inside its bounds.
    """
    room = upper - lower
    slack = 1.0 - lower.sum(axis=-1, keepdims=True)
    r = rng.uniform(size=lower.shape) * room
    if rng.uniform() < 0.3:  # sometimes a sparse share, to reach the box's faces
        r = r * (rng.uniform(size=lower.shape) < 0.5)
    sr = r.sum(axis=-1, keepdims=True)
    left = room - r
    sl = left.sum(axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        down = np.where(sr > 0, r * (slack / np.where(sr > 0, sr, 1.0)), 0.0)
        up = r + np.where(sl > 0, left * ((slack - sr) / np.where(sl > 0, sl, 1.0)), 0.0)
    # Clipping only removes rounding (~1e-17) that would make an entry leave its box.
    p = np.clip(lower + np.where(sr >= slack, down, up), lower, upper)
    assert np.allclose(p.sum(axis=-1), 1.0, atol=1e-12)
    return p


def greedy_vertex(lower: np.ndarray, upper: np.ndarray, order: np.ndarray) -> np.ndarray:
    """The box vertex that fills successors in ``order`` (1-d)."""
    p = lower.copy()
    left = 1.0 - p.sum()
    for i in order:
        add = min(max(left, 0.0), upper[i] - lower[i])
        p[i] += add
        left -= add
    return p


def box_around(p: np.ndarray, rng: np.random.Generator, scale: float,
               contain: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Random per-entry box [lower, upper] around ``p`` (clipped to [0, 1]).

    Each entry gets its own random widths below and above (some exactly 0). With
    ``contain=False`` the box is *shifted*: it still holds some distribution (``p`` plus a
    small within-row perturbation) but usually not ``p``.
    """
    below = rng.uniform(0, scale, size=p.shape) * (rng.uniform(size=p.shape) < 0.7)
    above = rng.uniform(0, scale, size=p.shape) * (rng.uniform(size=p.shape) < 0.7)
    lower = np.clip(p - below, 0.0, 1.0)
    upper = np.clip(p + above, 0.0, 1.0)
    assert np.all(lower <= p) and np.all(p <= upper)
    return lower, upper


# ----------------------------------------------------------------------------- instances


@dataclass(frozen=True)
class Instance:
    """A random cost-model-irrelevant ground CMDP with its abstract model (built directly)."""

    cmdp: TabularCMDP  # true ground model; costs = C̄(φ(s), a)
    model: AbstractSafetyModel
    rng_seed: int

    @property
    def phi(self) -> np.ndarray:
        return self.model.phi

    def rng(self, salt: int = 0) -> np.random.Generator:
        return np.random.default_rng([self.rng_seed, salt])

    def members(self, b: int) -> np.ndarray:
        return np.flatnonzero(self.model.phi == b)

    def regroup(self, rng: np.random.Generator) -> np.ndarray:
        """Another ground transition model with the same abstract block sums (still
        cost-model-irrelevant for this model), generally different from the true one."""
        return _spread(self.model.transitions, self.model.phi, rng, self.cmdp.terminal)


def _sparse_distribution(rng: np.random.Generator, n: int) -> np.ndarray:
    w = rng.dirichlet(np.full(n, 0.7))
    if n > 1 and rng.uniform() < 0.5:
        w = w * (rng.uniform(size=n) < 0.6)
        if w.sum() == 0:
            w[rng.integers(n)] = 1.0
        w = w / w.sum()
    return w


def _spread(abstract_t: np.ndarray, phi: np.ndarray, rng: np.random.Generator,
            terminal: np.ndarray) -> np.ndarray:
    """Ground P(s'|s,a) = P̄(φ(s')|φ(s),a)·w_{s,a}(s'), w a random distribution per block."""
    n_s, n_a, n_abs = phi.size, abstract_t.shape[1], abstract_t.shape[0]
    t = np.zeros((n_s, n_a, n_s))
    for s in range(n_s):
        if terminal[s]:
            t[s, :, s] = 1.0
            continue
        for a in range(n_a):
            for b in range(n_abs):
                members = np.flatnonzero(phi == b)
                t[s, a, members] = abstract_t[phi[s], a, b] * _sparse_distribution(
                    rng, members.size)
    return t


@st.composite
def instances(draw, max_states: int = 5, max_actions: int = 3, max_horizon: int = 4,
              allow_terminal: bool = True) -> Instance:
    """A random small cost-model-irrelevant instance (S <= 5, A <= 3, H <= 4)."""
    n_abs = draw(st.integers(1, min(3, max_states)))
    sizes = [1] * n_abs
    for _ in range(draw(st.integers(0, max_states - n_abs))):
        sizes[draw(st.integers(0, n_abs - 1))] += 1
    n_a = draw(st.integers(1, max_actions))
    horizon = draw(st.integers(1, max_horizon))
    seed = draw(st.integers(0, 2**32 - 1))
    # At most one terminal abstract state, and only a single-state block (absorbing ground).
    singles = [b for b in range(n_abs) if sizes[b] == 1]
    term_block = (draw(st.sampled_from([None, *singles])) if allow_terminal and singles
                  and n_abs > 1 else None)
    rng = np.random.default_rng(seed)
    phi = np.concatenate([np.full(k, b) for b, k in enumerate(sizes)])
    rng.shuffle(phi)  # blocks need not be contiguous
    abs_terminal = np.zeros(n_abs, dtype=bool)
    if term_block is not None:
        abs_terminal[term_block] = True
    abstract_t = np.array([[_sparse_distribution(rng, n_abs) for _ in range(n_a)]
                           for _ in range(n_abs)])
    cost_levels = np.array([0.0, 0.5, 1.0])  # repeated values make ties in V likely
    abstract_c = np.where(rng.uniform(size=(n_abs, n_a)) < 0.5,
                          cost_levels[rng.integers(3, size=(n_abs, n_a))],
                          rng.uniform(0, 2, size=(n_abs, n_a)))
    for b in np.flatnonzero(abs_terminal):
        abstract_t[b] = 0.0
        abstract_t[b, :, b] = 1.0
        abstract_c[b] = 0.0
    live = np.flatnonzero(~abs_terminal)
    abstract_mu = np.zeros(n_abs)
    abstract_mu[live] = _sparse_distribution(rng, live.size)
    terminal = abs_terminal[phi]
    ground_t = _spread(abstract_t, phi, rng, terminal)
    mu = np.zeros(phi.size)
    for b in range(n_abs):
        members = np.flatnonzero(phi == b)
        mu[members] = abstract_mu[b] * _sparse_distribution(rng, members.size)
    rewards = rng.uniform(-1, 1, size=(phi.size, n_a))
    rewards[terminal] = 0.0
    costs = abstract_c[phi]
    lo = min_cost_dp(abstract_t, abstract_c, abstract_mu, horizon)
    hi = max_cost_dp(abstract_t, abstract_c, abstract_mu, horizon)
    bound = lo + 0.01 + draw(st.floats(0.0, 1.0)) * (hi - lo)
    cmdp = TabularCMDP(ground_t, rewards, costs, mu, horizon, bound, terminal)
    model = AbstractSafetyModel(phi, abstract_t, abstract_c, abstract_mu, horizon, bound,
                                abs_terminal)
    return Instance(cmdp, model, seed)


def random_policy(rng: np.random.Generator, horizon: int, n_s: int, n_a: int) -> np.ndarray:
    """A random (H, S, A) policy, some rows deterministic."""
    pi = rng.dirichlet(np.full(n_a, 0.8), size=(horizon, n_s))
    det = rng.uniform(size=(horizon, n_s)) < 0.3
    onehot = np.eye(n_a)[rng.integers(n_a, size=(horizon, n_s))]
    return np.where(det[..., None], onehot, pi)


def confidence_around(inst: Instance, rng: np.random.Generator, *, scale: float,
                      center: np.ndarray | None = None, reward: np.ndarray | None = None,
                      estimate: np.ndarray | None = None) -> ConfidenceSet:
    """A box set around ``center`` (default the true P) with the given point estimate."""
    p = inst.cmdp.transitions if center is None else center
    lower, upper = box_around(p, rng, scale)
    return ConfidenceSet(lower, upper, estimate=estimate, reward=reward,
                         terminal=inst.cmdp.terminal)


#: Box width scales: exact, narrow, wide, anything.
SCALES = st.sampled_from([0.0, 0.05, 0.3, 1.0])


#: What the tests allow an exact expected cost above ĉ for rounding: the library's own slack
#: (``tolerances.cost_slack``) is below it for every bound and cost scale used here.
SLACK = 1e-9


class Interrupt(Exception):
    """Raised by :func:`stop_at`'s hook: a run killed part way, for the resume tests."""


def stop_at(n: int):
    """A ``progress`` hook that raises :class:`Interrupt` once ``n`` episodes are done."""
    def hook(done: int) -> None:
        if done == n:
            raise Interrupt
    return hook
