"""Run the paper's experiments: the task list of some setups and seeds, then aggregate.

:func:`run_experiment` runs every (setup, agent, seed) task not finished yet
(:mod:`.task_runner`), then writes ``episodes.csv``, ``summary.csv`` and ``figure.png`` per
setup (docs/design.md §9).

Layout of ``out_dir`` (every CSV and ``config.json`` with a ``.sha256`` checksum sidecar;
``safe_shield._io``)::

    <setup>/config.json                 K and ConfidenceConfig of the results in this folder
    <setup>/runs/<agent>__seed<k>.csv   one finished task (TASK_COLUMNS)
    <setup>/runs/<agent>__seed<k>.ckpt  checkpoint of an unfinished task (sealed data)
    <setup>/episodes.csv                all tasks (COLUMNS), sorted by agent, seed, episode
    <setup>/summary.csv                 one row per agent (summary.SUMMARY_COLUMNS)
    <setup>/figure.png                  Figure 3 style plot

Every file read back is verified first; a damaged one (docs/design.md §9) raises
:class:`~safe_shield.errors.DamagedFileError` naming it and the fix, and
:func:`run_experiment` reports all of them after running everything else.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .._io import remove_stale_temporaries
from ..agents import AGENT_NAMES
from ..config import ConfidenceConfig
from ..errors import DamagedFileError, DamagedFilesError
from .config_file import check_config
from .figure import plot
from .results_csv import write_csv
from .setups import get_setup
from .summary import SUMMARY_COLUMNS, summarize
from .task_files import read_task_csv, write_task_csv
from .task_runner import CHECKPOINT_EVERY, run_task_list
from .tasks import COLUMNS, TASK_COLUMNS, Task, UserSource, planned_confidence, seed_list

__all__ = ["run_experiment"]

#: The files of a setup's folder besides its tasks'.
_SETUP_FILES = ("config.json", "episodes.csv", "summary.csv", "figure.png")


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
    ``episodes`` and a true CMDP (:class:`~.tasks.UserSource`), and its results go to
    ``out_dir/<function>``. ``confidence`` sets the preset, δ and ranges of the learners'
    confidence sets (default: :func:`~.tasks.planned_confidence`, the default preset); its
    ``planned_episodes`` is replaced by each setup's K, the episodes every task runs.
    ``backend="local"`` runs ``workers`` processes (default ``os.cpu_count()``; in-process
    when ``workers == 1``); ``"ray"`` runs one Ray task per (setup, agent, seed) on
    ``ray.init(address)``. With ``progress`` a tqdm bar counts episodes on stderr. Returns the
    summary rows (:data:`~.summary.SUMMARY_COLUMNS`) by setup key.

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
        setup_source = getattr(setup, "source", None)
        configs[setup.key] = {"setup": setup.key, "env_id": setup.env_id, "episodes": k,
                              "confidence": config.to_dict(),
                              **({} if setup_source is None
                                 else {"source": setup_source.to_dict()})}
        tasks += [Task(setup.key, agent, seed, k, config, setup_source)
                  for agent in setup.agents for seed in seed_values]
    # What an earlier run killed mid-write left of this run's files (nothing writes them now).
    remove_stale_temporaries([out / key / name for key in configs for name in _SETUP_FILES]
                             + [p for task in tasks for p in task.own_files(out)])
    for key, setup_config in configs.items():
        check_config(out / key, setup_config)
    pending = [t for t in tasks if not t.csv_path(out).exists()]
    done_before = sum(t.episodes for t in tasks) - sum(t.episodes for t in pending)
    results, damaged_at = run_task_list(pending, out, backend=backend, workers=workers,
                                        address=address, progress=progress,
                                        initial=done_before,
                                        total=sum(t.episodes for t in tasks),
                                        checkpoint_every=checkpoint_every)
    damaged: list[DamagedFileError] = [results[i] for i in damaged_at]
    for i, (task, rows) in enumerate(zip(pending, results, strict=True)):
        # A remote worker without a shared file system wrote its CSV elsewhere: write it here.
        if i not in damaged_at and not task.csv_path(out).exists():
            write_task_csv(task.csv_path(out), rows)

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
                         for r in read_task_csv(task.csv_path(out), task)]
            except DamagedFileError as error:
                damaged.append(error)
                complete = False
        if not complete:
            continue  # its aggregates wait until the damaged tasks are re-run
        folder = out / setup.key
        write_csv(folder / "episodes.csv", rows, COLUMNS)
        summary = summarize(rows, agents=setup.agents)
        write_csv(folder / "summary.csv", summary, SUMMARY_COLUMNS)
        plot(rows, folder / "figure.png", title=f"{setup.title} — {setup.env_id}",
                    agents=setup.agents)
        summaries[setup.key] = summary
    if damaged:
        raise DamagedFilesError(damaged)
    return summaries
