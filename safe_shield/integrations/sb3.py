"""Stable-Baselines3 under the shield: PPO, A2C and DQN on Discrete actions (docs/design.md §6).

The recipe (three lines)::

    env = SafeWrapper(gym.make("AlwaysSafe/Factored-v0"), abstract_model)
    model = PPO("MlpPolicy", env, seed=0)
    model.learn(10_000, callback=attach(model))

``attach(model, lagrangian=True)`` also makes the model optimise reward − λ·cost with a
PID-adapted λ (:mod:`safe_shield.integrations.lagrangian`), so that its own policy earns the
shield's certificate instead of being replaced by π_A.

:func:`attach` gives every :class:`~safe_shield.SafeWrapper` (and every
:class:`EpisodePolicyRecorder`) inside the model's environment an :class:`SB3PolicyProvider`
for the model, and returns the :class:`ExecutedActionCallback` that makes the model learn from
the action the shield *executed* rather than the one its policy proposed (SB3 itself stores
the proposal: a wrapper that changes actions is invisible to its buffers). :func:`shield_sb3`
does the three steps at once; :mod:`safe_shield.integrations.sb3_training` trains one
configuration with small hyper-parameters.

What the shield needs from SB3, and where it comes from in SB3 2.x:

- ``episode_policy()``: the (S, A) table of action probabilities of every discrete
  observation, which the wrapper certifies at each ``reset``. PPO/A2C: ``policy.get_distribution
  (obs).distribution.probs`` over all S observations in one batch (SB3 one-hot encodes
  Discrete and MultiDiscrete observations itself). DQN: ε-greedy with the current
  ``exploration_rate``, ``ε/A + (1 − ε)·onehot(argmax Q)``, because ``DQN.predict`` draws
  uniformly with probability ε and otherwise takes ``q_net``'s argmax; while
  ``num_timesteps < learning_starts`` ``OffPolicyAlgorithm._sample_action`` samples uniformly,
  so the table is uniform.
- ``action_distribution(state, t)``: the distribution the proposal of this step was drawn
  from, evaluated with the network *now* (the network can change mid-episode: PPO updates at
  the end of a rollout, DQN every ``train_freq`` steps). The wrapper's maximal coupling needs it
  to keep the proposal whenever possible while executing exactly the certified policy.

Learning from the executed action: in ``OnPolicyAlgorithm.collect_rollouts`` the callback's
``on_step`` runs after ``env.step`` and before ``rollout_buffer.add(obs, actions, ..., values,
log_probs)``; :class:`ExecutedActionCallback` overwrites ``actions`` in place with
``info["shield"]["executed"]`` and ``log_probs`` with the current policy's log-probability of
the executed action. In ``OffPolicyAlgorithm.collect_rollouts`` it runs before
``_store_transition(replay_buffer, buffer_actions, ...)``; the callback overwrites
``buffer_actions`` (for Discrete actions the same array object as ``actions``).

The PPO/A2C update then treats executed actions as if the network had proposed them (the
log-probability is the network's, not the shield's); this is the usual choice for shielded
policy-gradient agents and ignores the importance weight π_shield/π_network.

Limitations: the model must see the SafeWrapper's observations unchanged (no observation
wrappers or ``VecNormalize(norm_obs=True)`` between them), and the SafeWrapper must live in the
learner's process (``DummyVecEnv``, which SB3 builds when given a plain env), because the
provider evaluates the model's network in ``step``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

try:
    import torch as th
    from stable_baselines3 import DQN
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList
    from stable_baselines3.common.distributions import CategoricalDistribution
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
    from stable_baselines3.common.policies import ActorCriticPolicy, BaseModel
    from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "safe_shield.integrations.sb3 needs Stable-Baselines3 and PyTorch: "
        "pip install safe-shield[sb3]"
    ) from exc

from ..abstraction import AbstractSafetyModel
from ..cmdp import TabularCMDP
from ..shield.decision import evaluate_mixture, mixture_components
from ..shield.provider import Certifier, PolicyProvider
from ..shield.spaces import episode_horizon
from ..shield.wrapper import SafeWrapper

if TYPE_CHECKING:
    from .lagrangian import LagrangianCallbacks

__all__ = [
    "EpisodePolicyRecorder",
    "EpisodeRecord",
    "ExecutedActionCallback",
    "SB3PolicyProvider",
    "Shielded",
    "attach",
    "shield_sb3",
]


def _all_observations(space: spaces.Space) -> np.ndarray:
    """Every observation of a Discrete(n) or MultiDiscrete(nvec) space, in flat-index order."""
    if isinstance(space, spaces.Discrete):
        return np.arange(int(space.n), dtype=np.int64) + int(space.start)
    if isinstance(space, spaces.MultiDiscrete):
        nvec = np.asarray(space.nvec).ravel()
        flat = np.unravel_index(np.arange(int(np.prod(nvec))), tuple(int(n) for n in nvec))
        obs = np.stack(flat, axis=1).astype(np.int64)
        start = np.asarray(getattr(space, "start", 0)).ravel()
        return (obs + start).reshape((-1, *space.shape))
    raise TypeError(
        f"SB3PolicyProvider needs a Discrete or MultiDiscrete observation space, got {space}"
    )


def _normalised(probs: np.ndarray) -> np.ndarray:
    """float32 network probabilities as float64 rows that sum to 1."""
    p = np.clip(np.asarray(probs, dtype=np.float64), 0.0, None)
    return p / p.sum(axis=-1, keepdims=True)


def _log_probabilities(policy: ActorCriticPolicy, obs) -> th.Tensor:
    """log π(· | obs) (batch, A) of an actor-critic policy over Discrete actions.

    For SB3's own ``get_distribution`` with a :class:`CategoricalDistribution` this is
    ``log_softmax(action_net(latent_pi))``, the normalised logits ``Categorical.log_prob``
    reads, computed without building a ``torch.distributions`` object (several times
    faster per step); a policy that overrides ``get_distribution`` is asked directly.
    """
    if (type(policy).get_distribution is ActorCriticPolicy.get_distribution
            and isinstance(policy.action_dist, CategoricalDistribution)):
        # get_distribution calls BaseModel.extract_features with the actor's extractor.
        features = BaseModel.extract_features(policy, obs, policy.pi_features_extractor)
        logits = policy.action_net(policy.mlp_extractor.forward_actor(features))
        return th.log_softmax(logits, dim=-1)
    return policy.get_distribution(obs).distribution.logits


class SB3PolicyProvider(PolicyProvider):
    """The :class:`~safe_shield.PolicyProvider` of an SB3 PPO, A2C or DQN model.

    Args:
        model: the SB3 model (Discrete actions; Discrete or MultiDiscrete observations).
        observation_space: the SafeWrapper's observation space; defaults to the model's.
            Row ``s`` of every table is the observation whose flat index is ``s``
            (``np.ravel_multi_index`` order for MultiDiscrete, as in the wrapper).

    Attributes:
        deterministic: set True when actions come from ``model.predict(deterministic=True)``
            (e.g. a shielded evaluation run): the reported table and distribution are then
            the point masses the model actually proposes, so the shield certifies the greedy
            policy and keeps every proposal. Safety does not depend on it (the shield keeps
            an unsampled proposal only where any choice in the policy's support is safe);
            leaving it False under greedy proposals only costs overrides.
        training: whether the model is inside ``learn()`` (set by
            :class:`ExecutedActionCallback`); only DQN's warm-up depends on it, because
            ``learn()`` samples uniformly while ``num_timesteps < learning_starts`` but
            ``predict`` never does. Defaults to True (the provider is for training).
    """

    def __init__(self, model: BaseAlgorithm, observation_space: spaces.Space | None = None):
        if not isinstance(model.action_space, spaces.Discrete):
            raise TypeError(
                f"the shield needs a Discrete action space, the model has {model.action_space}"
            )
        if isinstance(model, OnPolicyAlgorithm):
            if not isinstance(model.policy, ActorCriticPolicy):
                raise TypeError(f"unsupported on-policy policy {type(model.policy).__name__}")
            self.kind = "actor-critic"
        elif isinstance(model, DQN):
            self.kind = "dqn"
        else:
            raise TypeError(
                f"SB3PolicyProvider supports PPO, A2C (on-policy) and DQN, got "
                f"{type(model).__name__}"
            )
        self.model = model
        space = model.observation_space if observation_space is None else observation_space
        self.observations = _all_observations(space)
        self.n_states = int(self.observations.shape[0])
        self.n_actions = int(model.action_space.n)
        self.deterministic = False
        self.training = True
        self._obs_tensor = None

    # -- the PolicyProvider protocol ----------------------------------------------------

    def episode_policy(self, certifier: Certifier | None = None) -> np.ndarray:
        """The (S, A) table the model draws its actions from now, for every observation."""
        return self._table(self._observations_tensor())

    def action_distribution(self, state: int, t: int) -> np.ndarray:
        """The distribution of the model's proposal in flat state ``state`` now (t unused)."""
        s = int(state)
        return self._table(self._observations_tensor()[s:s + 1])[0]

    # -- internals -----------------------------------------------------------------------

    def _observations_tensor(self):
        device = self.model.policy.device
        if self._obs_tensor is None or self._obs_tensor.device != device:
            self._obs_tensor = self.model.policy.obs_to_tensor(self.observations)[0]
        return self._obs_tensor

    def _table(self, obs) -> np.ndarray:
        n = obs.shape[0]
        with th.no_grad():
            if self.kind == "actor-critic":
                probs = _log_probabilities(self.model.policy, obs).exp().cpu().numpy()
                if self.deterministic:  # Categorical.mode() is the argmax of the probs
                    return np.eye(self.n_actions)[probs.argmax(axis=1)]
                return _normalised(probs)
            greedy = self.model.policy.q_net(obs).argmax(dim=1).cpu().numpy()
        onehot = np.eye(self.n_actions)[greedy]
        if self.deterministic:
            return onehot
        model = self.model
        if self.training and model.num_timesteps < model.learning_starts:
            return np.full((n, self.n_actions), 1.0 / self.n_actions)
        eps = float(model.exploration_rate)
        return eps / self.n_actions + (1.0 - eps) * onehot


class ExecutedActionCallback(BaseCallback):
    """Make an SB3 model learn from the action the shield executed, not the one it proposed.

    Per step it reads ``info["shield"]["executed"]`` of every shielded sub-env and writes it
    in place into the model's ``actions`` (PPO/A2C, with ``log_probs`` recomputed for the
    executed actions) or ``buffer_actions`` (DQN) before SB3 stores the transition. Sub-envs
    without a shield are left alone. ``overrides`` counts the actions it rewrote.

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

    def _on_training_start(self) -> None:
        if not isinstance(self.model, OnPolicyAlgorithm | OffPolicyAlgorithm):
            raise TypeError(f"unsupported algorithm {type(self.model).__name__}")
        if self.provider is not None:
            self.provider.training = True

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
        executed = np.array([a for _, a in changed], dtype=actions.dtype)
        if actions.ndim == 1:
            actions[rows] = executed
        else:
            actions[rows, 0] = executed
        if on_policy:
            log_probs = self.locals["log_probs"]
            obs = self.locals["obs_tensor"]
            with th.no_grad():
                index = th.as_tensor(rows, device=log_probs.device)
                table = _log_probabilities(self.model.policy, obs[index])
                chosen = th.as_tensor(executed, device=table.device).long().unsqueeze(1)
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

    @property
    def mixed(self) -> bool:
        """Whether the episode followed a mixture of the agent's policy and π_A (0 < λ < 1)."""
        return 0.0 < self.mixing_weight < 1.0

    def expected(self, cmdp: TabularCMDP) -> tuple[float, float]:
        """The exact (expected cost, expected return) on ``cmdp`` of the episode's policy: for
        a mixed plan the mixture of π and π_A, else of the executed ``policy``."""
        return evaluate_mixture(cmdp, mixture_components(self.policy, self.mixing_weight,
                                                         self.proposal, self.fallback))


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
        self.shield = _find_safe_wrapper(env)
        self.provider = provider
        self.per_step = per_step
        self.on_reset = on_reset
        self.horizon = (self.shield.horizon if self.shield is not None
                        else episode_horizon(env, None))
        self.n_states = int(_all_observations(env.observation_space).shape[0])
        self.n_actions = int(env.action_space.n)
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


def _find_safe_wrapper(env: gym.Env) -> SafeWrapper | None:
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
            "in the learner's process (use DummyVecEnv)"
        )
    return list(envs)


def _chain(env: gym.Env) -> list[gym.Env]:
    found = [env]
    while isinstance(found[-1], gym.Wrapper):
        found.append(found[-1].env)
    return found


def attach(model: BaseAlgorithm,
           wrapper: SafeWrapper | Sequence[SafeWrapper] | None = None, *,
           lagrangian: bool = False,
           **pid: Any) -> ExecutedActionCallback | LagrangianCallbacks:
    """Give the shield(s) of ``model``'s env an :class:`SB3PolicyProvider`; return the callback.

    With ``wrapper=None`` every :class:`SafeWrapper` and :class:`EpisodePolicyRecorder` found
    in the model's ``DummyVecEnv`` gets the provider. Pass the returned
    :class:`ExecutedActionCallback` to ``model.learn`` (alone or in a list with others).

    ``lagrangian=True`` is the one-line switch to cost-aware training: the model learns from
    reward − λ·cost with λ adapted by a PID Lagrangian, and the returned
    :class:`~safe_shield.integrations.lagrangian.LagrangianCallbacks` (a ``CallbackList``)
    runs the executed-action callback, then the Lagrangian one. ``pid`` are the
    :class:`~safe_shield.integrations.lagrangian.LagrangianCallback` options (``kp``, ``ki``,
    ``kd``, ``cost_bound``, ...; an unshielded env needs ``cost_bound``)::

        model.learn(10_000, callback=attach(model, lagrangian=True))
    """
    if lagrangian:
        from .lagrangian import attach_lagrangian  # it imports this module

        return attach_lagrangian(model, wrapper, **pid)
    if pid:
        raise TypeError(f"attach() got the Lagrangian options {sorted(pid)} without "
                        "lagrangian=True")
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


@dataclass
class Shielded:
    """An SB3 model on a shielded env: ``model``, ``wrapper`` and the ``callback`` to learn with.

    ``recorder`` is set when :func:`shield_sb3` was asked to record executed policies.
    """

    model: BaseAlgorithm
    wrapper: SafeWrapper
    callback: ExecutedActionCallback
    recorder: EpisodePolicyRecorder | None = None

    def learn(self, total_timesteps: int, callback: BaseCallback | list | None = None,
              **kwargs: Any) -> BaseAlgorithm:
        """``model.learn`` with the executed-action callback (plus ``callback`` if given)."""
        extra = [] if callback is None else list(callback) if isinstance(callback, list) \
            else [callback]
        return self.model.learn(total_timesteps, callback=CallbackList([self.callback, *extra]),
                                **kwargs)


def shield_sb3(algorithm: type[BaseAlgorithm] | Callable[..., BaseAlgorithm], env: gym.Env,
               abstract_model: AbstractSafetyModel, *, policy: str = "MlpPolicy",
               wrapper_kwargs: dict[str, Any] | None = None, record: bool = False,
               **algorithm_kwargs: Any) -> Shielded:
    """Wrap ``env`` in a SafeWrapper, build ``algorithm(policy, shielded_env, ...)``, attach.

    ``wrapper_kwargs`` go to :class:`SafeWrapper`, ``algorithm_kwargs`` to the algorithm;
    ``record=True`` puts an :class:`EpisodePolicyRecorder` around the wrapper. The shield's
    own ``seed`` defaults to the algorithm's (``reset(seed=)`` never reseeds a shield, so
    this is what makes a seeded run reproducible). Example::

        run = shield_sb3(PPO, gym.make("AlwaysSafe/Factored-v0"), abstract_model, seed=0)
        run.learn(2_000)
        print(run.wrapper.statistics)
    """
    wrapper_kwargs = dict(wrapper_kwargs or {})
    wrapper_kwargs.setdefault("seed", algorithm_kwargs.get("seed"))
    wrapper = SafeWrapper(env, abstract_model, **wrapper_kwargs)
    recorder = EpisodePolicyRecorder(wrapper) if record else None
    model = algorithm(policy, recorder if record else wrapper, **algorithm_kwargs)
    return Shielded(model, wrapper, attach(model, wrapper), recorder)
