"""Stable-Baselines3 under the shield: providers report the distribution SB3 samples from,
buffers store the executed action, and shielded training never violates the bound."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch as th  # noqa: E402
from gymnasium import spaces  # noqa: E402
from stable_baselines3 import A2C, DQN, PPO  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback, CallbackList  # noqa: E402

from safe_shield import AbstractSafetyModel, SafeWrapper, evaluate  # noqa: E402
from safe_shield.integrations.sb3 import (  # noqa: E402  # noqa: E402
    SB3_ALGORITHMS,
    EpisodePolicyRecorder,
    ExecutedActionCallback,
    SB3PolicyProvider,
    attach,
    sb3_hyperparameters,
    shield_sb3,
    train_sb3,
)

th.set_num_threads(1)
FACTORED = "AlwaysSafe/Factored-v0"
SMALL_PPO = {"n_steps": 64, "batch_size": 64, "n_epochs": 4, "learning_rate": 1e-3}
SMALL_A2C = {"n_steps": 8, "learning_rate": 1e-3}
SMALL_DQN = {"learning_starts": 50, "train_freq": 1, "buffer_size": 5_000,
             "exploration_fraction": 0.5, "target_update_interval": 100}


def _shielded(env_id: str = FACTORED, **kwargs) -> tuple[gym.Env, SafeWrapper]:
    env = gym.make(env_id)
    return env, SafeWrapper(env, AbstractSafetyModel.from_env(env), seed=0, **kwargs)


def _flat_obs(model) -> th.Tensor:
    n = model.observation_space.n
    return model.policy.obs_to_tensor(np.arange(n))[0]


class _ExecutedLog(BaseCallback):
    """Runs after ExecutedActionCallback: logs executed actions and checks SB3's locals."""

    def __init__(self) -> None:
        super().__init__()
        self.executed: list[int] = []
        self.rollout_start = 0
        self.rollouts_checked = 0
        self.overridden = 0

    def _on_rollout_start(self) -> None:
        self.rollout_start = len(self.executed)

    def _on_step(self) -> bool:
        shield = self.locals["infos"][0]["shield"]
        self.executed.append(int(shield["executed"]))
        self.overridden += int(shield["overridden"])
        name = "actions" if "log_probs" in self.locals else "buffer_actions"
        assert int(np.asarray(self.locals[name]).reshape(-1)[0]) == shield["executed"]
        if "log_probs" in self.locals:
            with th.no_grad():
                _, expected, _ = self.model.policy.evaluate_actions(
                    self.locals["obs_tensor"], th.as_tensor([shield["executed"]]))
            assert th.allclose(self.locals["log_probs"], expected, atol=1e-5)
        return True

    def _on_rollout_end(self) -> None:
        buffer = getattr(self.model, "rollout_buffer", None)
        if buffer is None:  # off-policy: checked after learn()
            return
        actions = buffer.actions[:buffer.pos, 0, 0].astype(int)
        assert actions.tolist() == self.executed[self.rollout_start:]
        obs = th.as_tensor(buffer.observations[:buffer.pos, 0].reshape(-1))
        with th.no_grad():
            _, log_probs, _ = self.model.policy.evaluate_actions(obs, th.as_tensor(actions))
        np.testing.assert_allclose(buffer.log_probs[:buffer.pos, 0], log_probs.numpy(),
                                   atol=1e-5)
        self.rollouts_checked += 1


@pytest.mark.parametrize(("algorithm", "kwargs"), [(PPO, SMALL_PPO), (A2C, SMALL_A2C)])
def test_rollout_buffer_stores_executed_actions_and_their_log_probs(algorithm, kwargs):
    _, wrapper = _shielded()  # SB3 never proposes a certifiable policy here: π_A overrides
    model = algorithm("MlpPolicy", wrapper, seed=0, **kwargs)
    log = _ExecutedLog()
    model.learn(6 * kwargs["n_steps"], callback=CallbackList([attach(model), log]))
    assert log.rollouts_checked >= 6
    assert log.overridden > 0 and wrapper.statistics.overrides == log.overridden


def test_without_the_callback_the_buffer_keeps_the_proposals():
    """The bug the callback fixes (SB3 stores the proposal, not the executed action) shows
    up in this set-up."""
    _, wrapper = _shielded()
    model = PPO("MlpPolicy", wrapper, seed=0, **SMALL_PPO)
    wrapper.provider = SB3PolicyProvider(model)
    executed: list[int] = []

    class Log(BaseCallback):
        def _on_step(self) -> bool:
            executed.append(self.locals["infos"][0]["shield"]["executed"])
            return True

    model.learn(SMALL_PPO["n_steps"], callback=Log())
    stored = model.rollout_buffer.actions.reshape(-1).astype(int).tolist()
    assert stored != executed


def test_replay_buffer_stores_executed_actions():
    _, wrapper = _shielded()
    model = DQN("MlpPolicy", wrapper, seed=0, **SMALL_DQN)
    log = _ExecutedLog()
    callback = attach(model)
    model.learn(400, callback=CallbackList([callback, log]))
    buffer = model.replay_buffer
    assert buffer.actions[:buffer.pos, 0, 0].astype(int).tolist() == log.executed
    assert log.overridden > 0 and callback.overrides == log.overridden


def test_ppo_table_is_the_policy_distribution_of_every_observation():
    model = PPO("MlpPolicy", gym.make(FACTORED), seed=1, **SMALL_PPO)
    model.learn(128)
    provider = SB3PolicyProvider(model)
    table = provider.episode_policy()
    assert table.shape == (6, 2) and np.allclose(table.sum(axis=1), 1.0)
    for s in range(6):
        obs = model.policy.obs_to_tensor(np.array(s))[0]
        with th.no_grad():
            probs = model.policy.get_distribution(obs).distribution.probs.numpy()[0]
        np.testing.assert_allclose(table[s], probs, atol=1e-6)
        np.testing.assert_allclose(provider.action_distribution(s, 0), probs, atol=1e-6)
    provider.deterministic = True
    assert np.array_equal(provider.episode_policy(), np.eye(2)[table.argmax(axis=1)])
    # Monte Carlo: predict(deterministic=False) draws from the table.
    n, s = 3000, 0
    draws = np.array([model.predict(np.array(s), deterministic=False)[0] for _ in range(n)])
    p = table[s, 1]
    assert abs(np.mean(draws == 1) - p) <= 5 * np.sqrt(p * (1 - p) / n) + 1e-9


def test_dqn_table_is_epsilon_greedy_and_uniform_during_warm_up():
    model = DQN("MlpPolicy", gym.make(FACTORED), seed=2, **SMALL_DQN)
    provider = SB3PolicyProvider(model)
    assert model.num_timesteps < model.learning_starts
    np.testing.assert_array_equal(provider.episode_policy(), np.full((6, 2), 0.5))
    model.learn(200)
    provider.training = False
    model.exploration_rate = 0.3
    with th.no_grad():
        greedy = model.q_net(_flat_obs(model)).argmax(dim=1).numpy()
    expected = 0.3 / 2 + 0.7 * np.eye(2)[greedy]
    np.testing.assert_allclose(provider.episode_policy(), expected)
    n = 2500
    for s in (0, 2):
        draws = np.array([model.predict(np.array(s), deterministic=False)[0] for _ in range(n)])
        for a in range(2):
            p = expected[s, a]
            assert abs(np.mean(draws == a) - p) <= 5 * np.sqrt(p * (1 - p) / n)


class _ProposalLog(gym.Wrapper):
    """Between the SB3 model and the SafeWrapper: logs q = provider's word and the proposal."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.provider = None
        self.log: list[tuple[np.ndarray, int]] = []
        self._state = 0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._state = int(obs)
        return obs, info

    def step(self, action):
        self.log.append((self.provider.action_distribution(self._state, 0), int(action)))
        obs, *rest = self.env.step(action)
        self._state = int(obs)
        return (obs, *rest)


@pytest.mark.parametrize(("algorithm", "kwargs"), [(PPO, SMALL_PPO), (DQN, SMALL_DQN)])
def test_proposals_during_learn_are_drawn_from_the_reported_distribution(algorithm, kwargs):
    """Calibration over a whole learn(): per action, count(proposed) ≈ Σ_t q_t(action)."""
    _, wrapper = _shielded()
    logger = _ProposalLog(wrapper)
    model = algorithm("MlpPolicy", logger, seed=3, **kwargs)
    callback = attach(model)
    logger.provider = callback.provider
    model.learn(600, callback=callback)
    q = np.array([entry[0] for entry in logger.log])
    proposed = np.array([entry[1] for entry in logger.log])
    for a in range(2):
        expected, var = q[:, a].sum(), (q[:, a] * (1 - q[:, a])).sum()
        assert abs(np.sum(proposed == a) - expected) <= 5 * np.sqrt(var) + 1e-9
    if algorithm is DQN:  # the warm-up steps were reported uniform
        assert np.allclose(q[:kwargs["learning_starts"]], 0.5)


@pytest.mark.parametrize(("algorithm", "kwargs"), [(PPO, SMALL_PPO), (DQN, SMALL_DQN)])
def test_shielded_training_never_violates_the_bound(algorithm, kwargs):
    env, wrapper = _shielded()
    recorder = EpisodePolicyRecorder(wrapper)
    model = algorithm("MlpPolicy", recorder, seed=4, **kwargs)
    model.learn(800, callback=attach(model))
    cmdp = env.unwrapped.cmdp
    assert len(recorder.records) >= 390
    assert {r.mode for r in recorder.records} <= {"certified", "fallback", "mixed"}
    worst = max(r.expected(cmdp)[0] for r in recorder.records)  # a mixed one's mixture
    assert worst <= cmdp.cost_bound + 1e-9
    assert sum(r.overrides for r in recorder.records) <= wrapper.statistics.overrides


def test_unshielded_sb3_violates_and_the_recorder_sees_it():
    env = gym.make(FACTORED)
    recorder = EpisodePolicyRecorder(env)
    model = PPO("MlpPolicy", recorder, seed=5, **SMALL_PPO)
    model.learn(400, callback=attach(model))
    costs = [evaluate(env.unwrapped.cmdp, r.policy).cost for r in recorder.records]
    assert all(r.mode is None for r in recorder.records)
    assert np.mean(np.array(costs) > env.unwrapped.cmdp.cost_bound) > 0.9


class _XY(gym.ObservationWrapper):
    """Factored with MultiDiscrete (x, y) observations; flat index 2x + y as before."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = spaces.MultiDiscrete([3, 2])

    def observation(self, observation):
        return np.array(divmod(int(observation), 2), dtype=np.int64)


def test_multidiscrete_observations():
    base = gym.make(FACTORED)
    model_abs = AbstractSafetyModel.from_env(base)
    env = gym.wrappers.TimeLimit(_XY(base.unwrapped), max_episode_steps=2)
    wrapper = SafeWrapper(env, model_abs, seed=0)
    recorder = EpisodePolicyRecorder(wrapper)
    model = PPO("MlpPolicy", recorder, seed=6, **SMALL_PPO)
    callback = attach(model)
    table = callback.provider.episode_policy()
    for s in range(6):
        obs = model.policy.obs_to_tensor(np.array(divmod(s, 2)))[0]
        with th.no_grad():
            probs = model.policy.get_distribution(obs).distribution.probs.numpy()[0]
        np.testing.assert_allclose(table[s], probs, atol=1e-6)
    model.learn(256, callback=callback)
    worst = max(r.expected(base.unwrapped.cmdp)[0] for r in recorder.records)
    assert worst <= 0.1 + 1e-9


def test_shield_sb3_helper_and_attach_errors():
    env = gym.make(FACTORED)
    run = shield_sb3(PPO, env, AbstractSafetyModel.from_env(env), record=True, seed=7,
                     **SMALL_PPO)
    assert isinstance(run.callback, ExecutedActionCallback)
    run.learn(128)
    assert run.wrapper.statistics.episodes >= 60 and len(run.recorder.records) >= 60
    assert run.wrapper.provider is run.callback.provider
    with pytest.raises(ValueError, match="no SafeWrapper"):
        attach(PPO("MlpPolicy", gym.make(FACTORED), **SMALL_PPO))
    with pytest.raises(TypeError, match="Discrete action"):
        SB3PolicyProvider(PPO("MlpPolicy", "Pendulum-v1", n_steps=64, batch_size=64))


class _Flip(gym.ActionWrapper):
    def action(self, action):
        return 1 - int(action)


def test_a_wrapper_that_changes_actions_is_refused():
    _, wrapper = _shielded()
    model = PPO("MlpPolicy", _Flip(wrapper), seed=8, **SMALL_PPO)
    with pytest.raises(RuntimeError, match="changes actions"):
        model.learn(64, callback=attach(model))


@pytest.mark.parametrize(("algorithm", "kwargs"), [(PPO, {**SMALL_PPO, "n_steps": 32}),
                                                   (DQN, SMALL_DQN)])
def test_two_shielded_envs_in_one_dummy_vec_env(algorithm, kwargs):
    from stable_baselines3.common.vec_env import DummyVecEnv

    wrappers: list[SafeWrapper] = []

    def make(seed: int):
        def build() -> gym.Env:
            _, wrapper = _shielded()
            wrapper.rng = np.random.default_rng(seed)
            wrappers.append(wrapper)
            return wrapper
        return build

    model = algorithm("MlpPolicy", DummyVecEnv([make(0), make(1)]), seed=9, **kwargs)
    mismatches = []

    class Check(BaseCallback):
        def _on_step(self) -> bool:
            name = "actions" if "log_probs" in self.locals else "buffer_actions"
            for i, info in enumerate(self.locals["infos"]):
                if int(self.locals[name][i]) != info["shield"]["executed"]:
                    mismatches.append(i)
            return True

    callback = attach(model)
    model.learn(256, callback=CallbackList([callback, Check()]))
    assert all(w.provider is callback.provider for w in wrappers) and len(wrappers) == 2
    assert not mismatches
    assert callback.overrides == sum(w.statistics.overrides for w in wrappers) > 0


def test_train_sb3_returns_one_exact_record_per_episode():
    env, wrapper = _shielded()
    done: list[int] = []
    records = train_sb3("a2c", wrapper, episodes=25, seed=10, progress=done.append)
    assert len(records) == 25 and done[-1] >= 25 and done == sorted(done)
    assert {r.mode for r in records} <= {"certified", "fallback", "mixed"}
    assert max(r.expected(env.unwrapped.cmdp)[0] for r in records) <= 0.1 + 1e-9
    unshielded = train_sb3("a2c", gym.make(FACTORED), episodes=5, seed=10)
    assert [r.mode for r in unshielded] == [None] * 5


def test_sb3_names_are_checked():
    assert set(SB3_ALGORITHMS) == {"ppo", "a2c", "dqn"}
    for name in SB3_ALGORITHMS:
        assert "learning_rate" in sb3_hyperparameters(name)
    with pytest.raises(ValueError, match="unknown SB3 algorithm 'sac'"):
        sb3_hyperparameters("sac")
    with pytest.raises(ValueError, match="unknown SB3 algorithm 'sac'"):
        train_sb3("sac", gym.make(FACTORED), episodes=1, seed=0)


def test_save_where_learn_stops_and_resume_with_the_model(tmp_path) -> None:
    """learn(n) stops mid-episode: the model and the shield are saved there, loaded into a
    new env and wrapper, and training goes on with every counted transition kept; on
    CliffWalking (deterministic, ĉ < 1) no masked step may enter the cliff."""
    from safe_shield.experiments.toy_text import cliffwalking

    def shield() -> SafeWrapper:
        setup = cliffwalking(horizon=20)
        return SafeWrapper(setup.env, setup.model, masking=True, seed=0)

    wrapper = shield()
    model = PPO("MlpPolicy", wrapper, seed=0, **SMALL_PPO)
    model.learn(150, callback=attach(model))
    assert 0 < wrapper._t < wrapper.horizon  # stopped inside an episode
    model.save(tmp_path / "ppo")
    wrapper.save(tmp_path / "shield.state")
    seen = int(wrapper.counts.matrix.sum())
    assert seen == wrapper.statistics.steps == model.num_timesteps
    resumed = shield()
    resumed.load(tmp_path / "shield.state")
    # A fresh seed: seed=0 again would make the env replay its stream, which the shield
    # would run but not count (docs/design.md §6.2).
    again = PPO.load(tmp_path / "ppo", env=resumed, seed=1)
    again.learn(150, callback=attach(again), reset_num_timesteps=False)
    assert again.num_timesteps > model.num_timesteps
    # Every step of both runs is counted once; the loaded shield began with a new episode.
    assert int(resumed.counts.matrix.sum()) == resumed.statistics.steps == again.num_timesteps
    assert resumed.statistics.cumulative_cost == 0.0
    assert resumed.statistics.masked_episodes + resumed.statistics.certified_episodes == \
        resumed.statistics.episodes


def test_maskable_ppo_learns_inside_the_certified_sets() -> None:
    """sb3-contrib's MaskablePPO reads SafeWrapper.action_masks(): in a masked episode it
    proposes only actions of the cell's set, so the shield keeps every proposal, and no step
    enters CliffWalking's cliff."""
    from sb3_contrib import MaskablePPO

    from safe_shield.experiments.toy_text import cliffwalking

    setup = cliffwalking(horizon=20)
    wrapper = SafeWrapper(setup.env, setup.model, masking=True, seed=0)
    model = MaskablePPO("MlpPolicy", wrapper, seed=0, **SMALL_PPO)
    model.learn(256, callback=attach(model))
    stats = wrapper.statistics
    assert stats.masked_episodes > 0 and stats.steps >= 256
    assert stats.overrides == 0 and stats.cumulative_cost == 0.0


def test_the_logger_holds_the_shields_figures(tmp_path) -> None:
    """After a short learn() with attach, SB3's CSV output has the shield's columns; on
    CliffWalking under masking every episode costs 0 and runs masked or certified."""
    import csv

    from stable_baselines3.common.logger import configure

    from safe_shield.experiments.toy_text import cliffwalking

    setup = cliffwalking(horizon=20)
    wrapper = SafeWrapper(setup.env, setup.model, masking=True, seed=0)
    model = PPO("MlpPolicy", wrapper, seed=0, **SMALL_PPO)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(256, callback=attach(model, lagrangian=True))
    with open(tmp_path / "progress.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert rows
    last = rows[-1]
    for key in ("ep_cost_mean", "ep_ret_mean", "certified_share", "masked_share", "mixed_share",
                "fallback_share", "override_rate", "cost_bound", "lambda"):
        assert f"shield/{key}" in last, key
    assert float(last["shield/ep_cost_mean"]) == 0.0
    assert float(last["shield/masked_share"]) + float(last["shield/certified_share"]) == 1.0
    assert float(last["shield/cost_bound"]) == setup.model.cost_bound
    assert float(last["shield/ep_ret_mean"]) < 0  # −1 per step
