"""Exact policy evaluation (``docs/design.md §1``): hand-solved CMDPs, policy validation and an
independent forward computation of the occupancy measures (paper §2.1)."""

from __future__ import annotations

import numpy as np
import pytest

from safe_shield.cmdp import TabularCMDP
from safe_shield.errors import InvalidPolicyError
from safe_shield.evaluation import EvaluationCache, evaluate, min_expected_cost


def two_state_chain(
    q: float, horizon: int, initial: tuple[float, float] = (1.0, 0.0)
) -> TabularCMDP:
    """State 0: action 0 stays (reward 1, cost 0); action 1 (reward 0, cost 1) moves to state 1
    w.p. q. State 1 keeps the agent forever with reward 2 and cost 0 (not terminal)."""
    p = np.zeros((2, 2, 2))
    p[0, 0] = [1.0, 0.0]
    p[0, 1] = [1.0 - q, q]
    p[1, :, 1] = 1.0
    rewards = np.array([[1.0, 0.0], [2.0, 2.0]])
    costs = np.array([[0.0, 1.0], [0.0, 0.0]])
    return TabularCMDP(p, rewards, costs, np.array(initial), horizon, cost_bound=1.0)


@pytest.mark.parametrize(
    ("q", "theta", "horizon"),
    [(0.5, 0.4, 5), (1.0, 1.0, 3), (0.3, 0.0, 4), (0.8, 0.25, 1), (0.2, 0.9, 12)],
)
def test_two_state_chain_closed_form(q: float, theta: float, horizon: int) -> None:
    # Playing action 1 in state 0 w.p. θ, the agent is still in state 0 at step t w.p. ρ^t with
    # ρ = 1 - θq. Let G = Σ_{t<H} ρ^t. In state 0 a step earns 1 - θ and costs θ; in state 1 it
    # earns 2. So V_R = G(1 - θ) + 2(H - G) = 2H - (1 + θ)G and V_C = θG.
    rho = 1.0 - theta * q
    g = float(horizon) if rho == 1.0 else (1.0 - rho**horizon) / (1.0 - rho)
    m = two_state_chain(q, horizon, initial=(0.6, 0.4))
    pi = np.array([[1.0 - theta, theta], [0.5, 0.5]])
    result = evaluate(m, pi)
    v0, c0 = 2 * horizon - (1 + theta) * g, theta * g
    assert result.value == pytest.approx(0.6 * v0 + 0.4 * 2 * horizon, rel=1e-12)
    assert result.cost == pytest.approx(0.6 * c0, rel=1e-12, abs=1e-15)
    assert result.state_values.shape == result.state_costs.shape == (horizon + 1, 2)
    assert result.state_values[0, 0] == pytest.approx(v0, rel=1e-12)
    # From state 1 at step t there are H - t steps of reward 2 left.
    np.testing.assert_allclose(result.state_values[:, 1], 2.0 * np.arange(horizon, -1, -1))
    np.testing.assert_array_equal(result.state_costs[:, 1], 0.0)
    np.testing.assert_array_equal(result.state_values[horizon], 0.0)
    np.testing.assert_array_equal(result.state_costs[horizon], 0.0)


def exit_chain(horizon: int) -> TabularCMDP:
    """State 0: action 0 stays (reward 1); action 1 exits to the terminal state 1 (reward 5,
    cost 2)."""
    p = np.zeros((2, 2, 2))
    p[0, 0, 0] = 1.0
    p[0, 1, 1] = 1.0
    p[1, :, 1] = 1.0
    rewards = np.array([[1.0, 5.0], [0.0, 0.0]])
    costs = np.array([[0.0, 2.0], [0.0, 0.0]])
    return TabularCMDP(p, rewards, costs, [1.0, 0.0], horizon, 2.0, terminal=[False, True])


@pytest.mark.parametrize("exit_time", [0, 1, 3, 5])
def test_time_dependent_policy_with_a_terminal_state(exit_time: int) -> None:
    horizon = 5
    pi = np.zeros((horizon, 2, 2))
    pi[:, :, 0] = 1.0
    if exit_time < horizon:
        pi[exit_time, 0] = [0.0, 1.0]
    result = evaluate(exit_chain(horizon), pi)
    # Stay (reward 1 each) until exit_time, then exit once (reward 5, cost 2); nothing after.
    if exit_time < horizon:
        assert (result.value, result.cost) == pytest.approx((exit_time + 5.0, 2.0))
    else:
        assert (result.value, result.cost) == pytest.approx((5.0, 0.0))


def test_mixed_exit_time() -> None:
    # Exit at t = 0 w.p. ½, otherwise at t = 2: value ½·5 + ½·(2 + 5), cost 2.
    pi = np.zeros((4, 2, 2))
    pi[:, :, 0] = 1.0
    pi[0, 0] = [0.5, 0.5]
    pi[2, 0] = [0.0, 1.0]
    result = evaluate(exit_chain(4), pi)
    assert (result.value, result.cost) == pytest.approx((6.0, 2.0))


def random_cmdp(seed: int, n_states: int = 5, n_actions: int = 3, horizon: int = 7) -> TabularCMDP:
    """A random CMDP with sparse transitions and its last state terminal."""
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.full(n_states, 0.5), size=(n_states, n_actions))
    p[rng.random(p.shape) < 0.3] = 0.0
    p[:, :, 0] += 1e-3  # keep every row non-empty before normalising
    p /= p.sum(axis=-1, keepdims=True)
    last = n_states - 1
    p[last] = 0.0
    p[last, :, last] = 1.0
    rewards = rng.normal(size=(n_states, n_actions))
    costs = rng.exponential(size=(n_states, n_actions))
    rewards[last] = costs[last] = 0.0
    initial = rng.dirichlet(np.ones(n_states))
    terminal = np.arange(n_states) == last
    return TabularCMDP(p, rewards, costs, initial, horizon, 1.0, terminal)


def random_policy(rng: np.random.Generator, m: TabularCMDP) -> np.ndarray:
    return rng.dirichlet(np.ones(m.n_actions), size=(m.horizon, m.n_states))


def forward(m: TabularCMDP, pi: np.ndarray, initial: np.ndarray) -> tuple[float, float]:
    """V_R and V_C from occupancies: y_t(s, a) = μ_t(s) π_t(a|s), μ_{t+1}(s') = Σ y_t P
    (paper §2.1)."""
    mu = np.array(initial, dtype=float)
    value = cost = 0.0
    for t in range(pi.shape[0]):
        y = mu[:, None] * pi[t]
        value += float(np.sum(y * m.rewards))
        cost += float(np.sum(y * m.costs))
        mu = np.einsum("sa,sak->k", y, m.transitions)
        assert mu.sum() == pytest.approx(1.0)
    return value, cost


@pytest.mark.parametrize("seed", range(8))
def test_evaluate_matches_forward_occupancies(seed: int) -> None:
    m = random_cmdp(seed)
    pi = random_policy(np.random.default_rng(100 + seed), m)
    result = evaluate(m, pi)
    assert (result.value, result.cost) == pytest.approx(forward(m, pi, m.initial), rel=1e-12)
    # Every entry of the (H + 1, S) tables: start in s at step t, follow π_t, ..., π_{H-1}.
    for t in range(m.horizon):
        for s in range(m.n_states):
            v, c = forward(m, pi[t:], np.eye(m.n_states)[s])
            assert result.state_values[t, s] == pytest.approx(v, rel=1e-12, abs=1e-12)
            assert result.state_costs[t, s] == pytest.approx(c, rel=1e-12, abs=1e-12)


def test_stationary_policy_broadcasts_over_time() -> None:
    m = random_cmdp(11)
    rng = np.random.default_rng(0)
    pi = rng.dirichlet(np.ones(m.n_actions), size=m.n_states)
    stationary = evaluate(m, pi)
    tiled = evaluate(m, np.tile(pi, (m.horizon, 1, 1)))
    as_list = evaluate(m, pi.tolist())
    for other in (tiled, as_list):
        # Equal up to summation order (einsum on a broadcast view vs a contiguous copy).
        assert (other.value, other.cost) == pytest.approx(
            (stationary.value, stationary.cost), rel=1e-14
        )
        np.testing.assert_allclose(other.state_values, stationary.state_values, rtol=1e-14)
        np.testing.assert_allclose(other.state_costs, stationary.state_costs, rtol=1e-14)


def test_evaluations_compare_by_identity() -> None:
    # An array-holding dataclass: `==` must not raise on the arrays' truth value.
    m = random_cmdp(5)
    pi = random_policy(np.random.default_rng(5), m)
    a, b = evaluate(m, pi), evaluate(m, pi)
    assert a == a and a != b


def test_evaluation_cache_follows_the_table_not_the_name() -> None:
    # Closed form of the chain (q = 1, H = 3): "move at once" earns 0 + 2 + 2 at cost 1,
    # "stay" earns 1 + 1 + 1 at cost 0.
    m = two_state_chain(1.0, 3)
    move = np.tile([[0.0, 1.0], [1.0, 0.0]], (3, 1, 1))
    exact = EvaluationCache(m)
    assert exact(move) == (1.0, 4.0)
    assert exact(move) == (1.0, 4.0)  # the same table again
    move[:, 0] = [1.0, 0.0]  # changed in place: now "stay"
    assert exact(move) == (0.0, 3.0)
    assert exact(move.copy()) == (0.0, 3.0)  # another array with the same table


def test_policy_is_not_mutated() -> None:
    m = random_cmdp(3)
    pi = random_policy(np.random.default_rng(3), m)
    before = pi.copy()
    evaluate(m, pi)
    np.testing.assert_array_equal(pi, before)
    assert pi.flags.writeable


@pytest.mark.parametrize("shape", [(5, 4), (4, 3), (8, 5, 3), (7, 5, 2), (7, 5, 3, 1), (3,)])
def test_wrong_policy_shape(shape: tuple[int, ...]) -> None:
    m = random_cmdp(0)  # H, S, A = 7, 5, 3
    pi = np.full(shape, 1.0 / shape[-1])
    with pytest.raises(InvalidPolicyError, match=r"`policy` must have shape \(7, 5, 3\)"):
        evaluate(m, pi)


def test_policy_row_not_a_distribution_names_its_index() -> None:
    m = random_cmdp(0)
    pi = np.full((7, 5, 3), 1.0 / 3)
    pi[1, 2] = [0.5, 0.3, 0.1]
    with pytest.raises(InvalidPolicyError, match=r"`policy`\[1, 2\] sums to"):
        evaluate(m, pi)
    pi[1, 2] = [1.2, -0.2, 0.0]
    with pytest.raises(InvalidPolicyError, match=r"`policy`\[1, 2, 1\] is negative: -0\.2"):
        evaluate(m, pi)
    pi[1, 2] = [np.nan, 0.5, 0.5]
    with pytest.raises(InvalidPolicyError, match=r"`policy`\[1, 2, 0\] is not finite: nan"):
        evaluate(m, pi)


def test_stationary_row_not_a_distribution() -> None:
    m = random_cmdp(0)
    pi = np.full((5, 3), 1.0 / 3)
    pi[4] = 0.0
    # The stationary table is broadcast first, so the error names step 0.
    with pytest.raises(InvalidPolicyError, match=r"`policy`\[0, 4\] sums to"):
        evaluate(m, pi)


# --------------------------------------------------------------------------- min_expected_cost


def costly_exit(q: float, horizon: int) -> TabularCMDP:
    """State 0: action 0 stays at cost 1; action 1 costs 3 and reaches the cost-free state 1
    w.p. q (else stays)."""
    p = np.zeros((2, 2, 2))
    p[0, 0] = [1.0, 0.0]
    p[0, 1] = [1.0 - q, q]
    p[1, :, 1] = 1.0
    costs = np.array([[1.0, 3.0], [0.0, 0.0]])
    return TabularCMDP(p, np.zeros((2, 2)), costs, [0.5, 0.5], horizon, 10.0)


@pytest.mark.parametrize(
    ("q", "horizon", "expected_from_0"),
    # q = 1: min(k, 3) with k steps left. q = ½: V_k = min(1 + V_{k-1}, 3 + ½ V_{k-1}):
    # 1, 2, 3, 4, 5 (tie), 5.5.
    [(1.0, 1, 1.0), (1.0, 2, 2.0), (1.0, 3, 3.0), (1.0, 6, 3.0),
     (0.5, 3, 3.0), (0.5, 5, 5.0), (0.5, 6, 5.5)],
)
def test_min_expected_cost_by_hand(q: float, horizon: int, expected_from_0: float) -> None:
    m = costly_exit(q, horizon)
    assert min_expected_cost(m) == pytest.approx(0.5 * expected_from_0)


def test_min_expected_cost_is_attained_and_is_a_lower_bound() -> None:
    horizon = 6
    m = costly_exit(1.0, horizon)
    # Optimal: exit when more than 3 steps are left, i.e. at t = 0, 1, 2.
    pi = np.zeros((horizon, 2, 2))
    pi[:, :, 0] = 1.0
    pi[:3, 0] = [0.0, 1.0]
    assert evaluate(m, pi).cost == pytest.approx(min_expected_cost(m))
    rng = np.random.default_rng(0)
    for seed in range(5):
        r = random_cmdp(seed)
        floor = min_expected_cost(r)
        for _ in range(5):
            assert floor <= evaluate(r, random_policy(rng, r)).cost + 1e-12
