"""N copies of one env sharing one statistics store (docs/design.md §6.8)."""

from __future__ import annotations

import multiprocessing
import pickle
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv  # noqa: E402

import safe_shield  # noqa: E402, F401  (registers the envs)
from safe_shield import (  # noqa: E402
    AbstractSafetyModel,
    PolicyProvider,
    ReplayWarning,
    SafeWrapper,
    SharedStatistics,
    StateMismatchError,
)
from safe_shield.counts import TransitionCounts  # noqa: E402
from safe_shield.errors import DamagedFileError  # noqa: E402
from safe_shield.integrations.sb3 import attach, shield_vec_env  # noqa: E402
from safe_shield.monitor import ModelMismatchError, ModelMismatchWarning  # noqa: E402
from safe_shield.shield.seeds import wrapper_rng  # noqa: E402
from safe_shield.starts import START_SHARE  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from mismatch_cases import factored_wrong_model  # noqa: E402
from vec_sharing import certification_run, violations  # noqa: E402

FACTORED = "AlwaysSafe/Factored-v0"


def factored_copies(n: int, **kwargs) -> tuple[list[SafeWrapper], SharedStatistics]:
    shared = SharedStatistics()
    copies = []
    for _ in range(n):
        env = gym.make(FACTORED)
        copies.append(SafeWrapper(env, AbstractSafetyModel.from_env(env), share=shared,
                                  **kwargs))
    return copies, shared


def play(wrapper: SafeWrapper, seed: int | None = None) -> None:
    """One episode of π_A (no provider: the proposal is ignored)."""
    wrapper.reset(seed=seed)
    done = False
    while not done:
        _, _, terminated, truncated, _ = wrapper.step(0)
        done = terminated or truncated


def test_four_copies_certify_in_about_a_quarter_of_the_episodes_each() -> None:
    # With one store, certification depends on the data of all copies, so a copy of four
    # needs about a quarter of the episodes a lone copy needs (the same total).
    alone = certification_run(1, seed=0, max_episodes=400)
    four = certification_run(4, seed=0, max_episodes=400)
    assert None not in alone.first_certified and None not in four.first_certified
    ratio = alone.first_certified[0] / np.mean(four.first_certified)
    assert 2.5 <= ratio <= 8.0, (alone.first_certified, four.first_certified)
    bound = gym.make("AlwaysSafe/SlipperyRobot-v0").unwrapped.cmdp.cost_bound
    assert violations(alone.costs, bound) == violations(four.costs, bound) == 0
    assert four.costs.size >= 4 * min(four.first_certified)


def test_a_copy_sees_every_copys_transitions_and_rebuilds_its_set() -> None:
    (a, b), shared = factored_copies(2, seed=0)
    assert a.counts is b.counts is shared.counts and a.monitor is b.monitor
    before = b.confidence_set()
    play(a, seed=1)
    # Factored's H = 2: one episode of a is two transitions, and b's Ξ is rebuilt from them.
    assert b.counts.matrix.sum() == 2 and b.counts.episodes == 1
    assert b.confidence_set() is not before
    play(b, seed=2)
    assert a.counts.matrix.sum() == 4 and shared.counts.episodes == 2
    assert a.statistics.episodes == b.statistics.episodes == 1  # each copy's own


class StreamLog(PolicyProvider):
    """Logs every executed transition of every copy in the order they are drawn, and checks at
    each reset that the Ξ the copy certifies with is the one of exactly that sequence."""

    log: list[tuple] = []

    def __init__(self, store: SharedStatistics) -> None:
        self.store, self.checked = store, 0

    def episode_policy(self, certifier=None):
        wrapper = certifier.__self__
        replay = TransitionCounts(wrapper.model.n_states, wrapper.model.n_actions)
        for transition in self.log:
            replay.update(*transition)
        rewards = [t[2] for t in self.log]
        assert (self.store.counts.matrix != replay.matrix).nnz == 0
        config = wrapper.confidence
        if wrapper.learns_starts:  # the start set's share of δ (design §3.5)
            config = config.replace(delta=config.delta * (1.0 - START_SHARE))
        expected = replay.confidence_set(
            config, horizon=wrapper.horizon,
            reward_range=(min(rewards), max(rewards)) if rewards else (0.0, 1.0),
            cost_range=(0.0, float(wrapper.model.costs.max())), terminal=wrapper.terminal)
        xi = wrapper.confidence_set()
        assert np.array_equal(xi.lower, expected.lower)
        assert np.array_equal(xi.upper, expected.upper)
        self.checked += 1
        return None

    def action_distribution(self, state: int, t: int):
        return None

    def observe(self, state, action, reward, cost, next_state, terminated) -> None:
        self.log.append((state, action, reward, cost, next_state, terminated))


def test_each_reset_certifies_on_every_transition_drawn_before_it() -> None:
    # The premise of the soundness argument (docs/design.md §6.8): at any copy's reset the
    # store holds a prefix of the merged stream of all copies, the other copies' episodes in
    # progress included, and Ξ is built from exactly that.
    StreamLog.log = []
    shared = SharedStatistics()
    providers = [StreamLog(shared) for _ in range(3)]

    def make(i):
        def build():
            env = gym.make(FACTORED)
            return SafeWrapper(env, AbstractSafetyModel.from_env(env), providers[i], seed=0,
                               share=shared)
        return build
    venv = DummyVecEnv([make(i) for i in range(3)])
    venv.seed(4)
    venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(40):
        venv.step(rng.integers(0, 2, size=3))
    assert sum(p.checked for p in providers) >= 3 + 3 * 19
    assert shared.counts.matrix.sum() == len(StreamLog.log) == 120


def test_share_with_a_wrapper_joins_its_store() -> None:
    env = gym.make(FACTORED)
    model = AbstractSafetyModel.from_env(env)
    first = SafeWrapper(env, model, share=SharedStatistics())
    second = SafeWrapper(gym.make(FACTORED), model, share=first)
    assert second.shared_statistics is first.shared_statistics
    assert first.shared_statistics.members == (first, second)


def test_a_differently_configured_copy_is_refused() -> None:
    (a,), shared = factored_copies(1)
    env = gym.make(FACTORED)
    model = AbstractSafetyModel.from_env(env)
    with pytest.raises(StateMismatchError, match="tighten: True in the share, False"):
        SafeWrapper(env, model, share=shared, tighten=False)
    with pytest.raises(ValueError, match="same `monitor`.*'warn' here, 'stop'"):
        SafeWrapper(env, model, share=shared, monitor="warn")
    with pytest.raises(TypeError, match="`share` must be a SharedStatistics"):
        SafeWrapper(env, model, share="all")
    with pytest.raises(TypeError):  # not a PolicyProvider
        SafeWrapper(env, model, provider=object(), share=shared)
    assert shared.members == (a,)  # no refused copy joined


def test_the_copies_monitor_one_model_and_all_stop_once_it_is_found_wrong() -> None:
    # The copies' visits add up in one test: the wrong row is found on the data of both, and
    # after that no copy starts an episode (monitor="stop", docs/design.md §6.4).
    shared = SharedStatistics()
    copies = []
    for _ in range(2):
        env = gym.make(FACTORED)
        copies.append(SafeWrapper(env, factored_wrong_model(env), seed=0, share=shared))
    with pytest.warns(ModelMismatchWarning, match="abstract state 0"):
        for k in range(200):
            play(copies[k % 2], seed=k)
            if copies[0].monitor.detected:
                break
    assert 0 < copies[0].statistics.episodes and 0 < copies[1].statistics.episodes
    for wrapper in copies:
        with pytest.raises(ModelMismatchError):
            wrapper.reset()


def test_a_seed_one_copy_used_is_a_replay_in_another() -> None:
    # reset(seed=3) restarts the env's stream: the second copy would read the same draws.
    (a, b), shared = factored_copies(2, seed=0)
    play(a, seed=3)
    with pytest.warns(ReplayWarning):
        play(b, seed=3)
    assert shared.counts.episodes == 1 and b.statistics.replayed_episodes == 1


def test_copies_given_one_seed_draw_apart_and_the_first_as_a_lone_wrapper() -> None:
    (a, b), _ = factored_copies(2, seed=5)
    lone = wrapper_rng(5)
    draws = [g.random(4) for g in (a.rng, b.rng, lone)]
    assert not np.allclose(draws[0], draws[1])
    assert np.array_equal(draws[0], draws[2])


def test_save_once_and_load_into_all_copies(tmp_path) -> None:
    (a, b), shared = factored_copies(2, seed=0)
    for k in range(3):
        play(a, seed=10 + k)
        play(b, seed=20 + k)
    play(b, seed=30)
    a.reset(seed=40)  # begun but not stepped: left out of the state
    path = tmp_path / "share.state"
    shared.save(path)
    with pytest.raises(RuntimeError, match="shared_statistics.save"):
        a.save(tmp_path / "one.state")
    (c, d), loaded = factored_copies(2, seed=1)
    loaded.load(path)
    assert loaded.counts.matrix.toarray().tolist() == shared.counts.matrix.toarray().tolist()
    assert loaded.counts.episodes == 7 and loaded.reset_seeds == shared.reset_seeds
    assert (c.statistics, d.statistics) == (a.statistics, b.statistics)
    assert c.counts is d.counts is loaded.counts
    assert c.rng.random() == a.rng.random() and d.rng.random() == b.rng.random()
    (e,), alone = factored_copies(1)
    with pytest.raises(StateMismatchError, match="holds 2 copies, this one 1"):
        alone.load(path)
    # Mid-episode: the step is in the saved counts, and the episode goes on in its copy.
    b.reset(seed=41)
    b.step(0)
    shared.save(tmp_path / "mid.state")
    (f, g), later = factored_copies(2, seed=1)
    later.load(tmp_path / "mid.state")
    assert later.counts.matrix.sum() == shared.counts.matrix.sum()
    assert later.counts.episodes == shared.counts.episodes == 7
    b.step(0)  # not disturbed
    with pytest.raises(gym.error.ResetNeeded):
        g.step(0)


def test_a_bad_copy_field_is_named_and_nothing_is_taken() -> None:
    (a, b), shared = factored_copies(2, seed=0)
    play(a, seed=1)
    state = {**shared.state_dict(), "copies": [a.copy_state(), b.copy_state()]}
    state["copies"][1]["statistics"]["steps"] = -1
    (c, d), fresh = factored_copies(2)
    with pytest.raises(safe_shield.errors.InvalidStateError,
                       match=r"copies\[1\]\.statistics\.steps"):
        fresh.load_state_dict(state)
    assert fresh.counts.episodes == 0 and c.statistics.episodes == 0


def test_a_damaged_share_file_is_refused(tmp_path) -> None:
    (a,), shared = factored_copies(1, seed=0)
    play(a, seed=1)
    path = tmp_path / "share.state"
    shared.save(path)
    data = bytearray(path.read_bytes())
    data[-1] ^= 1
    path.write_bytes(bytes(data))
    with pytest.raises(DamagedFileError):
        factored_copies(1)[1].load(path)


def test_a_share_cannot_cross_processes() -> None:
    with pytest.raises(TypeError, match="DummyVecEnv"):
        pickle.dumps(SharedStatistics())
    env = gym.make(FACTORED)
    pickle.loads(pickle.dumps(SafeWrapper(env, AbstractSafetyModel.from_env(env))))
    model = AbstractSafetyModel.from_env(gym.make(FACTORED))
    with pytest.raises(TypeError, match="cannot be sent to another process"):
        make_vec_env(FACTORED, 2, vec_env_cls=SubprocVecEnv, wrapper_class=SafeWrapper,
                     wrapper_kwargs={"model": model, "share": SharedStatistics()})


def _join_in_child(shared: SharedStatistics, answers) -> None:
    env = gym.make(FACTORED)
    try:
        SafeWrapper(env, AbstractSafetyModel.from_env(env), share=shared)
        answers.put("joined")
    except RuntimeError as error:
        answers.put(str(error))


def test_a_share_inherited_by_a_forked_worker_refuses_its_copies() -> None:
    shared = SharedStatistics()
    context = multiprocessing.get_context("fork")
    answers = context.Queue()
    child = context.Process(target=_join_in_child, args=(shared, answers))
    child.start()
    answer = answers.get(timeout=60)
    child.join(timeout=60)
    assert "created in another process" in answer and "DummyVecEnv" in answer
    assert shared.members == ()


def test_make_vec_env_and_attach_train_one_store() -> None:
    model = AbstractSafetyModel.from_env(gym.make(FACTORED))
    venv = shield_vec_env(FACTORED, model, 3, seed=0)
    shields = [env for env in venv.envs if isinstance(env, SafeWrapper)]
    assert len(shields) == 3 and len({id(s.shared_statistics) for s in shields}) == 1
    agent = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, n_epochs=1, seed=0)
    agent.learn(48, callback=attach(agent))
    shared = shields[0].shared_statistics
    assert all(s.provider is shields[0].provider is not None for s in shields)
    assert shared.counts.episodes == sum(s.statistics.episodes for s in shields) > 0
    assert shared.counts.matrix.sum() == sum(s.statistics.steps for s in shields)


def test_attach_on_a_subproc_vec_env_says_what_to_do() -> None:
    venv = SubprocVecEnv([lambda: gym.make(FACTORED)] * 2, start_method="fork")  # fast
    try:
        agent = PPO("MlpPolicy", venv, n_steps=8, batch_size=8, seed=0)
        with pytest.raises(ValueError, match="Use DummyVecEnv.*SharedStatistics.*shield_vec_env"):
            attach(agent)
    finally:
        venv.close()
