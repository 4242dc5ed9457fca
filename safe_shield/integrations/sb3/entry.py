"""The entry points of Stable-Baselines3 under the shield: :func:`attach`, :func:`shield_sb3`.

The recipe (three lines)::

    env = SafeWrapper(gym.make("AlwaysSafe/Factored-v0"), abstract_model)
    model = PPO("MlpPolicy", env, seed=0)
    model.learn(10_000, callback=attach(model))

:func:`attach` gives every :class:`~safe_shield.SafeWrapper` (and every
:class:`~safe_shield.integrations.sb3.recorder.EpisodePolicyRecorder`) inside the model's
environment an :class:`~safe_shield.integrations.sb3.tables.SB3PolicyProvider` for the model,
and returns the :class:`~safe_shield.integrations.sb3.recorder.ExecutedActionCallback` that
makes the model learn from the action the shield *executed* rather than the one its policy
proposed. ``attach(model, lagrangian=True)`` (:func:`attach_lagrangian`) also makes the model
optimise reward − λ·cost with a PID-adapted λ (:mod:`safe_shield.integrations.sb3.lagrangian`),
so that its own policy earns the shield's certificate instead of being replaced by π_A.
:func:`shield_sb3` does the three steps at once; :func:`shield_vec_env` builds N shielded
copies of an env that share one :class:`~safe_shield.shield.sharing.SharedStatistics`.

Limitations: the model must see the SafeWrapper's observations unchanged (no observation
wrappers or ``VecNormalize(norm_obs=True)`` between them), and the SafeWrapper must live in the
learner's process (``DummyVecEnv``, which SB3 builds when given a plain env), because the
provider evaluates the model's network in ``step``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from ...abstraction import AbstractSafetyModel
from ...shield.sharing import SharedStatistics
from ...shield.wrapper import SafeWrapper
from .lagrangian import LagrangianCallback
from .recorder import EpisodePolicyRecorder, ExecutedActionCallback, connect

__all__ = ["LagrangianCallbacks", "Shielded", "attach", "attach_lagrangian", "shield_sb3",
           "shield_vec_env"]


class LagrangianCallbacks(CallbackList):
    """``CallbackList([executed, lagrangian])`` with both callbacks as attributes.

    ``executed`` is None when the model's env has neither a SafeWrapper nor an
    :class:`EpisodePolicyRecorder`.
    """

    def __init__(self, executed: ExecutedActionCallback | None,
                 lagrangian: LagrangianCallback) -> None:
        super().__init__([c for c in (executed, lagrangian) if c is not None])
        self.executed = executed
        self.lagrangian = lagrangian


def attach_lagrangian(model: BaseAlgorithm,
                      wrapper: SafeWrapper | Sequence[SafeWrapper] | None = None,
                      **options: Any) -> LagrangianCallbacks:
    """The one-line switch: :func:`attach` plus the Lagrangian.

    ``options`` go to :class:`LagrangianCallback`. When the model's env holds a SafeWrapper
    (or an EpisodePolicyRecorder), or ``wrapper`` is given, ``attach(model, wrapper)`` gives
    the shield its provider and the returned list runs the
    :class:`ExecutedActionCallback` first, then the
    :class:`LagrangianCallback`. The two rewrite different locals (``actions``/``log_probs``
    or ``buffer_actions`` versus ``rewards``) and the penalty reads only ``infos[i]["cost"]``,
    the executed action's cost, so either order gives the same stored transition; the
    executed-action callback goes first because it validates the step (the proposal the
    shield saw is the model's) before anything is rewritten. Without a shield only the
    Lagrangian callback is returned (it then needs ``cost_bound``)::

        model.learn(10_000, callback=attach_lagrangian(model))
    """
    lagrangian = LagrangianCallback(**options)
    venv = model.get_env()
    if venv is None:
        raise ValueError("the model has no environment")
    shielded = any(venv.env_is_wrapped(SafeWrapper)) or \
        any(venv.env_is_wrapped(EpisodePolicyRecorder))
    executed = connect(model, wrapper) if shielded or wrapper is not None else None
    return LagrangianCallbacks(executed, lagrangian)


def attach(model: BaseAlgorithm,
           wrapper: SafeWrapper | Sequence[SafeWrapper] | None = None, *,
           lagrangian: bool = False,
           **pid: Any) -> ExecutedActionCallback | LagrangianCallbacks:
    """Give the shield(s) of ``model``'s env an SB3 policy provider; return the callback.

    With ``wrapper=None`` every :class:`SafeWrapper` and :class:`EpisodePolicyRecorder` found
    in the model's ``DummyVecEnv`` gets the provider. Pass the returned
    :class:`ExecutedActionCallback` to ``model.learn`` (alone or in a list with others).

    ``lagrangian=True`` is the one-line switch to cost-aware training: the model learns from
    reward − λ·cost with λ adapted by a PID Lagrangian, and the returned
    :class:`LagrangianCallbacks` (a ``CallbackList``) runs the executed-action callback,
    then the Lagrangian one. ``pid`` are the :class:`LagrangianCallback` options (``kp``,
    ``ki``, ``kd``, ``cost_bound``, ...; an unshielded env needs ``cost_bound``)::

        model.learn(10_000, callback=attach(model, lagrangian=True))
    """
    if lagrangian:
        return attach_lagrangian(model, wrapper, **pid)
    if pid:
        raise TypeError(f"attach() got the Lagrangian options {sorted(pid)} without "
                        "lagrangian=True")
    return connect(model, wrapper)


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

    ``wrapper_kwargs`` go to :class:`SafeWrapper` (``masking`` defaults to True here: the
    model acts every step within certified action sets and learns inside the shield,
    docs/design.md §6.9), ``algorithm_kwargs`` to the algorithm; ``record=True`` puts an
    :class:`EpisodePolicyRecorder` around the wrapper. The shield's own ``seed`` defaults to
    the algorithm's (``reset(seed=)`` never reseeds a shield, so
    this is what makes a seeded run reproducible). Example::

        run = shield_sb3(PPO, gym.make("AlwaysSafe/Factored-v0"), abstract_model, seed=0)
        run.learn(2_000)
        print(run.wrapper.statistics)
    """
    wrapper_kwargs = dict(wrapper_kwargs or {})
    wrapper_kwargs.setdefault("seed", algorithm_kwargs.get("seed"))
    wrapper_kwargs.setdefault("masking", True)
    wrapper = SafeWrapper(env, abstract_model, **wrapper_kwargs)
    recorder = EpisodePolicyRecorder(wrapper) if record else None
    model = algorithm(policy, recorder if record else wrapper, **algorithm_kwargs)
    return Shielded(model, wrapper, cast(ExecutedActionCallback, attach(model, wrapper)), recorder)


def shield_vec_env(env_id: str | Callable[..., gym.Env], model: AbstractSafetyModel,
                   n_envs: int, *, seed: int | None = None,
                   share: SharedStatistics | None = None,
                   env_kwargs: dict[str, Any] | None = None,
                   **wrapper_kwargs: Any) -> DummyVecEnv:
    """``n_envs`` copies of ``env_id``, each in a :class:`SafeWrapper` around ``model``, all
    sharing one :class:`SharedStatistics` (``share``, or a new one), in a ``DummyVecEnv``
    (``make_vec_env``; a SubprocVecEnv cannot hold them, docs/design.md §6.8).

    ``seed`` seeds the envs (``seed + i``) and, unless ``wrapper_kwargs`` give one, the shields'
    own streams (one seed, each copy's stream spawned apart); ``wrapper_kwargs`` go to every
    SafeWrapper (``masking`` defaults to True, as in :func:`shield_sb3`). The store is
    ``venv.envs[0].shared_statistics``. Example::

        venv = shield_vec_env("AlwaysSafe/Factored-v0", abstract_model, 4, seed=0)
        model = PPO("MlpPolicy", venv, seed=0)
        model.learn(10_000, callback=attach(model))
    """
    wrapper_kwargs.setdefault("seed", seed)
    wrapper_kwargs.setdefault("masking", True)
    share = SharedStatistics() if share is None else share
    # make_vec_env asks for rgb_array rendering unless told otherwise, which gymnasium's
    # toy-text envs draw with pygame (not a dependency); the shield renders nothing itself.
    if isinstance(env_id, str):
        env_kwargs = {"render_mode": None, **(env_kwargs or {})}
    return cast(DummyVecEnv, make_vec_env(  # a DummyVecEnv: vec_env_cls
        env_id, n_envs, seed=seed, env_kwargs=env_kwargs, vec_env_cls=DummyVecEnv,
        wrapper_class=SafeWrapper,  # type: ignore[arg-type]  # SB3 passes wrapper_kwargs too
        wrapper_kwargs={"model": model, "share": share, **wrapper_kwargs}))
