"""save() during an episode: what the episode has seen is saved, and the episode goes on."""

from __future__ import annotations

import gymnasium as gym
import pytest
from fault_cases import CMDPEnv, GivenProvider, always, chain, identity_model, run_episode

from safe_shield.shield import SafeWrapper


def test_save_during_an_episode_keeps_its_steps_and_lets_it_go_on(tmp_path) -> None:
    """SB3's learn(n) stops mid-episode: the file holds every transition counted so far, the
    saving wrapper's episode is not disturbed, and a loading wrapper starts with a reset."""
    cmdp = chain()

    def shield() -> SafeWrapper:
        return SafeWrapper(CMDPEnv(cmdp), identity_model(cmdp),
                           GivenProvider(always(1, cmdp)), horizon=4, seed=0)

    wrapper = shield()
    run_episode(wrapper, lambda s, t: 1, seed=0)
    wrapper.reset()
    wrapper.step(1)
    wrapper.save(tmp_path / "shield.state")
    restored = shield()
    restored.load(tmp_path / "shield.state")
    assert restored.statistics == wrapper.statistics  # 5 steps, 1 finished episode
    assert (restored.statistics.steps, restored.statistics.episodes) == (5, 1)
    assert restored.counts.matrix.sum() == 5 and restored.counts.episodes == 1
    assert restored.starts.total == 2  # the episode in progress was begun: its start counts
    with pytest.raises(gym.error.ResetNeeded):
        restored.step(1)
    for _ in range(3):
        *_, info = wrapper.step(1)
    assert info["shield"]["episode"]["steps"] == 4  # the saving wrapper's episode went on
    run_episode(restored, lambda s, t: 1, seed=1)
    assert restored.statistics.episodes == 2 and restored.counts.episodes == 2
