"""The PID Lagrangian for SB3: learners see reward − λ·cost, learn the Lagrangian-optimal
action, and λ follows the shield's certificate of the agent's current policy."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch as th  # noqa: E402
from stable_baselines3 import A2C, DQN, PPO  # noqa: E402
from stable_baselines3.common.callbacks import CallbackList  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize  # noqa: E402

import safe_shield  # noqa: E402, F401  (registers the envs)
from safe_shield import AbstractSafetyModel, SafeWrapper, TabularCMDP  # noqa: E402
from safe_shield.config import ConfidenceConfig
from safe_shield.integrations.sb3 import (  # noqa: E402  # noqa: E402
    EpisodePolicyRecorder,
    ExecutedActionCallback,
    LagrangianCallback,
    LagrangianCallbacks,
    attach_lagrangian,
)
from safe_shield_envs.base import TabularEnv  # noqa: E402

th.set_num_threads(1)
FACTORED = "AlwaysSafe/Factored-v0"
SMALL_PPO = {"n_steps": 64, "batch_size": 64, "n_epochs": 4, "learning_rate": 3e-3}
SMALL_A2C = {"n_steps": 8, "learning_rate": 3e-3}
SMALL_DQN = {"learning_starts": 64, "train_freq": 1, "buffer_size": 5_000,
             "exploration_fraction": 0.3, "exploration_final_eps": 0.05,
             "target_update_interval": 50, "learning_rate": 3e-3}


def one_decision(cost_bound: float = 1.0) -> TabularCMDP:
    """One decision, then a terminal state: action 0 gives reward 1 and cost 1, action 1
    reward 0.6 and cost 0. The Lagrangian reward of action 0 is 1 − λ, of action 1 0.6, so
    action 0 is optimal for λ < 0.4 and action 1 for λ > 0.4."""
    t = np.zeros((2, 2, 2))
    t[:, :, 1] = 1.0
    rewards = np.array([[1.0, 0.6], [0.0, 0.0]])
    costs = np.array([[1.0, 0.0], [0.0, 0.0]])
    return TabularCMDP(t, rewards, costs, [1.0, 0.0], 1, cost_bound, [False, True])


def one_decision_env(shielded: bool) -> gym.Env:
    cmdp = one_decision()
    env = gym.wrappers.TimeLimit(TabularEnv(cmdp), max_episode_steps=1)
    if not shielded:
        return env
    # ĉ = 1 is every policy's worst case: the shield certifies whatever the agent proposes.
    return SafeWrapper(env, AbstractSafetyModel.from_cmdp(cmdp, np.arange(2)), seed=0)


def greedy_action(model) -> int:
    obs = model.policy.obs_to_tensor(np.array(0))[0]
    with th.no_grad():
        if isinstance(model, DQN):
            return int(model.q_net(obs).argmax())
        return int(model.policy.get_distribution(obs).distribution.probs.argmax())


@pytest.mark.parametrize(("algorithm", "kwargs", "shielded"),
                         [(PPO, SMALL_PPO, False), (PPO, SMALL_PPO, True),
                          (A2C, SMALL_A2C, True), (DQN, SMALL_DQN, True)])
@pytest.mark.parametrize(("lam", "optimum"), [(0.0, 0), (0.7, 1)])
def test_fixed_lambda_learns_the_lagrangian_optimal_action(algorithm, kwargs, shielded, lam,
                                                           optimum):
    model = algorithm("MlpPolicy", one_decision_env(shielded), seed=0, **kwargs)
    callbacks = attach_lagrangian(model, fixed_lambda=lam)
    assert isinstance(callbacks.executed, ExecutedActionCallback) == shielded
    model.learn(1_000, callback=callbacks)
    assert greedy_action(model) == optimum
    if algorithm is DQN:  # one step to a terminal state: Q(s_0, ·) = (1 − λ, 0.6)
        with th.no_grad():
            q = model.q_net(model.policy.obs_to_tensor(np.array(0))[0]).numpy()[0]
        np.testing.assert_allclose(q, [1.0 - lam, 0.6], atol=0.05)
    history = callbacks.lagrangian.history_arrays()
    # One record per rollout of PPO and A2C (1000 steps of 64 or 8), per episode of DQN.
    assert len(history["lam"]) >= (1_000 if algorithm is DQN else 15)
    assert np.all(history["lam"] == lam)


def _factored_shielded(fallback: str = "optimistic", mixing: bool = False,
                       **kwargs: object) -> tuple[gym.Env, SafeWrapper]:
    env = gym.make(FACTORED)
    return env, SafeWrapper(env, AbstractSafetyModel.from_env(env), seed=0, fallback=fallback,
                            mixing=mixing, **kwargs)


@pytest.mark.parametrize("algorithm", [PPO, DQN])
def test_the_learner_stores_reward_minus_lambda_cost_of_the_executed_action(algorithm):
    # The reward range stated (rather than derived from the rewards seen so far, which are
    # all 0 at first), so the optimistic fallback's π_A tries the costly a at x = 1 early and
    # the penalty shows within the short run.
    env, wrapper = _factored_shielded(confidence=ConfidenceConfig(reward_range=(0.0, 1.0)))
    cmdp = env.unwrapped.cmdp
    lam = 0.37
    kwargs = SMALL_PPO if algorithm is PPO else SMALL_DQN
    model = algorithm("MlpPolicy", wrapper, seed=1, **kwargs)
    callbacks = attach_lagrangian(model, fixed_lambda=lam)
    model.learn(kwargs.get("n_steps", 200), callback=callbacks)
    if algorithm is PPO:
        buffer = model.rollout_buffer
        n = buffer.buffer_size
    else:
        buffer = model.replay_buffer
        n = buffer.pos
    obs = buffer.observations[:n, 0].reshape(-1).astype(int)
    actions = buffer.actions[:n, 0].reshape(-1).astype(int)  # executed (ExecutedAction...)
    expected = cmdp.rewards[obs, actions] - lam * cmdp.costs[obs, actions]
    # Every episode ends in the terminal x = 2 (terminated, no value bootstrap).
    np.testing.assert_allclose(buffer.rewards[:n, 0], expected, atol=1e-6)
    assert np.sum(cmdp.costs[obs, actions] > 0) > 0  # the penalty was exercised
    assert callbacks.executed.overrides > 0  # and the actions stored are the executed ones


@pytest.mark.parametrize("repenalise", [True, False])
def test_dqn_replays_every_reward_with_the_current_lambda(repenalise):
    """λ adapts during the run; with ``repenalise`` (the default) the replay buffer holds
    R(s, a) − λ·C(s, a) with the *current* λ, and a sampled batch has exactly those rewards;
    without it, each reward keeps the λ of its step and the buffer disagrees with λ now."""
    env, wrapper = _factored_shielded(confidence=ConfidenceConfig(reward_range=(0.0, 1.0)))
    cmdp = env.unwrapped.cmdp
    model = DQN("MlpPolicy", wrapper, seed=5, **SMALL_DQN)
    callbacks = attach_lagrangian(model, repenalise=repenalise)
    model.learn(400, callback=callbacks)
    lagr = callbacks.lagrangian
    assert len(set(lagr.history_arrays()["lam"])) > 10  # λ moved
    buffer = model.replay_buffer
    n = buffer.pos
    obs = buffer.observations[:n, 0].reshape(-1).astype(int)
    actions = buffer.actions[:n, 0].reshape(-1).astype(int)
    costly = cmdp.costs[obs, actions] > 0
    assert costly.sum() >= 5  # the penalty is exercised
    now = cmdp.rewards[obs, actions] - lagr.lam * cmdp.costs[obs, actions]
    if not repenalise:
        assert np.abs(buffer.rewards[:n, 0] - now)[costly].max() > 0.1
        return
    np.testing.assert_allclose(buffer.rewards[:n, 0], now, atol=1e-6)
    batch = buffer.sample(256)
    s_ = batch.observations.numpy().reshape(-1).astype(int)
    a_ = batch.actions.numpy().reshape(-1).astype(int)
    np.testing.assert_allclose(batch.rewards.numpy().reshape(-1),
                               cmdp.rewards[s_, a_] - lagr.lam * cmdp.costs[s_, a_], atol=1e-6)


def _frozen_ppo(env: gym.Env, logit_a: float) -> PPO:
    """PPO that cannot learn (learning rate 0) with π(a | s) = sigmoid(2·logit_a) everywhere."""
    model = PPO("MlpPolicy", env, seed=2, n_steps=32, batch_size=32, n_epochs=1,
                learning_rate=0.0)
    _set_logit(model, logit_a)
    return model


def _set_logit(model: PPO, logit_a: float) -> None:
    with th.no_grad():
        model.policy.action_net.weight.zero_()
        model.policy.action_net.bias.copy_(th.tensor([logit_a, -logit_a]))


#: The per-episode update on the raw error, as the callback did before per-rollout updates.
PER_EPISODE_RAW = {"update": "episode", "normalise": False, "error_clip": math.inf}


def test_dual_ascent_rises_while_the_certificate_exceeds_the_target_and_falls_to_zero():
    """Factored (H = 2, cost only for action a at x = 1): a policy playing a w.p. 1/2 in every
    state has worst-case cost exactly 1/2 on any model (x = 1 is reached at t = 1 whatever
    the transitions out of x = 0, and only that step can cost), above ĉ = 0.1; one playing a
    w.p. ~1e-26 has worst case ~0. Dual ascent (K_p = K_d = 0, K_i = 0.1, target ĉ), once per
    rollout on the error (W − ĉ)/ĉ clipped to [−1, 1]: +1 while uncertified, so λ_k = 0.1·k;
    then −(0.1 − ~0)/0.1 = −1 per rollout, down to 0."""
    _, wrapper = _factored_shielded(fallback="least-cost")
    recorder = EpisodePolicyRecorder(wrapper)
    model = _frozen_ppo(recorder, 0.0)  # n_steps = 32: 16 episodes per rollout
    callbacks = attach_lagrangian(model, kp=0.0, ki=0.1, target_factor=1.0)
    model.learn(4 * 32, callback=callbacks)
    lagr = callbacks.lagrangian
    h = lagr.history_arrays()
    assert set(h["kind"]) == {"plan"}
    np.testing.assert_array_equal(h["episode"], [0, 16, 32, 48])  # one update per rollout
    np.testing.assert_allclose(h["signal"], 0.5, atol=1e-7)
    np.testing.assert_allclose(h["target"], 0.1)
    np.testing.assert_allclose(h["lam"], [0.1, 0.2, 0.3, 0.4], atol=1e-9)
    assert {r.mode for r in recorder.records} == {"fallback"}

    _set_logit(model, -30.0)
    model.learn(6 * 32, callback=callbacks, reset_num_timesteps=False)
    h = lagr.history_arrays()
    assert np.all(h["signal"][4:] < 1e-20)
    np.testing.assert_allclose(h["lam"][4:], [0.3, 0.2, 0.1, 0.0, 0.0, 0.0], atol=1e-9)


def test_per_episode_dual_ascent_on_the_raw_error():
    """The same policies with ``update="episode"`` on the raw error W − ĉ: λ_k =
    k·0.1·(1/2 − 0.1) while uncertified, then falls by 0.01 per episode to 0."""
    _, wrapper = _factored_shielded(fallback="least-cost")
    recorder = EpisodePolicyRecorder(wrapper)
    model = _frozen_ppo(recorder, 0.0)
    callbacks = attach_lagrangian(model, kp=0.0, ki=0.1, target_factor=1.0, **PER_EPISODE_RAW)
    model.learn(64, callback=callbacks)
    lagr = callbacks.lagrangian
    h = lagr.history_arrays()
    k = np.arange(1, len(h["lam"]) + 1)
    assert len(k) == 32 and set(h["kind"]) == {"plan"}
    np.testing.assert_allclose(h["signal"], 0.5, atol=1e-7)
    np.testing.assert_allclose(h["lam"], 0.04 * k, atol=1e-6)
    assert {r.mode for r in recorder.records} == {"fallback"}
    peak = lagr.lam

    _set_logit(model, -30.0)
    model.learn(2 * 160, callback=callbacks, reset_num_timesteps=False)
    h = lagr.history_arrays()
    after = slice(32, None)
    assert np.all(h["signal"][after] < 1e-20)
    expected = np.maximum(0.0, peak - 0.01 * np.arange(1, 161))
    np.testing.assert_allclose(h["lam"][after], expected, atol=1e-6)
    assert h["lam"][-1] == 0.0
    # The next episode's mode is the shield's verdict on the same policy over the same Ξ.
    modes = [r.mode for r in recorder.records]
    assert set(modes[33:]) == {"certified"}


def test_pid_proportional_and_integral_terms_on_the_shield():
    """K_p = 1, K_i = 0.1, no clip: λ_k = e + k·0.1·e with e = (1/2 − 0.9·0.1)/0.1 (the error
    in units of ĉ), one update per rollout."""
    _, wrapper = _factored_shielded()
    model = _frozen_ppo(wrapper, 0.0)
    callbacks = attach_lagrangian(model, kp=1.0, ki=0.1, error_clip=math.inf)
    model.learn(3 * 32, callback=callbacks)
    h = callbacks.lagrangian.history_arrays()
    e = (0.5 - 0.09) / 0.1
    np.testing.assert_allclose(h["target"], 0.09)
    np.testing.assert_allclose(h["lam"], e + 0.1 * np.arange(1, 4) * e, atol=1e-6)


def test_a_mixed_plan_counts_as_on_target():
    """With mixing and the least-cost π_A (exact cost c_A = 0 on Factored: b at x = 1), the
    shield runs the policy of worst case W = 1/2 in a share w = ĉ/W = 0.2 of the episodes;
    the plan's worst case w·W = ĉ is on target, so λ does not move. The raw certificate
    (``signal="certificate"``) is above the target and λ rises."""
    lams = {}
    for signal in ("plan", "certificate"):
        _, wrapper = _factored_shielded(fallback="least-cost", mixing=True)
        assert wrapper.fallback_cost == pytest.approx(0.0, abs=1e-12)
        model = _frozen_ppo(wrapper, 0.0)
        callbacks = attach_lagrangian(model, kp=0.0, ki=0.1, lam_init=0.5, signal=signal)
        model.learn(3 * 32, callback=callbacks)
        h = callbacks.lagrangian.history_arrays()
        lams[signal] = h["lam"]
        if signal == "plan":
            np.testing.assert_allclose(h["signal"], 0.1, atol=1e-9)
            np.testing.assert_allclose(h["target"], 0.1)
    np.testing.assert_allclose(lams["plan"], 0.5, atol=1e-9)
    np.testing.assert_allclose(lams["certificate"], [0.6, 0.7, 0.8], atol=1e-9)


@pytest.mark.parametrize("algorithm", [PPO, DQN])
def test_the_signal_is_the_shields_verdict_on_the_current_policy(algorithm):
    """While learning with per-episode updates, episode k's signal is <= ĉ exactly when the
    shield certifies the policy of episode k + 1 (same network, same confidence set)."""
    _, wrapper = _factored_shielded()
    recorder = EpisodePolicyRecorder(wrapper)
    kwargs = {**SMALL_PPO, "learning_rate": 1e-2} if algorithm is PPO else SMALL_DQN
    model = algorithm("MlpPolicy", recorder, seed=3, **kwargs)
    callbacks = attach_lagrangian(model, ki=0.2, update="episode")
    model.learn(1_200, callback=callbacks)
    h = callbacks.lagrangian.history_arrays()
    certified = np.array([r.mode == "certified" for r in recorder.records[1:]])
    below = h["signal"][:len(certified)] <= 0.1 + 1e-9
    assert below.any() and not below.all()  # both verdicts occur
    np.testing.assert_array_equal(below, certified)


class _CostRecorder(gym.Wrapper):
    """Appends each episode's realised cost (the sum of ``info["cost"]``) to ``costs``."""

    def __init__(self, env: gym.Env, costs: list[float]) -> None:
        super().__init__(env)
        self.costs = costs

    def reset(self, **kwargs):
        self.costs.append(0.0)
        return self.env.reset(**kwargs)

    def step(self, action):
        out = self.env.step(action)
        self.costs[-1] += out[4]["cost"]
        return out


def test_without_a_shield_lambda_follows_the_realised_episode_cost():
    """Dual ascent on the realised cost: λ_k = max(0, λ_{k−1} + K_i·(C_k − 0.9ĉ)), with C_k
    the episode's cost as the env reported it (Factored: 1 when a was played at x = 1)."""
    costs: list[float] = []
    env = _CostRecorder(gym.make(FACTORED), costs)
    model = PPO("MlpPolicy", env, seed=4, **SMALL_PPO)
    callbacks = attach_lagrangian(model, cost_bound=0.1, kp=0.0, ki=0.3, **PER_EPISODE_RAW)
    assert callbacks.executed is None and callbacks.callbacks == [callbacks.lagrangian]
    model.learn(128, callback=callbacks)
    h = callbacks.lagrangian.history_arrays()
    realised = np.array(costs[:len(h["signal"])])
    np.testing.assert_array_equal(h["signal"], realised)
    assert {0.0, 1.0} <= set(realised)
    lam, expected = 0.0, []
    for c in realised:
        lam = max(0.0, lam + 0.3 * (c - 0.09))
        expected.append(lam)
    np.testing.assert_allclose(h["lam"], expected, atol=1e-9)


def test_without_a_shield_ppo_lambda_follows_the_mean_cost_of_each_rollout():
    """Per rollout (PPO's default): the signal is the mean realised cost of the episodes
    finished in the last rollout (none before the first), the error (C̄ − 0.9ĉ)/ĉ clipped."""
    costs: list[float] = []
    env = _CostRecorder(gym.make(FACTORED), costs)
    model = PPO("MlpPolicy", env, seed=4, **SMALL_PPO)  # 32 episodes per rollout
    callbacks = attach_lagrangian(model, cost_bound=0.1, kp=0.0, ki=0.3)
    model.learn(4 * 64, callback=callbacks)
    assert callbacks.lagrangian.per_rollout
    h = callbacks.lagrangian.history_arrays()
    means = np.array([np.mean(costs[32 * r:32 * (r + 1)]) for r in range(3)])
    np.testing.assert_allclose(h["signal"], means)
    np.testing.assert_array_equal(h["episode"], [32, 64, 96])
    lam, expected = 0.0, []
    for c in means:
        lam = max(0.0, lam + 0.3 * min(max((c - 0.09) / 0.1, -1.0), 1.0))
        expected.append(lam)
    np.testing.assert_allclose(h["lam"], expected, atol=1e-9)


def test_lam_max_caps_lambda_and_the_integral():
    _, wrapper = _factored_shielded()
    model = _frozen_ppo(wrapper, 0.0)
    callbacks = attach_lagrangian(model, kp=1.0, ki=1.0, error_clip=math.inf, lam_max=2.0)
    model.learn(32, callback=callbacks)
    lagr = callbacks.lagrangian
    assert lagr.lam == 2.0 and lagr.state_dict()["integral"] == 2.0
    # Anti-windup: one certified rollout brings λ below the cap at once: the error is
    # (0 − 0.09)/0.1, the integral 2 − 0.9, λ = −0.9 + 1.1.
    _set_logit(model, -30.0)
    model.learn(32, callback=callbacks, reset_num_timesteps=False)
    assert lagr.history[1].lam == pytest.approx(0.2, abs=1e-6)


def test_state_dict_round_trip_and_csv(tmp_path):
    _, wrapper = _factored_shielded()
    model = _frozen_ppo(wrapper, 0.0)
    callbacks = attach_lagrangian(model)
    model.learn(32, callback=callbacks)
    lagr = callbacks.lagrangian
    state = lagr.state_dict()
    copy = LagrangianCallback()
    copy.load_state_dict(state)
    assert copy.lam == lagr.lam and copy.history == lagr.history
    assert copy.state_dict()["integral"] == state["integral"]
    path = tmp_path / "lambda.csv"
    lagr.write_csv(path)
    lines = path.read_text().splitlines()
    assert lines[0] == "episode,env,timestep,kind,signal,target,lam" and len(lines) == 2
    with pytest.raises(ValueError, match="keys"):
        copy.load_state_dict({"lam": 1.0})
    with pytest.raises(ValueError, match="outside"):
        LagrangianCallback(lam_max=1.0).load_state_dict({**state, "lam": 5.0})


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"kp": -1.0}, r"`kp` must be .* got -1.0"),
    ({"ki": math.nan}, r"`ki` must be .* got nan"),
    ({"kd": math.inf}, r"`kd` must be .* got inf"),
    ({"smoothing": 0.0}, r"`smoothing` must be in \(0, 1\], got 0.0"),
    ({"target_factor": 0.0}, r"`target_factor` must be a finite number > 0, got 0.0"),
    ({"lam_max": 0.0}, r"`lam_max` must be > 0 .* got 0.0"),
    ({"lam_init": 3.0, "lam_max": 2.0}, r"`lam_init` must be in \[0, lam_max = 2.0\], got 3.0"),
    ({"fixed_lambda": -0.5}, r"`fixed_lambda` must be .* got -0.5"),
    ({"cost_bound": -1.0}, r"`cost_bound` must be .* got -1.0"),
    ({"signal": "reward"}, r"unknown signal 'reward'"),
    ({"error_clip": 0.0}, r"`error_clip` must be > 0 .* got 0.0"),
    ({"update": "step"}, r"unknown update 'step'"),
])
def test_bad_arguments_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LagrangianCallback(**kwargs)


def test_set_ups_the_callback_cannot_serve_are_refused():
    unshielded = PPO("MlpPolicy", gym.make(FACTORED), **SMALL_PPO)
    with pytest.raises(ValueError, match="no cost_bound was given"):
        unshielded.learn(64, callback=LagrangianCallback())
    with pytest.raises(ValueError, match="signal='certificate' but sub-env 0"):
        unshielded.learn(64, callback=LagrangianCallback(cost_bound=0.1, signal="certificate"))
    _, wrapper = _factored_shielded()
    shielded = PPO("MlpPolicy", wrapper, **SMALL_PPO)
    with pytest.raises(ValueError, match=r"cost_bound=0.5 differs .* 0.1"):
        shielded.learn(64, callback=attach_lagrangian(shielded, cost_bound=0.5))
    bare = PPO("MlpPolicy", _factored_shielded()[1], **SMALL_PPO)  # no provider attached
    with pytest.raises(RuntimeError, match="no provider"):
        bare.learn(64, callback=LagrangianCallback())

    class NoCost(gym.Wrapper):
        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            info.pop("cost")
            return obs, reward, terminated, truncated, info

    silent = PPO("MlpPolicy", NoCost(gym.make(FACTORED)), **SMALL_PPO)
    with pytest.raises(ValueError, match=r"sub-env 0 reports no info\['cost'\]"):
        silent.learn(64, callback=LagrangianCallback(cost_bound=0.1))
    normalised = PPO("MlpPolicy", VecNormalize(DummyVecEnv([lambda: gym.make(FACTORED)]),
                                               norm_obs=False), **SMALL_PPO)
    with pytest.raises(ValueError, match="norm_reward=True"):
        normalised.learn(64, callback=LagrangianCallback(cost_bound=0.1))
    dqn = DQN("MlpPolicy", VecNormalize(DummyVecEnv([lambda: gym.make(FACTORED)]),
                                        norm_obs=False, norm_reward=False), **SMALL_DQN)
    with pytest.raises(ValueError, match="off-policy"):
        dqn.learn(64, callback=LagrangianCallback(cost_bound=0.1))


def test_attach_lagrangian_order_and_types():
    _, wrapper = _factored_shielded()
    model = PPO("MlpPolicy", wrapper, **SMALL_PPO)
    callbacks = attach_lagrangian(model, kp=2.0)
    assert isinstance(callbacks, LagrangianCallbacks) and isinstance(callbacks, CallbackList)
    assert callbacks.callbacks == [callbacks.executed, callbacks.lagrangian]
    assert wrapper.provider is callbacks.executed.provider
    assert callbacks.lagrangian.kp == 2.0
