"""The shield runs the model-mismatch monitor on its own counts after every episode."""

from __future__ import annotations

import warnings

import gymnasium as gym
import pytest
from mismatch_cases import factored_wrong_model

import safe_shield  # noqa: F401  (registers the envs)
from safe_shield import AbstractSafetyModel
from safe_shield.monitor import MismatchMonitor, ModelMismatchError, ModelMismatchWarning
from safe_shield.shield import SafeWrapper


def _play(wrapper: SafeWrapper, episodes: int, first_seed: int = 0) -> None:
    for k in range(first_seed, first_seed + episodes):
        wrapper.reset(seed=k)
        done = False
        while not done:
            *_, terminated, truncated, _ = wrapper.step(0)
            done = terminated or truncated


def test_a_wrong_abstract_model_is_flagged_once_and_a_right_one_never() -> None:
    # monitor="warn" goes on after the warning (the default stops: test_mismatch_response.py).
    env = gym.make("AlwaysSafe/Factored-v0")
    wrong = SafeWrapper(env, factored_wrong_model(env), seed=0, monitor="warn")
    with pytest.warns(ModelMismatchWarning, match=r"abstract state 0") as caught:
        _play(wrong, 200)
    # Once per visited pair: the least-cost π_A plays one action at x = 0.
    assert len([w for w in caught if issubclass(w.category, ModelMismatchWarning)]) == 1
    right_env = gym.make("AlwaysSafe/Factored-v0")
    right = SafeWrapper(right_env, AbstractSafetyModel.from_env(right_env), seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelMismatchWarning)
        _play(right, 2000)


def test_raise_mode_and_off() -> None:
    env = gym.make("AlwaysSafe/Factored-v0")
    strict = SafeWrapper(env, factored_wrong_model(env), seed=0, monitor="raise")
    with pytest.raises(ModelMismatchError):
        _play(strict, 200)
    quiet_env = gym.make("AlwaysSafe/Factored-v0")
    quiet = SafeWrapper(quiet_env, factored_wrong_model(quiet_env), seed=0, monitor=None)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelMismatchWarning)
        _play(quiet, 200)
    assert quiet.monitor is None


def test_a_resumed_shield_does_not_warn_again(tmp_path) -> None:
    env = gym.make("AlwaysSafe/Factored-v0")
    model = factored_wrong_model(env)
    first = SafeWrapper(env, model, seed=0, monitor="warn")
    with pytest.warns(ModelMismatchWarning):
        _play(first, 200)
    first.save(tmp_path / "shield.save")
    again = SafeWrapper(gym.make("AlwaysSafe/Factored-v0"), model, seed=0, monitor="warn")
    again.load(tmp_path / "shield.save")
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelMismatchWarning)
        _play(again, 20, first_seed=200)  # seeds 0..199 would replay the first run's stream
    assert isinstance(again.monitor, MismatchMonitor)
    assert again.statistics.void_episodes == first.statistics.void_episodes + 20
