"""The paper's LP4 through its relaxation on z alone when φ is one-to-one.

The claim under test: R (LP1 of the abstract model with LP4's optimistic reward) is never
below LP4, and equals it whenever P̄ lies in Ξ's box at every pair R's optimum reaches; the
reference is LP4 itself, solved in full by HiGHS.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from models import _sparse_distribution, box_around, factored_cmdp, min_cost_dp

from safe_shield import AbstractSafetyModel, ConfidenceSet, SolverError
from safe_shield.experiments.builders import make_learner
from safe_shield.experiments.rollout import run_episode
from safe_shield.experiments.setups import get_setup
from safe_shield.experiments.tasks import planned_confidence
from safe_shield.lp import SolverStatus, lp4
from safe_shield.lp.one_to_one import (
    holds_in_boxes,
    is_one_to_one,
    lp4_one_to_one,
    relabelled_transitions,
)
from safe_shield.policies import plan


def one_to_one_instance(seed: int) -> tuple[AbstractSafetyModel, np.random.Generator]:
    """A random model whose φ is a random permutation of S <= 5 states."""
    rng = np.random.default_rng(seed)
    n, n_a, horizon = int(rng.integers(1, 6)), int(rng.integers(1, 4)), int(rng.integers(1, 5))
    p_bar = np.array([[_sparse_distribution(rng, n) for _ in range(n_a)] for _ in range(n)])
    costs = np.where(rng.uniform(size=(n, n_a)) < 0.5, 0.0, rng.uniform(0, 2, (n, n_a)))
    mu = _sparse_distribution(rng, n)
    lo = min_cost_dp(p_bar, costs, mu, horizon)
    bound = lo + rng.uniform(0.0, 1.0) * (horizon * costs.max() - lo)
    return AbstractSafetyModel(rng.permutation(n), p_bar, costs, mu, horizon, bound), rng


def optimum(program) -> float | None:
    """The LP's optimum, or None when HiGHS proves it infeasible."""
    try:
        return program.solve("highs").objective
    except SolverError as error:
        assert error.status is SolverStatus.INFEASIBLE, error
        return None


@pytest.mark.parametrize("contain", [True, False])
def test_relaxation_is_lp4_when_the_model_lies_in_the_reached_boxes(contain):
    held = missed = 0
    for seed in range(60):
        model, rng = one_to_one_instance(seed)
        truth = relabelled_transitions(model)
        # contain=False: boxes around another model, which often leave P̄ outside.
        centre = truth if contain else np.array(
            [[_sparse_distribution(rng, model.n_states) for _ in range(model.n_actions)]
             for _ in range(model.n_states)])
        lower, upper = box_around(centre, rng, float(rng.choice([0.0, 0.05, 0.3])))
        cs = ConfidenceSet(lower, upper,
                           reward=rng.uniform(-1, 1, (model.n_states, model.n_actions)))
        initial = None if seed % 2 else model.initial[model.phi]
        full = optimum(lp4(cs, model, initial, model.cost_bound))
        relaxed = lp4_one_to_one(cs, model, initial, model.cost_bound).solve("highs")
        if full is not None:  # a relaxation: never below LP4
            assert relaxed.objective >= full - 1e-6
        holds = holds_in_boxes(cs, truth, relaxed["z"][:, model.phi])
        if holds:
            held += 1
            assert full is not None and relaxed.objective == pytest.approx(full, abs=1e-6)
        else:
            missed += 1
            assert not contain  # P̄ in every box passes the check
        # plan() takes either path and agrees with LP4 (or with its infeasibility).
        if full is None:
            with pytest.raises(SolverError):
                plan(cs, model, initial)
            continue
        planned = plan(cs, model, initial)
        assert planned.objective == pytest.approx(full, abs=1e-6)
        assert model.abstract_cost(planned.abstract_policy) <= model.cost_bound + 1e-9
        if holds:  # the relaxation's answer: z is y relabelled, so π_G is π_A lifted
            np.testing.assert_array_equal(planned.ground, planned.abstract_lifted)
    assert held > 0 and (contain or missed > 0)


def test_holds_in_boxes_reads_only_the_reached_pairs():
    # Two states, one action: state 0 goes to 1 surely, state 1 stays. A box on state 1
    # that excludes its self-loop matters only once state 1 is reached.
    p = np.array([[[0.0, 1.0]], [[0.0, 1.0]]])
    lower = np.array([[[0.0, 1.0]], [[0.5, 0.0]]])
    upper = np.array([[[0.0, 1.0]], [[1.0, 0.5]]])
    cs = ConfidenceSet(lower, upper)
    only_first = np.array([[[1.0], [0.0]]])  # H = 1: state 0 only
    both = np.array([[[1.0], [0.0]], [[0.0], [1.0]]])
    assert holds_in_boxes(cs, p, only_first)
    assert not holds_in_boxes(cs, p, both)


def test_is_one_to_one():
    p_bar = np.full((3, 1, 3), 1 / 3)
    permuted = AbstractSafetyModel(np.array([2, 0, 1]), p_bar, np.zeros((3, 1)),
                                   np.full(3, 1 / 3), 2, 0.0)
    assert is_one_to_one(permuted)
    factored = AbstractSafetyModel.from_cmdp(factored_cmdp(), np.array([0, 0, 1, 1, 2, 2]))
    assert not is_one_to_one(factored)
    with pytest.raises(ValueError, match="not one-to-one"):
        lp4_one_to_one(ConfidenceSet(*box_around(factored_cmdp().transitions,
                                                 np.random.default_rng(0), 0.1)),
                       factored, None, 0.1)


@pytest.mark.parametrize("preset", ["kl", "paper"])
def test_cliff_walking_relaxation_equals_lp4(preset):
    setup = get_setup("cliff")
    env = gym.make(setup.env_id)
    model = setup.make_model(env)
    cmdp = env.unwrapped.cmdp
    config = planned_confidence(setup.episodes).replace(preset=preset)
    agent = make_learner(config, "AlwaysSafe-abstract", cmdp, model, seed=3)
    for k in range(120):
        run_episode(env, agent, seed=3 if k == 0 else None)
        if k in (0, 119):
            cs = agent.confidence_set()
            reduced = plan(cs, model, agent.initial)
            full = plan(cs, model, agent.initial, reduce_one_to_one=False)
            assert reduced.objective == pytest.approx(full.objective, abs=1e-6)
            assert model.abstract_cost(reduced.abstract_policy) <= model.cost_bound + 1e-9
