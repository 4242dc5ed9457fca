"""Running reproduction tasks: one agent on one setup for K episodes, resumable, on an executor.

:func:`run_task` records per episode the EXACT expected cost and value of the executed policy
on the true model (what the paper's Figure 3 plots), checkpointed so that an interrupted task
resumes bit for bit (:mod:`.task_files`); :func:`run_tasks` runs a list of tasks on an
executor (:mod:`.executors`: in-process, a local process pool or Ray).
"""

from __future__ import annotations

import functools
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

from ..abstraction import AbstractSafetyModel
from ..cmdp import TabularCMDP
from ..config import ConfidenceConfig
from ..errors import DamagedFileError, DamagedFilesError, DiskFullError
from ..evaluation import EvaluationCache
from ..planning import solve
from .builders import ModelCost, log_if_slow, make_learner
from .executors import ProgressHook, TaskFailure, run_jobs
from .rollout import run_episode
from .setups import get_setup
from .task_files import read_checkpoint, read_task_csv, resume, write_checkpoint, write_task_csv
from .tasks import Task, UserSource, derive_seeds

__all__ = ["CHECKPOINT_EVERY", "CHECKPOINT_SECONDS", "optimal_value", "run_task",
           "run_task_list", "run_tasks"]

#: Default checkpoint period in episodes; a checkpoint is also written when this many seconds
#: passed since the last one (the time trigger does not change results: a checkpoint only
#: records the state at an episode boundary).
CHECKPOINT_EVERY = 500
CHECKPOINT_SECONDS = 60.0


@functools.cache
def optimal_value(setup_key: str, source: UserSource | None = None) -> float:
    """LP1 optimum of the setup's true CMDP (the dotted line of Figure 3); cached per process.

    ``source`` names a user setup instead (its CMDP; ``setup_key`` is then its folder)."""
    if source is not None:
        env, _, cmdp, _ = source.open()
    else:
        env = get_setup(setup_key).make_env()
        cmdp = cast(Any, env.unwrapped).cmdp  # a paper env carries its true CMDP
    try:
        began = time.perf_counter()
        value = float(solve(cmdp).value)
        log_if_slow("LP1 (the optimum line)", time.perf_counter() - began,
                    states=cmdp.n_states, actions=cmdp.n_actions, horizon=cmdp.horizon)
        return value
    finally:
        env.close()


def _open(setup_key: str, source: UserSource | None) -> tuple[Any, AbstractSafetyModel,
                                                              TabularCMDP]:
    """(env, abstract model, true CMDP) of a paper setup or of a user one (whose env reports
    the model's cost when it reports none, as a shield would)."""
    if source is not None:
        env, model, cmdp, _ = source.open()
        return ModelCost(env, model), model, cmdp
    setup = get_setup(setup_key)
    env = setup.make_env()
    return env, setup.make_model(env), cast(Any, env.unwrapped).cmdp  # its true CMDP


def run_task(
    setup_key: str,
    agent_name: str,
    seed: int,
    episodes: int,
    out_dir: str | os.PathLike,
    confidence: ConfidenceConfig | None = None,
    checkpoint_every: int = CHECKPOINT_EVERY,
    *,
    checkpoint_seconds: float = CHECKPOINT_SECONDS,
    progress: ProgressHook | None = None,
    source: UserSource | None = None,
) -> list[tuple]:
    """Run one agent on one setup for ``episodes`` episodes; return the rows (TASK_COLUMNS).

    ``setup_key`` is a paper setup, or with ``source`` the folder of that user setup.

    The learner builds its confidence sets as ``confidence`` says (default:
    :func:`~.tasks.planned_confidence`). Per episode: roll the episode out with
    :func:`~.rollout.run_episode` (``reset(seed=env seed)`` before the first episode, plain
    ``reset()`` after, so one env random stream runs through the task) and record the exact
    expected cost and value of the policy it executed on the true model
    (:func:`safe_shield.evaluate`).

    A finished task (its CSV exists) is read back, not re-run. Otherwise the task starts from
    its checkpoint when there is one: the rows so far, ``agent.state_dict()`` and the env's
    generator state, taken at an episode boundary, where the env holds nothing else (every
    episode starts with ``reset``). A resumed task gives the same rows, bit for bit, as an
    uninterrupted one. ``progress`` is called after every episode with the number done.

    Both files are verified before use: a damaged one (checksum, format version, rows that
    are not episodes 1..n of this task) raises :class:`~safe_shield.errors.DamagedFileError`;
    a checkpoint of another task raises ``ValueError``.
    """
    if episodes < 1:
        raise ValueError(f"`episodes` must be >= 1, got {episodes}")
    if checkpoint_every < 1:
        raise ValueError(f"`checkpoint_every` must be >= 1, got {checkpoint_every}")
    task = Task(setup_key, agent_name, int(seed), int(episodes), confidence, source)
    csv_path, ckpt_path = task.csv_path(out_dir), task.checkpoint_path(out_dir)
    if csv_path.exists():
        rows = read_task_csv(csv_path, task)
        if progress is not None:
            progress(episodes)
        return rows

    env_seed, agent_seed = derive_seeds(seed)
    meta = {"setup": task.setup, "agent": task.agent, "seed": task.seed,
            "episodes": task.episodes,
            "confidence": cast(ConfidenceConfig, task.confidence).to_dict(),  # Task fills it
            "env_seed": env_seed, "agent_seed": agent_seed}
    if source is not None:
        meta["source"] = source.to_dict()
    # Verified before anything is built from it.
    state = read_checkpoint(ckpt_path, task, meta) if ckpt_path.exists() else None
    env, model, cmdp = _open(setup_key, source)
    try:
        agent = make_learner(cast(ConfidenceConfig, task.confidence), agent_name, cmdp, model,
                             seed=agent_seed)
        bound, best = float(cmdp.cost_bound), optimal_value(setup_key, source)

        rows = []
        start = 0
        if state is not None:
            rows, start = list(state["rows"]), int(state["episode"])
            resume(ckpt_path, state, agent, env)
        if progress is not None:
            progress(start)

        exact_of = EvaluationCache(cmdp)
        last_checkpoint = time.monotonic()
        for k in range(start, episodes):
            began = time.perf_counter()
            plans_before = agent.plans
            episode = run_episode(env, agent, seed=env_seed if k == 0 else None)
            replanned = int(agent.plans != plans_before)
            plan_seconds = float(agent.last_plan.get("seconds", math.nan)) if replanned \
                else math.nan
            cost, value = exact_of(episode.policy)
            rows.append((agent_name, task.seed, k + 1, cost, value,
                         bound, best, time.perf_counter() - began, replanned, plan_seconds))

            now = time.monotonic()
            finished = k + 1 == episodes
            if not finished and ((k + 1) % checkpoint_every == 0
                                 or now - last_checkpoint >= checkpoint_seconds):
                write_checkpoint(ckpt_path, meta, rows, agent, env)
                last_checkpoint = now
            if progress is not None:
                progress(k + 1)
    finally:
        env.close()

    write_task_csv(csv_path, rows)
    ckpt_path.unlink(missing_ok=True)  # the CSV now marks the task finished
    return rows


def _task_job(task: Task, progress: ProgressHook, *, out_dir: Path,
              checkpoint_every: int) -> list[tuple] | DamagedFileError | DiskFullError:
    """:func:`run_task` of ``task``, as an executor job; a damaged file or a full disk is
    returned, not raised, so that :func:`run_tasks` reports it apart from failures (and
    stops the run on a full disk)."""
    try:
        return run_task(task.setup, task.agent, task.seed, task.episodes, out_dir,
                        task.confidence, checkpoint_every, progress=progress,
                        source=task.source)
    except (DamagedFileError, DiskFullError) as error:
        return error


def run_tasks(
    tasks: Sequence[Task],
    out_dir: str | os.PathLike,
    *,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    progress: bool = True,
    initial: int = 0,
    total: int | None = None,
    checkpoint_every: int = CHECKPOINT_EVERY,
) -> list[list[tuple]]:
    """Run ``tasks`` with :func:`~.executors.run_jobs`; return each task's rows, in order.

    ``backend``, ``workers``, ``address``, ``progress``, ``initial`` and ``total`` are those of
    :func:`~.executors.run_jobs`. After the other tasks finished, raises
    :class:`~.executors.TaskFailure` if any task raised (damaged files among its failures),
    else :class:`~safe_shield.errors.DamagedFilesError` if tasks found damaged files.
    """
    results, damaged = run_task_list(tasks, out_dir, backend=backend, workers=workers,
                                     address=address, progress=progress, initial=initial,
                                     total=total, checkpoint_every=checkpoint_every)
    if damaged:
        raise DamagedFilesError([results[i] for i in damaged])
    return results


def run_task_list(tasks: Sequence[Task], out_dir: str | os.PathLike, *, backend: str,
                  workers: int | None, address: str | None, progress: bool, initial: int,
                  total: int | None, checkpoint_every: int) -> tuple[list[Any], list[int]]:
    """:func:`run_tasks` without the final DamagedFilesError: each task's rows or
    DamagedFileError, and the indices of the damaged."""
    # Absolute path: a Ray worker's working directory is not the driver's.
    job = functools.partial(_task_job, out_dir=Path(out_dir).resolve(),
                            checkpoint_every=checkpoint_every)
    damaged: dict[int, DamagedFileError] = {}

    def note(index: int, result: Any) -> None:
        if isinstance(result, DiskFullError):  # every other task would fail on it too
            raise result
        if isinstance(result, DamagedFileError):
            damaged[index] = result

    try:
        results = run_jobs(job, tasks, backend=backend, workers=workers, address=address,
                           progress=progress, initial=initial, total=total, on_result=note)
    except TaskFailure as failure:
        if not damaged:
            raise
        raise TaskFailure({**failure.failures,
                           **{tasks[i]: str(e) for i, e in sorted(damaged.items())}}) from None
    return results, sorted(damaged)

