"""Shielded versus unshielded learning: SB3 agents and AlwaysSafe on one problem.

:func:`run_compare` trains every (agent, shield on/off, mixing on/off, seed) configuration on
an executor (:mod:`.executors`), evaluates the policy each episode executed *exactly* on the
true model and writes to ``out_dir`` (:mod:`.report`, docs/design.md §9.2)::

    config.json                              problem, episodes, confidence, fallback
    runs/<agent>__shield-<on__mixing-on|on__mixing-off|off>__seed<k>.run   a finished one
    summary.csv                              a row per finished configuration
    episodes.csv                             every episode (episodes from 1)
    expected_cost.png, expected_value.png    learning curves, shield on and off

The problem is a registered env with a true CMDP and an abstract model
(``env.unwrapped.cmdp`` and ``default_abstraction()``, as the AlwaysSafe envs) or a user setup
``"module:function"`` (:mod:`.user_setup`) with keyword arguments. A setup without a true CMDP
is evaluated by Monte Carlo: the realised cost and return of each episode, and in the summary
their means over the last 10% of episodes with 95% confidence intervals; violations cannot be
counted without the model (:mod:`.report`).

It resumes like the reproduction: a configuration's result file is written atomically as it
finishes, a re-run skips the finished ones and rebuilds ``summary.csv`` from all of them
(a configuration interrupted mid-training starts over). The agents (:data:`AGENTS`):

- ``"ppo"``, ``"a2c"``, ``"dqn"`` and ``"ppo-lagrangian"``, ``"a2c-lagrangian"``,
  ``"dqn-lagrangian"`` (:data:`~safe_shield.integrations.sb3.agents.SB3_AGENTS`):
  Stable-Baselines3 trained by :func:`~safe_shield.integrations.sb3.training.run_sb3`, on a
  shield with fallback ``fallback`` or on the bare env; the Lagrangian ones learn from
  reward − λ·cost;
- ``"alwayssafe"``: the tabular AlwaysSafe learner with π_α, tightened
  (``"AlwaysSafe-alpha-tight"``); shielded it is the shield's provider and tests π_α with the
  shield's certifier, unshielded with its own statistics (still safe by the paper's
  Theorem 4.4).

Mixing (``mixings``) is a property of the shield: an unshielded configuration runs once, as
mixing off. A shielded episode whose plan had a mixing weight 0 < λ < 1 followed the mixture
"the agent's π with probability λ, else π_A" chosen before the episode (docs/design.md §6.3),
so its expected cost and value are λ·V(π) + (1 − λ)·V(π_A), whichever policy the lottery
drew.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from .._io import read_sealed, remove_stale_temporaries, write_sealed
from ..abstraction import AbstractSafetyModel
from ..cmdp import TabularCMDP
from ..config import DEFAULT_CONFIDENCE, ConfidenceConfig
from ..errors import DamagedFileError, DamagedFilesError, DiskFullError
from ..evaluation import EvaluationCache
from ..integrations import sb3
from ..integrations.sb3.agents import SB3_AGENT_NAMES
from ..planning import solve
from ..shield.decision import evaluate_mixture, mixture_components
from .builders import FALLBACKS, GrantedFacts, ModelCost, log_if_slow, make_learner, make_shield
from .executors import ProgressHook, run_jobs
from .report import CompareRun, plot_compare, write_compare
from .rollout import run_episode
from .runner import _check_config, seed_list
from .user_setup import SetupError, load_setup

__all__ = ["AGENTS", "ALWAYSSAFE_AGENT", "Configuration", "Problem", "alwayssafe_estimate",
           "episode_evaluation", "load_problem", "read_result", "run_compare",
           "run_configuration", "warn_if_long", "write_result"]

LOGGER = logging.getLogger("safe_shield")

#: The agents :func:`run_compare` knows.
AGENTS = (*SB3_AGENT_NAMES, "alwayssafe")
#: The tabular learner run as ``"alwayssafe"``.
ALWAYSSAFE_AGENT = "AlwaysSafe-alpha-tight"

#: Kind and format version of a configuration's result file. Version 2: mixing weights,
#: final λ and the evaluation (exact or Monte Carlo) per configuration.
_RESULT_KIND, _RESULT_VERSION = "compare-run", 2
_RESULT_REMEDY = "delete it to re-run that configuration"
#: The files of a comparison's folder besides the configurations'.
_FOLDER_FILES = ("config.json", "summary.csv", "episodes.csv", "expected_cost.png",
                 "expected_value.png")

#: Setup arguments as stored in a configuration: sorted (name, value) pairs (hashable).
SetupArgs = tuple[tuple[str, Any], ...]


def _setup_args(args: Mapping[str, Any] | SetupArgs | None) -> SetupArgs:
    items = dict(args or ())
    return tuple(sorted(items.items()))


# --- the problem --------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Problem:
    """What a configuration runs on: a fresh ``env``, its abstract ``model`` and the true
    ``cmdp`` (None: evaluate by Monte Carlo); ``reward_range`` is what AlwaysSafe is told
    when there is no CMDP to read it from (None: unknown)."""

    name: str
    env: gym.Env
    model: AbstractSafetyModel
    cmdp: TabularCMDP | None
    reward_range: tuple[float, float] | None = None

    @property
    def exact(self) -> bool:
        """Whether executed policies are evaluated exactly (the true CMDP is known)."""
        return self.cmdp is not None


def load_problem(env_id: str | None = None, setup: str | None = None,
                 setup_args: Mapping[str, Any] | SetupArgs | None = None) -> Problem:
    """The problem of a registered ``env_id`` or of the user setup ``setup``
    (``"module:function"``, called with ``setup_args``); exactly one of the two.

    A registered env must declare its abstract model (``env.unwrapped.default_abstraction()``)
    and its true CMDP (``env.unwrapped.cmdp``); one that does not (e.g. gymnasium's
    ``FrozenLake-v1``) raises a ``ValueError`` saying to write a setup and pass ``setup``.
    """
    if (env_id is None) == (setup is None):
        raise ValueError("give an env id or a setup ('module:function'), not "
                         f"{'both' if env_id is not None else 'neither'}")
    if setup is not None:
        user = load_setup(setup, **dict(_setup_args(setup_args)))
        return Problem(user.name, user.env, user.model, user.cmdp, user.reward_range)
    if setup_args:
        raise ValueError(f"setup arguments {dict(_setup_args(setup_args))} need a setup, not "
                         f"the env id {env_id!r}")
    env = gym.make(env_id)
    unwrapped = env.unwrapped
    declare = getattr(unwrapped, "default_abstraction", None)
    cmdp = getattr(unwrapped, "cmdp", None)
    if declare is None or not isinstance(cmdp, TabularCMDP):
        env.close()
        missing = " and ".join(what for what, gone in (
            ("no abstract safety model (default_abstraction())", declare is None),
            ("no true CMDP (env.unwrapped.cmdp)", not isinstance(cmdp, TabularCMDP))) if gone)
        raise ValueError(
            f"{env_id} declares {missing}: the shield needs the abstract model, and the exact "
            "evaluation the CMDP. Write a setup function returning a UserSetup(name, env, "
            "model, cmdp=None) and pass --setup module:function (run_compare(setup=...)); "
            "examples/setups.py has FrozenLake and Taxi, e.g. --setup "
            "examples.setups:frozenlake4x4")
    return Problem(env_id, env, declare(), cmdp)


#: Seconds per unit H·S²·A of one AlwaysSafe plan (π_α over the tightened LP4 by DP, with the
#: certifications it makes), and the fixed part of a plan. Measured on a shared 2-core
#: machine: 0.21 s for FrozenLake 8x8 (H·S²·A = 1.6e6), 14.5 s for Taxi (7.5e7), 0.04 s for
#: FrozenLake 4x4 (3.1e4).
PLAN_SECONDS_PER_UNIT, PLAN_SECONDS_FIXED = 2e-7, 0.03
#: Estimated AlwaysSafe seconds per configuration above which :func:`run_compare` warns.
ESTIMATE_WARNING_SECONDS = 120.0


def alwayssafe_estimate(n_states: int, n_actions: int, horizon: int,
                        episodes: int) -> tuple[int, float]:
    """(plans, seconds): an upper estimate of AlwaysSafe's plans in ``episodes`` episodes and
    of their time (:data:`PLAN_SECONDS_PER_UNIT`).

    The doubling schedule re-plans when some state-action counter has doubled, so at most
    S·A·(1 + log2(K·H)) times in K episodes of H steps, and at most once per episode; early
    on it re-plans almost every episode.
    """
    bound = n_states * n_actions * (1 + math.ceil(math.log2(max(episodes * horizon, 2))))
    plans = int(min(episodes, bound))
    unit = float(horizon) * n_states ** 2 * n_actions
    return plans, plans * (PLAN_SECONDS_FIXED + PLAN_SECONDS_PER_UNIT * unit)


def warn_if_long(problem: Problem, episodes: int) -> bool:
    """Log a warning (logger ``safe_shield``) when AlwaysSafe's :func:`alwayssafe_estimate`
    on ``problem`` exceeds :data:`ESTIMATE_WARNING_SECONDS`; return whether it did."""
    model = problem.model
    plans, seconds = alwayssafe_estimate(model.n_states, model.n_actions, model.horizon,
                                         episodes)
    if seconds > ESTIMATE_WARNING_SECONDS:
        per_plan = seconds / max(plans, 1)
        LOGGER.warning(
            "AlwaysSafe on %s may take up to %.0f min per configuration: up to %d plans of "
            "about %.1f s each (S=%d ground states, A=%d, H=%d: each plan is a dynamic "
            "programme of about H·S²·A = %.2g operations); drop alwayssafe or reduce the "
            "episodes to finish sooner", problem.name, seconds / 60.0, plans, per_plan,
            model.n_states, model.n_actions, model.horizon,
            float(model.horizon) * model.n_states ** 2 * model.n_actions)
        return True
    return False


# --- configurations and their result files ----------------------------------------------------

@dataclass(frozen=True)
class Configuration:
    """One (agent, shield, mixing, seed) configuration of a comparison: an executor job. Its
    confidence sets are built as ``confidence`` says (default
    :data:`~safe_shield.config.DEFAULT_CONFIDENCE`), planned over ``episodes``.

    The problem is ``env_id`` or, when ``setup`` is given (``"module:function"``), that user
    setup called with ``setup_args`` (then ``env_id`` is None)."""

    env_id: str | None
    agent: str
    shielded: bool
    seed: int
    episodes: int
    confidence: ConfidenceConfig | None = None
    fallback: str = "least-cost"
    mixing: bool | None = None  # None: on when shielded, as SafeWrapper
    setup: str | None = None
    setup_args: SetupArgs = ()

    def __post_init__(self) -> None:
        if self.mixing is None:
            object.__setattr__(self, "mixing", self.shielded)
        if self.confidence is None:
            object.__setattr__(self, "confidence", DEFAULT_CONFIDENCE.replace(
                planned_episodes=int(self.episodes)))
        object.__setattr__(self, "setup_args", _setup_args(self.setup_args))

    def result_path(self, out_dir: str | os.PathLike) -> Path:
        """Where the finished configuration's result goes."""
        shield = ("on__mixing-" + ("on" if self.mixing else "off")) if self.shielded else "off"
        return Path(out_dir) / "runs" / f"{self.agent}__shield-{shield}__seed{self.seed}.run"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able fields."""
        assert self.confidence is not None
        problem: dict[str, Any] = {"env_id": self.env_id} if self.setup is None else \
            {"setup": self.setup, "setup_args": dict(self.setup_args)}
        return {**problem, "agent": self.agent, "shielded": bool(self.shielded),
                "mixing": bool(self.mixing), "seed": int(self.seed),
                "episodes": int(self.episodes), "confidence": self.confidence.to_dict(),
                "fallback": self.fallback}


def write_result(path: str | os.PathLike, config: Configuration, run: CompareRun) -> None:
    """Write ``run``, the result of ``config``, to ``path`` atomically: JSON (floats exact)
    sealed with its format version and checksum (``safe_shield._io``)."""
    modes = [str(getattr(m, "value", m)) for m in run.modes]
    payload = {"configuration": config.to_dict(), "cost_bound": float(run.cost_bound),
               "exact": bool(run.exact), "costs": [float(c) for c in run.costs],
               "values": [float(v) for v in run.values], "modes": modes,
               "weights": [float(w) for w in run.weights], "overrides": int(run.overrides),
               "final_lambda": float(run.final_lambda)}
    write_sealed(path, json.dumps(payload).encode("utf-8"), kind=_RESULT_KIND,
                 version=_RESULT_VERSION)


def read_result(path: str | os.PathLike, config: Configuration) -> CompareRun:
    """The verified result :func:`write_result` stored for ``config``.

    A damaged file (checksum, format version, episode count) raises
    :class:`~safe_shield.errors.DamagedFileError`; the result of another configuration
    ``ValueError``.
    """
    payload = read_sealed(path, kind=_RESULT_KIND, version=_RESULT_VERSION,
                          remedy=_RESULT_REMEDY)
    try:
        data = json.loads(payload.decode("utf-8"))
        stored, bound = data["configuration"], float(data["cost_bound"])
        exact = bool(data["exact"])
        costs = np.array(data["costs"], dtype=np.float64)
        values = np.array(data["values"], dtype=np.float64)
        weights = np.array(data["weights"], dtype=np.float64)
        modes, overrides = [str(m) for m in data["modes"]], int(data["overrides"])
        final_lambda = float(data["final_lambda"])
    except (ValueError, KeyError, TypeError) as error:
        raise DamagedFileError(path, f"verified but not a comparison result ({error!r})",
                               _RESULT_REMEDY) from None
    if stored != config.to_dict():
        raise ValueError(f"{path} holds the result of another configuration ({stored}), not "
                         f"{config.to_dict()}; delete it to re-run that configuration")
    n = config.episodes
    if costs.shape != (n,) or values.shape != (n,) or weights.shape != (n,) \
            or len(modes) != n or math.isnan(bound):
        raise DamagedFileError(path, f"{costs.size} costs, {values.size} values, "
                                     f"{weights.size} weights and {len(modes)} modes for {n} "
                                     "episodes", _RESULT_REMEDY)
    return CompareRun(config.agent, config.shielded, config.seed, bound, costs, values, modes,
                      overrides, mixing=config.mixing, weights=weights,
                      final_lambda=final_lambda, exact=exact)


def _checked(agents: Iterable[str], fallback: str, episodes: int,
             confidence: ConfidenceConfig | None) -> ConfidenceConfig:
    """Refuse unknown agents and fallbacks; the confidence configuration planned over
    ``episodes``."""
    for agent in agents:
        if agent not in AGENTS:
            raise ValueError(f"unknown agent {agent!r}; choose from {AGENTS}")
    if fallback not in FALLBACKS:
        raise ValueError(f"unknown fallback {fallback!r}; choose from {FALLBACKS}")
    if episodes < 1:
        raise ValueError(f"`episodes` must be >= 1, got {episodes}")
    return (confidence or DEFAULT_CONFIDENCE).replace(planned_episodes=int(episodes))


# --- one configuration ------------------------------------------------------------------------

class _Evaluator(EvaluationCache):
    """Exact (cost, value) of episodes on ``cmdp``; each distinct policy array evaluated once
    (π_A is often the same array for many episodes)."""

    def episode(self, policy: np.ndarray, weight: float, proposal: np.ndarray | None,
                fallback: np.ndarray | None) -> tuple[float, float]:
        """The episode's exact (cost, value): of the mixture λ·π + (1 − λ)·π_A when its plan
        was mixed (0 < λ < 1), else of the executed policy."""
        return evaluate_mixture(self.cmdp, mixture_components(policy, weight, proposal,
                                                              fallback), exact=self)


class _Played(NamedTuple):
    """One episode as the comparison keeps it, from a tabular rollout or an SB3 record."""

    policy: np.ndarray
    mode: str
    weight: float
    proposal: np.ndarray | None
    fallback: np.ndarray | None
    cost: float
    reward: float


def episode_evaluation(cmdp: TabularCMDP, policy: np.ndarray, mixing_weight: float,
                       proposal: np.ndarray | None = None,
                       fallback: np.ndarray | None = None) -> tuple[float, float]:
    """The exact (expected cost, expected value) on ``cmdp`` of a shielded episode: for a
    mixed plan (0 < ``mixing_weight`` = λ < 1) the mixture λ·V(``proposal``) +
    (1 − λ)·V(``fallback``), whichever policy the lottery drew (docs/design.md §6.3); else
    of the executed ``policy``."""
    return _Evaluator(cmdp).episode(policy, mixing_weight, proposal, fallback)


def run_configuration(env_id: str | None, agent: str, shielded: bool, seed: int,
                      episodes: int, *, confidence: ConfidenceConfig | None = None,
                      fallback: str = "least-cost", mixing: bool | None = None,
                      setup: str | None = None,
                      setup_args: Mapping[str, Any] | SetupArgs | None = None,
                      progress: ProgressHook | None = None) -> CompareRun:
    """Train one configuration for ``episodes`` episodes; evaluate every executed policy.

    The problem is ``env_id`` or the user ``setup`` with ``setup_args``
    (:func:`load_problem`). ``confidence`` (default
    :data:`~safe_shield.config.DEFAULT_CONFIDENCE`) is planned over ``episodes``.
    ``fallback`` is the shield's π_A for SB3 agents; AlwaysSafe offers its own. ``mixing``
    (shielded only; None: on when shielded, as SafeWrapper) lets the shield mix an
    uncertified policy with π_A. With the true CMDP
    every episode is evaluated exactly (a mixed plan as the mixture, module docstring), else
    by its realised cost and return. ``progress(done)`` is called with the episodes finished
    so far.
    """
    confidence = _checked([agent], fallback, episodes, confidence)
    if mixing is None:
        mixing = shielded
    if mixing and not shielded:
        raise ValueError("mixing is the shield's: an unshielded configuration has mixing off")
    problem = load_problem(env_id, setup, setup_args)
    env, model, cmdp = problem.env, problem.model, problem.cmdp
    size = {"states": model.n_states, "actions": model.n_actions, "horizon": model.horizon}
    played: list[_Played] = []
    final_lambda = math.nan
    if agent == "alwayssafe":
        if cmdp is not None:
            facts: TabularCMDP | GrantedFacts = cmdp
        elif problem.reward_range is not None:
            facts = GrantedFacts.of_model(model, problem.reward_range)
        else:
            raise SetupError(f"{problem.name} has no true CMDP and states no reward_range: "
                             "AlwaysSafe needs the reward range for its confidence widths; "
                             "give the UserSetup a reward_range=(low, high)")
        learner = make_learner(confidence, ALWAYSSAFE_AGENT, facts, model, seed=seed)
        shield = make_shield(confidence, env, model, learner, mixing=mixing, seed=seed) \
            if shielded else None
        bare = ModelCost(env, model)
        for k in range(episodes):
            e = run_episode(shield or bare, learner, seed=seed if k == 0 else None)
            played.append(_Played(e.policy, e.mode, e.mixing_weight, e.proposal, e.fallback,
                                  e.cost, e.reward))
            if progress is not None:
                progress(k + 1)
    else:
        shield = make_shield(confidence, env, model, fallback=fallback, mixing=mixing,
                             seed=seed) if shielded else None

        def on_reset(seconds: float) -> None:
            what = "shield reset (certification, fallback plan)" if shielded else "reset"
            log_if_slow(f"{agent}: {what}", seconds, **size)

        run = sb3.run_sb3(agent, shield or ModelCost(env, model), episodes=episodes, seed=seed,
                          cost_bound=float(model.cost_bound), progress=progress,
                          on_reset=on_reset)
        played = [_Played(r.policy, r.mode or "", r.mixing_weight, r.proposal, r.fallback,
                          r.cost, r.reward) for r in run.records]
        final_lambda = run.final_lambda
    weights = np.array([e.weight for e in played], dtype=np.float64)
    if cmdp is not None:
        judge = _Evaluator(cmdp)
        pairs = np.array([judge.episode(e.policy, e.weight, e.proposal, e.fallback)
                          for e in played]).reshape(-1, 2)
        costs, values = pairs[:, 0].copy(), pairs[:, 1].copy()
    else:  # Monte Carlo: the realised sums
        costs = np.array([e.cost for e in played], dtype=np.float64)
        values = np.array([e.reward for e in played], dtype=np.float64)
    env.close()
    overrides = 0 if shield is None else int(shield.statistics.overrides)
    return CompareRun(agent, bool(shielded), int(seed), float(model.cost_bound), costs, values,
                      [e.mode for e in played], overrides, mixing=bool(mixing),
                      weights=weights, final_lambda=float(final_lambda), exact=cmdp is not None)


def _optimum(cmdp: TabularCMDP) -> float:
    """LP1's optimum (by DP), the dotted line of the value figure; logged when slow."""
    began = time.perf_counter()
    value = float(solve(cmdp).value)
    log_if_slow("LP1 (the optimum line)", time.perf_counter() - began, states=cmdp.n_states,
                actions=cmdp.n_actions, horizon=cmdp.horizon)
    return value


def _job(config: Configuration, progress: ProgressHook, *,
         out_dir: Path) -> CompareRun | DiskFullError:
    """:func:`run_configuration` of ``config``, its result file written as it finishes; a
    full disk is returned, so that :func:`run_compare` stops the run with it."""
    run = run_configuration(config.env_id, config.agent, config.shielded, config.seed,
                            config.episodes, confidence=config.confidence,
                            fallback=config.fallback, mixing=config.mixing,
                            setup=config.setup, setup_args=config.setup_args,
                            progress=progress)
    try:
        write_result(config.result_path(out_dir), config, run)
    except DiskFullError as error:
        return error
    return run


def run_compare(env_id: str | None = "AlwaysSafe/Factored-v0",
                agents: Sequence[str] = ("ppo", "dqn", "alwayssafe"),
                shields: Sequence[bool] = (True, False), seeds: int | Iterable[int] = 1,
                episodes: int = 200, out_dir: str | Path = "results/compare", *,
                mixings: Sequence[bool] = (True,),
                setup: str | None = None,
                setup_args: Mapping[str, Any] | None = None,
                confidence: ConfidenceConfig | None = None, fallback: str = "least-cost",
                backend: str = "local", workers: int = 1, address: str | None = None,
                progress: bool = True) -> list[CompareRun]:
    """Train every (agent, shield, mixing, seed) configuration not finished yet; write
    summary, episodes and figures of all of them; return their runs in configuration order.

    The problem is ``env_id``, or the user setup ``setup`` (``"module:function"``, called
    with ``setup_args``; then ``env_id`` is ignored). It is loaded once here first, so that
    an env without a model fails before anything runs, and AlwaysSafe's expected time is
    logged up front when it is long (:func:`alwayssafe_estimate`). ``seeds`` is a count
    (seeds 0..N−1) or the seeds themselves. ``mixings`` applies to shielded configurations
    (an unshielded one runs once, mixing off). ``confidence`` builds the confidence sets of
    the shield and of AlwaysSafe (default :data:`~safe_shield.config.DEFAULT_CONFIDENCE`),
    its ``planned_episodes`` replaced by ``episodes``. ``backend``, ``workers`` and
    ``address`` choose the executor (:func:`~.executors.run_jobs`; default: in this
    process).

    Each configuration's result is written to ``runs/`` as it finishes and ``summary.csv``
    rebuilt, so an interrupted comparison keeps what finished and a re-run skips it;
    ``config.json`` refuses a folder of another problem, episode count, confidence or
    fallback. A damaged result file is not re-run: after the others,
    :class:`~safe_shield.errors.DamagedFilesError` names it and the fix.
    """
    confidence = _checked(agents, fallback, episodes, confidence)
    if not agents or not shields or not mixings:
        raise ValueError("need at least one agent, one shield and one mixing setting")
    if setup is not None:
        env_id = None
    args = _setup_args(setup_args)
    problem = load_problem(env_id, setup, args)
    problem.env.close()
    if "alwayssafe" in agents:
        warn_if_long(problem, int(episodes))
    variants = list(dict.fromkeys((bool(s), bool(m) and bool(s))
                                  for s in shields for m in mixings))
    configs = [Configuration(env_id, agent, shielded, seed, int(episodes), confidence,
                             fallback, mixing, setup, args)
               for agent in agents for shielded, mixing in variants
               for seed in seed_list(seeds)]
    out = Path(out_dir)
    # What an earlier run killed mid-write left of this run's files (nothing writes them now).
    remove_stale_temporaries([out / name for name in _FOLDER_FILES]
                             + [c.result_path(out) for c in configs])
    where: dict[str, Any] = {"env_id": env_id} if setup is None else \
        {"setup": setup, "setup_args": dict(args)}
    _check_config(out, {**where, "episodes": int(episodes),
                        "confidence": confidence.to_dict(), "fallback": fallback})
    finished: dict[int, CompareRun] = {}
    damaged: list[DamagedFileError] = []
    for i, config in enumerate(configs):
        if config.result_path(out).exists():
            try:
                finished[i] = read_result(config.result_path(out), config)
            except DamagedFileError as error:
                damaged.append(error)
    pending = [i for i, c in enumerate(configs)
               if i not in finished and not c.result_path(out).exists()]

    def write_finished(index: int, run: CompareRun | DiskFullError) -> None:
        if isinstance(run, DiskFullError):  # every other configuration would fail on it too
            raise run
        config = configs[pending[index]]
        # A remote worker without a shared file system wrote its result elsewhere.
        if not config.result_path(out).exists():
            write_result(config.result_path(out), config, run)
        finished[pending[index]] = run
        write_compare([finished[i] for i in sorted(finished)], out, episodes=False)

    # Absolute path: a Ray worker's working directory is not the driver's.
    job = functools.partial(_job, out_dir=out.resolve())
    done = sum(configs[i].episodes for i in finished)
    run_jobs(job, [configs[i] for i in pending], backend=backend, workers=workers,
             address=address, progress=progress, initial=done,
             total=done + sum(configs[i].episodes for i in pending), on_result=write_finished)
    runs = [finished[i] for i in sorted(finished)]
    if runs:
        write_compare(runs, out)
        optimum = None if problem.cmdp is None else _optimum(problem.cmdp)
        plot_compare(runs, out / "expected_cost.png", title=problem.name, quantity="cost")
        plot_compare(runs, out / "expected_value.png", title=problem.name, quantity="value",
                     optimum=optimum)
    if damaged:
        raise DamagedFilesError(damaged)
    return runs
