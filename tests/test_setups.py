"""The shipped setups (safe_shield/experiments/toy_text.py) and the loader of any setup
(safe_shield/experiments/user_setup.py).

Expected values are hand-computed from the maps (FrozenLake moves the intended way or to
either side with probability 1/3 each; Taxi moves deterministically, or 0.8 / 0.1 / 0.1 when
rainy), or come from an independent method (dynamic programming against LP1, a one-hot
product against the sorted block sums).
"""

from __future__ import annotations

import importlib
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from safe_shield import AbstractSafetyModel, InvalidModelError, TabularCMDP, evaluate, solve
from safe_shield.experiments.user_setup import (
    SetupError,
    UserSetup,
    block_sums,
    load_setup,
    time_limit,
)

ROOT = Path(__file__).resolve().parents[1]

# FrozenLake's actions and Taxi's.
LEFT, DOWN, RIGHT, UP = range(4)
SOUTH, NORTH, EAST, WEST, PICKUP, DROPOFF = range(6)

USER_MODULE = '''
import gymnasium as gym
import numpy as np

from safe_shield.experiments.toy_text import (
    continuing_cmdp,
    frozenlake4x4,
    taxi_cost,
    taxi_position_phi,
)
from safe_shield import AbstractSafetyModel, TabularCMDP
from safe_shield.experiments.user_setup import UserSetup

NOT_A_FUNCTION = 3


def wrong_type():
    return 42


def boom():
    raise RuntimeError("boom")


def bad_horizon():
    good = frozenlake4x4(horizon=10)
    env = gym.make("FrozenLake-v1", is_slippery=True, max_episode_steps=11)
    return UserSetup("bad horizon", env, good.model, good.cmdp)


def naive_taxi():
    env = gym.make("Taxi-v4", max_episode_steps=20)
    cmdp = TabularCMDP.from_env(env, taxi_cost(env), cost_bound=0.5)
    return UserSetup("naive", env, AbstractSafetyModel.from_cmdp(cmdp, taxi_position_phi(env)),
                     cmdp)
'''


@pytest.fixture(scope="module", autouse=True)
def setups():
    """The shipped setups, with the repository root on sys.path."""
    with pytest.MonkeyPatch.context() as patch:
        patch.syspath_prepend(str(ROOT))
        yield importlib.import_module("safe_shield.experiments.toy_text")


@pytest.fixture(scope="module")
def user_modules(tmp_path_factory):
    """Module names of a user's setup file and of one importing a missing package."""
    folder = tmp_path_factory.mktemp("user")
    (folder / "my_user_setups.py").write_text(textwrap.dedent(USER_MODULE))
    (folder / "my_broken_setups.py").write_text("import not_installed_pkg_xyz  # noqa\n")
    with pytest.MonkeyPatch.context() as patch:
        patch.syspath_prepend(str(folder))
        yield "my_user_setups", "my_broken_setups"
        for name in ("my_user_setups", "my_broken_setups"):
            sys.modules.pop(name, None)


def same_partition(p: np.ndarray, q: np.ndarray) -> bool:
    """Whether two maps φ define the same blocks (up to renumbering)."""
    pairs = np.unique(np.stack([p, q]), axis=1).shape[1]
    return pairs == np.unique(p).size == np.unique(q).size


def reward_optimal_min_cost(cmdp: TabularCMDP, tol: float = 1e-9) -> tuple[float, float]:
    """(optimal value, least cost among reward-optimal policies), by backward induction.

    A policy optimal from μ takes an optimal action wherever it goes, so restricting every
    (t, s) to its optimal actions and minimising the cost gives the least such cost. If that
    exceeds ĉ, no optimal policy is feasible: the constrained optimum is strictly lower.
    """
    value = np.zeros(cmdp.n_states)
    cost = np.zeros(cmdp.n_states)
    for _ in range(cmdp.horizon):
        q = cmdp.rewards + cmdp.transitions @ value
        qc = cmdp.costs + cmdp.transitions @ cost
        qc = np.where(q >= q.max(axis=1, keepdims=True) - tol, qc, np.inf)
        value, cost = q.max(axis=1), qc.min(axis=1)
    return float(cmdp.initial @ value), float(cmdp.initial @ cost)


# --- Loading and the abstraction -----------------------------------------------------------

@pytest.mark.parametrize("spec, kwargs, sizes, horizon", [
    ("safe_shield.experiments.toy_text:frozenlake4x4", {}, (16, 12, 4), 30),
    ("safe_shield.experiments.toy_text:frozenlake8x8", {}, (64, 54, 4), 100),
    ("safe_shield.experiments.toy_text:taxi", {}, (500, 25, 6), 50),
    ("safe_shield.experiments.toy_text:taxi", {"rainy": True, "horizon": 20}, (500, 25, 6), 20),
])
def test_setups_load_with_the_stated_sizes(spec, kwargs, sizes, horizon):
    setup = load_setup(spec, **kwargs)
    assert isinstance(setup, UserSetup)
    model = setup.model
    assert (model.n_states, model.n_abstract, model.n_actions) == sizes
    assert setup.horizon == model.horizon == setup.cmdp.horizon == time_limit(setup.env) == horizon
    assert setup.cost_bound == model.cost_bound == setup.cmdp.cost_bound


@pytest.mark.parametrize("name, n_abstract", [("frozenlake4x4", 12), ("frozenlake8x8", 54)])
def test_lake_merges_exactly_the_terminal_states_and_that_is_coarsest(setups, name, n_abstract):
    setup = getattr(setups, name)(horizon=5)
    cmdp, phi = setup.cmdp, setup.model.phi
    rebuilt = AbstractSafetyModel.from_cmdp(cmdp, phi)
    np.testing.assert_array_equal(rebuilt.transitions, setup.model.transitions)
    desc = setup.env.unwrapped.desc.ravel()
    # Holes and goal are the terminal states, and only they share a block.
    np.testing.assert_array_equal(cmdp.terminal, np.isin(desc, [b"H", b"G"]))
    assert setup.model.n_abstract == n_abstract == (~cmdp.terminal).sum() + 1
    assert np.unique(phi[cmdp.terminal]).size == 1
    assert np.unique(phi[~cmdp.terminal]).size == (~cmdp.terminal).sum()
    assert same_partition(setups.coarsest_irrelevant_phi(cmdp), phi)


def test_no_two_blocks_of_the_4x4_abstraction_can_be_merged(setups):
    setup = setups.frozenlake4x4(horizon=5)
    phi = setup.model.phi
    for b1 in range(setup.model.n_abstract):
        for b2 in range(b1 + 1, setup.model.n_abstract):
            merged = np.where(phi == b2, b1, phi)
            merged = np.unique(merged, return_inverse=True)[1].ravel()
            with pytest.raises(InvalidModelError, match="not cost-model-irrelevant"):
                AbstractSafetyModel.from_cmdp(setup.cmdp, merged)


def test_coarsest_phi_on_the_paper_envs_matches_their_known_abstractions(setups):
    # Simple: the cost reads the action only, one block. Factored: keep x (Anc(Pa(C))).
    simple = gym.make("AlwaysSafe/Simple-v0").unwrapped.cmdp
    assert np.all(setups.coarsest_irrelevant_phi(simple) == 0)
    factored = gym.make("AlwaysSafe/Factored-v0")
    expected = AbstractSafetyModel.from_env(factored).phi
    assert same_partition(setups.coarsest_irrelevant_phi(factored.unwrapped.cmdp), expected)


def test_block_sums_equal_the_one_hot_product():
    rng = np.random.default_rng(3)
    p = rng.dirichlet(np.ones(7), size=(7, 3))
    phi = np.array([2, 0, 1, 2, 0, 3, 1])
    np.testing.assert_allclose(block_sums(p, phi, 4), p @ np.eye(4)[phi], atol=1e-15)


@pytest.mark.filterwarnings("ignore:.*is different from the unwrapped version")
@pytest.mark.parametrize("name", ["frozenlake4x4", "frozenlake8x8", "taxi"])
def test_gymnasium_check_env_passes(setups, name):
    check_env(getattr(setups, name)().env, skip_render_check=True)


# --- Costs -----------------------------------------------------------------------------------

def test_lake_cost_is_the_probability_of_falling_into_a_hole(setups):
    small = setups.frozenlake4x4(horizon=5)
    # 4x4 map SFFF / FHFH / FFFH / HFFG, index 4·row + col.
    assert small.cmdp.costs[0, LEFT] == 0.0  # left, up stay; down to (1,0)
    assert small.cmdp.costs[1, LEFT] == pytest.approx(1 / 3)  # down into (1,1)
    assert small.cmdp.costs[6, DOWN] == pytest.approx(2 / 3)  # left (1,1), right (1,3)
    assert small.cmdp.costs[6, LEFT] == pytest.approx(1 / 3)  # into (1,1); up, down are ice
    big = setups.frozenlake8x8(horizon=5)
    # 8x8: (2,3) and (4,3) are holes, (5,1), (5,2); index 8·row + col.
    assert big.cmdp.costs[18, RIGHT] == pytest.approx(1 / 3)  # right into (2,3)
    assert big.cmdp.costs[40, RIGHT] == pytest.approx(1 / 3)  # right into (5,1)
    assert big.cmdp.costs[43, LEFT] == pytest.approx(2 / 3)  # left (5,2), up (4,3)
    for setup in (small, big):
        np.testing.assert_array_equal(setup.model.ground_costs[~setup.cmdp.terminal],
                                      setup.cmdp.costs[~setup.cmdp.terminal])


def test_taxi_cost_is_one_for_driving_into_the_centre_column(setups):
    dry, rainy = setups.taxi(horizon=5), setups.taxi(horizon=5, rainy=True)
    encode = dry.env.unwrapped.encode
    cases = [((2, 1), EAST, 1.0, 0.8),  # into (2,2); rainy: 0.1 each to (1,1), (3,1)
             ((1, 2), SOUTH, 1.0, 0.8),  # into (2,2); rainy: east (1,3), west is a wall
             ((3, 2), NORTH, 1.0, 0.8),  # from one dangerous cell into another
             ((0, 1), EAST, 0.0, 0.0),  # wall between columns 1 and 2 in row 0
             ((2, 2), PICKUP, 0.0, 0.0),  # waiting in a dangerous cell is free
             ((2, 2), WEST, 0.0, 0.1)]  # out to (2,1); rainy: 0.1 south into (3,2)
    for (row, col), action, cost, rainy_cost in cases:
        # Every passenger and destination (non-terminal: the passenger is not delivered).
        states = [encode(row, col, p, d) for p in range(5) for d in range(4) if p != d]
        np.testing.assert_allclose(dry.cmdp.costs[states, action], cost)
        np.testing.assert_allclose(rainy.cmdp.costs[states, action], rainy_cost)
        assert dry.model.costs[5 * row + col, action] == pytest.approx(cost)


# --- The bound bites -------------------------------------------------------------------------

@pytest.mark.parametrize("name, optimum, least_cost", [
    ("frozenlake4x4", 0.3479, 0.1243),
    ("frozenlake8x8", 0.6407, 0.1121),
    ("taxi", 7.93, 7 / 6),
])
def test_cost_bound_is_reachable_but_excludes_every_reward_optimal_policy(
        setups, name, optimum, least_cost):
    setup = getattr(setups, name)()
    assert setup.model.min_cost() == 0.0 <= setup.cost_bound
    value, cost = reward_optimal_min_cost(setup.cmdp)
    assert value == pytest.approx(optimum, abs=1e-4)
    assert cost == pytest.approx(least_cost, abs=1e-4)
    assert cost > setup.cost_bound


def test_lp1_on_the_4x4_lake_is_below_the_unconstrained_optimum(setups):
    setup = setups.frozenlake4x4()
    unconstrained, _ = reward_optimal_min_cost(setup.cmdp)
    constrained = solve(setup.cmdp)
    assert constrained.cost <= setup.cost_bound + 1e-9
    assert constrained.value < unconstrained - 0.1  # 0.228 against 0.348
    # LP1 with a loose bound recovers the dynamic-programming optimum.
    assert solve(setup.cmdp.replace(cost_bound=1.0)).value == pytest.approx(unconstrained,
                                                                             abs=1e-6)


# --- Taxi: the naive abstraction, and the one that works -------------------------------------

def test_taxi_position_map_is_rejected_on_the_true_cmdp(setups):
    setup = setups.taxi(horizon=5)
    env, cmdp = setup.env.unwrapped, setup.cmdp
    # The four delivered states (taxi, passenger and destination at one landmark) are terminal.
    delivered = [env.encode(*env.locs[d], d, d) for d in range(4)]
    np.testing.assert_array_equal(np.flatnonzero(cmdp.terminal), sorted(delivered))
    position = setups.taxi_position_phi(setup.env)
    with pytest.raises(InvalidModelError,
                       match=r"ground states 0 and 1 share abstract state 0, but under action "
                             r"0 they reach abstract state 0 with probability 1 and 0"):
        AbstractSafetyModel.from_cmdp(cmdp, position)
    assert tuple(env.decode(0)) == (0, 0, 0, 0) and cmdp.terminal[0]  # delivered at R
    # Terminal states apart (26 blocks): the drop-off still tells the states apart.
    with pytest.raises(InvalidModelError,
                       match=r"ground states 1 and 16 share abstract state 0, but under action "
                             r"5 they reach abstract state 0 with probability 1 and 0"):
        AbstractSafetyModel.from_cmdp(cmdp, np.where(cmdp.terminal, 25, position))
    assert tuple(env.decode(16)) == (0, 0, 4, 0)  # at R carrying a passenger for R


def test_taxi_true_cmdp_has_no_abstraction_coarser_than_merging_its_terminals(setups):
    setup = setups.taxi(horizon=5, exact_abstraction=True)
    assert setup.model.n_abstract == 497
    assert same_partition(setups.coarsest_irrelevant_phi(setup.cmdp), setup.model.phi)


def test_taxi_continuing_model_is_exact_off_the_terminal_states(setups):
    setup = setups.taxi(horizon=5)
    cmdp = setup.cmdp
    relaxed = setups.continuing_cmdp(setup.env, setups.taxi_cost(setup.env), cost_bound=0.5,
                                     horizon=5)
    live = ~cmdp.terminal
    np.testing.assert_array_equal(relaxed.transitions[live], cmdp.transitions[live])
    np.testing.assert_array_equal(relaxed.costs[live], cmdp.costs[live])
    assert not relaxed.terminal.any()
    # Delivered at R, the taxi keeps driving in the relaxed model: south to (1,0).
    south = relaxed.transitions[0, SOUTH]
    assert south[setup.env.unwrapped.encode(1, 0, 0, 0)] == 1.0
    model = AbstractSafetyModel.from_cmdp(relaxed, setups.taxi_position_phi(setup.env))
    np.testing.assert_array_equal(model.transitions, setup.model.transitions)
    np.testing.assert_allclose(model.initial, np.full(25, 1 / 25))


def test_taxi_lifted_policies_cost_at_most_their_abstract_cost(setups):
    setup = setups.taxi(horizon=30)
    model = setup.model
    relaxed = setups.continuing_cmdp(setup.env, setups.taxi_cost(setup.env), cost_bound=0.5,
                                     horizon=30)
    rng = np.random.default_rng(0)
    # Random tables, and one that picks up and drops off at the landmarks R, G, Y, B.
    tables = [rng.dirichlet(np.full(6, 0.5), size=(30, 25)) for _ in range(3)]
    errand = np.zeros((25, 6))
    errand[:, :4] = 0.25
    errand[[0, 4, 20, 23]] = [1 / 12] * 4 + [1 / 3, 1 / 3]
    gaps = []
    for abstract in [*tables, errand]:
        bound = model.abstract_cost(abstract)
        lifted = model.lift(abstract)
        # Exact on the continuing CMDP (Theorem 4.1), an upper bound on the true one.
        assert evaluate(relaxed, lifted).cost == pytest.approx(bound, abs=1e-12)
        true = evaluate(setup.cmdp, lifted).cost
        assert true <= bound + 1e-12
        gaps.append(bound - true)
    # The errand policy delivers now and then and the true episode stops paying there.
    assert gaps[-1] > 1e-4


# --- load_setup's errors ---------------------------------------------------------------------

@pytest.mark.parametrize("spec", ["safe_shield.experiments.toy_text",
                                  "safe_shield.experiments.toy_text:", ":taxi", "a:b:c",
                                  "examples..setups:taxi",
                                  "safe_shield.experiments.toy_text:taxi()", 42])
def test_malformed_spec(spec):
    with pytest.raises(SetupError, match="expected 'module:function'"):
        load_setup(spec)


def test_missing_module():
    with pytest.raises(SetupError, match=r"'examples\.nope:f'.*no module named 'examples\.nope'"):
        load_setup("examples.nope:f")
    with pytest.raises(SetupError, match="no module named 'nowhere_pkg_xyz'"):
        load_setup("nowhere_pkg_xyz.setups:f")


def test_module_with_a_missing_dependency(user_modules):
    with pytest.raises(SetupError, match="needs 'not_installed_pkg_xyz'") as caught:
        load_setup(f"{user_modules[1]}:f")
    assert isinstance(caught.value.__cause__, ModuleNotFoundError)


def test_missing_or_non_callable_function(user_modules):
    with pytest.raises(SetupError, match=r"has no function 'nope'; its functions: .*taxi"):
        load_setup("safe_shield.experiments.toy_text:nope")
    with pytest.raises(SetupError, match="'NOT_A_FUNCTION' is a int, not a function"):
        load_setup(f"{user_modules[0]}:NOT_A_FUNCTION")


def test_the_working_directory_is_searched_and_sys_path_restored(tmp_path, monkeypatch):
    # An installed console script does not put the working directory on sys.path.
    (tmp_path / "cwd_setups_xyz.py").write_text(
        "from safe_shield.experiments.toy_text import frozenlake4x4\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "cwd_setups_xyz", raising=False)
    before = list(sys.path)
    assert load_setup("cwd_setups_xyz:frozenlake4x4", horizon=5).horizon == 5
    assert sys.path == before
    sys.modules.pop("cwd_setups_xyz", None)


def test_unknown_keyword():
    with pytest.raises(SetupError, match=r"does not accept the arguments \['slippery'\].*"
                                         r"taxi\(horizon"):
        load_setup("safe_shield.experiments.toy_text:taxi", slippery=True)


def test_wrong_return_type(user_modules):
    with pytest.raises(SetupError, match=r"'my_user_setups:wrong_type' returned int, not a "
                                         r"UserSetup"):
        load_setup(f"{user_modules[0]}:wrong_type")


def test_setup_function_errors_are_chained(user_modules):
    with pytest.raises(SetupError, match="'my_user_setups:boom' raised RuntimeError: boom") as e:
        load_setup(f"{user_modules[0]}:boom")
    assert isinstance(e.value.__cause__, RuntimeError)
    with pytest.raises(SetupError, match=r"naive_taxi' raised InvalidModelError: .*ground "
                                         r"states 0 and 1") as e:
        load_setup(f"{user_modules[0]}:naive_taxi")
    assert isinstance(e.value.__cause__, InvalidModelError)


def test_mismatched_horizon(user_modules):
    with pytest.raises(SetupError, match=r"'my_user_setups:bad_horizon': the env's TimeLimit is "
                                         r"11 steps but the model's horizon is 10"):
        load_setup(f"{user_modules[0]}:bad_horizon")


# --- UserSetup's checks ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def lake(setups):
    return setups.frozenlake4x4(horizon=10)


def test_user_setup_field_types(lake):
    with pytest.raises(SetupError, match="`name` must be a non-empty string"):
        UserSetup("", lake.env, lake.model, lake.cmdp)
    with pytest.raises(SetupError, match="`env` must be a gymnasium.Env, got str"):
        UserSetup("x", "FrozenLake-v1", lake.model, lake.cmdp)
    with pytest.raises(SetupError, match="`model` must be an AbstractSafetyModel, got"):
        UserSetup("x", lake.env, lake.cmdp, lake.cmdp)
    with pytest.raises(SetupError, match="`cmdp` must be a TabularCMDP or None, got"):
        UserSetup("x", lake.env, lake.model, lake.model)
    assert UserSetup("no cmdp", lake.env, lake.model).cmdp is None  # Monte-Carlo only


def test_user_setup_env_spaces_and_time_limit(lake):
    with pytest.raises(SetupError, match="observation_space must be gymnasium.spaces.Discrete"):
        UserSetup("x", gym.make("CartPole-v1", max_episode_steps=10), lake.model)
    with pytest.raises(SetupError, match=r"Discrete\(64\) does not match the model's 16 ground"):
        UserSetup("x", gym.make("FrozenLake-v1", map_name="8x8", max_episode_steps=10),
                  lake.model)
    with pytest.raises(SetupError, match="no TimeLimit; wrap it with max_episode_steps=10"):
        UserSetup("x", lake.env.unwrapped, lake.model)
    nested = gym.wrappers.TimeLimit(gym.make("FrozenLake-v1", max_episode_steps=20), 10)
    assert time_limit(nested) == 10
    assert UserSetup("nested", nested, lake.model).horizon == 10


def test_user_setup_cmdp_must_match_the_model(lake, setups):
    with pytest.raises(SetupError, match="horizon 11 != the model's 10"):
        UserSetup("x", lake.env, lake.model, lake.cmdp.replace(horizon=11))
    with pytest.raises(SetupError, match=r"cost bound 0\.1 != the model's 0\.05"):
        UserSetup("x", lake.env, lake.model, lake.cmdp.replace(cost_bound=0.1))
    taxi = setups.taxi(horizon=10, cost_bound=0.05)
    with pytest.raises(SetupError, match="has 500 states and 6 actions, the model 16 ground"):
        UserSetup("x", lake.env, lake.model, taxi.cmdp)


def test_user_setup_rejects_a_model_of_another_cmdp(lake, setups):
    phi = lake.model.phi
    doubled = AbstractSafetyModel.from_cmdp(lake.cmdp.replace(costs=2 * lake.cmdp.costs), phi)
    # State 1 = (0,1): LEFT slips down into the hole (1,1) with probability 1/3.
    with pytest.raises(SetupError, match=r"state 1 \(abstract 1\), action 0: cost 0\.333333 in "
                                         r"the CMDP and 0\.666667 in the model"):
        UserSetup("x", lake.env, doubled, lake.cmdp)
    start4 = np.eye(16)[4]
    moved = AbstractSafetyModel.from_cmdp(lake.cmdp.replace(initial=start4), phi)
    with pytest.raises(SetupError, match="initial probability of abstract state 0 is 0, the "
                                         "CMDP's mass on its ground states is 1"):
        UserSetup("x", lake.env, moved, lake.cmdp)
    dry, rainy = setups.taxi(horizon=10), setups.taxi(horizon=10, rainy=True)
    with pytest.raises(SetupError, match=r"non-terminal state \d+ .* reaches abstract state"):
        UserSetup("x", dry.env, rainy.model, dry.cmdp)


def test_user_setup_rejects_an_unreachable_bound(lake):
    # Every action at the start state costs 1, and every episode starts there.
    costs = np.zeros((16, 4))
    costs[0] = 1.0
    at_start = lake.cmdp.replace(costs=costs)
    model = AbstractSafetyModel.from_cmdp(at_start, lake.model.phi)
    assert model.min_cost() >= 1.0
    with pytest.raises(SetupError, match=r"no policy meets the cost bound 0\.05: the least "
                                         r"expected cost in the abstract model is 1\.\d+"):
        UserSetup("x", lake.env, model, at_start)


# --- Under the shield ------------------------------------------------------------------------

def test_a_loaded_setup_runs_under_the_shield():
    from safe_shield import SafeWrapper

    setup = load_setup("safe_shield.experiments.toy_text:frozenlake4x4", horizon=8)
    wrapper = SafeWrapper(setup.env, setup.model, seed=0)
    for k in range(2):
        obs, _ = wrapper.reset(seed=k)
        assert evaluate(setup.cmdp, wrapper.executed_policy).cost <= setup.cost_bound + 1e-9
        done = False
        while not done:
            obs, _, terminated, truncated, info = wrapper.step(setup.env.action_space.sample())
            done = terminated or truncated
