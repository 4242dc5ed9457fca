"""An SB3 model's policy as the shield reads it: the table of action probabilities.

:class:`SB3PolicyProvider` is the :class:`~safe_shield.PolicyProvider` of a PPO, A2C or DQN
model (docs/design.md §6). What the shield needs from SB3, and where it comes from in SB3 2.x:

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
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.distributions import CategoricalDistribution
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import ActorCriticPolicy, BaseModel

from ...shield.provider import Certifier, PolicyProvider

__all__ = ["SB3PolicyProvider", "all_observations", "log_probabilities"]


def all_observations(space: spaces.Space) -> np.ndarray:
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


def log_probabilities(policy: Any, obs) -> th.Tensor:  # also MaskablePPO's (not an ActorCritic)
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
    """The :class:`~safe_shield.PolicyProvider` of an SB3 PPO, A2C or DQN model (or
    sb3-contrib's MaskablePPO: its table is the unmasked policy, the one it proposes from
    when a shield's masks allow every action).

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
            # SB3's actor-critic policies, and sb3-contrib's maskable one (MaskablePPO), which
            # states its distribution through get_distribution too.
            if not (isinstance(model.policy, ActorCriticPolicy)
                    or callable(getattr(model.policy, "get_distribution", None))):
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
        self.observations = all_observations(space)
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
                probs = log_probabilities(self.model.policy, obs).exp().cpu().numpy()
                if self.deterministic:  # Categorical.mode() is the argmax of the probs
                    return np.eye(self.n_actions)[probs.argmax(axis=1)]
                return _normalised(probs)
            greedy = cast(DQN, self.model).policy.q_net(obs).argmax(dim=1).cpu().numpy()
        onehot = np.eye(self.n_actions)[greedy]
        if self.deterministic:
            return onehot
        model = cast(DQN, self.model)  # kind "dqn"
        if self.training and model.num_timesteps < model.learning_starts:
            return np.full((n, self.n_actions), 1.0 / self.n_actions)
        eps = float(model.exploration_rate)
        return eps / self.n_actions + (1.0 - eps) * onehot
