"""A task's files: its finished CSV and the checkpoint of an unfinished task, each verified.

A finished task's rows go to ``<setup>/runs/<agent>__seed<k>.csv`` (:data:`~.tasks.TASK_COLUMNS`,
a results CSV of :mod:`.results_csv`); an unfinished task's state at an episode boundary to
``<agent>__seed<k>.ckpt`` (sealed data, ``safe_shield._io``). A file that fails its check
raises :class:`~safe_shield.errors.DamagedFileError` naming it and the fix.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._io import read_checked, read_sealed_data, write_checked, write_sealed_data
from .._state import fields, integer_array, real, rng_state
from ..errors import DELETE_TO_RERUN, DamagedFileError, InvalidStateError, ResultsMismatchError
from .results_csv import CSV_KIND, CSV_VERSION
from .tasks import TASK_COLUMNS, Task

__all__ = ["read_checkpoint", "read_task_csv", "resume", "write_checkpoint", "write_task_csv"]

#: Version 2: the checkpoint's task holds the ConfidenceConfig (``to_dict``), not a preset name.
#: Version 3: sealed (format version and SHA-256 in a header, ``safe_shield._io``).
#: Version 4: data only (JSON and .npy arrays, the rows as columns); version 3 was a pickle,
#: refused unread. Version 5: the agent's state holds its start counts (docs/design.md §3.5);
#: version 4 has none and is refused as another version.
_CHECKPOINT_KIND, _CHECKPOINT_VERSION = "checkpoint", 5
_PICKLED_CHECKPOINTS = (3,)
_CHECKPOINT_FIELDS = ("task", "episode", "rows", "agent", "env_rng")


def write_task_csv(path: Path, rows: Sequence[tuple]) -> None:
    """Write a finished task's ``rows`` (TASK_COLUMNS) atomically, with its checksum."""
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(TASK_COLUMNS)
    writer.writerows(rows)  # floats print as repr: exact round trip
    write_checked(path, text.getvalue(), kind=CSV_KIND, version=CSV_VERSION)


def read_task_csv(path: Path, task: Task) -> list[tuple]:
    """The verified rows of ``task``'s finished CSV: all K episodes, in order."""
    text = read_checked(path, kind=CSV_KIND, version=CSV_VERSION)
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



def write_checkpoint(path: Path, meta: dict[str, Any], rows: Sequence[tuple], agent: Any,
                     env: Any) -> None:
    """Seal the state of the task ``meta`` after its ``rows``: the rows, ``agent.state_dict()``
    and the env's generator state (taken at an episode boundary, where the env holds nothing
    else)."""
    state = {"task": meta, "episode": len(rows), "rows": _columns(rows),
             "agent": agent.state_dict(),
             "env_rng": env.unwrapped.np_random.bit_generator.state}
    write_sealed_data(path, state, kind=_CHECKPOINT_KIND, version=_CHECKPOINT_VERSION)


def read_checkpoint(path: Path, task: Task, meta: dict[str, Any]) -> dict[str, Any]:
    """The verified checkpoint of ``task``: its rows are episodes 1..n of the counter n, each
    field of the right type and range (the agent's and the env's state are checked by
    :func:`resume`, once they exist)."""
    state = read_sealed_data(path, kind=_CHECKPOINT_KIND, version=_CHECKPOINT_VERSION,
                             pickled=_PICKLED_CHECKPOINTS,
                             pickled_remedy=f"{DELETE_TO_RERUN} from its start")
    try:
        fields("", state, _CHECKPOINT_FIELDS)
    except InvalidStateError as error:
        raise DamagedFileError(path, f"verified but not a checkpoint ({error})") from None
    if state["task"] != json.loads(json.dumps(meta)):  # as the file holds it
        raise ResultsMismatchError(f"{path} belongs to another task ({state['task']}), not {meta}; "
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


def resume(path: Path, state: dict[str, Any], agent: Any, env: Any) -> None:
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


def _rows(value: Any, n: int) -> list[tuple]:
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

