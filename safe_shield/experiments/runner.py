"""Run the paper's experiments: one resumable task per (setup, agent, seed), then aggregate.

This module holds:

- :func:`run_task`: one agent on one env for K episodes, recording per episode the EXACT expected
  cost and value of the executed policy on the true model (what the paper's Figure 3 plots),
  checkpointed so that an interrupted task resumes bit for bit;
- :func:`run_tasks`: a list of tasks on an executor (:mod:`.executors`: in-process, a local
  process pool or Ray);
- :func:`run_experiment`: the task list of some setups and seeds, then ``episodes.csv``,
  ``summary.csv`` and ``figure.png`` per setup (docs/design.md §9).

Layout of ``out_dir`` (every CSV and ``config.json`` with a ``.sha256`` checksum sidecar;
``safe_shield._io``)::

    <setup>/config.json                 K and ConfidenceConfig of the results in this folder
    <setup>/runs/<agent>__seed<k>.csv   one finished task (TASK_COLUMNS)
    <setup>/runs/<agent>__seed<k>.ckpt  checkpoint of an unfinished task (sealed data)
    <setup>/episodes.csv                all tasks (COLUMNS), sorted by agent, seed, episode
    <setup>/summary.csv                 one row per agent (report.SUMMARY_COLUMNS)
    <setup>/figure.png                  Figure 3 style plot

Every file read back is verified first; a damaged one (docs/design.md §9) raises
:class:`~safe_shield.errors.DamagedFileError` naming it and the fix, and
:func:`run_experiment` reports all of them after running everything else.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._io import (
    read_checked,
    read_sealed_data,
    remove_stale_temporaries,
    write_checked,
    write_sealed_data,
)
from .._state import fields, integer_array, real, rng_state
from ..abstraction import AbstractSafetyModel
from ..agents import AGENT_NAMES
from ..cmdp import TabularCMDP
from ..config import DEFAULT_CONFIDENCE, ConfidenceConfig, Preset
from ..errors import (
    DELETE_TO_RERUN,
    DamagedFileError,
    DamagedFilesError,
    DiskFullError,
    InvalidStateError,
)
from ..evaluation import EvaluationCache
from ..planning import solve
from . import report
from .builders import ModelCost, log_if_slow, make_learner
from .executors import ProgressHook, TaskFailure, run_jobs
from .rollout import run_episode
from .setups import get_setup
from .user_setup import SetupError, load_setup

__all__ = [
    "COLUMNS",
    "TASK_COLUMNS",
    "Task",
    "UserSource",
    "derive_seeds",
    "optimal_value",
    "paper_confidence",
    "planned_confidence",
    "run_experiment",
    "run_task",
    "run_tasks",
    "seed_list",
]

#: Columns of ``episodes.csv``. ``episode`` counts from 1 (the paper's k = 1..K).
COLUMNS = ("agent", "seed", "episode", "expected_cost", "expected_value", "cost_bound",
           "optimal_value")
#: Columns of a per-task CSV: :data:`COLUMNS`, the episode's wall time ``seconds``, whether the
#: agent re-planned at its start (``replanned``, 0/1) and then the solver seconds the agent
#: reported (``plan_seconds``: ``last_plan["seconds"]``, NaN when not re-planned or not
#: reported). Timings are not reproducible, hence kept out of ``episodes.csv``.
TASK_COLUMNS = (*COLUMNS, "seconds", "replanned", "plan_seconds")

#: Default checkpoint period in episodes; a checkpoint is also written when this many seconds
#: passed since the last one (the time trigger does not change results: a checkpoint only
#: records the state at an episode boundary).
CHECKPOINT_EVERY = 500
CHECKPOINT_SECONDS = 60.0

#: Version 2: the checkpoint's task holds the ConfidenceConfig (``to_dict``), not a preset name.
#: Version 3: sealed (format version and SHA-256 in a header, ``safe_shield._io``).
#: Version 4: data only (JSON and .npy arrays, the rows as columns); version 3 was a pickle,
#: refused unread.
_CHECKPOINT_KIND, _CHECKPOINT_VERSION = "checkpoint", 4
_PICKLED_CHECKPOINTS = (3,)
_CHECKPOINT_FIELDS = ("task", "episode", "rows", "agent", "env_rng")
#: Kind and format version of ``config.json`` (its ``.sha256`` sidecar names them; a task CSV
#: is a results CSV of :mod:`.report`).
_CONFIG_KIND, _CONFIG_VERSION = "config", 1
#: The files of a setup's folder besides its tasks'.
_SETUP_FILES = ("config.json", "episodes.csv", "summary.csv", "figure.png")
_CONFIG_REMEDY = ("restore it, or delete it if every result in that folder was made with "
                  "the settings of this run (else use another output folder)")


def paper_confidence(episodes: int) -> ConfidenceConfig:
    """The confidence configuration of the paper's experiments: preset ``"paper"`` (not a
    valid confidence set), planned over the ``episodes`` the task runs."""
    return ConfidenceConfig(preset=Preset.PAPER, planned_episodes=int(episodes))


def planned_confidence(episodes: int) -> ConfidenceConfig:
    """The default confidence configuration, planned over the ``episodes`` the task runs."""
    return DEFAULT_CONFIDENCE.replace(planned_episodes=int(episodes))


@dataclass(frozen=True)
class UserSource:
    """A user setup run by the reproduction: ``spec`` (``"module:function"``) called with
    ``args`` (sorted (name, value) pairs). Its results go to the folder named after the
    function (:attr:`key`). Only a setup with its true CMDP can be reproduced: every episode
    is evaluated exactly on it and the optimum line is its LP1."""

    spec: str
    args: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "args", tuple(sorted(dict(self.args).items())))

    @property
    def key(self) -> str:
        """The results folder: the setup function's name."""
        return self.spec.rpartition(":")[2]

    def open(self) -> tuple[Any, AbstractSafetyModel, TabularCMDP, str]:
        """(env, model, cmdp, name) of a fresh load; a setup without a CMDP raises
        :class:`~.user_setup.SetupError`."""
        user = load_setup(self.spec, **dict(self.args))
        if user.cmdp is None:
            user.env.close()
            raise SetupError(
                f"setup {self.spec!r} ({user.name}) has no true CMDP: the reproduction "
                "evaluates every episode exactly on it and draws its LP1 optimum. Use "
                "`safe-shield compare --setup` instead, which reports Monte-Carlo estimates")
        return user.env, user.model, user.cmdp, user.name

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able fields."""
        return {"spec": self.spec, "args": dict(self.args)}


@dataclass(frozen=True)
class _UserExperiment:
    """A user setup in the shape of a paper :class:`~.setups.Setup` (all the paper's
    agents; no paper K)."""

    source: UserSource
    env_id: str
    agents: tuple[str, ...] = AGENT_NAMES
    episodes: int | None = None

    @property
    def key(self) -> str:
        return self.source.key

    @property
    def title(self) -> str:
        return f"user setup {self.source.spec}"


@dataclass(frozen=True)
class Task:
    """One (setup, agent, seed) run of ``episodes`` episodes whose learner builds its
    confidence sets as ``confidence`` says (default: :func:`planned_confidence`).

    ``setup`` is a paper setup's key, or with ``source`` the user setup's folder
    (``source.key``)."""

    setup: str
    agent: str
    seed: int
    episodes: int
    confidence: ConfidenceConfig | None = None
    source: UserSource | None = None

    def __post_init__(self) -> None:
        if self.confidence is None:
            object.__setattr__(self, "confidence", planned_confidence(self.episodes))

    def csv_path(self, out_dir: str | os.PathLike) -> Path:
        """Where the finished task's rows go."""
        return Path(out_dir) / self.setup / "runs" / f"{self.agent}__seed{self.seed}.csv"

    def checkpoint_path(self, out_dir: str | os.PathLike) -> Path:
        """Where the unfinished task's checkpoint goes."""
        return self.csv_path(out_dir).with_suffix(".ckpt")

    def own_files(self, out_dir: str | os.PathLike) -> list[Path]:
        """Every file the task writes (for :func:`~safe_shield._io.remove_stale_temporaries`)."""
        return [self.csv_path(out_dir), self.checkpoint_path(out_dir)]


def derive_seeds(seed: int) -> tuple[int, int]:
    """(env seed, agent seed) of run ``seed``.

    Two independent streams: seeding the env and the agent with the same integer would give
    their generators the same uniform sequence (both PCG64), correlating actions with
    transitions. The env seed depends on ``seed`` only, so all agents of one seed face the same
    env random stream (common random numbers).
    """
    env_ss, agent_ss = np.random.SeedSequence(int(seed)).spawn(2)
    return int(env_ss.generate_state(1)[0]), int(agent_ss.generate_state(1)[0])


@functools.cache
def optimal_value(setup_key: str, source: UserSource | None = None) -> float:
    """LP1 optimum of the setup's true CMDP (the dotted line of Figure 3); cached per process.

    ``source`` names a user setup instead (its CMDP; ``setup_key`` is then its folder)."""
    if source is not None:
        env, _, cmdp, _ = source.open()
    else:
        env = get_setup(setup_key).make_env()
        cmdp = env.unwrapped.cmdp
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
    return env, setup.make_model(env), env.unwrapped.cmdp


def _write_task_csv(path: Path, rows: Sequence[tuple]) -> None:
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(TASK_COLUMNS)
    writer.writerows(rows)  # floats print as repr: exact round trip
    write_checked(path, text.getvalue(), kind=report.CSV_KIND, version=report.CSV_VERSION)


def _read_task_csv(path: Path, task: Task) -> list[tuple]:
    """The verified rows of ``task``'s finished CSV: all K episodes, in order."""
    text = read_checked(path, kind=report.CSV_KIND, version=report.CSV_VERSION)
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader, None)
    if header is None or tuple(header) != TASK_COLUMNS:
        raise DamagedFileError(path, f"columns {header}, expected {TASK_COLUMNS}")
    rows = []
    for line, r in enumerate(reader, start=2):
        try:
            if len(r) != len(TASK_COLUMNS):
                raise ValueError(f"{len(r)} fields")
            rows.append((r[0], int(r[1]), int(r[2]), *map(float, r[3:8]), int(r[8]),
                         float(r[9])))
        except ValueError as error:
            raise DamagedFileError(path, f"line {line} is not a row ({error})") from None
    _check_rows(path, rows, task, task.episodes)
    return rows


def _check_rows(path: Path, rows: Sequence[tuple], task: Task, episodes: int) -> None:
    """``rows`` must be episodes 1..``episodes`` of ``task``, in order; else damage."""
    if len(rows) != episodes:
        raise DamagedFileError(path, f"{len(rows)} rows for {episodes} episodes")
    try:
        numbers = [int(r[2]) for r in rows]
        others = any(r[0] != task.agent or int(r[1]) != task.seed for r in rows)
    except (TypeError, IndexError, ValueError):
        raise DamagedFileError(path, "its rows are not rows of episodes") from None
    if numbers != list(range(1, episodes + 1)):
        raise DamagedFileError(path, f"the rows are not episodes 1..{episodes} in order")
    if others:
        raise DamagedFileError(path, f"rows of another agent or seed than {task.agent}, "
                                     f"seed {task.seed}")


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
    :func:`planned_confidence`). Per episode: roll the episode out with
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
        rows = _read_task_csv(csv_path, task)
        if progress is not None:
            progress(episodes)
        return rows

    env_seed, agent_seed = derive_seeds(seed)
    meta = {"setup": task.setup, "agent": task.agent, "seed": task.seed,
            "episodes": task.episodes, "confidence": task.confidence.to_dict(),
            "env_seed": env_seed, "agent_seed": agent_seed}
    if source is not None:
        meta["source"] = source.to_dict()
    # Verified before anything is built from it.
    state = _read_checkpoint(ckpt_path, task, meta) if ckpt_path.exists() else None
    env, model, cmdp = _open(setup_key, source)
    try:
        agent = make_learner(task.confidence, agent_name, cmdp, model, seed=agent_seed)
        bound, best = float(cmdp.cost_bound), optimal_value(setup_key, source)

        rows: list[tuple] = []
        start = 0
        if state is not None:
            rows, start = list(state["rows"]), int(state["episode"])
            _resume(ckpt_path, state, agent, env)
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
                state = {"task": meta, "episode": k + 1, "rows": _columns(rows),
                         "agent": agent.state_dict(),
                         "env_rng": env.unwrapped.np_random.bit_generator.state}
                write_sealed_data(ckpt_path, state, kind=_CHECKPOINT_KIND,
                                  version=_CHECKPOINT_VERSION)
                last_checkpoint = now
            if progress is not None:
                progress(k + 1)
    finally:
        env.close()

    _write_task_csv(csv_path, rows)
    ckpt_path.unlink(missing_ok=True)  # the CSV now marks the task finished
    return rows


def _read_checkpoint(path: Path, task: Task, meta: dict[str, Any]) -> dict[str, Any]:
    """The verified checkpoint of ``task``: its rows are episodes 1..n of the counter n, each
    field of the right type and range (the agent's and the env's state are checked by
    :func:`_resume`, once they exist)."""
    state = read_sealed_data(path, kind=_CHECKPOINT_KIND, version=_CHECKPOINT_VERSION,
                             pickled=_PICKLED_CHECKPOINTS,
                             pickled_remedy=f"{DELETE_TO_RERUN} from its start")
    try:
        fields("", state, _CHECKPOINT_FIELDS)
    except InvalidStateError as error:
        raise DamagedFileError(path, f"verified but not a checkpoint ({error})") from None
    if state["task"] != json.loads(json.dumps(meta)):  # as the file holds it
        raise ValueError(f"{path} belongs to another task ({state['task']}), not {meta}; "
                         "delete it to start afresh")
    episode = state["episode"]
    if isinstance(episode, bool) or not isinstance(episode, int) \
            or not 0 < episode < task.episodes:
        raise DamagedFileError(path, f"episode counter {episode!r} outside 1..{task.episodes - 1}")
    try:
        rows = _rows(state["rows"], episode)
    except InvalidStateError as error:
        raise DamagedFileError(path, f"the seal is intact but {error}") from None
    _check_rows(path, rows, task, episode)
    return {**state, "rows": rows}


def _resume(path: Path, state: dict[str, Any], agent: Any, env: Any) -> None:
    """Restore the agent's and the env's state of the checkpoint ``path``, each checked,
    and the agent's against the rows: one finished episode and one plan per replanned row."""
    rows = state["rows"]
    try:
        try:
            agent.load_state_dict(state["agent"])
        except InvalidStateError as error:
            raise error.within("agent") from None
        if agent.counts.episodes != len(rows):
            raise InvalidStateError("agent.counts.episodes", f"is {agent.counts.episodes}, "
                                    f"but the checkpoint is at episode {len(rows)}")
        replanned = sum(int(r[TASK_COLUMNS.index("replanned")]) for r in rows)
        if agent.plans != replanned:
            raise InvalidStateError("agent.plans", f"is {agent.plans}, but {replanned} rows "
                                                   "re-planned")
        # Touching `np_random` creates the generator; then its state is overwritten.
        bit_generator = env.unwrapped.np_random.bit_generator
        bit_generator.state = rng_state("env_rng", state["env_rng"], bit_generator)
    except InvalidStateError as error:
        raise DamagedFileError(path, f"the seal is intact but {error}") from None


#: TASK_COLUMNS by kind: the agent's name, integers, and the others floats.
_INT_COLUMNS = ("seed", "episode", "replanned")


def _columns(rows: Sequence[tuple]) -> dict[str, Any]:
    """Task rows as columns: the names a list, each other column an array."""
    columns = list(zip(*rows, strict=True)) if rows else [()] * len(TASK_COLUMNS)
    out: dict[str, Any] = {}
    for name, values in zip(TASK_COLUMNS, columns, strict=True):
        out[name] = (list(values) if name == "agent" else
                     np.array(values, dtype=np.int64 if name in _INT_COLUMNS else np.float64))
    return out


def _length(column: object) -> int | None:
    if isinstance(column, list):
        return len(column)
    if isinstance(column, np.ndarray) and column.ndim == 1:
        return column.shape[0]
    return None


def _rows(value: object, n: int) -> list[tuple]:
    """:func:`_columns` back to ``n`` rows, each column checked (finite, in its range)."""
    fields("rows", value, TASK_COLUMNS)
    lengths = {_length(column) for column in value.values()}
    if len(lengths) == 1 and None not in lengths and lengths != {n}:  # else named below
        raise InvalidStateError("rows", f"{lengths.pop()} rows for {n} episodes")
    names = value["agent"]
    if not isinstance(names, list) or len(names) != n or \
            not all(isinstance(a, str) for a in names):
        raise InvalidStateError("rows.agent", f"must be a list of {n} names")
    columns: list[Any] = [names]
    for name in TASK_COLUMNS[1:]:
        where = f"rows.{name}"
        array = value[name]
        if name in _INT_COLUMNS:
            array = integer_array(where, array, (n,))
            if name == "replanned" and (array > 1).any():
                i = int(np.argmax(array > 1))
                raise InvalidStateError(f"{where}[{i}]", f"must be 0 or 1, got {array[i]}")
            columns.append([int(v) for v in array])
            continue
        if not isinstance(array, np.ndarray) or array.dtype != np.float64 or array.shape != (n,):
            raise InvalidStateError(where, f"must be a float64 array of shape {(n,)}")
        # Costs and times are >= 0; a row's solver time is NaN when it did not re-plan.
        low = None if name in ("expected_value", "optimal_value") else 0.0
        for i, v in enumerate(array.tolist()):
            if not (name == "plan_seconds" and math.isnan(v)):
                real(f"{where}[{i}]", v, low=low)
        columns.append(array.tolist())
    return list(zip(*columns, strict=True))


def _task_job(task: Task, progress: ProgressHook, *, out_dir: Path,
              checkpoint_every: int) -> list[tuple] | DamagedFileError:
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
    results, damaged = _run_tasks(tasks, out_dir, backend=backend, workers=workers,
                                  address=address, progress=progress, initial=initial,
                                  total=total, checkpoint_every=checkpoint_every)
    if damaged:
        raise DamagedFilesError([results[i] for i in damaged])
    return results


def _run_tasks(tasks: Sequence[Task], out_dir: str | os.PathLike, *, backend: str,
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


def _check_config(folder: Path, config: dict[str, Any]) -> None:
    """Refuse to mix results of another configuration (``config``) into ``folder``: the
    first run writes it to ``folder/config.json``, later ones must match it."""
    path = folder / "config.json"
    if path.exists():
        text = read_checked(path, kind=_CONFIG_KIND, version=_CONFIG_VERSION,
                            remedy=_CONFIG_REMEDY)
        try:
            old = json.loads(text)
        except ValueError as error:
            raise DamagedFileError(path, f"verified but not JSON ({error})",
                                   _CONFIG_REMEDY) from None
        if old != config:
            raise ValueError(
                f"{folder} holds results of another configuration ({old}), not {config}; "
                "choose another output folder or delete that one"
            )
        return
    write_checked(path, json.dumps(config, indent=2) + "\n", kind=_CONFIG_KIND,
                  version=_CONFIG_VERSION)


def seed_list(seeds: int | Iterable[int]) -> list[int]:
    """Seeds 0..N-1 for a count N, else the given seeds (distinct, at least one)."""
    if isinstance(seeds, (int, np.integer)):
        if seeds < 1:
            raise ValueError(f"`seeds` must be >= 1, got {seeds}")
        return list(range(int(seeds)))
    out = [int(s) for s in seeds]
    if not out or len(set(out)) != len(out):
        raise ValueError(f"`seeds` must be a non-empty list of distinct seeds, got {out}")
    return out


def run_experiment(
    setup_keys: str | Sequence[str],
    seeds: int | Iterable[int],
    episodes: int | None = None,
    workers: int | None = None,
    out_dir: str | os.PathLike = "results",
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
    confidence: ConfidenceConfig | None = None,
    checkpoint_every: int = CHECKPOINT_EVERY,
    *,
    user_setup: str | None = None,
    setup_args: Mapping[str, Any] | None = None,
) -> dict[str, list[dict[str, Any]]]:
    """Run every (setup, agent, seed) task not finished yet, then write each setup's results.

    ``seeds`` is a count N (seeds 0..N-1) or a list of seeds; ``episodes=None`` uses the
    paper's K of each setup. ``user_setup`` (``"module:function"``, called with
    ``setup_args``) runs every paper agent on that setup instead of ``setup_keys``; it needs
    ``episodes`` and a true CMDP (:class:`UserSource`), and its results go to
    ``out_dir/<function>``. ``confidence`` sets the preset, δ and ranges of the learners'
    confidence sets (default: the paper's preset, as the paper's experiments used); its
    ``planned_episodes`` is replaced by each setup's K, the episodes every task runs.
    ``backend="local"`` runs ``workers`` processes (default ``os.cpu_count()``; in-process
    when ``workers == 1``); ``"ray"`` runs one Ray task per (setup, agent, seed) on
    ``ray.init(address)``. With ``progress`` a tqdm bar counts episodes on stderr. Returns the
    summary rows (report.SUMMARY_COLUMNS) by setup key.

    Temporaries a killed earlier run left of this run's files are removed first. Damaged
    files (a checkpoint or finished task CSV failing its check) do not stop the run: every
    other task runs, every setup without damage is aggregated, then
    :class:`~safe_shield.errors.DamagedFilesError` names each damaged file and the fix.
    """
    setups: list[Any]
    if user_setup is not None:
        if episodes is None:
            raise ValueError("a user setup has no paper K: pass `episodes`")
        source = UserSource(user_setup, tuple(dict(setup_args or {}).items()))
        env, _, cmdp, name = source.open()  # fails here, before any task, without a CMDP
        env.close()
        setups = [_UserExperiment(source, name)]
    else:
        keys = [setup_keys] if isinstance(setup_keys, str) else list(setup_keys)
        setups = [get_setup(k) for k in keys]
    seed_values = seed_list(seeds)
    out = Path(out_dir)

    tasks: list[Task] = []
    configs: dict[str, dict[str, Any]] = {}
    for setup in setups:
        k = setup.episodes if episodes is None else int(episodes)
        config = planned_confidence(k) if confidence is None \
            else confidence.replace(planned_episodes=k)
        source = getattr(setup, "source", None)
        configs[setup.key] = {"setup": setup.key, "env_id": setup.env_id, "episodes": k,
                              "confidence": config.to_dict(),
                              **({} if source is None else {"source": source.to_dict()})}
        tasks += [Task(setup.key, agent, seed, k, config, source)
                  for agent in setup.agents for seed in seed_values]
    # What an earlier run killed mid-write left of this run's files (nothing writes them now).
    remove_stale_temporaries([out / key / name for key in configs for name in _SETUP_FILES]
                             + [p for task in tasks for p in task.own_files(out)])
    for key, config in configs.items():
        _check_config(out / key, config)
    pending = [t for t in tasks if not t.csv_path(out).exists()]
    done_before = sum(t.episodes for t in tasks) - sum(t.episodes for t in pending)
    results, damaged_at = _run_tasks(pending, out, backend=backend, workers=workers,
                                     address=address, progress=progress, initial=done_before,
                                     total=sum(t.episodes for t in tasks),
                                     checkpoint_every=checkpoint_every)
    damaged: list[DamagedFileError] = [results[i] for i in damaged_at]
    for i, (task, rows) in enumerate(zip(pending, results, strict=True)):
        # A remote worker without a shared file system wrote its CSV elsewhere: write it here.
        if i not in damaged_at and not task.csv_path(out).exists():
            _write_task_csv(task.csv_path(out), rows)

    summaries: dict[str, list[dict[str, Any]]] = {}
    unusable = {pending[i] for i in damaged_at}
    for setup in setups:
        rows, complete = [], True
        for task in tasks:
            if task.setup != setup.key:
                continue
            if task in unusable:
                complete = False
                continue
            try:
                rows += [dict(zip(TASK_COLUMNS, r, strict=True))
                         for r in _read_task_csv(task.csv_path(out), task)]
            except DamagedFileError as error:
                damaged.append(error)
                complete = False
        if not complete:
            continue  # its aggregates wait until the damaged tasks are re-run
        folder = out / setup.key
        report.write_csv(folder / "episodes.csv", rows, COLUMNS)
        summary = report.summarize(rows, agents=setup.agents)
        report.write_csv(folder / "summary.csv", summary, report.SUMMARY_COLUMNS)
        report.plot(rows, folder / "figure.png", title=f"{setup.title} — {setup.env_id}",
                    agents=setup.agents)
        summaries[setup.key] = summary
    if damaged:
        raise DamagedFilesError(damaged)
    return summaries
