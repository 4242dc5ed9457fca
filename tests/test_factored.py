"""Factored confidence boxes: pooling by hand, coverage on many runs, the shield's use of them."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import safe_shield  # noqa: F401  (registers the envs)
from safe_shield import SafeWrapper
from safe_shield.bounds import kl_interval, mixture_level
from safe_shield.confidence import ConfidenceSet
from safe_shield.errors import InvalidModelError, StateMismatchError
from safe_shield.factored import TransitionFactors, factored_boxes, intersect

FACTORED = "AlwaysSafe/Factored-v0"
ROBOT = "AlwaysSafe/SlipperyRobot-v0"


def _env(env_id: str):
    env = gym.make(env_id)
    return env, env.unwrapped.structure, env.unwrapped.cmdp


def test_pairs_sharing_a_factors_parents_pool_their_samples() -> None:
    """Factored: x' reads x, y' reads (x, y), neither the action. From (0, 0): action a saw
    (1, 1) 10 times, action b saw (1, 1) 30 times and (1, 0) 10 times. So y' at the key
    (x, y) = (0, 0) has 40 of 50 samples at 1, and x' at x = 0 has 50 of 50 at 1 (the other
    start (0, 1) is unvisited but shares x = 0)."""
    env, structure, cmdp = _env(FACTORED)
    factors = structure.transition_factors()
    enc = structure.encode
    counts = np.zeros((6, 2, 6))
    counts[enc((0, 0)), 0, enc((1, 1))] = 10
    counts[enc((0, 0)), 1, enc((1, 1))] = 30
    counts[enc((0, 0)), 1, enc((1, 0))] = 10
    delta = 0.1
    lower, upper = factored_boxes(counts, factors, delta)
    entries = 3 * 3 + 6 * 2  # (keys × values) of x (keys x) and of y (keys (x, y))
    n = 50.0
    level_y1 = mixture_level(40, n, delta / entries)
    level_x1 = mixture_level(50, n, delta / entries)
    ly, uy = kl_interval(0.8, n, level_y1)
    lx, ux = kl_interval(1.0, n, level_x1)
    for start in (enc((0, 0)), enc((0, 1))):  # both starts share the x-key; only (0, 0) the y-key
        for a in (0, 1):
            assert lower[start, a, enc((1, 1))] == pytest.approx(
                lx * (ly if start == enc((0, 0)) else 0.0), rel=1e-12)
            assert upper[start, a, enc((1, 1))] == pytest.approx(
                ux * (uy if start == enc((0, 0)) else 1.0), rel=1e-12)
    # x' = 2 from x = 0 has 0 of 50 samples: its upper end is 1 − e^{−L/n}, tiny but > 0.
    level_x2 = mixture_level(0, n, delta / entries)
    assert upper[enc((0, 0)), 0, enc((2, 1))] == pytest.approx(
        -np.expm1(-level_x2 / n) * uy, rel=1e-9)
    # Unvisited keys (x = 1) give [0, 1] for every factor.
    assert (lower[enc((1, 0))] == 0).all() and (upper[enc((1, 0))] == 1).all()


def test_the_hull_covers_the_truth_on_many_runs() -> None:
    """SlipperyRobot: 150 samples at a time from every pair in turn, the truth checked after
    each batch up to 1500 samples; at δ = 0.2 the share of runs in which it ever leaves the
    hull stays below δ (the bound is time-uniform)."""
    env, structure, cmdp = _env(ROBOT)
    factors = structure.transition_factors()
    truth = cmdp.transitions
    n_s, n_a = cmdp.n_states, cmdp.n_actions
    pairs = np.array([(s, a) for s in range(n_s) for a in range(n_a)])
    cum = truth.cumsum(axis=-1)
    delta, runs, missed = 0.2, 100, 0
    rng = np.random.default_rng(7)
    for _ in range(runs):
        counts = np.zeros((n_s, n_a, n_s))
        for batch in range(10):
            chosen = pairs[(np.arange(150) + 150 * batch) % len(pairs)]
            u = rng.random(150)[:, None]
            nxt = (cum[chosen[:, 0], chosen[:, 1]] < u).sum(axis=-1)
            np.add.at(counts, (chosen[:, 0], chosen[:, 1], nxt), 1)
            lower, upper = factored_boxes(counts, factors, delta)
            if ((truth < lower - 1e-12) | (truth > upper + 1e-12)).any():
                missed += 1
                break
    assert missed / runs < delta


def test_a_pair_whose_intersection_is_empty_keeps_its_box() -> None:
    lower = np.array([[[0.2, 0.5]], [[0.0, 0.0]]])
    upper = np.array([[[0.5, 0.8]], [[1.0, 1.0]]])
    xi = ConfidenceSet(lower, upper)
    other_low = np.array([[[0.6, 0.0]], [[0.0, 0.0]]])  # pair 0: [0.6, 1] meets [0.2, 0.5] in ∅
    other_up = np.array([[[1.0, 0.4]], [[0.3, 1.0]]])
    met = intersect(xi, other_low, other_up)
    np.testing.assert_array_equal(met.lower[0], lower[0])
    np.testing.assert_array_equal(met.upper[0], upper[0])
    np.testing.assert_array_equal(met.upper[1], [[0.3, 1.0]])


def test_the_shield_certifies_with_the_factored_boxes() -> None:
    """On SlipperyRobot the flag's flip reads only the flag: every pair counts for it, so with
    the same data the factored Ξ is narrower in total than the per-pair one, still holds the
    true model, certifies π_A, and the shield's fingerprint names the factors."""
    env, structure, cmdp = _env(ROBOT)
    model = env.unwrapped.default_abstraction()
    with_f = SafeWrapper(env, model, factors=structure.transition_factors(), seed=0)
    without = SafeWrapper(gym.make(ROBOT), model, seed=0)
    for wrapper in (with_f, without):
        wrapper.reset(seed=3)
        for _ in range(300 * cmdp.horizon):
            _, _, terminated, truncated, _ = wrapper.step(0)
            if terminated or truncated:
                wrapper.reset()
    xi_f, xi = with_f.confidence_set(), without.confidence_set()
    assert (xi_f.upper - xi_f.lower).sum() < (xi.upper - xi.lower).sum()
    assert xi_f.contains(cmdp.transitions)
    fallback = with_f.fallback
    assert with_f.certify(fallback).certified
    assert with_f.fingerprint()["factors"] != without.fingerprint()["factors"]


def test_bad_factors_are_refused() -> None:
    env, structure, cmdp = _env(ROBOT)
    factors = structure.transition_factors()
    with pytest.raises(InvalidModelError, match="same factor values"):
        TransitionFactors(np.zeros((3, 1), dtype=int), (2,), ((0,),), (True,))
    with pytest.raises(InvalidModelError, match=r"value 2 in state 2 is outside its domain"):
        TransitionFactors(np.array([[0], [1], [2]]), (2,), ((0,),), (True,))
    with pytest.raises(InvalidModelError, match="unknown parents"):
        TransitionFactors(np.array([[0], [1]]), (2,), ((3,),), (True,))
    with pytest.raises(InvalidModelError, match="ground states"):
        SafeWrapper(gym.make(FACTORED), gym.make(FACTORED).unwrapped.default_abstraction(),
                    factors=factors)
    with pytest.raises(InvalidModelError, match="shape"):
        factored_boxes(np.zeros((6, 2, 6)), factors, 0.1)


def test_a_save_with_factors_is_refused_by_a_shield_without(tmp_path) -> None:
    env, structure, _ = _env(ROBOT)
    model = env.unwrapped.default_abstraction()
    with_f = SafeWrapper(env, model, factors=structure.transition_factors(), seed=0)
    with_f.save(tmp_path / "s.pkl")
    with pytest.raises(StateMismatchError, match="factors"):
        SafeWrapper(gym.make(ROBOT), model, seed=0).load(tmp_path / "s.pkl")
