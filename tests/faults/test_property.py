"""Whatever a provider or an env returns, every episode either raises a clear error or runs a
policy whose exact expected cost on the true model is <= ĉ + SLACK.

Instances are random small cost-model-irrelevant CMDPs with their exact abstract model
(tests/models.py), so the truth satisfies the model; the preset is Bernstein, whose Ξ holds the
truth (with so few visits its boxes are [0, 1] wherever the data are thin). The provider's
episode policies and action distributions are arbitrary arrays (valid, nearly valid, shapes,
NaN, negative, strings); the env's flags, rewards and costs are arbitrary and its observations
leave the state space at random. Faults that keep the env inside its model (a wrong but
possible observation) are not the shield's to detect and are not drawn.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from fault_cases import CMDPEnv
from gymnasium.error import ResetNeeded
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from models import SLACK, Instance, instances

import safe_shield.errors as errors
from safe_shield import PolicyProvider, evaluate
from safe_shield.policy import as_time_dependent
from safe_shield.shield import EpisodeMode, SafeWrapper
from safe_shield.tolerances import PROBABILITY_ATOL

EPISODES = 4
SHIELD_ERRORS = tuple(getattr(errors, name) for name in errors.__all__
                      if isinstance(getattr(errors, name), type))
WILD_FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                        st.sampled_from([0.0, 1.0, -1.0, 1e300, -1e300, 0.5]))


def _arrays(data: st.DataObject, shape: tuple[int, ...], rng: np.random.Generator) -> Any:
    """An array for a provider to return: a valid distribution table, one off by a little
    (inside or outside PROBABILITY_ATOL), one of another shape, arbitrary floats or junk."""
    kind = data.draw(st.sampled_from(["valid", "valid", "near", "far", "shape", "wild",
                                      "junk", "none"]))
    valid = rng.dirichlet(np.full(shape[-1], 0.5), size=shape[:-1])
    if kind == "valid":
        return valid
    if kind in ("near", "far"):
        scale = PROBABILITY_ATOL * (0.5 if kind == "near" else 10.0)
        return valid * (1.0 + data.draw(st.sampled_from([-scale, scale])))
    if kind == "shape":
        return rng.dirichlet(np.ones(shape[-1] + 1), size=shape[:-1])
    if kind == "wild":
        return data.draw(hnp.arrays(np.float64, shape, elements=WILD_FLOATS))
    if kind == "junk":
        return data.draw(st.sampled_from(["policy", [1.0, "a"], object(), [[1.0], [0.5, 0.5]]]))
    return None


class ArbitraryProvider(PolicyProvider):
    """Answers with whatever hypothesis draws; remembers its last episode policy."""

    def __init__(self, data: st.DataObject, inst: Instance) -> None:
        self.data, self.inst = data, inst
        self.rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
        self.last: Any = None
        self.pending: Any = None

    def episode_policy(self, certifier=None) -> Any:
        cmdp = self.inst.cmdp
        stationary = self.data.draw(st.booleans())
        shape = ((cmdp.n_states, cmdp.n_actions) if stationary
                 else (cmdp.horizon, cmdp.n_states, cmdp.n_actions))
        self.last = _arrays(self.data, shape, self.rng)
        return self.last

    def draw_distribution(self) -> Any:
        """The answer of the next :meth:`action_distribution` call."""
        self.pending = _arrays(self.data, (self.inst.cmdp.n_actions,), self.rng)
        return self.pending

    def action_distribution(self, state: int, t: int) -> Any:
        return self.pending


def _fault(data: st.DataObject, n_states: int):
    def fault(obs, reward, terminated, info, step):
        kind = data.draw(st.sampled_from(["none"] * 6 + ["flag", "obs", "reward", "cost"]))
        if kind == "flag":
            terminated = data.draw(st.booleans())
        elif kind == "obs":
            obs = data.draw(st.sampled_from([-1, n_states, n_states + 7, 0.5, "0", None]))
        elif kind == "reward":
            reward = data.draw(WILD_FLOATS)
        elif kind == "cost":
            info = {**info, "cost": data.draw(st.one_of(WILD_FLOATS, st.none()))}
        return obs, reward, terminated, info
    return fault


def _clear(exc: BaseException) -> bool:
    """A clear error: one of safe_shield's, gymnasium's ResetNeeded, or a Type/ValueError
    with a message."""
    if isinstance(exc, SHIELD_ERRORS + (ResetNeeded,)):
        return bool(str(exc))
    return isinstance(exc, (TypeError, ValueError)) and bool(str(exc))


def _cost(inst: Instance, policy: np.ndarray) -> float:
    return evaluate(inst.cmdp, policy).cost


@pytest.mark.filterwarnings("ignore::safe_shield.monitor.ModelMismatchWarning")
@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(instances(max_states=4, max_actions=2, max_horizon=3), st.data())
def test_no_fault_makes_the_shield_run_an_unsafe_policy(inst: Instance,
                                                        data: st.DataObject) -> None:
    cmdp, bound = inst.cmdp, inst.model.cost_bound
    env = CMDPEnv(cmdp, fault=_fault(data, cmdp.n_states),
                  reset_obs=lambda s, k: data.draw(st.sampled_from([s] * 8 + [-1, 99])))
    provider = ArbitraryProvider(data, inst)
    wrapper = SafeWrapper(env, inst.model, provider, horizon=cmdp.horizon,
                          initial=data.draw(st.sampled_from([None, cmdp.initial])),
                          fallback=data.draw(st.sampled_from(["least-cost", "optimistic"])),
                          mixing=data.draw(st.booleans()), tighten=data.draw(st.booleans()),
                          seed=data.draw(st.integers(0, 2**16)))
    ran = 0
    for episode in range(EPISODES):
        try:
            obs, info = wrapper.reset(seed=episode)
        except Exception as exc:  # noqa: BLE001 - the property is about every exception
            assert _clear(exc), f"unclear error at reset: {exc!r}"
            event(f"reset raised {type(exc).__name__}")
            continue
        shield = info["shield"]
        event(f"episode {shield['mode']}")
        fallback_cost = _cost(inst, wrapper.fallback)
        assert fallback_cost <= bound + SLACK
        executed = _cost(inst, wrapper.executed_policy)
        if shield["mode"] is EpisodeMode.CERTIFIED:
            assert executed <= shield["worst_case_cost"] + SLACK
            assert executed <= bound + SLACK
        weight = shield["mixing_weight"]
        if 0.0 < weight < 1.0:  # the lottery ran: the episode's policy is the mixture
            proposal = as_time_dependent(provider.last, cmdp.horizon, cmdp.n_states,
                                         cmdp.n_actions)
            mixture = weight * _cost(inst, proposal) + (1.0 - weight) * fallback_cost
            assert mixture <= bound + SLACK
        ran += 1
        state, t, done = wrapper.state_index(obs), 0, False
        while not done:
            q = provider.draw_distribution()
            proposal = data.draw(st.integers(-1, cmdp.n_actions))
            if isinstance(q, np.ndarray) and q.shape == (cmdp.n_actions,) and \
                    np.all(np.isfinite(q)) and np.all(q >= 0) and q.sum() > 0:
                proposal = int(provider.rng.choice(cmdp.n_actions, p=q / q.sum()))  # honest
            try:
                obs, _, terminated, truncated, info = wrapper.step(proposal)
            except Exception as exc:  # noqa: BLE001
                assert _clear(exc), f"unclear error at step: {exc!r}"
                event(f"step raised {type(exc).__name__}")
                break
            # The executed action is one the episode's policy allows.
            assert wrapper.executed_policy[t, state, info["shield"]["executed"]] > 0
            state, t, done = wrapper.state_index(obs), t + 1, terminated or truncated
    assert wrapper.statistics.episodes <= ran


def test_the_env_used_by_the_property_samples_the_model() -> None:
    """CMDPEnv without faults follows P exactly: a chi-square-free check on a deterministic
    model (every transition is forced)."""
    t = np.zeros((2, 1, 2))
    t[0, 0, 1] = t[1, 0, 0] = 1.0
    from safe_shield import TabularCMDP

    env = CMDPEnv(TabularCMDP(t, np.zeros((2, 1)), np.ones((2, 1)), [1.0, 0.0], 3, 3.0))
    obs, _ = env.reset(seed=0)
    seen = [obs] + [env.step(0)[0] for _ in range(4)]
    assert seen == [0, 1, 0, 1, 0]
    assert isinstance(env, gym.Env)
