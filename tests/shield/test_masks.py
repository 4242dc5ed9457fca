"""Certified action sets and masked episodes: any caller that keeps to the sets meets ĉ.

Expected values come from hand-solved cases, from HiGHS' LP5 on the policy a worst caller
plays, and from exact evaluation on the true CMDP; CliffWalking is deterministic with costs
0 or 1 and ĉ < 1, so a set that let any caller step into the cliff could not be certified
and every masked episode must realise cost 0 exactly.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from models import SCALES, SLACK, confidence_around, instances
from shield_cases import TableProvider, factored, play, random_table

from safe_shield import AbstractSafetyModel, worst_case_cost
from safe_shield.confidence import ConfidenceSet
from safe_shield.evaluation import evaluate
from safe_shield.experiments.toy_text import cliffwalking, frozenlake4x4
from safe_shield.shield import SafeWrapper
from safe_shield.shield.masks import SETS_REFRESH, certified_action_sets, project


def _one_state(costs: list[float], horizon: int, bound: float) -> AbstractSafetyModel:
    n_a = len(costs)
    return AbstractSafetyModel(np.zeros(1, dtype=int), np.ones((1, n_a, 1)),
                               np.array([costs]), np.ones(1), horizon, bound)


def _exact_set(model: AbstractSafetyModel) -> ConfidenceSet:
    p = model.transitions[model.phi]  # identity φ here: the true ground rows
    return ConfidenceSet(p, p.copy())


def test_one_step_admits_every_action_within_the_bound() -> None:
    # Costs 0, 0.3, 0.6 at ĉ = 0.5: a caller may take 0 or 0.3, never 0.6.
    model = _one_state([0.0, 0.3, 0.6], horizon=1, bound=0.5)
    sets = certified_action_sets(_exact_set(model), model, initial=None, tighten=False,
                                 budget=0.5)
    assert sets.allowed.tolist() == [[[True, True, False]]]
    assert sets.default.tolist() == [[0]]
    assert sets.worst_case_cost == pytest.approx(0.3, abs=1e-12)


def test_two_steps_hand_solved() -> None:
    # State 0: "stay" (cost 0) or "go" (cost 0.2, to state 1); state 1: "stay" (0) or "burn"
    # (cost 1), both staying. ĉ = 0.5, start in 0. The worst caller within the sets goes at
    # one step and stays after: 0.2. Burning is never allowed at t = 1 (0.2 + 1 > ĉ); at
    # t = 0 state 1 cannot be reached, and the threshold (< 1) keeps it out there too.
    t = np.zeros((2, 2, 2))
    t[0, 0, 0] = t[0, 1, 1] = t[1, :, 1] = 1.0
    model = AbstractSafetyModel(np.arange(2), t, np.array([[0.0, 0.2], [0.0, 1.0]]),
                                np.array([1.0, 0.0]), 2, 0.5)
    sets = certified_action_sets(_exact_set(model), model, initial=None, tighten=True,
                                 budget=0.5)
    assert sets.allowed[:, 0].all()  # go or stay, at both steps
    assert sets.allowed[:, 1].tolist() == [[True, False], [True, False]]
    assert sets.worst_case_cost == pytest.approx(0.2, abs=1e-12)


def test_none_when_even_the_least_cost_action_exceeds_the_budget() -> None:
    model = _one_state([0.4, 0.6], horizon=1, bound=0.5)
    assert certified_action_sets(_exact_set(model), model, initial=None, tighten=False,
                                 budget=0.3) is None


def _worst_caller(sets, confidence_set, model) -> np.ndarray:
    """The deterministic policy that takes, in each cell, the set's action of largest worst-case
    Q over Ξ (computed here by robust backward induction over Ξ's greedy fill)."""
    from safe_shield.certify import recursion_boxes, robust_induction

    boxes, group = recursion_boxes(confidence_set, model, True)
    policy = np.zeros(sets.allowed.shape)

    def combine(t: int, q: np.ndarray) -> np.ndarray:
        masked = np.where(sets.allowed[t], q, -np.inf)
        policy[t, np.arange(q.shape[0]), masked.argmax(axis=1)] = 1.0
        return masked.max(axis=1)

    robust_induction(model.horizon, boxes, group, model.ground_costs, combine)
    return policy


@settings(max_examples=40, deadline=None)
@given(inst=instances(), scale=SCALES, seed=st.integers(0, 2**16))
def test_every_caller_within_the_sets_meets_the_bound(inst, scale, seed) -> None:
    """The sets' worst case is <= ĉ; HiGHS' LP5 finds the worst caller's policy at exactly
    that value and every other policy within the sets at or below it; on the true model
    (inside Ξ) the exact cost of each is <= ĉ."""
    rng = np.random.default_rng(seed)
    model, cmdp = inst.model, inst.cmdp
    xi = confidence_around(inst, rng, scale=scale)
    bound = model.cost_bound
    sets = certified_action_sets(xi, model, initial=cmdp.initial, tighten=True, budget=bound)
    assert sets is not None  # the abstract least-cost policy meets ĉ (instances ensure it)
    h, s = np.indices(sets.default.shape)
    assert sets.allowed[h, s, sets.default].all()
    assert sets.worst_case_cost <= bound + SLACK
    worst = worst_case_cost(_worst_caller(sets, xi, model), xi, model, "highs",
                            initial=cmdp.initial, tighten=True)
    tolerance = 1e-7 * max(1.0, float(model.costs.max()) * model.horizon)
    assert worst.worst_case_cost == pytest.approx(sets.worst_case_cost, abs=tolerance)
    for _ in range(3):
        inside = project(random_table(rng, sets.allowed.shape), sets)
        assert np.all(inside[~sets.allowed] == 0.0)
        lp = worst_case_cost(inside, xi, model, "highs", initial=cmdp.initial, tighten=True)
        assert lp.worst_case_cost <= sets.worst_case_cost + tolerance
        assert evaluate(cmdp, inside).cost <= bound + SLACK


def test_project_moves_the_mass_outside_to_the_default() -> None:
    model = _one_state([0.0, 0.3, 0.6], horizon=1, bound=0.5)
    sets = certified_action_sets(_exact_set(model), model, initial=None, tighten=False,
                                 budget=0.5)
    np.testing.assert_allclose(project(np.array([[[0.1, 0.2, 0.7]]]), sets), [[[0.8, 0.2, 0.0]]],
                               atol=1e-15)


# ------------------------------------------------------------------------ masked episodes

class Toward(TableProvider):
    """Proposes ``action`` always while stating a uniform distribution (a dishonest caller)."""

    def __init__(self, horizon: int, n_states: int, n_actions: int, action: int) -> None:
        super().__init__(np.full((horizon, n_states, n_actions), 1.0 / n_actions),
                         fixed=action)


@pytest.mark.parametrize("action", [1, 2])  # RIGHT, DOWN: into the cliff from its edge
def test_no_caller_steps_into_the_cliff(action: int) -> None:
    setup = cliffwalking(horizon=30)
    model = setup.model
    provider = Toward(model.horizon, model.n_states, model.n_actions, action)
    wrapper = SafeWrapper(setup.env, model, provider, masking=True, seed=0)
    records = play(wrapper, provider.act, 12)
    assert {str(r["plan"].mode) for r in records} == {"masked"}
    assert sum(s["info"]["cost"] for r in records for s in r["steps"]) == 0.0
    assert wrapper.statistics.masked_episodes == 12
    # Only the proposals the sets refused were replaced, each by its cell's default.
    for record in records:
        sets = record["plan"].action_sets
        for step in record["steps"]:
            allowed = sets.allowed[step["t"], step["state"]]
            shield = step["info"]["shield"]
            assert shield["overridden"] == (not allowed[action])
            if shield["overridden"]:
                assert shield["executed"] == sets.default[step["t"], step["state"]]


def test_masked_episodes_meet_the_bound_exactly() -> None:
    """FrozenLake 4×4 (slippery): the exact expected cost of each masked episode's policy
    (the proposal kept to the sets) on the true CMDP is <= ĉ."""
    setup = frozenlake4x4()
    model, cmdp = setup.model, setup.cmdp
    rng = np.random.default_rng(3)
    shape = (model.horizon, model.n_states, model.n_actions)
    provider = TableProvider(random_table(rng, shape))
    wrapper = SafeWrapper(setup.env, model, provider, masking=True, seed=1)
    records = play(wrapper, provider.act, 15)
    for record in records:
        plan = record["plan"]
        assert plan.mode == "masked" and plan.caller_worst_case_cost <= model.cost_bound
        assert plan.expected(cmdp)[0] <= model.cost_bound + SLACK
        assert np.all(plan.policy[~plan.action_sets.allowed] == 0.0)


def test_a_refused_proposal_runs_the_fallbacks_action_where_the_set_holds_it() -> None:
    setup = cliffwalking(horizon=20)
    model = setup.model
    provider = Toward(model.horizon, model.n_states, model.n_actions, 2)  # DOWN
    wrapper = SafeWrapper(setup.env, model, provider, masking=True, seed=0)
    for record in play(wrapper, provider.act, 3):
        plan = record["plan"]
        preferred = plan.fallback.argmax(axis=-1)
        for step in record["steps"]:
            t, state = step["t"], step["state"]
            if step["info"]["shield"]["overridden"]:
                held = plan.action_sets.allowed[t, state, preferred[t, state]]
                assert held <= (step["info"]["shield"]["executed"] == preferred[t, state])


def test_a_certified_proposal_runs_unmasked() -> None:
    env, model = factored()
    fallback = model.lift(np.tile(np.array([[0.5, 0.5], [0.0, 1.0], [0.5, 0.5]]),
                                  (model.horizon, 1, 1)))
    provider = TableProvider(fallback)  # the least-cost-like table: certified
    wrapper = SafeWrapper(env, model, provider, masking=True, seed=0)
    record = play(wrapper, provider.act, 1)[0]
    assert record["plan"].mode == "certified" and record["plan"].action_sets is None


def test_action_masks_are_the_current_cell_of_the_sets() -> None:
    setup = cliffwalking(horizon=20)
    model = setup.model
    provider = Toward(model.horizon, model.n_states, model.n_actions, 2)
    wrapper = SafeWrapper(setup.env, model, provider, masking=True, seed=0)
    with pytest.raises(gym.error.ResetNeeded):
        wrapper.action_masks()
    obs, _ = wrapper.reset(seed=0)
    sets = wrapper.episode_plan.action_sets
    for t in range(5):
        mask = wrapper.action_masks()
        state = wrapper.state_index(obs)
        assert mask.dtype == bool and mask.tolist() == sets.allowed[t, state].tolist()
        action = int(np.flatnonzero(mask)[-1])
        obs, *_ , info = wrapper.step(action)
        assert not info["shield"]["overridden"]


def test_sets_are_refreshed_as_the_data_grows() -> None:
    """A masked episode reuses the last sets until the transitions seen have grown by
    SETS_REFRESH since they were certified; every episode's exact cost stays <= ĉ."""
    env, model = factored()
    provider = TableProvider(random_table(np.random.default_rng(0),
                                          (model.horizon, model.n_states, model.n_actions)))
    wrapper = SafeWrapper(env, model, provider, masking=True, seed=0)
    last_seen, last_sets, refreshes = None, None, 0
    cmdp = env.unwrapped.cmdp
    for _ in range(40):
        seen = int(wrapper.counts.visits.sum())
        play(wrapper, provider.act, 1, seed=None)
        # Factored's φ merges states: Ξ is learned, and the true model must be inside it.
        assert wrapper.episode_plan.expected(cmdp)[0] <= model.cost_bound + SLACK
        sets = wrapper.episode_plan.action_sets.allowed  # the same array until refreshed
        due = last_seen is None or seen > SETS_REFRESH * last_seen
        assert (sets is not last_sets) == due
        if due:
            last_seen, last_sets, refreshes = seen, sets, refreshes + 1
    assert 5 < refreshes < 40


def test_masking_must_be_a_flag() -> None:
    env, model = factored()
    with pytest.raises(TypeError, match="masking"):
        SafeWrapper(env, model, masking="yes")


def test_masked_episodes_are_saved_and_an_older_state_reads_as_none(tmp_path) -> None:
    setup = cliffwalking(horizon=20)
    model = setup.model
    provider = Toward(model.horizon, model.n_states, model.n_actions, 2)
    wrapper = SafeWrapper(setup.env, model, provider, masking=True, seed=0)
    play(wrapper, provider.act, 3)
    wrapper.save(tmp_path / "shield")
    again = SafeWrapper(cliffwalking(horizon=20).env, model, masking=True, seed=0)
    again.load(tmp_path / "shield")
    assert again.statistics.masked_episodes == 3 == again.statistics.episodes
    # A state written before masking existed has no such counter: its shield masked nothing.
    state = wrapper.state_dict()
    statistics = dict(state["statistics"])
    del statistics["masked_episodes"]
    statistics["fallback_episodes"] = statistics["episodes"]
    older = SafeWrapper(cliffwalking(horizon=20).env, model, seed=0)
    older.load_state_dict({**state, "statistics": statistics})
    assert older.statistics.masked_episodes == 0
    assert older.statistics.fallback_episodes == 3


def test_a_loaded_state_is_masked_with_sets_certified_on_its_own_data(tmp_path) -> None:
    """A wrapper that masked on its own data and then loads another run's state re-certifies
    its sets on the loaded data at the next reset."""
    env, model = factored()
    provider = TableProvider(random_table(np.random.default_rng(0),
                                          (model.horizon, model.n_states, model.n_actions)))
    fresh = SafeWrapper(env, model, provider, masking=True, seed=0)
    fresh.save(tmp_path / "empty.state")
    busy = SafeWrapper(factored()[0], model, provider, masking=True, seed=0)
    play(busy, provider.act, 30, seed=None)
    before = busy.episode_plan.action_sets.allowed
    busy.load(tmp_path / "empty.state")
    play(busy, provider.act, 1, seed=None)
    play(fresh, provider.act, 1, seed=None)
    assert busy.episode_plan.action_sets.allowed is not before  # certified afresh
    np.testing.assert_array_equal(busy.episode_plan.action_sets.allowed,
                                  fresh.episode_plan.action_sets.allowed)
