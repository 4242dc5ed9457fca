"""Cost-aware Stable-Baselines3 training: reward − λ·cost with a PID-adapted multiplier λ.

PPO, A2C and DQN ignore ``info["cost"]``. Under the shield that means their own policy is
rarely certified, and the shield runs π_A in nearly every episode. :class:`LagrangianCallback`
makes any of them optimise the Lagrangian of the episode constraint E[Σ_t c_t] <= ĉ
(``docs/design.md`` §1) without touching the algorithm or its hyper-parameters:

    L(π, λ) = E[Σ_t r_t] − λ·(E[Σ_t c_t] − ĉ),

so each step's reward becomes r_t − λ·c_t. The penalty is per step and the constraint is on
the episode sum; summed over an episode the penalties are exactly λ·Σ_t c_t, the multiplier
term of the episode constraint, so the two scales agree (the constant λĉ does not change the
maximiser). λ is in reward units per unit of cost.

Where the rewrite happens. In SB3 2.x ``collect_rollouts`` calls ``callback.on_step()`` after
``env.step`` and before the transition is stored (``rollout_buffer.add(..., rewards, ...)``
on-policy, ``_store_transition(replay_buffer, ..., rewards, ...)`` off-policy), with the step's
``rewards`` array among the locals; the callback subtracts λ·``infos[i]["cost"]`` from it in
place. The cost is the one the env (or the SafeWrapper, for the action it *executed*) reports,
so the penalty always belongs to the executed action. On-policy, SB3 adds γ·V(s_T) to a
truncated episode's last reward after ``on_step``; that bootstrap is untouched. The episode
returns SB3 logs (``ep_rew_mean``, from ``Monitor``) stay the true rewards.

When λ adapts (``update``): PPO and A2C change their policy once per rollout of ``n_steps``
steps, so λ moves once per rollout, at its start (``on_rollout_start``, after the previous
policy update): every reward of a rollout is penalised with the same λ, and one policy is
judged once. DQN changes its policy every ``train_freq`` steps, so λ moves at every finished
episode. The signal:

- under a shield (``signal="plan"``, the default when the sub-env has a SafeWrapper): the
  shield's own certificate of the agent's *current* policy,
  ``wrapper.certify(provider.episode_policy()).worst_case_cost`` = W, the very test that
  decides whether the agent's policy is executed in the next episode (certifying it again
  here costs one robust recursion and one network pass over all observations). One
  exception: when the shield would *mix* that policy (W > ĉ, ``mixing=True`` and a π_A of
  exact cost c_A < ĉ; ``docs/design.md`` §6.3), the planned episode's worst case is
  w·W + (1 − w)·c_A = ĉ, and the signal is that, against the target ĉ: a plan the shield
  runs as it is neither raises nor lowers λ. ``signal="certificate"`` uses W always.
- without a shield (``signal="cost"``) the realised cost Σ_t c_t: of the episode (per
  episode) or the mean over the episodes finished in the last rollout (per rollout), as in
  the usual Lagrangian baselines (OmniSafe, Safety-Gymnasium).

The target is ``target_factor``·ĉ (default 0.9ĉ: the certificate then has margin, and the
λ oscillation of a Lagrangian method does not cross ĉ so often). The error is measured in
units of ĉ and clipped, e_k = clip((signal_k − target)/ĉ, −1, 1) (``normalise``,
``error_clip``): a policy far above the target (Factored: W up to 9ĉ) then winds the
integral up no faster than one far below it unwinds it, and the gains do not depend on the
scale of the cost. The update is the PID Lagrangian of Stooke, Achiam & Abbeel ("Responsive
Safety in Reinforcement Learning by PID Lagrangian Methods", ICML 2020, Algorithm 2)::

    ē_k = (1 − α)·ē_{k−1} + α·e_k                smoothed error (α = ``smoothing``; ē_1 = e_1)
    I_k = clip(I_{k−1} + K_i·e_k, 0, λ_max)      integral (anti-windup at λ_max)
    λ_k = clip(K_p·ē_k + I_k + K_d·max(0, ē_k − ē_{k−1}), 0, λ_max)

Plain dual (sub-gradient) ascent on λ is the special case K_p = K_d = 0. The gains are per
update. Defaults: K_p = 1, K_i = 0.05, K_d = 0, λ_max = 100, α = 1 (no smoothing) per
rollout, where the signal is one policy's certificate or a rollout's mean cost, and α = 0.2
per episode, where it is a single noisy episode's.

Off-policy, each replay-buffer slot's unpenalised reward and cost are kept beside the buffer,
and before every training phase (``on_rollout_end``, right before SB3's gradient steps) the
buffer's rewards are rewritten to r − λ·c with the current λ (``repenalise``; one vector
operation over the buffer, only when λ changed): a sampled batch is always penalised with
the λ in force, not with the λ of the step it was stored at.

With ``fixed_lambda`` λ never changes (for tests and ablations); the signal is still recorded.

What it achieves under the shield on Factored and CliffWalking, and why (the measurements and
the limits they show): ``benchmarks/lagrangian.py``, which reproduces them.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import astuple, dataclass, fields
from typing import Any, cast

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize

from ..._io import atomic_open
from ...shield.wrapper import SafeWrapper
from .recorder import find_safe_wrapper

__all__ = ["SIGNALS", "UPDATES", "LagrangianCallback", "LambdaUpdate"]

#: What λ reacts to: ``"auto"`` (``"plan"`` on shielded sub-envs, the realised cost on the
#: others), ``"plan"`` (the worst case of the plan the shield makes for the agent's current
#: policy: its certificate W, except that a mixed plan counts as on target), ``"certificate"``
#: (W always; both need every sub-env shielded) or ``"cost"`` (the realised episode cost).
SIGNALS = ("auto", "plan", "certificate", "cost")
#: When λ moves: ``"auto"`` (once per rollout for PPO/A2C, once per finished episode for
#: DQN), ``"rollout"`` or ``"episode"``.
UPDATES = ("auto", "rollout", "episode")


@dataclass(frozen=True)
class LambdaUpdate:
    """One update of λ by :class:`LagrangianCallback` (or, with ``fixed_lambda``, one
    reading of the signal).

    ``episode`` is the number of episodes finished before it (per episode: the index of the
    episode that just ended), ``env`` the sub-env (−1: the mean over several sub-envs, per
    rollout), ``timestep`` the model's ``num_timesteps``, ``kind`` the signal (``"plan"``,
    ``"certificate"`` or ``"cost"``), ``signal`` its value, ``target`` what it was compared
    with (NaN when no ĉ is known and λ is fixed), ``lam`` the multiplier after the update.
    """

    episode: int
    env: int
    timestep: int
    kind: str
    signal: float
    target: float
    lam: float


def _check_gain(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"`{name}` must be a finite number >= 0, got {value!r}")
    return value


class LagrangianCallback(BaseCallback):
    """Train an SB3 algorithm on reward − λ·cost, adapting λ by a PID Lagrangian (see module).

    Args:
        cost_bound: ĉ of the episode constraint. None: the shield's ``model.cost_bound`` on
            shielded sub-envs; required for unshielded sub-envs unless ``fixed_lambda`` is set.
        kp, ki, kd: proportional, integral (per update) and derivative gains, >= 0.
        smoothing: α in (0, 1] of the exponential average of the error used by the P and D
            terms (1: no smoothing); None: 1 per rollout, 0.2 per episode.
        target_factor: aim the signal at target_factor·ĉ (> 0). Above 1 the agent's own
            policy is never certified without mixing; with ``signal="certificate"`` and a
            mixing shield it aims W just above ĉ (module docstring).
        lam_init: λ (and the integral) before the first update, in [0, lam_max].
        lam_max: upper clip of λ and of the integral (> 0; ``math.inf`` for none).
        fixed_lambda: a constant λ >= 0; no adaptation.
        signal: one of :data:`SIGNALS`.
        normalise: divide the error by ĉ (when ĉ > 0), so that the gains do not depend on
            the scale of the cost.
        error_clip: clip the (normalised) error to [−error_clip, error_clip] (> 0;
            ``math.inf`` for none); see the module docstring for why.
        update: one of :data:`UPDATES`.
        repenalise: off-policy, rewrite the replay buffer's rewards to r − λ·c with the
            current λ before every training phase, rather than keep the λ of their step.

    Attributes:
        lam: the current multiplier.
        history: one :class:`LambdaUpdate` per update (all sub-envs, in order).
    """

    _LOCALS = ("rewards", "infos", "dones")

    def __init__(self, cost_bound: float | None = None, *, kp: float = 1.0, ki: float = 0.05,
                 kd: float = 0.0, smoothing: float | None = None, target_factor: float = 0.9,
                 lam_init: float = 0.0, lam_max: float = 100.0,
                 fixed_lambda: float | None = None, signal: str = "auto",
                 normalise: bool = True, error_clip: float = 1.0, update: str = "auto",
                 repenalise: bool = True, verbose: int = 0) -> None:
        super().__init__(verbose)
        if cost_bound is not None:
            cost_bound = float(cost_bound)
            if not math.isfinite(cost_bound) or cost_bound < 0.0:
                raise ValueError(f"`cost_bound` must be a finite number >= 0, got {cost_bound!r}")
        self.cost_bound = cost_bound
        self.kp, self.ki, self.kd = _check_gain("kp", kp), _check_gain("ki", ki), \
            _check_gain("kd", kd)
        if smoothing is not None:
            smoothing = float(smoothing)
            if not 0.0 < smoothing <= 1.0:
                raise ValueError(f"`smoothing` must be in (0, 1], got {smoothing!r}")
        self._smoothing = smoothing
        target_factor = float(target_factor)
        if not (math.isfinite(target_factor) and target_factor > 0.0):
            raise ValueError(f"`target_factor` must be a finite number > 0, got "
                             f"{target_factor!r}")
        self.target_factor = target_factor
        lam_max = float(lam_max)
        if math.isnan(lam_max) or lam_max <= 0.0:
            raise ValueError(f"`lam_max` must be > 0 (math.inf for no cap), got {lam_max!r}")
        self.lam_max = lam_max
        lam_init = float(lam_init)
        if not 0.0 <= lam_init <= lam_max:
            raise ValueError(f"`lam_init` must be in [0, lam_max = {lam_max!r}], got {lam_init!r}")
        if fixed_lambda is not None:
            fixed_lambda = float(fixed_lambda)
            if not math.isfinite(fixed_lambda) or fixed_lambda < 0.0:
                raise ValueError(
                    f"`fixed_lambda` must be a finite number >= 0, got {fixed_lambda!r}")
        self.fixed_lambda = fixed_lambda
        if signal not in SIGNALS:
            raise ValueError(f"unknown signal {signal!r}; choose from {SIGNALS}")
        self.signal = signal
        self.normalise = bool(normalise)
        error_clip = float(error_clip)
        if math.isnan(error_clip) or error_clip <= 0.0:
            raise ValueError(f"`error_clip` must be > 0 (math.inf for none), got {error_clip!r}")
        self.error_clip = error_clip
        if update not in UPDATES:
            raise ValueError(f"unknown update {update!r}; choose from {UPDATES}")
        self.update = update
        self.repenalise = bool(repenalise)
        self.lam = lam_init if fixed_lambda is None else fixed_lambda
        self.history: list[LambdaUpdate] = []
        self._integral = lam_init
        self._smoothed: float | None = None
        self._shields: list[SafeWrapper | None] = []
        self._bounds: list[float | None] = []
        self._episode_cost = np.zeros(0)
        self._episodes = 0
        # Per rollout: the realised costs of the episodes each sub-env finished since the
        # last update (the unshielded signal).
        self._finished: list[list[float]] = []
        # Off-policy: the unpenalised reward and the cost of every replay-buffer slot.
        self._raw: np.ndarray | None = None
        self._slot_costs: np.ndarray | None = None
        self._buffer_lam = math.nan

    # -- set-up ---------------------------------------------------------------------------

    @property
    def smoothing(self) -> float:
        """α of the error's average: as given, else 1 (none) per rollout, where the signal is
        one policy's certificate or a rollout's mean cost, and 0.2 per episode, where it is
        one noisy episode's."""
        if self._smoothing is not None:
            return self._smoothing
        return 1.0 if self.per_rollout else 0.2

    @property
    def per_rollout(self) -> bool:
        """Whether λ moves once per rollout (else once per finished episode); ``"auto"``
        is per rollout once the callback knows an on-policy model."""
        if self.update == "auto":
            return isinstance(getattr(self, "model", None), OnPolicyAlgorithm)
        return self.update == "rollout"

    def _on_training_start(self) -> None:
        venv = self.model.get_env()
        if venv is None:
            raise ValueError("the model has no environment")
        self._check_reward_path(venv)
        self._shields = _shields_of(venv)
        n = venv.num_envs
        # learn() resets the env when it starts from timestep 0: no episode is in progress.
        if self._episode_cost.shape != (n,) or len(self._finished) != n \
                or self.model.num_timesteps == 0:
            self._episode_cost = np.zeros(n)
            self._finished = [[] for _ in range(n)]
        self._bounds = []
        for i, shield in enumerate(self._shields):
            kind = self._kind(shield)
            if kind in ("plan", "certificate") and shield is None:
                raise ValueError(
                    f"signal={kind!r} but sub-env {i} has no SafeWrapper the callback can "
                    "reach (DummyVecEnv only)"
                )
            bound = self.cost_bound
            if shield is not None:
                slack = shield.model.cost_slack
                if bound is not None and abs(shield.model.cost_bound - bound) > slack:
                    raise ValueError(
                        f"cost_bound={bound!r} differs from sub-env {i}'s shield bound "
                        f"{shield.model.cost_bound!r}; pass cost_bound=None to use the shield's"
                    )
                bound = float(shield.model.cost_bound)
            if bound is None and self.fixed_lambda is None:
                raise ValueError(
                    f"sub-env {i} has no shield, so λ adapts from its realised cost, but no "
                    "cost_bound was given"
                )
            self._bounds.append(bound)
        self._set_up_replay()

    def _set_up_replay(self) -> None:
        """Off-policy with ``repenalise``: the slots' raw rewards and costs, kept beside the
        replay buffer (slots stored before this callback saw them keep their rewards)."""
        if not (self.repenalise and isinstance(self.model, OffPolicyAlgorithm)):
            return
        buffer = self.model.replay_buffer
        if type(buffer) is not ReplayBuffer:
            raise ValueError(
                f"repenalise=True rewrites a plain ReplayBuffer's rewards; the model has a "
                f"{type(buffer).__name__} (pass repenalise=False)")
        if self._raw is None or self._raw.shape != buffer.rewards.shape:
            self._raw = buffer.rewards.astype(np.float64)
            self._slot_costs = np.zeros(buffer.rewards.shape)
            self._buffer_lam = math.nan

    def _check_reward_path(self, venv: VecEnv) -> None:
        """Refuse set-ups where the rewritten ``rewards`` would not be what SB3 stores."""
        layer = venv
        while isinstance(layer, VecEnvWrapper):
            if isinstance(layer, VecNormalize):
                if isinstance(self.model, OffPolicyAlgorithm):
                    raise ValueError(
                        "VecNormalize around an off-policy model: SB3 stores its original "
                        "rewards, so the cost penalty would be lost"
                    )
                if layer.norm_reward:
                    raise ValueError(
                        "VecNormalize(norm_reward=True) rescales the rewards the penalty is "
                        "subtracted from; use norm_reward=False"
                    )
            layer = layer.venv

    def _kind(self, shield: SafeWrapper | None) -> str:
        if self.signal == "auto":
            return "cost" if shield is None else "plan"
        return self.signal

    # -- the step -------------------------------------------------------------------------

    def _on_rollout_start(self) -> None:
        if self.per_rollout:
            self._rollout_update()

    def _on_step(self) -> bool:
        missing = [name for name in self._LOCALS if name not in self.locals]
        if missing:
            raise RuntimeError(
                f"SB3's collect_rollouts exposes no {missing}; this Stable-Baselines3 version "
                "is not supported by LagrangianCallback"
            )
        rewards = self.locals["rewards"]
        infos = self.locals["infos"]
        try:
            costs = np.array([float(info["cost"]) for info in infos])
        except KeyError:
            bad = next(i for i, info in enumerate(infos) if "cost" not in info)
            raise ValueError(
                f"sub-env {bad} reports no info['cost'] at this step; the Lagrangian needs "
                "the cost of every step (the SafeWrapper and the AlwaysSafe envs report it)"
            ) from None
        if self._raw is not None:
            # _store_transition writes this step into slot `pos` right after on_step.
            pos = cast(Any, self.model).replay_buffer.pos  # _raw: an off-policy model's buffer
            self._raw[pos] = rewards
            cast(np.ndarray, self._slot_costs)[pos] = costs  # set with _raw
        # In place: SB3 stores this very array after on_step. The λ of this step is the one
        # in force when it was taken; episodes that end here update λ for the next steps.
        rewards -= (self.lam * costs).astype(rewards.dtype, copy=False)
        self._episode_cost += costs
        for i in np.flatnonzero(np.asarray(self.locals["dones"])):
            self._end_episode(int(i), infos[int(i)])
        return True

    def _on_rollout_end(self) -> None:
        self.logger.record("shield/lambda", float(self.lam))
        # Before the gradient steps: every stored reward with the λ in force now.
        if self._raw is None or self.lam == self._buffer_lam:
            return
        buffer: ReplayBuffer = cast(Any, self.model).replay_buffer  # _raw: off-policy
        n = buffer.buffer_size if buffer.full else buffer.pos
        slot_costs = cast(np.ndarray, self._slot_costs)  # set with _raw
        buffer.rewards[:n] = (self._raw[:n] - self.lam * slot_costs[:n]).astype(
            buffer.rewards.dtype)
        self._buffer_lam = self.lam

    def _end_episode(self, i: int, info: dict[str, Any]) -> None:
        shield = self._shields[i] if i < len(self._shields) else None
        if shield is None and "shield" in info and self.signal != "cost":
            raise RuntimeError(
                f"sub-env {i} is shielded but its SafeWrapper is out of reach (it must run in "
                "the learner's process: DummyVecEnv)"
            )
        realised = float(self._episode_cost[i])
        self._episode_cost[i] = 0.0
        self._episodes += 1
        if self.per_rollout:
            if i < len(self._finished):
                self._finished[i].append(realised)
            return
        kind = self._kind(shield)
        bound = self._bounds[i] if i < len(self._bounds) else self.cost_bound
        target = math.nan if bound is None else self.target_factor * float(bound)
        value = realised
        if kind != "cost":
            # kind "plan" or "certificate": the sub-env has a SafeWrapper (checked at set-up)
            value, target = self._judged(i, cast(SafeWrapper, shield), kind, target)
        if self.fixed_lambda is None:
            self._update(self._error(value, target, bound))
        self.history.append(LambdaUpdate(self._episodes - 1, i, int(self.num_timesteps), kind,
                                         value, target, self.lam))

    def _rollout_update(self) -> None:
        """One update from the certificate of the policy this rollout runs (shielded) or the
        mean realised cost of the episodes finished since the last update (unshielded)."""
        signals, targets, errors, kinds = [], [], [], set()
        for i, shield in enumerate(self._shields):
            kind = self._kind(shield)
            bound = self._bounds[i]
            target = math.nan if bound is None else self.target_factor * float(bound)
            if kind != "cost":
                # kind "plan" or "certificate": the sub-env has a SafeWrapper (checked at set-up)
                value, target = self._judged(i, cast(SafeWrapper, shield), kind, target)
            elif self._finished[i]:
                value = float(np.mean(self._finished[i]))
            else:
                continue
            self._finished[i] = []
            signals.append(value)
            targets.append(target)
            errors.append(self._error(value, target, bound))
            kinds.add(kind)
        if not errors:
            return
        if self.fixed_lambda is None:
            self._update(float(np.mean(errors)))
        env = 0 if len(self._shields) == 1 else -1
        self.history.append(LambdaUpdate(self._episodes, env, int(self.num_timesteps),
                                         "/".join(sorted(kinds)), float(np.mean(signals)),
                                         float(np.mean(targets)), self.lam))

    def _error(self, value: float, target: float, bound: float | None) -> float:
        """signal − target, divided by ĉ when ``normalise`` (and ĉ > 0), clipped."""
        error = value - target
        if self.normalise and bound is not None and bound > 0.0:
            error /= float(bound)
        return min(max(error, -self.error_clip), self.error_clip)

    def _judged(self, i: int, shield: SafeWrapper, kind: str,
                target: float) -> tuple[float, float]:
        """(signal, target) of the shield's verdict on the current policy (kind "plan" or
        "certificate"): W against ``target``, or for a plan the shield would mix (W > ĉ, a
        mixing shield whose π_A costs c_A < ĉ) the mixture's planned worst case
        w·W + (1 − w)·c_A = ĉ against ĉ itself."""
        worst = self._certificate(i, shield)
        bound = float(shield.model.cost_bound)
        if kind == "plan" and shield.mixing and worst > bound + shield.model.cost_slack:
            fallback_cost = float(shield.fallback_cost)
            if fallback_cost < bound:
                # w = (ĉ − c_A)/(W − c_A) makes w·W + (1 − w)·c_A = ĉ; exactly ĉ here, so
                # rounding cannot move λ.
                return bound, bound
        return worst, target

    @staticmethod
    def _certificate(i: int, shield: SafeWrapper) -> float:
        provider = shield.provider
        if provider is None:
            raise RuntimeError(
                f"sub-env {i}'s SafeWrapper has no provider to certify; use "
                "attach_lagrangian(model) (or sb3.attach(model)) before learn()"
            )
        policy = provider.episode_policy(shield.certify)
        if policy is None:
            raise RuntimeError(f"sub-env {i}'s provider offers no policy to certify")
        return float(shield.certify(policy).worst_case_cost)

    def _update(self, error: float) -> None:
        """One PID step (Stooke, Achiam & Abbeel 2020, Algorithm 2) with error ``error``."""
        previous = self._smoothed
        smoothed = error if previous is None else \
            (1.0 - self.smoothing) * previous + self.smoothing * error
        derivative = 0.0 if previous is None else max(0.0, smoothed - previous)
        self._integral = min(max(self._integral + self.ki * error, 0.0), self.lam_max)
        self._smoothed = smoothed
        lam = self.kp * smoothed + self._integral + self.kd * derivative
        self.lam = min(max(lam, 0.0), self.lam_max)

    # -- read-out and persistence ---------------------------------------------------------

    def history_arrays(self) -> dict[str, np.ndarray]:
        """The history as columns (one array per :class:`LambdaUpdate` field)."""
        names = [f.name for f in fields(LambdaUpdate)]
        rows = [astuple(u) for u in self.history]
        return {name: np.array([r[k] for r in rows]) for k, name in enumerate(names)}

    def write_csv(self, path: str | os.PathLike) -> None:
        """Write the history as CSV (header: the :class:`LambdaUpdate` fields), atomically."""
        with atomic_open(path, "w") as handle:
            writer = csv.writer(handle)
            writer.writerow([f.name for f in fields(LambdaUpdate)])
            writer.writerows(astuple(u) for u in self.history)

    def state_dict(self) -> dict[str, Any]:
        """λ, the PID's memory and the history (the gains are constructor arguments)."""
        return {"lam": self.lam, "integral": self._integral, "smoothed": self._smoothed,
                "episode_cost": self._episode_cost.copy(), "episodes": self._episodes,
                "finished": [list(costs) for costs in self._finished],
                "history": [astuple(u) for u in self.history]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` saved."""
        expected = {"lam", "integral", "smoothed", "episode_cost", "episodes", "finished",
                    "history"}
        if set(state) != expected:
            raise ValueError(f"a LagrangianCallback state has keys {sorted(expected)}, got "
                             f"{sorted(state)}")
        lam = float(state["lam"])
        if not 0.0 <= lam <= self.lam_max:
            raise ValueError(f"saved lam {lam!r} is outside [0, lam_max = {self.lam_max!r}]")
        self.lam = lam if self.fixed_lambda is None else self.fixed_lambda
        self._integral = float(state["integral"])
        self._smoothed = None if state["smoothed"] is None else float(state["smoothed"])
        self._episode_cost = np.array(state["episode_cost"], dtype=np.float64)
        self._episodes = int(state["episodes"])
        self._finished = [[float(c) for c in costs] for costs in state["finished"]]
        self.history = [LambdaUpdate(*row) for row in state["history"]]


def _shields_of(venv: VecEnv) -> list[SafeWrapper | None]:
    """The SafeWrapper of each sub-env (None if it has none or lives in another process)."""
    layer = venv
    while isinstance(layer, VecEnvWrapper):
        layer = layer.venv
    envs = getattr(layer, "envs", None)
    if envs is None:
        return [None] * venv.num_envs
    return [find_safe_wrapper(env) for env in envs]
