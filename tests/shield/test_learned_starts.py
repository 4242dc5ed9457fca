"""The shield learns the start within each abstract start block (docs/design.md §3.5)."""

from __future__ import annotations

import numpy as np
import pytest
from shield_cases import TableProvider
from start_cases import COST_BOUND, HORIZON, condition_cmdp, condition_model, condition_proposal

from safe_shield import ConfidenceConfig, ReplayWarning
from safe_shield._io import read_sealed_any, write_sealed
from safe_shield.errors import DamagedFileError, InvalidStateError
from safe_shield.shield import EpisodeMode, SafeWrapper
from safe_shield_envs.base import TabularEnv

EPISODES, WARM_UP = 300, 150


def _shield(**kwargs) -> tuple[SafeWrapper, object]:
    cmdp = condition_cmdp()
    proposal = condition_proposal()
    wrapper = SafeWrapper(TabularEnv(cmdp), condition_model(cmdp), TableProvider(proposal),
                          horizon=HORIZON, seed=5, **kwargs)
    return wrapper, cmdp


def _run(wrapper: SafeWrapper, episodes: int, first_seed: int = 0) -> list:
    provider = wrapper.provider
    plans = []
    for k in range(episodes):
        obs, _ = wrapper.reset(seed=first_seed + k)
        plans.append(wrapper.episode_plan)
        state, t, done = int(obs), 0, False
        while not done:
            obs, _, terminated, truncated, _ = wrapper.step(provider.act(state, t))
            state, t, done = int(obs), t + 1, terminated or truncated
    return plans


def test_a_safe_proposal_is_certified_once_the_starts_are_learned() -> None:
    """Exact cost 0.6ĉ, adversarial start 1.33ĉ: certified in >= 90% of the episodes after the
    warm-up without `initial=`, and no episode's policy above ĉ in exact expected cost."""
    wrapper, cmdp = _shield()
    assert wrapper.learns_starts
    plans = _run(wrapper, EPISODES)
    late = [plan.mode is EpisodeMode.CERTIFIED for plan in plans[WARM_UP:]]
    assert np.mean(late) >= 0.9
    costs = [plan.expected(cmdp)[0] for plan in plans]
    assert max(costs) <= COST_BOUND + 1e-9
    assert wrapper.starts.total == EPISODES


def test_a_stated_start_certifies_from_the_first_episode_and_learns_nothing() -> None:
    wrapper, cmdp = _shield(initial=condition_cmdp().initial)
    assert not wrapper.learns_starts and wrapper.start_set() is None
    plans = _run(wrapper, 5)
    assert all(plan.mode is EpisodeMode.CERTIFIED for plan in plans)
    assert plans[0].worst_case_cost == pytest.approx(0.45)


def test_the_lp_methods_certify_over_the_same_start_set() -> None:
    recursion, _ = _shield()
    highs, _ = _shield(method="highs")
    assert highs.learns_starts
    for wrapper in (recursion, highs):
        _run(wrapper, 60)
    assert np.array_equal(highs.starts.counts, recursion.starts.counts)
    assert highs.certify(condition_proposal()).worst_case_cost == pytest.approx(
        recursion.certify(condition_proposal()).worst_case_cost, abs=1e-7)


def test_the_start_set_spends_its_share_of_delta_and_the_boxes_the_rest() -> None:
    wrapper, _ = _shield(confidence=ConfidenceConfig(delta=0.1))
    _run(wrapper, 3)
    reference = wrapper.counts.confidence_set(ConfidenceConfig(delta=0.09), horizon=HORIZON,
                                              reward_range=(0.0, 0.0), cost_range=(0.0, 1.0),
                                              terminal=wrapper.terminal)
    assert np.array_equal(wrapper.confidence_set().table.entry_upper,
                          reference.table.entry_upper)
    mine = wrapper.starts.start_set(wrapper.model.phi, wrapper.model.initial, 0.01)
    assert np.array_equal(wrapper.start_set().upper, mine.upper)


def test_a_replayed_start_is_not_counted() -> None:
    wrapper, _ = _shield()
    _run(wrapper, 3)
    with pytest.warns(ReplayWarning):
        _run(wrapper, 2)  # seeds 0 and 1 again
    assert wrapper.starts.total == 3


def test_the_start_counts_are_saved_and_loaded(tmp_path) -> None:
    wrapper, _ = _shield()
    _run(wrapper, 40)
    path = tmp_path / "shield.state"
    wrapper.save(path)
    fresh, _ = _shield()
    fresh.load(path)
    assert np.array_equal(fresh.starts.counts, wrapper.starts.counts)
    assert np.array_equal(fresh.start_set().upper, wrapper.start_set().upper)
    state = wrapper.state_dict()
    state["starts"] = state["starts"][:-1]
    with pytest.raises(InvalidStateError, match="starts"):
        fresh.load_state_dict(state)
    state["starts"] = np.zeros(wrapper.model.n_states, dtype=np.int64)
    with pytest.raises(InvalidStateError, match="fewer than the 40 finished episodes"):
        fresh.load_state_dict(state)


def test_a_state_file_of_the_version_before_the_start_counts_is_refused(tmp_path) -> None:
    wrapper, _ = _shield()
    _run(wrapper, 2)
    path = tmp_path / "shield.state"
    wrapper.save(path)
    kind, _, payload = read_sealed_any(path, "")
    write_sealed(path, payload, kind=kind, version=3)
    fresh, _ = _shield()
    with pytest.raises(DamagedFileError, match="format version 3, this safe_shield reads "
                                               "version 4"):
        fresh.load(path)
