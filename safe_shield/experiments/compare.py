"""Shielded versus unshielded learning: SB3 agents and AlwaysSafe on one problem.

:func:`run_compare` trains every (agent, shield on/off, mixing on/off, seed) configuration on
an executor (:mod:`.executors`), evaluates the policy each episode executed *exactly* on the
true model (a mixed plan as its mixture, :mod:`safe_shield.integrations.sb3.evaluation`) and
writes to ``out_dir`` (:mod:`.report`, docs/design.md §9.2)::

    config.json                              problem, episodes, confidence, fallback
    runs/<agent>__shield-<on__mixing-on|on__mixing-off|off>__seed<k>.run   a finished one
    summary.csv                              a row per finished configuration
    episodes.csv                             every episode (episodes from 1)
    expected_cost.png, expected_value.png    learning curves, shield on and off

The problem is a registered env or a user setup (:mod:`.problem`); one without a true CMDP is
evaluated by Monte Carlo, from the realised cost and return of each episode (:mod:`.report`).

It resumes like the reproduction: a configuration's result file (:mod:`.configurations`) is
written atomically as it finishes, a re-run skips the finished ones and rebuilds
``summary.csv`` from all of them (a configuration interrupted mid-training starts over). The
agents (:data:`AGENTS`):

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
mixing off.
"""

from __future__ import annotations

import functools
import math
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._io import remove_stale_temporaries
from ..cmdp import TabularCMDP
from ..config import DEFAULT_CONFIDENCE, ConfidenceConfig
from ..errors import DamagedFileError, DamagedFilesError, DiskFullError
from ..integrations import sb3
from ..integrations.sb3.agents import SB3_AGENT_NAMES
from ..integrations.sb3.evaluation import PlayedEpisode, episode_outcomes
from ..planning import solve
from .builders import FALLBACKS, ModelCost, log_if_slow, make_learner, make_shield
from .compare_plot import plot_compare
from .compare_results import CompareRun, write_compare
from .config_file import check_config
from .configurations import Configuration, read_result, write_result
from .executors import ProgressHook, run_jobs
from .problem import SetupArgs, load_problem, sorted_setup_args, warn_if_long
from .rollout import run_episode
from .tasks import seed_list

__all__ = ["AGENTS", "ALWAYSSAFE_AGENT", "run_compare", "run_configuration"]

#: The agents :func:`run_compare` knows.
AGENTS = (*SB3_AGENT_NAMES, "alwayssafe")
#: The tabular learner run as ``"alwayssafe"``.
ALWAYSSAFE_AGENT = "AlwaysSafe-alpha-tight"

#: The files of a comparison's folder besides the configurations'.
_FOLDER_FILES = ("config.json", "summary.csv", "episodes.csv", "expected_cost.png",
                 "expected_value.png")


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


def run_configuration(env_id: str | None, agent: str, shielded: bool, seed: int,
                      episodes: int, *, confidence: ConfidenceConfig | None = None,
                      fallback: str = "least-cost", mixing: bool | None = None,
                      masking: bool = False, setup: str | None = None,
                      setup_args: Mapping[str, Any] | SetupArgs | None = None,
                      progress: ProgressHook | None = None) -> CompareRun:
    """Train one configuration for ``episodes`` episodes; evaluate every executed policy.

    The problem is ``env_id`` or the user ``setup`` with ``setup_args``
    (:func:`load_problem`). ``confidence`` (default
    :data:`~safe_shield.config.DEFAULT_CONFIDENCE`) is planned over ``episodes``.
    ``fallback`` is the shield's π_A for SB3 agents; AlwaysSafe offers its own. ``mixing``
    (shielded only; None: on when shielded, as SafeWrapper) lets the shield mix an
    uncertified policy with π_A; ``masking`` (shielded only) keeps it to certified action
    sets instead (docs/design.md §6.9). With the true CMDP every episode is evaluated exactly (a
    mixed plan as its mixture), else by its realised cost and return. ``progress(done)`` is
    called with the episodes finished so far.
    """
    confidence = _checked([agent], fallback, episodes, confidence)
    if mixing is None:
        mixing = shielded and not masking
    if (mixing or masking) and not shielded:
        raise ValueError("mixing and masking are the shield's: an unshielded configuration "
                         "has both off")
    problem = load_problem(env_id, setup, setup_args)
    env, model, cmdp = problem.env, problem.model, problem.cmdp
    played: list[PlayedEpisode] = []
    final_lambda = math.nan
    if agent == "alwayssafe":
        learner = make_learner(confidence, ALWAYSSAFE_AGENT, problem.learner_facts(), model,
                               seed=seed)
        shield = make_shield(confidence, env, model, learner, mixing=mixing, masking=masking,
                             seed=seed) if shielded else None
        bare = ModelCost(env, model)
        for k in range(episodes):
            played.append(run_episode(shield or bare, learner, seed=seed if k == 0 else None))
            if progress is not None:
                progress(k + 1)
    else:
        shield = make_shield(confidence, env, model, fallback=fallback, mixing=mixing,
                             masking=masking, seed=seed) if shielded else None
        size = {"states": model.n_states, "actions": model.n_actions, "horizon": model.horizon}

        def on_reset(seconds: float) -> None:
            what = "shield reset (certification, fallback plan)" if shielded else "reset"
            log_if_slow(f"{agent}: {what}", seconds, **size)

        run = sb3.run_sb3(agent, shield or ModelCost(env, model), episodes=episodes, seed=seed,
                          cost_bound=float(model.cost_bound), progress=progress,
                          on_reset=on_reset)
        played, final_lambda = list(run.records), run.final_lambda
    costs, values = episode_outcomes(played, cmdp)
    env.close()
    overrides = 0 if shield is None else int(shield.statistics.overrides)
    weights = np.array([e.mixing_weight for e in played], dtype=np.float64)
    return CompareRun(agent, bool(shielded), int(seed), float(model.cost_bound), costs, values,
                      [e.mode or "" for e in played], overrides, mixing=bool(mixing),
                      masking=bool(masking),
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
                            masking=config.masking,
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
                mixings: Sequence[bool] = (True,), maskings: Sequence[bool] = (False,),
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
    (an unshielded one runs once, mixing off), and so does ``maskings`` (a masked one has no
    mixing: the sets take its place). ``confidence`` builds the confidence sets of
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
    if not agents or not shields or not mixings or not maskings:
        raise ValueError("need at least one agent, one shield, one mixing and one masking "
                         "setting")
    if setup is not None:
        env_id = None
    args = sorted_setup_args(setup_args)
    problem = load_problem(env_id, setup, args)
    problem.env.close()
    if "alwayssafe" in agents:
        warn_if_long(problem, int(episodes))
    variants = list(dict.fromkeys(
        (bool(s), bool(m) and bool(s) and not bool(k), bool(k) and bool(s))
        for s in shields for k in maskings for m in mixings))
    configs = [Configuration(env_id, agent, shielded, seed, int(episodes), confidence,
                             fallback, mixing, setup, args, masking)
               for agent in agents for shielded, mixing, masking in variants
               for seed in seed_list(seeds)]
    out = Path(out_dir)
    # What an earlier run killed mid-write left of this run's files (nothing writes them now).
    remove_stale_temporaries([out / name for name in _FOLDER_FILES]
                             + [c.result_path(out) for c in configs])
    where: dict[str, Any] = {"env_id": env_id} if setup is None else \
        {"setup": setup, "setup_args": dict(args)}
    check_config(out, {**where, "episodes": int(episodes),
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
        if not progress:  # the bar says how far the run is; without it, one line each
            violations = "-" if run.violations is None else run.violations
            print(f"finished {config.result_path(out).stem} ({len(finished)}/{len(configs)}): "
                  f"{violations} violations, final value {run.final_value:.4g}",
                  file=sys.stderr, flush=True)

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
