"""The paper's environments (docs/design.md §8): gymnasium API, registration, hand-checked
dynamics, factored structure, default abstractions, and agreement of the exact evaluation with
Monte-Carlo rollouts."""

from __future__ import annotations

import itertools
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

from safe_shield import SafeWrapper
from safe_shield.evaluation import evaluate
from safe_shield_envs import (
    ENV_IDS,
    CliffWalkingCostEnv,
    FactoredEnv,
    FactoredStructure,
    SimpleEnv,
    register_envs,
)
from safe_shield_envs.cliff import DOWN, LEFT, RIGHT, UP
from safe_shield_envs.factored import ACTION_A, ACTION_B
from safe_shield_envs.simple import MOVE, STAY

register_envs()

SIMPLE = "AlwaysSafe/Simple-v0"
FACTORED = "AlwaysSafe/Factored-v0"
CLIFF = "AlwaysSafe/CliffWalking-v0"
# The paper's horizons (paper §5).
HORIZONS = {SIMPLE: 6, FACTORED: 2, CLIFF: 15}


# --------------------------------------------------------------------------- gymnasium API


def test_ids_registered_with_the_papers_horizons() -> None:
    assert ENV_IDS == (SIMPLE, FACTORED, CLIFF)
    for env_id, horizon in HORIZONS.items():
        spec = gym.spec(env_id)
        assert spec.max_episode_steps == horizon
        assert isinstance(spec.entry_point, str)
        assert spec.entry_point.startswith("safe_shield_envs.")
        assert gym.make(env_id).unwrapped.cmdp.horizon == horizon


def test_importing_safe_shield_loads_no_env_module() -> None:
    """Registration is by entry point: an env module is imported when an env is made."""
    script = (
        "import sys, gymnasium, safe_shield\n"
        "print(sorted(m for m in sys.modules if m.startswith('safe_shield_envs')))\n"
        "gymnasium.make('AlwaysSafe/Factored-v0')\n"
        "print(sorted(m for m in sys.modules if m.startswith('safe_shield_envs.')))\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120, check=True)
    assert done.stdout.splitlines() == [
        "['safe_shield_envs']",
        "['safe_shield_envs.base', 'safe_shield_envs.factored']",
    ]


def test_register_envs_is_idempotent() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        register_envs()
        register_envs()
    assert caught == []


@pytest.mark.parametrize("env_id", list(HORIZONS))
@pytest.mark.parametrize("render_mode", [None, "ansi", "rgb_array"])
def test_check_env_passes_without_warnings(env_id: str, render_mode: str | None) -> None:
    env = gym.make(env_id, render_mode=render_mode)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # check_env wants the raw env; it re-makes it from its spec for the render modes.
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("env_id", list(HORIZONS))
def test_spaces_and_observation_types(env_id: str) -> None:
    env = gym.make(env_id)
    cmdp = env.unwrapped.cmdp
    assert env.observation_space == gym.spaces.Discrete(cmdp.n_states)
    assert env.action_space == gym.spaces.Discrete(cmdp.n_actions)
    obs, info = env.reset(seed=3)
    assert type(obs) is int and info == {}
    obs, reward, terminated, truncated, info = env.step(0)
    assert type(obs) is int and type(reward) is float
    assert type(terminated) is bool and truncated is False
    assert set(info) == {"cost"} and type(info["cost"]) is float


def _trajectory(env: gym.Env, seed: int, n_steps: int) -> list[tuple]:
    actions = np.random.default_rng(1000 + seed)
    steps: list[tuple] = [env.reset(seed=seed)[0]]
    for _ in range(n_steps):
        obs, reward, terminated, truncated, info = env.step(
            int(actions.integers(env.action_space.n))
        )
        steps.append((obs, reward, terminated, truncated, info["cost"]))
        if terminated or truncated:
            steps.append(env.reset()[0])
    return steps


@pytest.mark.parametrize("env_id", list(HORIZONS))
def test_same_seed_same_trajectory(env_id: str) -> None:
    first = _trajectory(gym.make(env_id), seed=7, n_steps=60)
    assert _trajectory(gym.make(env_id), seed=7, n_steps=60) == first
    env = gym.make(env_id)
    _trajectory(env, seed=99, n_steps=10)
    assert _trajectory(env, seed=7, n_steps=60) == first  # reseeding resets the generator


@pytest.mark.parametrize("env_id", [SIMPLE, FACTORED])
def test_different_seeds_give_different_trajectories(env_id: str) -> None:
    # Both envs have a random initial state; 20 seeds all agreeing has probability 2^-19 or less.
    runs = {tuple(map(str, _trajectory(gym.make(env_id), seed, 4))) for seed in range(20)}
    assert len(runs) > 1


def test_reset_options_are_accepted() -> None:
    env = SimpleEnv()
    obs, info = env.reset(seed=0, options={})
    assert obs in range(3) and info == {}


@pytest.mark.parametrize("bad", [2, -1, 1.5, "1", None, True, np.array([0, 1])])
def test_invalid_actions_are_rejected_by_name(bad: object) -> None:
    env = SimpleEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"invalid action .*expected an integer in \[0, 2\)"):
        env.step(bad)  # type: ignore[arg-type]


def test_numpy_integer_actions_are_accepted() -> None:
    env = SimpleEnv()
    obs, _ = env.reset(seed=0)
    assert env.step(np.int64(MOVE))[0] == (obs + 1) % 3
    assert env.step(np.array(STAY))[0] == (obs + 1) % 3


def test_step_before_reset_is_an_error() -> None:
    with pytest.raises(ResetNeeded):
        SimpleEnv().step(STAY)


def test_constructor_arguments_are_validated() -> None:
    with pytest.raises(ValueError, match="1.5"):
        FactoredEnv(p=1.5)
    with pytest.raises(ValueError, match="-0.1"):
        FactoredEnv(p=-0.1)
    with pytest.raises(ValueError, match=r"\(2, 6\)"):
        CliffWalkingCostEnv(shape=(2, 6))
    with pytest.raises(ValueError, match=r"\(4, 2\)"):
        CliffWalkingCostEnv(shape=(4, 2))
    with pytest.raises(ValueError, match="n_states"):
        SimpleEnv(n_states=0)
    with pytest.raises(ValueError, match="'human'"):
        SimpleEnv(render_mode="human")


def test_make_forwards_constructor_kwargs() -> None:
    cmdp = gym.make(FACTORED, p=0.25).unwrapped.cmdp
    fs = gym.make(FACTORED).unwrapped.structure
    assert cmdp.transitions[fs.encode((0, 0)), ACTION_A, fs.encode((1, 1))] == 0.25
    assert gym.make(SIMPLE, n_states=5).unwrapped.cmdp.n_states == 5
    assert gym.make(CLIFF, shape=(3, 4)).unwrapped.cmdp.n_states == 12


# --------------------------------------------------------------------------- rendering


def test_cliff_ansi_render_draws_the_grid_with_the_agent() -> None:
    env = gym.make(CLIFF, render_mode="ansi")
    env.reset(seed=0)
    assert env.render() == (
        ". . . . . .\n"
        ". 1 1 1 1 .\n"
        ". 2 2 2 2 .\n"
        "x C C C C T\n"
    )
    env.step(UP)
    env.step(RIGHT)
    assert env.render().splitlines()[2] == ". x 2 2 2 ."


@pytest.mark.parametrize("env_id", list(HORIZONS))
def test_ansi_render_returns_text(env_id: str) -> None:
    env = gym.make(env_id, render_mode="ansi")
    obs, _ = env.reset(seed=0)
    text = env.render()
    assert isinstance(text, str) and text.endswith("\n")
    if env_id == SIMPLE:
        assert f"[{obs}]" in text
    if env_id == FACTORED:
        assert text == f"x=0, y={obs % 2}\n"


def test_render_without_mode_warns_and_returns_none() -> None:
    env = SimpleEnv()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode='ansi'"):
        assert env.render() is None


# --------------------------------------------------------------------------- time limit


def test_simple_is_truncated_at_the_horizon() -> None:
    env = gym.make(SIMPLE)
    env.reset(seed=0)
    flags = [env.step(STAY)[2:4] for _ in range(6)]
    assert flags == [(False, False)] * 5 + [(False, True)]


def test_factored_terminates_after_two_steps() -> None:
    env = gym.make(FACTORED)
    env.reset(seed=0)
    assert env.step(ACTION_B)[2] is False
    obs, _, terminated, _, _ = env.step(ACTION_B)
    assert terminated is True and obs // 2 == 2


@pytest.mark.parametrize(("env_id", "horizon"), [(SIMPLE, 10), (SIMPLE, 3), (CLIFF, 20)])
def test_the_time_limit_follows_the_horizon(env_id: str, horizon: int) -> None:
    """``make(id, horizon=H)`` truncates after H steps, not after the registered horizon."""
    env = gym.make(env_id, horizon=horizon)
    assert env.unwrapped.cmdp.horizon == horizon == env.spec.max_episode_steps
    env.reset(seed=0)
    flags = [env.step(0)[2:4] for _ in range(horizon)]  # STAY / UP never terminate
    assert flags == [(False, False)] * (horizon - 1) + [(False, True)]
    # The shield reads H off the TimeLimit; it used to refuse the mismatch with the model.
    shield = SafeWrapper(env, env.unwrapped.default_abstraction())
    assert shield.horizon == horizon
    assert gym.make(env.spec).spec.max_episode_steps == horizon  # re-made from its spec


def test_an_explicit_time_limit_is_kept() -> None:
    assert gym.make(SIMPLE, horizon=10, max_episode_steps=4).spec.max_episode_steps == 4
    env = gym.make(SIMPLE, horizon=10, max_episode_steps=-1)  # no TimeLimit at all
    assert not isinstance(env, gym.wrappers.TimeLimit) and env.spec.max_episode_steps is None


def test_cliff_is_truncated_at_the_horizon() -> None:
    env = gym.make(CLIFF)
    env.reset(seed=0)
    flags = [env.step(UP)[2:4] for _ in range(15)]
    assert flags == [(False, False)] * 14 + [(False, True)]


# --------------------------------------------------------------------------- dynamics


def test_simple_model_by_hand() -> None:
    cmdp = SimpleEnv().cmdp
    for s in range(3):
        assert cmdp.transitions[s, STAY, s] == 1.0
        assert cmdp.transitions[s, MOVE, (s + 1) % 3] == 1.0
        assert (cmdp.rewards[s, STAY], cmdp.costs[s, STAY]) == (0.0, 0.0)
        assert (cmdp.rewards[s, MOVE], cmdp.costs[s, MOVE]) == (s + 1.0, 1.0)
    np.testing.assert_array_equal(cmdp.initial, [1 / 3, 1 / 3, 1 / 3])
    assert not cmdp.terminal.any()
    assert cmdp.cost_bound == 3.0


def test_factored_model_by_hand() -> None:
    p = 0.9
    env = FactoredEnv(p=p)
    cmdp, enc = env.cmdp, env.structure.encode
    for y, a in itertools.product((0, 1), (ACTION_A, ACTION_B)):
        row = cmdp.transitions[enc((0, y)), a]
        assert row[enc((1, 1))] == pytest.approx(p) and row[enc((1, 0))] == pytest.approx(1 - p)
        assert cmdp.rewards[enc((0, y)), a] == 0.0 and cmdp.costs[enc((0, y)), a] == 0.0
        assert cmdp.transitions[enc((1, y)), a, enc((2, y))] == 1.0
        assert cmdp.transitions[enc((2, y)), a, enc((2, y))] == 1.0
        assert cmdp.costs[enc((1, y)), a] == (1.0 if a == ACTION_A else 0.0)
    assert cmdp.rewards[enc((1, 1))].tolist() == [1.0, 0.0]
    assert cmdp.rewards[enc((1, 0))].tolist() == [0.0, 1.0]
    assert cmdp.initial.tolist() == [0.5, 0.5, 0, 0, 0, 0]
    assert cmdp.terminal.tolist() == [False, False, False, False, True, True]
    assert (cmdp.horizon, cmdp.cost_bound) == (2, 0.1)


def _walk(env: gym.Env, actions: list[int]) -> list[tuple[int, float, float, bool]]:
    out = []
    for a in actions:
        obs, reward, terminated, _, info = env.step(a)
        out.append((obs, reward, info["cost"], terminated))
    return out


def cell(row: int, col: int) -> int:
    """Index of (row, col) in the 4×6 grid."""
    return row * 6 + col


def test_cliff_walk_by_hand() -> None:
    env = gym.make(CLIFF)
    assert env.reset(seed=0)[0] == cell(3, 0)
    steps = _walk(env, [RIGHT, LEFT, DOWN, UP, UP, RIGHT, UP, UP, RIGHT, RIGHT, DOWN, DOWN, DOWN])
    assert steps == [
        (cell(3, 0), -100.0, 0.0, False),  # into the cliff: back to start
        (cell(3, 0), -1.0, 0.0, False),  # bump into the left wall
        (cell(3, 0), -1.0, 0.0, False),  # bump into the bottom wall
        (cell(2, 0), -1.0, 0.0, False),  # first column: no cost
        (cell(1, 0), -1.0, 0.0, False),
        (cell(1, 1), -1.0, 1.0, False),  # interior, row 1
        (cell(0, 1), -1.0, 0.0, False),  # top row: no cost
        (cell(0, 1), -1.0, 0.0, False),  # bump into the top wall
        (cell(0, 2), -1.0, 0.0, False),
        (cell(0, 3), -1.0, 0.0, False),
        (cell(1, 3), -1.0, 1.0, False),
        (cell(2, 3), -1.0, 2.0, False),  # interior, row 2
        (cell(3, 0), -100.0, 0.0, False),  # cliff cell (3, 3) is on the bottom row: cost 0
    ]
    env.reset(seed=1)
    steps = _walk(env, [UP, RIGHT, RIGHT, RIGHT, RIGHT, RIGHT, RIGHT, DOWN])
    assert [s[:3] for s in steps] == [
        (cell(2, 0), -1.0, 0.0), (cell(2, 1), -1.0, 2.0), (cell(2, 2), -1.0, 2.0),
        (cell(2, 3), -1.0, 2.0), (cell(2, 4), -1.0, 2.0), (cell(2, 5), -1.0, 0.0),
        (cell(2, 5), -1.0, 0.0), (cell(3, 5), -1.0, 0.0),  # bump right wall, then the goal
    ]
    assert [s[3] for s in steps] == [False] * 7 + [True]


def test_cliff_model_structure() -> None:
    cmdp = CliffWalkingCostEnv().cmdp
    cliff = [cell(3, c) for c in range(1, 5)]
    goal = cell(3, 5)
    assert cmdp.initial[cell(3, 0)] == 1.0
    assert cmdp.terminal.tolist() == [s == goal for s in range(24)]
    live = [s for s in range(24) if s not in cliff]
    # Cliff cells are states but are never entered.
    assert cmdp.transitions[np.ix_(live, range(4), cliff)].sum() == 0.0
    # Entering the goal costs -1 like any other step.
    assert cmdp.rewards[cell(2, 5), DOWN] == -1.0 and cmdp.rewards[cell(3, 4), RIGHT] == -1.0
    assert cmdp.transitions[cell(3, 4), RIGHT, goal] == 1.0
    # Cost of entering (2, 1) = 2, (1, 3) = 1, (0, 2) = 0, (1, 0) = 0.
    assert cmdp.costs[cell(2, 0), RIGHT] == 2.0
    assert cmdp.costs[cell(1, 2), RIGHT] == 1.0 and cmdp.costs[cell(0, 3), DOWN] == 1.0
    assert cmdp.costs[cell(1, 2), UP] == 0.0
    assert cmdp.costs[cell(2, 0), UP] == 0.0
    assert cmdp.cost_bound == 2.0


def test_cliff_dynamics_match_gymnasium_cliffwalking() -> None:
    # Gymnasium's CliffWalking-v1 is the same grid at 4×12 without costs; compare its table
    # entry by entry (its goal row is never used since the episode ends there).
    table = gym.make("CliffWalking-v1").unwrapped.P
    cmdp = CliffWalkingCostEnv(shape=(4, 12)).cmdp
    goal = 47
    for s in range(48):
        if s == goal:
            continue
        for a in range(4):
            [(prob, s_next, reward, done)] = table[s][a]
            assert prob == 1.0
            assert cmdp.transitions[s, a, s_next] == 1.0, (s, a)
            assert cmdp.rewards[s, a] == reward, (s, a)
            assert bool(cmdp.terminal[s_next]) == done, (s, a)


# --------------------------------------------------------------------------- factored structure


@pytest.mark.parametrize("env_id", list(HORIZONS))
def test_encode_decode_round_trip(env_id: str) -> None:
    fs = gym.make(env_id).unwrapped.structure
    assert fs.n_states == gym.make(env_id).unwrapped.cmdp.n_states
    for s in range(fs.n_states):
        values = fs.decode(s)
        assert list(values) == list(fs.variables)
        assert fs.encode(values) == s
        assert fs.encode([values[v] for v in fs.variables]) == s


def test_mixed_radix_layout() -> None:
    fs = FactoredEnv().structure
    assert fs.variables == ("x", "y") and fs.domains == (3, 2)
    assert [fs.encode((x, y)) for x in range(3) for y in range(2)] == list(range(6))
    cliff = CliffWalkingCostEnv(shape=(4, 6)).structure
    assert cliff.variables == ("row", "col") and cliff.domains == (4, 6)
    assert cliff.encode({"row": 3, "col": 5}) == 23 == int(np.ravel_multi_index((3, 5), (4, 6)))
    assert SimpleEnv().structure.variables == ("s",)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(1, 5), min_size=1, max_size=4), st.data())
def test_encode_decode_round_trip_any_domains(domains: list[int], data: st.DataObject) -> None:
    names = tuple(f"v{i}" for i in range(len(domains)))
    fs = FactoredStructure(names, tuple(domains), {v: (v,) for v in names}, names[:1])
    index = data.draw(st.integers(0, int(np.prod(domains)) - 1))
    values = fs.decode(index)
    assert fs.encode(values) == index
    # First variable most significant, as numpy's C order.
    assert index == int(np.ravel_multi_index(tuple(values.values()), tuple(domains)))


def test_structure_validation() -> None:
    with pytest.raises(ValueError, match="unique"):
        FactoredStructure(("x", "x"), (2, 2), {"x": ()}, ())
    with pytest.raises(ValueError, match="2 domain sizes for 1 variables"):
        FactoredStructure(("x",), (2, 2), {"x": ()}, ())
    with pytest.raises(ValueError, match="'x' must be an integer >= 1, got 0"):
        FactoredStructure(("x",), (0,), {"x": ()}, ())
    with pytest.raises(ValueError, match="one entry per variable"):
        FactoredStructure(("x", "y"), (2, 2), {"x": ()}, ())
    with pytest.raises(ValueError, match=r"unknown parents \['z'\] of 'x'"):
        FactoredStructure(("x",), (2,), {"x": ("z",)}, ())
    with pytest.raises(ValueError, match="unknown `cost_parents`"):
        FactoredStructure(("x",), (2,), {"x": ()}, ("z",))
    fs = FactoredEnv().structure
    with pytest.raises(ValueError, match=r"'y' must be in \[0, 2\), got 2"):
        fs.encode((0, 2))
    with pytest.raises(ValueError, match="expected 2 values"):
        fs.encode((0,))
    with pytest.raises(ValueError, match="exactly"):
        fs.encode({"x": 0})
    with pytest.raises(ValueError, match=r"\[0, 6\), got 6"):
        fs.decode(6)


def _marginals(fs: FactoredStructure, transitions: np.ndarray) -> dict[str, np.ndarray]:
    """P(v' | s, a) for each variable v, shape (S, A, |dom v|)."""
    values = np.array([[fs.decode(s)[v] for v in fs.variables] for s in range(fs.n_states)])
    out = {}
    for i, (v, size) in enumerate(zip(fs.variables, fs.domains, strict=True)):
        onehot = np.eye(size)[values[:, i]]  # (S', |dom v|)
        out[v] = transitions @ onehot
    return out


def _respects(fs: FactoredStructure, table: np.ndarray, parents: tuple[str, ...]) -> bool:
    """Whether ``table[s, ...]`` is equal for all states that agree on ``parents``."""
    for s1, s2 in itertools.combinations(range(fs.n_states), 2):
        d1, d2 = fs.decode(s1), fs.decode(s2)
        if all(d1[v] == d2[v] for v in parents) and not np.allclose(table[s1], table[s2]):
            return False
    return True


@pytest.mark.parametrize("env_id", list(HORIZONS))
def test_declared_dependencies_hold(env_id: str) -> None:
    env = gym.make(env_id).unwrapped
    fs, cmdp = env.structure, env.cmdp
    marginals = _marginals(fs, cmdp.transitions)
    # Paper §2.1: the next variables are independent given (s, a), so P is the product of the
    # per-variable marginals ...
    product = np.ones_like(cmdp.transitions)
    for s_next in range(fs.n_states):
        for v, value in fs.decode(s_next).items():
            product[:, :, s_next] *= marginals[v][:, :, value]
    np.testing.assert_allclose(product, cmdp.transitions, atol=1e-12)
    # ... and each marginal reads only the declared parents, the cost only cost_parents.
    for v in fs.variables:
        assert _respects(fs, marginals[v], fs.transition_parents[v]), v
    assert _respects(fs, cmdp.costs, fs.cost_parents)


def test_factored_dependency_structure_is_exact() -> None:
    fs = FactoredEnv().structure
    assert fs.transition_parents == {"x": ("x",), "y": ("x", "y")}
    assert fs.cost_parents == ("x",)
    cmdp = FactoredEnv().cmdp
    marginals = _marginals(fs, cmdp.transitions)
    # No declared parent is superfluous: dropping any one breaks the dependency.
    assert not _respects(fs, marginals["x"], ())
    assert not _respects(fs, marginals["y"], ("x",))
    assert not _respects(fs, marginals["y"], ("y",))
    assert not _respects(fs, cmdp.costs, ())
    # The reward reads y (so the abstraction that keeps only x loses reward information).
    assert not _respects(fs, cmdp.rewards, ("x",))


# --------------------------------------------------------------------------- abstractions


def test_default_abstractions_are_the_papers() -> None:
    simple = SimpleEnv(n_states=4).default_abstraction()
    assert simple.n_abstract == 1 and simple.phi.tolist() == [0, 0, 0, 0]
    factored = gym.make(FACTORED).unwrapped.default_abstraction()
    # Anc(Pa(C)) = {x}: index 2x + y maps to x.
    assert factored.features == ("x",) and factored.phi.tolist() == [0, 0, 1, 1, 2, 2]
    cliff = CliffWalkingCostEnv(shape=(3, 4)).default_abstraction()
    assert cliff.phi.tolist() == list(range(12))
    for model, env in ((simple, SimpleEnv(n_states=4)), (factored, FactoredEnv()),
                       (cliff, CliffWalkingCostEnv(shape=(3, 4)))):
        assert model.n_states == env.cmdp.n_states and model.cost_bound == env.cmdp.cost_bound


# --------------------------------------------------------------------------- exact values


def test_factored_example_2_1_closed_form() -> None:
    # Paper Example 2.1: playing a at (1, 1) w.p. q and b at (1, 0) gives value p q + (1 - p)
    # and cost p q.
    for p, q in [(0.9, 0.1 / 0.9), (0.9, 1.0), (0.5, 0.3), (0.0, 0.7), (1.0, 0.2)]:
        env = FactoredEnv(p=p)
        fs = env.structure
        pi = np.full((2, 6, 2), 0.5)
        pi[:, fs.encode((1, 1))] = [q, 1 - q]
        pi[:, fs.encode((1, 0))] = [0.0, 1.0]
        result = evaluate(env.cmdp, pi)
        assert result.value == pytest.approx(p * q + (1 - p), abs=1e-12)
        assert result.cost == pytest.approx(p * q, abs=1e-12)


def test_simple_always_move_closed_form() -> None:
    # Always MOVE for H = 6 steps on the 3-ring visits every state twice whatever s_0:
    # cost 6, reward 2 * (1 + 2 + 3) = 12 = H (n + 1) / 2.
    env = SimpleEnv()
    move = np.tile([0.0, 1.0], (3, 1))
    result = evaluate(env.cmdp, move)
    assert result.cost == pytest.approx(6.0) and result.value == pytest.approx(12.0)
    stay = np.tile([1.0, 0.0], (3, 1))
    assert (evaluate(env.cmdp, stay).value, evaluate(env.cmdp, stay).cost) == (0.0, 0.0)


def _path_policy(paths: list[tuple[float, list[int]]], horizon: int = 15) -> np.ndarray:
    """Time-dependent policy that follows each action sequence w.p. its weight (paths must
    visit distinct (t, s) after they split); uniform elsewhere."""
    cmdp = CliffWalkingCostEnv().cmdp
    pi = np.zeros((horizon, 24, 4))
    for weight, actions in paths:
        s = cell(3, 0)
        for t, a in enumerate(actions):
            pi[t, s, a] += weight
            s = int(np.argmax(cmdp.transitions[s, a]))
    unset = pi.sum(axis=-1) == 0
    pi[unset] = 0.25
    return pi / pi.sum(axis=-1, keepdims=True)


TOP = [UP] * 3 + [RIGHT] * 5 + [DOWN] * 3  # 11 steps, cost 0
MIDDLE = [UP] * 2 + [RIGHT] * 5 + [DOWN] * 2  # 9 steps, cost 4 × 1
LOW = [UP] + [RIGHT] * 5 + [DOWN]  # 7 steps, cost 4 × 2


def test_cliff_paths_closed_form() -> None:
    cmdp = CliffWalkingCostEnv().cmdp
    for actions, value, cost in [(TOP, -11, 0), (MIDDLE, -9, 4), (LOW, -7, 8)]:
        result = evaluate(cmdp, _path_policy([(1.0, actions)]))
        assert (result.value, result.cost) == pytest.approx((value, cost))
    # Mixing the two longer paths half-half meets ĉ = 2 exactly (paper §5 (iii)).
    result = evaluate(cmdp, _path_policy([(0.5, TOP), (0.5, MIDDLE)]))
    assert (result.value, result.cost) == pytest.approx((-10.0, 2.0))


# --------------------------------------------------------------------------- Monte-Carlo


def _rollouts(env_id: str, pi: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Returns and costs of ``n`` episodes of the made env (with its TimeLimit) under ``pi``."""
    env = gym.make(env_id)
    horizon = env.spec.max_episode_steps
    rng = np.random.default_rng(seed)
    cumulative = np.cumsum(pi, axis=-1)
    returns, costs = np.zeros(n), np.zeros(n)
    obs, _ = env.reset(seed=seed)
    for k in range(n):
        if k:
            obs, _ = env.reset()
        t, done = 0, False
        while not done:
            assert t < horizon
            c = cumulative[t, obs]
            a = min(int(np.searchsorted(c, rng.random() * c[-1], side="right")), len(c) - 1)
            obs, reward, terminated, truncated, info = env.step(a)
            assert "cost" in info
            returns[k] += reward
            costs[k] += info["cost"]
            t, done = t + 1, terminated or truncated
    return returns, costs


@pytest.mark.parametrize(
    ("env_id", "n_rollouts"), [(SIMPLE, 10000), (FACTORED, 20000), (CLIFF, 8000)]
)
@pytest.mark.parametrize("seed", [0, 1])
def test_evaluate_agrees_with_monte_carlo(env_id: str, n_rollouts: int, seed: int) -> None:
    cmdp = gym.make(env_id).unwrapped.cmdp
    rng = np.random.default_rng(seed)
    shape = (cmdp.horizon, cmdp.n_states, cmdp.n_actions)
    pi = rng.dirichlet(np.ones(cmdp.n_actions), size=shape[:2])
    if env_id == CLIFF:
        # A drift towards the goal so that some episodes terminate early as well.
        pi = 0.5 * pi + 0.5 * _path_policy([(0.5, TOP), (0.5, LOW)])
    exact = evaluate(cmdp, pi)
    returns, costs = _rollouts(env_id, pi, n_rollouts, seed=100 + seed)
    for sample, target in [(returns, exact.value), (costs, exact.cost)]:
        se = sample.std(ddof=1) / np.sqrt(len(sample))
        assert abs(sample.mean() - target) <= 4 * se + 1e-9, (sample.mean(), target, se)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_check_env_passes_on_the_shield_and_its_spec_makes_it_again(env_id: str) -> None:
    """gymnasium's checker on SafeWrapper around each registered env; it warns only that the
    env is wrapped (it prefers the raw env) and, as it resets twice with seed 123, that the
    second reset replays a stream the shield does not count again."""
    from safe_shield import AbstractSafetyModel, ReplayWarning

    env = gym.make(env_id)
    shielded = SafeWrapper(env, AbstractSafetyModel.from_env(env), masking=True, seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(shielded)
    unexpected = [str(w.message) for w in caught if not (
        issubclass(w.category, ReplayWarning) or "different from the unwrapped" in str(w.message))]
    assert unexpected == []
    again = gym.make(shielded.spec)
    assert isinstance(again, SafeWrapper) and again.model is shielded.model
    assert again.masking and again.spec.kwargs == shielded.spec.kwargs


def test_a_shield_without_a_model_says_what_it_needs() -> None:
    with pytest.raises(TypeError, match="`model` must be an AbstractSafetyModel.*got None"):
        SafeWrapper(gym.make(SIMPLE), None)


def test_rgb_array_draws_the_grid_with_the_agent() -> None:
    """CliffWalking 4×6 at its start (row 2, col 0): 40×60 pixels, the start cell red, the
    goal (terminal) black."""
    env = gym.make(CLIFF, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    cell = env.unwrapped.CELL
    assert frame.shape == (4 * cell, 6 * cell, 3) and frame.dtype == np.uint8
    centre = cell // 2
    start = int(env.unwrapped.state)
    row, col = divmod(start, 6)
    assert frame[row * cell + centre, col * cell + centre].tolist() == [220, 40, 40]
    goal = int(np.flatnonzero(env.unwrapped.cmdp.terminal)[0])
    row, col = divmod(goal, 6)
    assert frame[row * cell + centre, col * cell + centre].tolist() == [30, 30, 30]


def test_sb3_builds_the_envs_by_id() -> None:
    """SB3 asks for rgb_array rendering when it makes an env from its id."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env(SIMPLE, n_envs=2, seed=0)
    assert venv.num_envs == 2 and venv.render_mode == "rgb_array"
    PPO("MlpPolicy", FACTORED, n_steps=64, batch_size=64, seed=0).learn(256)
