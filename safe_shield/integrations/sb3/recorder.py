"""What an SB3 model learns from and what it executed: the executed-action callback, the
episode records and the wrapper that takes them, and :func:`connect`, which wires a model's
provider into its shields and recorders.

Learning from the executed action: in ``OnPolicyAlgorithm.collect_rollouts`` the callback's
``on_step`` runs after ``env.step`` and before ``rollout_buffer.add(obs, actions, ..., values,
log_probs)``; :class:`ExecutedActionCallback` overwrites ``actions`` in place with
``info["shield"]["executed"]`` and ``log_probs`` with the current policy's log-probability of
the executed action. In ``OffPolicyAlgorithm.collect_rollouts`` it runs before
``_store_transition(replay_buffer, buffer_actions, ...)``; the callback overwrites
``buffer_actions`` (for Discrete actions the same array object as ``actions``). SB3 itself
stores the proposal: a wrapper that changes actions is invisible to its buffers.

The PPO/A2C update then treats executed actions as if the network had proposed them (the
log-probability is the network's, not the shield's); this is the usual choice for shielded
policy-gradient agents and ignores the importance weight π_shield/π_network.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize

from ...cmdp import TabularCMDP
from ...shield.spaces import episode_horizon
from ...shield.wrapper import SafeWrapper
from .evaluation import episode_evaluation
from .metrics import ShieldMetrics
from .tables import SB3PolicyProvider, all_observations, log_probabilities

__all__ = ["EpisodePolicyRecorder", "EpisodeRecord", "ExecutedActionCallback", "connect",
           "find_safe_wrapper"]


class ExecutedActionCallback(BaseCallback):
    """Make an SB3 model learn from the action the shield executed, not the one it proposed.

    Per step it reads ``info["shield"]["executed"]`` of every shielded sub-env and writes it
    in place into the model's ``actions`` (PPO/A2C, with ``log_probs`` recomputed for the
    executed actions) or ``buffer_actions`` (DQN) before SB3 stores the transition. Sub-envs
    without a shield are left alone. ``overrides`` counts the actions it rewrote. At each
    rollout's end it records the shield's episode figures in the model's logger
    (:class:`~safe_shield.integrations.sb3.metrics.ShieldMetrics`: ``shield/ep_cost_mean``,
    ...).

    Raises RuntimeError when the proposal the shield saw differs from the model's (a wrapper
    between them changes actions) or when SB3's ``collect_rollouts`` no longer exposes the
    locals this relies on.
    """

    _ON_POLICY_LOCALS = ("actions", "log_probs", "obs_tensor", "infos")
    _OFF_POLICY_LOCALS = ("buffer_actions", "infos")

    def __init__(self, provider: SB3PolicyProvider | None = None, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.provider = provider
        self.overrides = 0
        self.metrics = ShieldMetrics()

    def _on_training_start(self) -> None:
        if not isinstance(self.model, OnPolicyAlgorithm | OffPolicyAlgorithm):
            raise TypeError(f"unsupported algorithm {type(self.model).__name__}")
        if self.provider is not None:
            self.provider.training = True

    def _on_rollout_end(self) -> None:
        self.metrics.record(self.logger)

    def _on_training_end(self) -> None:
        if self.provider is not None:
            self.provider.training = False

    def _on_step(self) -> bool:
        on_policy = isinstance(self.model, OnPolicyAlgorithm)
        needed = self._ON_POLICY_LOCALS if on_policy else self._OFF_POLICY_LOCALS
        missing = [name for name in needed if name not in self.locals]
        if missing:
            raise RuntimeError(
                f"SB3's collect_rollouts exposes no {missing}; this Stable-Baselines3 version "
                "is not supported by ExecutedActionCallback"
            )
        actions = self.locals["actions" if on_policy else "buffer_actions"]
        self.metrics.observe(self.locals["infos"])
        changed: list[tuple[int, int]] = []
        for i, info in enumerate(self.locals["infos"]):
            shield = info.get("shield")
            if shield is None or "executed" not in shield:
                continue
            proposed = int(np.asarray(actions[i]).reshape(-1)[0])
            if proposed != int(shield["proposed"]):
                raise RuntimeError(
                    f"env {i}: the model proposed {proposed} but the shield saw "
                    f"{shield['proposed']}; a wrapper between them changes actions"
                )
            executed = int(shield["executed"])
            if executed != proposed:
                changed.append((i, executed))
        if not changed:
            return True
        self.overrides += len(changed)
        rows = np.array([i for i, _ in changed])
        executed_actions = np.array([a for _, a in changed], dtype=actions.dtype)
        if actions.ndim == 1:
            actions[rows] = executed_actions
        else:
            actions[rows, 0] = executed_actions
        if on_policy:
            log_probs = self.locals["log_probs"]
            obs = self.locals["obs_tensor"]
            with th.no_grad():
                index = th.as_tensor(rows, device=log_probs.device)
                table = log_probabilities(self.model.policy, obs[index])
                masks = self.locals.get("action_masks")
                if masks is not None:  # MaskablePPO's log-probabilities are over the mask
                    allowed = th.as_tensor(np.asarray(masks)[rows], device=table.device)
                    table = th.where(allowed.bool(), table, -th.inf)
                    table = table - th.logsumexp(table, dim=1, keepdim=True)
                chosen = th.as_tensor(executed_actions, device=table.device).long().unsqueeze(1)
                new = table.gather(1, chosen).squeeze(1)
                log_probs[index] = new.to(device=log_probs.device, dtype=log_probs.dtype)
        return True


@dataclass
class EpisodeRecord:
    """One finished episode seen by :class:`EpisodePolicyRecorder`.

    ``policy`` is the (H, S, A) policy executed: the SafeWrapper's ``executed_policy`` when
    shielded (exact by construction), else row t is the provider's table when step t's action
    was drawn (rows after the last step repeat the last table). ``mode`` is the shield's mode
    (None unshielded); ``cost`` and ``reward`` are the realised sums.

    ``mixing_weight`` is the plan's λ (1 certified, 0 a plain fallback, λ in (0, 1) a mixed
    plan whichever policy its lottery chose; NaN unshielded). For a mixed plan ``proposal``
    and ``fallback`` hold the agent's policy π and π_A, whose mixture "π with probability λ,
    else π_A" the episode followed (docs/design.md §6.3); otherwise both are None.
    ``reset_seconds`` is the wall time of the episode's ``reset`` (the shield's certification
    and any fallback re-plan happen there).
    """

    policy: np.ndarray
    mode: str | None
    steps: int
    overrides: int
    cost: float
    reward: float
    mixing_weight: float = math.nan
    proposal: np.ndarray | None = None
    fallback: np.ndarray | None = None
    reset_seconds: float = math.nan

    def expected(self, cmdp: TabularCMDP) -> tuple[float, float]:
        """The exact (expected cost, expected return) on ``cmdp`` of the episode's policy: for
        a mixed plan the mixture of π and π_A, else of the executed ``policy``."""
        return episode_evaluation(cmdp, self.policy, self.mixing_weight, self.proposal,
                                  self.fallback)


class EpisodePolicyRecorder(gym.Wrapper):
    """Record every episode's executed policy, shielded or not, for exact evaluation.

    Put it outside the SafeWrapper (``EpisodePolicyRecorder(SafeWrapper(env, ...))``) to record
    ``SafeWrapper.executed_policy`` at each reset, or around a bare env with ``provider`` (or
    :func:`attach` sets it) to record what the learner follows. ``per_step=False`` records the
    provider's table at reset only (a stationary approximation of a learner that updates
    mid-episode). ``records`` holds the finished episodes. ``on_reset(seconds)``, if given, is
    called after every reset with its wall time (e.g. to log slow certifications).
    """

    def __init__(self, env: gym.Env, provider: Any = None, *, per_step: bool = True,
                 on_reset: Callable[[float], None] | None = None) -> None:
        super().__init__(env)
        self.shield = find_safe_wrapper(env)
        self.provider = provider
        self.per_step = per_step
        self.on_reset = on_reset
        self.horizon = (self.shield.horizon if self.shield is not None
                        else episode_horizon(env, None))
        self.n_states = int(all_observations(env.observation_space).shape[0])
        self.n_actions = int(cast(gym.spaces.Discrete, env.action_space).n)
        self.records: list[EpisodeRecord] = []
        self._policy: np.ndarray | None = None
        self._t = 0
        self._mode: str | None = None
        self._plan: tuple[float, np.ndarray | None, np.ndarray | None] = (math.nan, None, None)
        self._reset_seconds = math.nan
        self._cost = self._reward = 0.0
        self._overrides = 0

    def reset(self, **kwargs):
        """Reset and note the policy this episode executes."""
        began = time.perf_counter()
        obs, info = self.env.reset(**kwargs)
        self._reset_seconds = time.perf_counter() - began
        self._t, self._cost, self._reward, self._overrides = 0, 0.0, 0.0, 0
        if self.shield is not None:
            plan = self.shield.episode_plan
            self._policy = np.array(plan.policy, dtype=np.float64)
            self._mode = str(plan.mode)
            weight = float(plan.mixing_weight)
            self._plan = (weight, plan.proposal, plan.fallback) if 0.0 < weight < 1.0 \
                else (weight, None, None)
        else:
            if self.provider is None:
                raise RuntimeError(
                    "EpisodePolicyRecorder around an unshielded env needs `provider` "
                    "(attach(model) sets it)"
                )
            table = np.asarray(self.provider.episode_policy(), dtype=np.float64)
            self._policy = np.broadcast_to(table, (self.horizon, *table.shape[-2:])).copy()
            self._mode = None
            self._plan = (math.nan, None, None)
        if self.on_reset is not None:
            self.on_reset(self._reset_seconds)
        return obs, info

    def step(self, action):
        """Step, filling row t of an unshielded learner's table first (proposal time)."""
        if self.shield is None and self.per_step:
            t = min(self._t, self.horizon - 1)
            self._policy[t:] = np.asarray(self.provider.episode_policy(), dtype=np.float64)
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        self._cost += float(info.get("cost", 0.0))
        self._reward += float(reward)
        shield = info.get("shield")
        if shield is not None:
            self._overrides += int(shield.get("overridden", False))
        if terminated or truncated:
            weight, proposal, fallback = self._plan
            self.records.append(EpisodeRecord(self._policy, self._mode, self._t,
                                              self._overrides, self._cost, self._reward,
                                              weight, proposal, fallback,
                                              self._reset_seconds))
        return obs, reward, terminated, truncated, info


def find_safe_wrapper(env: gym.Env) -> SafeWrapper | None:
    """The SafeWrapper in ``env``'s chain of wrappers (``env`` itself included), or None."""
    current = env
    while True:
        if isinstance(current, SafeWrapper):
            return current
        if not isinstance(current, gym.Wrapper):
            return None
        current = current.env


def _sub_envs(model: BaseAlgorithm) -> list[gym.Env]:
    """The gym envs of the model's DummyVecEnv, refusing set-ups the provider cannot serve."""
    venv = model.get_env()
    if venv is None:
        raise ValueError("the model has no environment; create it with the shielded env")
    layer: VecEnv = venv
    while isinstance(layer, VecEnvWrapper):
        if isinstance(layer, VecNormalize) and layer.norm_obs:
            raise ValueError(
                "VecNormalize(norm_obs=True) changes the observations the model sees; the "
                "provider's tables would not match them"
            )
        layer = layer.venv
    envs = getattr(layer, "envs", None)
    if envs is None:
        raise ValueError(
            f"{type(layer).__name__} runs its envs in other processes; the SafeWrapper must run "
            "in the learner's process, since its provider evaluates the model's network at "
            "every step. Use DummyVecEnv (make_vec_env's default) and give the copies one "
            "SharedStatistics, so that each certifies on the data of all: "
            "shield_vec_env(env_id, model, n_envs) (docs/design.md §6.8)"
        )
    return list(envs)


def _chain(env: gym.Env) -> list[gym.Env]:
    found = [env]
    while isinstance(found[-1], gym.Wrapper):
        found.append(found[-1].env)
    return found

def connect(model: BaseAlgorithm,
            wrapper: SafeWrapper | Sequence[SafeWrapper] | None = None) -> ExecutedActionCallback:
    """Give the shield(s) of ``model``'s env an :class:`SB3PolicyProvider`; return the
    :class:`ExecutedActionCallback` to learn with.

    With ``wrapper=None`` every :class:`SafeWrapper` and :class:`EpisodePolicyRecorder` found
    in the model's ``DummyVecEnv`` gets the provider (``attach(model)`` without the
    Lagrangian).
    """
    provider = SB3PolicyProvider(model)
    chains = [e for env in _sub_envs(model) for e in _chain(env)]
    if wrapper is None:
        shields = [e for e in chains if isinstance(e, SafeWrapper)]
        if not shields and not any(isinstance(e, EpisodePolicyRecorder) for e in chains):
            raise ValueError("the model's env contains no SafeWrapper")
    else:
        shields = [wrapper] if isinstance(wrapper, SafeWrapper) else list(wrapper)
        absent = [w for w in shields if not any(w is e for e in chains)]
        if absent:
            raise ValueError("the SafeWrapper is not inside the model's env")
    for shield in shields:
        if shield.model.n_states != provider.n_states:
            raise ValueError(
                f"the model sees {provider.n_states} observations, the shield's abstract "
                f"model has {shield.model.n_states} ground states"
            )
        shield.provider = provider
    for env in chains:
        if isinstance(env, EpisodePolicyRecorder) and env.shield is None:
            env.provider = provider
    return ExecutedActionCallback(provider)
