"""What the shield does once its monitor finds the stated model wrong (``docs/design.md §6.4``).

By default the episode in which the contradiction is detected finishes normally and every
later ``reset`` raises :class:`ModelMismatchError`: no episode runs under a guarantee the
shield knows is void. ``monitor="warn"`` continues and says in ``info["shield"]`` and the
statistics that the guarantee is void. The three claims checked: P̄ (the transitions), C̄ (the
env's reported costs) and the start distribution (μ̄, and ``initial=`` when given).

The envs are :class:`TabularEnv` samplers of hand-built CMDPs (or the paper's Factored env);
expected detection times come from the statistics written out here, not from the monitor.
"""

from __future__ import annotations

import math
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from mismatch_cases import factored_wrong_model, hazard_cmdp, start_case
from models import SLACK
from shield_cases import TableProvider

import safe_shield  # noqa: F401  (registers the envs)
from safe_shield import AbstractSafetyModel, TabularCMDP
from safe_shield.monitor import ModelMismatchError, ModelMismatchWarning
from safe_shield.shield import EpisodeMode, SafeWrapper
from safe_shield_envs.base import TabularEnv

ALPHA = 1e-3  # the shield's default significance


class CountingEnv(gym.Wrapper):
    """Counts the resets that reach the env; ``cost`` (if given) replaces ``info["cost"]``."""

    def __init__(self, env: gym.Env, cost: float | None = None) -> None:
        super().__init__(env)
        self.resets, self.cost = 0, cost

    def reset(self, **kwargs):
        self.resets += 1
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.cost is not None:
            info = {**info, "cost": self.cost}
        return obs, reward, terminated, truncated, info


class EndCounter(TableProvider):
    """Proposes nothing (π_A runs); counts the hooks the shield calls."""

    def __init__(self) -> None:
        super().__init__(None)

    def episode_policy(self, certifier=None):
        return None


def kt_crossing(outcome: int, stated, n_tests: int) -> int:
    """The visit at which a pair that always lands in block ``outcome`` is flagged against
    ``stated``: the least n with log Λ_n >= log(M/α), log Λ_n the sum of the KT predictive
    log-probabilities (N_b + 1/2)/(i + k/2) less the stated log-probabilities."""
    k = sum(p > 0 for p in stated)
    log_ratio = 0.0
    for n in range(1, 100_000):
        i = n - 1
        log_ratio += math.log((i + 0.5) / (i + k / 2)) - math.log(stated[outcome])
        if log_ratio >= math.log(n_tests / ALPHA):
            return n
    raise AssertionError("never flagged")


def run(wrapper: SafeWrapper, provider: TableProvider | None, episodes: int,
        truth: TabularCMDP | None = None) -> list[dict]:
    """Play up to ``episodes`` episodes; stop at the first reset that raises
    ModelMismatchError. One record per episode that ran: its plan's exact cost on ``truth``,
    its mode, whether the monitor had flagged the model when it ended."""
    records = []
    for k in range(episodes):
        try:
            obs, info = wrapper.reset(seed=k)
        except ModelMismatchError as error:
            records.append({"refused": error})
            break
        record = {"reset_void": info["shield"]["guarantee_void"], "mode": info["shield"]["mode"],
                  "cost": None if truth is None else wrapper.episode_plan.expected(truth)[0]}
        state, t, done = wrapper.state_index(obs), 0, False
        while not done:
            action = 0 if provider is None or provider.q is None else provider.act(state, t)
            obs, _, terminated, truncated, info = wrapper.step(action)
            state, t, done = wrapper.state_index(obs), t + 1, terminated or truncated
        record["void_after"] = info["shield"]["guarantee_void"]
        records.append(record)
    return records


# ------------------------------------------------------------------------ P̄: stop by default


def test_by_default_no_episode_runs_after_the_model_is_found_wrong() -> None:
    env = CountingEnv(gym.make("AlwaysSafe/Factored-v0"))
    provider = EndCounter()
    wrapper = SafeWrapper(env, factored_wrong_model(env), provider, seed=0)
    # M = 2 tests: the two actions at x = 0 (x = 1 is deterministic, x = 2 terminal; C̄ is 0
    # or max C̄ = 1 everywhere; μ̄ is all on x = 0). π_A plays one action at x = 0, so the
    # pair is visited once per episode and always lands in block 1.
    expected = kt_crossing(1, [0.2, 0.8, 0.0], n_tests=2)
    with pytest.warns(ModelMismatchWarning, match="abstract state 0"):
        records = run(wrapper, None, 2 * expected)
    ran = records[:-1]
    assert len(ran) == expected
    # The detecting episode finished normally: its last step returned, the hooks ran.
    assert provider.ended == expected and len(provider.observed) == 2 * expected
    assert [r["void_after"] for r in ran] == [False] * (expected - 1) + [True]
    assert not any(r["reset_void"] for r in ran)
    error = records[-1]["refused"]
    message = str(error)
    assert "abstract state 0" in message and f"after {expected} visits" in message
    assert "0.8" in message and f"1: {expected}" in message
    assert "monitor=\"warn\"" in message and "from_cmdp" in message
    assert env.resets == expected  # the refused reset never reached the env
    for k in range(3):  # every later reset too
        with pytest.raises(ModelMismatchError, match="refuses"):
            wrapper.reset(seed=100 + k)
    assert env.resets == expected
    assert wrapper.statistics.episodes == expected
    assert wrapper.statistics.void_episodes == 0


@pytest.mark.parametrize("p_true", [0.2, 0.3])
def test_an_understated_hazard_stops_the_shield_and_warn_mode_goes_on_void(p_true) -> None:
    # Stated: action 0 reaches the hazard w.p. 0.1 (cost 0.1 <= ĉ); true: p_true > ĉ, so
    # every episode of the least-cost π_A violates the constraint.
    truth = hazard_cmdp(p_true)
    model = AbstractSafetyModel.from_cmdp(hazard_cmdp(0.1), np.arange(4))
    stopped = SafeWrapper(TabularEnv(truth), model, horizon=2, seed=1)
    with pytest.warns(ModelMismatchWarning, match="abstract state 0, action 0"):
        records = run(stopped, None, 3000, truth)
    assert "refused" in records[-1]
    ran = records[:-1]
    assert all(r["cost"] > truth.cost_bound + SLACK for r in ran)  # every one violated
    assert [r["void_after"] for r in ran].index(True) == len(ran) - 1  # none after detection
    # The opt-out continues, warns once, and says the guarantee is void from detection on.
    going = SafeWrapper(TabularEnv(truth), model, horizon=2, seed=1, monitor="warn")
    with pytest.warns(ModelMismatchWarning) as caught:
        records = run(going, None, len(ran) + 50, truth)
    (warned,) = [w for w in caught if "abstract state 0, action 0" in str(w.message)]
    assert "no guarantee" in str(warned.message)
    voids = [r["void_after"] for r in records]
    detected = voids.index(True)
    assert detected == len(ran) - 1  # the same run, the same detecting episode
    assert all(voids[detected:]) and all(r["reset_void"] for r in records[detected + 1:])
    assert going.statistics.void_episodes == len(records) - detected - 1 == 50


def test_raise_mode_raises_from_the_detecting_step_and_at_every_later_reset() -> None:
    env = gym.make("AlwaysSafe/Factored-v0")
    wrapper = SafeWrapper(env, factored_wrong_model(env), seed=0, monitor="raise")
    expected = kt_crossing(1, [0.2, 0.8, 0.0], n_tests=2)
    for k in range(expected):
        wrapper.reset(seed=k)
        wrapper.step(0)
        if k < expected - 1:
            wrapper.step(0)
    with pytest.raises(ModelMismatchError, match="abstract state 0"):
        wrapper.step(0)
    with pytest.raises(ModelMismatchError, match="refuses"):
        wrapper.reset(seed=99)


# ----------------------------------------------------------------------------------- costs


def test_an_env_reporting_costs_the_model_never_allows_is_stopped_after_one_episode() -> None:
    # Factored reports cost 5 at every step; the model's C̄ is 0 or 1. Realised cost 10 per
    # episode against ĉ = 0.1, while the shield's own fallback accounting says 0.
    env = CountingEnv(gym.make("AlwaysSafe/Factored-v0"), cost=5.0)
    wrapper = SafeWrapper(env, AbstractSafetyModel.from_env(env), seed=0)
    with pytest.warns(ModelMismatchWarning, match="cost 5"):
        records = run(wrapper, None, 100)
    assert len(records) == 2 and records[0]["void_after"]
    assert records[0]["mode"] == EpisodeMode.FALLBACK
    message = str(records[1]["refused"])
    assert "cost 5" in message and "at most" in message and "refuses" in message
    assert env.resets == 1


def coin_cost_case(reported_mean: float):
    """State 0 goes to the terminal state 1; action 0 has C̄ = 1/2, action 1 C̄ = 1 (H = 1,
    ĉ = 1, so π_A may play either). The env reports action 0's cost as a coin: 1 with
    probability ``reported_mean``, else 0."""
    t = np.zeros((2, 2, 2))
    t[:, :, 1] = 1.0
    costs = np.array([[0.5, 1.0], [0.0, 0.0]])
    cmdp = TabularCMDP(t, np.zeros((2, 2)), costs, np.array([1.0, 0.0]), 1, 1.0,
                       np.array([False, True]))
    model = AbstractSafetyModel.from_cmdp(cmdp, np.arange(2))
    rng = np.random.default_rng(5)

    class CoinCost(gym.Wrapper):
        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            if int(action) == 0:
                info = {**info, "cost": float(rng.random() < reported_mean)}
            return obs, reward, terminated, truncated, info

    return CoinCost(TabularEnv(cmdp)), model, cmdp


def test_stochastic_costs_with_the_stated_mean_raise_no_alarm_and_a_higher_mean_stops() -> None:
    fallback = np.array([[1.0, 0.0], [1.0, 0.0]])  # always action 0 (cost 1/2 <= ĉ = 1)
    env, model, _ = coin_cost_case(0.5)
    right = SafeWrapper(env, model, horizon=1, seed=0, fallback=fallback)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelMismatchWarning)
        records = run(right, None, 3000)
    assert len(records) == 3000 and "refused" not in records[-1]
    env, model, _ = coin_cost_case(0.9)
    wrong = SafeWrapper(env, model, horizon=1, seed=0, fallback=fallback)
    with pytest.warns(ModelMismatchWarning, match=r"mean reported cost .* C̄ = 0\.5"):
        records = run(wrong, None, 3000)
    assert "refused" in records[-1] and 5 < len(records) < 1000


# ---------------------------------------------------------------------------------- starts


def test_a_wrong_start_inside_a_block_is_detected_and_stops_the_shield() -> None:
    truth, model, stated = start_case()
    # The proposal plays the costly action at state 1 only: worst case 0.1 · 1 = ĉ under the
    # stated start, so it is certified; from the true start it costs 1.
    policy = np.array([[[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]]])
    provider = TableProvider(policy)
    wrapper = SafeWrapper(TabularEnv(truth), model, provider, horizon=1, initial=stated,
                          seed=0)
    # M = 1 test: the start inside block 0 (the transitions are deterministic, C̄ is 0 or
    # max C̄, μ̄ is all on block 0). The env starts at ground 1 every time.
    expected = kt_crossing(1, [0.9, 0.1], n_tests=1)
    with pytest.warns(ModelMismatchWarning, match="`initial`"):
        records = run(wrapper, provider, 500, truth)
    ran = records[:-1]
    assert len(ran) == expected
    assert all(r["mode"] == EpisodeMode.CERTIFIED for r in ran)
    assert all(r["cost"] == pytest.approx(1.0) for r in ran)
    message = str(records[-1]["refused"])
    assert "abstract state 0" in message and f"1: {expected}" in message


def test_starts_from_the_stated_distribution_raise_no_alarm() -> None:
    # Factored with the identity abstraction: μ̄ = (1/2, 1/2) over two blocks is tested, and
    # so are P̄ (four random pairs); `initial` stated and right. 2000 episodes, no alarm.
    env = gym.make("AlwaysSafe/Factored-v0")
    cmdp = env.unwrapped.cmdp
    model = AbstractSafetyModel.from_cmdp(cmdp, np.arange(cmdp.n_states))
    rng = np.random.default_rng(0)
    q = rng.dirichlet(np.ones(2), size=(2, 6))
    provider = TableProvider(q)
    wrapper = SafeWrapper(env, model, provider, initial=cmdp.initial, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelMismatchWarning)
        records = run(wrapper, provider, 2000)
    assert len(records) == 2000 and not any(r["void_after"] for r in records)
    assert wrapper.monitor.n_tests == 5


# ------------------------------------------------- the opt-in robust continuation ("robust")


def test_robust_mode_goes_on_with_a_fallback_safe_on_the_data_alone() -> None:
    # Action 1's hazard is 0.14 <= ĉ, stated right; action 0's is stated 0.1, truly 0.3, so
    # the least-cost π_A plays action 0 and violates until detection. After it, the robust
    # least-cost policy over the data's box for row (0, 0) and the stated row (0, 1) plays
    # action 1 (robust cost 0.14: the box for (0, 0) holds 0.3 and more), which is truly safe.
    truth = hazard_cmdp(0.3, 0.14)
    model = AbstractSafetyModel.from_cmdp(hazard_cmdp(0.1, 0.14), np.arange(4))
    wrapper = SafeWrapper(TabularEnv(truth), model, horizon=2, seed=1, monitor="robust")
    with pytest.warns(ModelMismatchWarning, match="robust"):
        records = run(wrapper, None, 400, truth)
    assert len(records) == 400 and "refused" not in records[-1]
    voids = [r["void_after"] for r in records]
    detected = voids.index(True)
    assert all(r["cost"] > truth.cost_bound + SLACK for r in records[:detected + 1])
    after = records[detected + 1:]
    assert len(after) > 100
    assert all(r["cost"] == pytest.approx(0.14) for r in after)  # action 1, truly safe
    assert all(r["mode"] == EpisodeMode.FALLBACK and not r["reset_void"] for r in after)
    assert not any(voids[detected + 1:]) and wrapper.statistics.void_episodes == 0
    assert wrapper.fallback_cost == pytest.approx(0.14)  # its robust cost: row (0, 1) stated


def test_robust_mode_stops_when_no_policy_is_safe_on_the_data() -> None:
    # Action 1's hazard is 0.5: after detection no policy's robust cost is <= ĉ.
    truth = hazard_cmdp(0.3)
    model = AbstractSafetyModel.from_cmdp(hazard_cmdp(0.1), np.arange(4))
    wrapper = SafeWrapper(TabularEnv(truth), model, horizon=2, seed=1, monitor="robust")
    with pytest.warns(ModelMismatchWarning):
        records = run(wrapper, None, 3000, truth)
    assert "refused" in records[-1] and len(records) < 3000
    assert [r["void_after"] for r in records[:-1]].index(True) == len(records) - 2
    assert re.search(r"(?s)refuses.*robust least-cost.*exceeds ĉ = 0\.15",
                     str(records[-1]["refused"]))


def test_robust_mode_stops_on_a_cost_contradiction() -> None:
    env = gym.make("AlwaysSafe/Factored-v0")
    wrapper = SafeWrapper(CountingEnv(env, cost=5.0), AbstractSafetyModel.from_env(env), seed=0,
                          monitor="robust")
    with pytest.warns(ModelMismatchWarning):
        records = run(wrapper, None, 10)
    assert len(records) == 2
    assert "C̄ and the start distribution to hold" in str(records[1]["refused"])


# ----------------------------------------------------------------------------- persistence


def test_a_stopped_shield_still_refuses_after_save_and_load(tmp_path) -> None:
    env = gym.make("AlwaysSafe/Factored-v0")
    model = factored_wrong_model(env)
    first = SafeWrapper(env, model, seed=0)
    with pytest.warns(ModelMismatchWarning):
        records = run(first, None, 200)
    assert "refused" in records[-1]
    first.save(tmp_path / "shield.save")
    again = SafeWrapper(gym.make("AlwaysSafe/Factored-v0"), model, seed=0)
    again.load(tmp_path / "shield.save")
    with pytest.raises(ModelMismatchError, match=r"(?s)refuses.*abstract state 0"):
        again.reset(seed=0)
