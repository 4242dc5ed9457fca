"""TabularCMDP validation (every check exercised) and its toy-text reader ``from_env``."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv

from safe_shield.cmdp import TabularCMDP
from safe_shield.errors import InvalidModelError

# The sum is shown as a plain number or, under numpy 2, as its repr "np.float64(...)";
# accept both so the tests pin the value, not numpy's repr.
NUM = r"(np\.float64\()?{}\b"


def chain(**changes: object) -> dict[str, object]:
    """A valid 3-state, 2-action model (state 2 terminal) as keyword arguments."""
    p = np.zeros((3, 2, 3))
    p[0, 0] = [0.5, 0.5, 0.0]
    p[0, 1] = [0.0, 0.0, 1.0]
    p[1, :, 2] = 1.0
    p[2, :, 2] = 1.0
    kwargs: dict[str, object] = dict(
        transitions=p,
        rewards=np.array([[1.0, -2.0], [0.5, 0.0], [0.0, 0.0]]),
        costs=np.array([[0.0, 1.0], [2.0, 0.0], [0.0, 0.0]]),
        initial=np.array([0.75, 0.25, 0.0]),
        horizon=4,
        cost_bound=1.0,
        terminal=np.array([False, False, True]),
    )
    kwargs.update(changes)
    return kwargs


def test_valid_model_and_properties() -> None:
    m = TabularCMDP(**chain())
    assert (m.n_states, m.n_actions, m.horizon, m.cost_bound) == (3, 2, 4, 1.0)
    assert m.reward_range == (-2.0, 1.0)  # over the non-terminal states only
    assert type(m.horizon) is int and type(m.cost_bound) is float


def test_terminal_defaults_to_none_terminal() -> None:
    kwargs = chain()
    del kwargs["terminal"]
    assert not TabularCMDP(**kwargs).terminal.any()


# --------------------------------------------------------------------------- shapes


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("transitions", np.ones((3, 2)), r"\(S, A, S\).*got \(3, 2\)"),
        ("transitions", np.ones((3, 2, 4)) / 4, r"\(S, A, S\).*got \(3, 2, 4\)"),
        ("transitions", np.ones((0, 2, 0)), r"S, A >= 1, got \(0, 2, 0\)"),
        ("rewards", np.zeros((3, 3)), r"`rewards` must have shape \(3, 2\), got \(3, 3\)"),
        ("rewards", np.zeros(3), r"`rewards` must have shape \(3, 2\), got \(3,\)"),
        ("costs", np.zeros((2, 2)), r"`costs` must have shape \(3, 2\), got \(2, 2\)"),
        ("initial", np.ones(4) / 4, r"`initial` must have shape \(3,\), got \(4,\)"),
        ("terminal", np.zeros(2, dtype=bool), r"`terminal` must have shape \(3,\), got \(2,\)"),
    ],
)
def test_wrong_shapes(field: str, value: np.ndarray, match: str) -> None:
    with pytest.raises(InvalidModelError, match=match):
        TabularCMDP(**chain(**{field: value}))


# --------------------------------------------------------------------------- distributions


def test_transition_row_not_summing_to_one_names_its_index() -> None:
    p = chain()["transitions"].copy()  # type: ignore[union-attr]
    p[1, 0] = [0.0, 0.5, 0.4]
    match = r"`transitions`\[1, 0\] sums to " + NUM.format(r"0\.9")
    with pytest.raises(InvalidModelError, match=match):
        TabularCMDP(**chain(transitions=p))


def test_negative_transition_probability_names_its_index() -> None:
    p = chain()["transitions"].copy()  # type: ignore[union-attr]
    p[0, 0] = [1.5, -0.5, 0.0]
    with pytest.raises(InvalidModelError, match=r"`transitions`\[0, 0, 1\] is negative: -0\.5"):
        TabularCMDP(**chain(transitions=p))


def test_sum_tolerance_is_tight() -> None:
    p = chain()["transitions"].copy()  # type: ignore[union-attr]
    p[0, 0] = [0.5, 0.5 + 1e-12, 0.0]
    TabularCMDP(**chain(transitions=p))  # rounding noise is accepted
    p[0, 0] = [0.5, 0.5 + 1e-6, 0.0]
    with pytest.raises(InvalidModelError, match=r"`transitions`\[0, 0\]"):
        TabularCMDP(**chain(transitions=p))


def test_negative_cost_names_its_index() -> None:
    c = np.array([[0.0, 1.0], [0.0, -0.25], [0.0, 0.0]])
    with pytest.raises(InvalidModelError, match=r"`costs`\[1, 1\] is negative: -0\.25"):
        TabularCMDP(**chain(costs=c))


def test_negative_rewards_are_fine() -> None:
    TabularCMDP(**chain(rewards=np.array([[-5.0, -1.0], [-0.5, 0.0], [0.0, 0.0]])))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize(
    ("field", "index"),
    [("transitions", (1, 1, 0)), ("rewards", (0, 1)), ("costs", (1, 0)), ("initial", (1,))],
)
def test_non_finite_entries_name_their_index(field: str, index: tuple, bad: float) -> None:
    arr = np.array(chain()[field], dtype=float)
    arr[index] = bad
    shown = str(list(index)).replace("[", r"\[").replace("]", r"\]")
    with pytest.raises(InvalidModelError, match=rf"`{field}`{shown} is not finite: {bad}"):
        TabularCMDP(**chain(**{field: arr}))


@pytest.mark.parametrize(
    ("initial", "match"),
    [
        ([0.5, 0.25, 0.0], r"`initial`(\[\])? sums to " + NUM.format(r"0\.75")),
        ([0.75, 0.75, -0.5], r"`initial`\[2\] is negative: -0\.5"),
        ([0.0, 0.0, 0.0], r"`initial`(\[\])? sums to " + NUM.format(r"0\.0")),
    ],
)
def test_initial_not_a_distribution(initial: list[float], match: str) -> None:
    with pytest.raises(InvalidModelError, match=match):
        TabularCMDP(**chain(initial=np.array(initial)))


# --------------------------------------------------------------------------- scalars


@pytest.mark.parametrize(
    ("horizon", "match"),
    [
        (0, r"`horizon` must be >= 1, got 0"),
        (-3, r"`horizon` must be >= 1, got -3"),
        (2.5, r"`horizon` must be an integer, got 2\.5"),
        (4.0, r"`horizon` must be an integer, got 4\.0"),
        ("4", r"`horizon` must be an integer, got '4'"),
        (True, r"`horizon` must be an integer, got True"),
    ],
)
def test_bad_horizon(horizon: object, match: str) -> None:
    with pytest.raises(InvalidModelError, match=match):
        TabularCMDP(**chain(horizon=horizon))


def test_numpy_integer_horizon_is_accepted() -> None:
    m = TabularCMDP(**chain(horizon=np.int64(3)))
    assert m.horizon == 3 and type(m.horizon) is int


@pytest.mark.parametrize("bound", [-1.0, -1e-12, np.nan, np.inf])
def test_bad_cost_bound(bound: float) -> None:
    match = rf"`cost_bound` must be finite and >= 0, got {bound}"
    with pytest.raises(InvalidModelError, match=match):
        TabularCMDP(**chain(cost_bound=bound))


def test_zero_cost_bound_is_allowed() -> None:
    assert TabularCMDP(**chain(cost_bound=0)).cost_bound == 0.0


# --------------------------------------------------------------------------- terminal states


def test_terminal_state_must_be_absorbing() -> None:
    p = chain()["transitions"].copy()  # type: ignore[union-attr]
    p[2, 1] = [1.0, 0.0, 0.0]
    with pytest.raises(InvalidModelError, match=r"terminal state 2 is not absorbing"):
        TabularCMDP(**chain(transitions=p))


def test_terminal_state_may_not_leak_probability() -> None:
    p = chain()["transitions"].copy()  # type: ignore[union-attr]
    p[2, 0] = [5e-6, 0.0, 1.0 - 5e-6]
    with pytest.raises(InvalidModelError, match=r"terminal state 2 is not absorbing"):
        TabularCMDP(**chain(transitions=p))


@pytest.mark.parametrize("field", ["rewards", "costs"])
def test_terminal_state_must_have_zero_reward_and_cost(field: str) -> None:
    arr = np.array(chain()[field], dtype=float)
    arr[2, 0] = 1.0
    with pytest.raises(InvalidModelError, match=r"terminal state 2 must have zero reward and cost"):
        TabularCMDP(**chain(**{field: arr}))


# --------------------------------------------------------------------------- immutability


def test_arrays_are_read_only_copies_and_inputs_are_not_mutated() -> None:
    kwargs = chain()
    originals = {k: np.array(v, copy=True) for k, v in kwargs.items() if isinstance(v, np.ndarray)}
    m = TabularCMDP(**kwargs)
    for name in ["transitions", "rewards", "costs", "initial", "terminal"]:
        arr = getattr(m, name)
        assert not arr.flags.writeable, name
        assert not np.shares_memory(arr, kwargs[name]), name
        with pytest.raises(ValueError, match="read-only"):
            arr[(0,) * arr.ndim] = 0
        np.testing.assert_array_equal(kwargs[name], originals[name])
        assert kwargs[name].flags.writeable, name  # the caller's array is left alone
    with pytest.raises(AttributeError):
        m.horizon = 5  # type: ignore[misc]


def test_lists_are_accepted() -> None:
    m = TabularCMDP([[[1.0]]], [[2.0]], [[0.5]], [1.0], 1, 0.5)
    assert m.transitions.dtype == np.float64 and m.transitions.shape == (1, 1, 1)


def test_replace_validates_and_copies() -> None:
    m = TabularCMDP(**chain())
    m2 = m.replace(cost_bound=0.5)
    assert m2.cost_bound == 0.5 and m.cost_bound == 1.0
    np.testing.assert_array_equal(m2.transitions, m.transitions)
    with pytest.raises(InvalidModelError, match="cost_bound"):
        m.replace(cost_bound=-1)
    with pytest.raises(TypeError, match="unknown TabularCMDP fields"):
        m.replace(discount=0.9)


# --------------------------------------------------------------------------- from_env

HOLES = {5, 7, 11, 12}  # FrozenLake 4×4: SFFF / FHFH / FFFH / HFFG
GOAL = 15


def _hole_cost(s: int, a: int, s_next: int) -> float:
    return 1.0 if s_next in HOLES else 0.0


def test_from_env_frozen_lake_slippery() -> None:
    env = gym.make("FrozenLake-v1", is_slippery=True)
    m = TabularCMDP.from_env(env, _hole_cost, cost_bound=0.5)
    assert (m.n_states, m.n_actions) == (16, 4)
    assert m.horizon == 100  # FrozenLake-v1's TimeLimit
    np.testing.assert_array_equal(m.initial, np.eye(16)[0])
    assert set(np.flatnonzero(m.terminal)) == HOLES | {GOAL}
    # Slippery: the intended move and the two perpendicular ones, 1/3 each. From state 14
    # (row 3, col 2) RIGHT (2) slips DOWN (wall: stays at 14), RIGHT (goal 15) or UP (10).
    row = m.transitions[14, 2]
    np.testing.assert_allclose(row[[10, 14, 15]], [1 / 3, 1 / 3, 1 / 3])
    assert row.sum() == pytest.approx(1.0) and np.count_nonzero(row) == 3
    assert m.rewards[14, 2] == pytest.approx(1 / 3)  # reward 1 on entering the goal
    # From state 0 LEFT (0) slips UP (stays), LEFT (stays) or DOWN (4).
    np.testing.assert_allclose(m.transitions[0, 0, [0, 4]], [2 / 3, 1 / 3])
    # Cost of (1, DOWN): slips LEFT (0), DOWN (hole 5) or RIGHT (2): expected cost 1/3.
    assert m.costs[1, 1] == pytest.approx(1 / 3)
    assert m.costs[0, 1] == 0.0  # from 0 nothing reaches a hole
    # Holes and the goal are absorbing with zero reward and cost.
    for s in HOLES | {GOAL}:
        np.testing.assert_array_equal(m.transitions[s, :, s], 1.0)
        assert not m.rewards[s].any() and not m.costs[s].any()


def test_from_env_cost_array_is_not_mutated() -> None:
    env = gym.make("FrozenLake-v1", is_slippery=True)
    cost = np.ones((16, 4))
    m = TabularCMDP.from_env(env, cost, cost_bound=1.0, horizon=7)
    np.testing.assert_array_equal(cost, 1.0)  # terminal rows zeroed in the copy only
    assert m.horizon == 7
    assert m.costs[0, 0] == 1.0 and m.costs[GOAL, 0] == 0.0


def _taxi_state(row: int, col: int, passenger: int, destination: int) -> int:
    # Gymnasium's Taxi encoding: ((row * 5 + col) * 5 + passenger) * 4 + destination.
    return ((row * 5 + col) * 5 + passenger) * 4 + destination


def test_from_env_taxi_with_a_transition_cost() -> None:
    # Illegal pickup or drop-off (reward -10) leaves the state unchanged; legal ones change it.
    def illegal(s: int, a: int, s_next: int) -> float:
        return 1.0 if a in (4, 5) and s_next == s else 0.0

    env = gym.make("Taxi-v4")
    m = TabularCMDP.from_env(env, illegal, cost_bound=1.0)
    assert (m.n_states, m.n_actions, m.horizon) == (500, 6, 200)
    # Taxi at (2, 2), passenger waiting at R (0), destination G (1).
    s = _taxi_state(2, 2, 0, 1)
    assert m.costs[s].tolist() == [0.0, 0.0, 0.0, 0.0, 1.0, 1.0]
    assert m.rewards[s].tolist() == [-1.0, -1.0, -1.0, -1.0, -10.0, -10.0]
    assert m.transitions[s, 0, _taxi_state(3, 2, 0, 1)] == 1.0  # south
    # Taxi at R with the passenger there: pickup is legal (passenger index 4 = in the taxi).
    s = _taxi_state(0, 0, 0, 1)
    assert m.costs[s, 4] == 0.0 and m.rewards[s, 4] == -1.0
    assert m.transitions[s, 4, _taxi_state(0, 0, 4, 1)] == 1.0
    # Drop-off at the destination ends the episode: that state is terminal.
    s = _taxi_state(0, 4, 4, 1)
    assert m.rewards[s, 5] == 20.0 and m.costs[s, 5] == 0.0
    assert m.terminal[_taxi_state(0, 4, 1, 1)]
    # Initial: passenger at one of 4 stands, destination another, taxi anywhere: 25*4*3 states.
    assert np.count_nonzero(m.initial) == 300
    np.testing.assert_allclose(m.initial[m.initial > 0], 1 / 300)


def test_from_env_without_a_table() -> None:
    with pytest.raises(InvalidModelError, match="CartPoleEnv exposes no toy-text transition table"):
        TabularCMDP.from_env(gym.make("CartPole-v1"), np.zeros((1, 2)), cost_bound=1.0)


def test_from_env_without_a_horizon() -> None:
    env = FrozenLakeEnv(is_slippery=True)  # made directly: no spec, no TimeLimit
    with pytest.raises(InvalidModelError, match="no TimeLimit.*horizon="):
        TabularCMDP.from_env(env, _hole_cost, cost_bound=1.0)
    assert TabularCMDP.from_env(env, _hole_cost, cost_bound=1.0, horizon=10).horizon == 10


def test_from_env_without_an_initial_distribution() -> None:
    class Bare:
        P = {0: {0: [(1.0, 0, 0.0, False)]}}

    with pytest.raises(InvalidModelError, match="initial_state_distrib.*initial="):
        TabularCMDP.from_env(Bare(), np.zeros((1, 1)), cost_bound=0.0, horizon=2)
    m = TabularCMDP.from_env(Bare(), np.zeros((1, 1)), cost_bound=0.0, horizon=2, initial=[1.0])
    assert m.n_states == 1


def test_from_env_bad_cost() -> None:
    env = gym.make("FrozenLake-v1")
    with pytest.raises(InvalidModelError, match=r"`cost` must have shape \(16, 4\), got \(4, 16\)"):
        TabularCMDP.from_env(env, np.zeros((4, 16)), cost_bound=1.0)
    with pytest.raises(InvalidModelError, match=r"`cost`\[0, 0\] is negative"):
        TabularCMDP.from_env(env, lambda s, a, s2: -1.0, cost_bound=1.0)
