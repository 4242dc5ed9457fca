"""Where experiment tasks run: in-process, on a local process pool, or on Ray.

:func:`run_tasks` runs a list of :class:`~safe_shield.experiments.runner.Task` and returns
their rows in the task order, with one tqdm bar counting the episodes done by all tasks.
Tasks report progress as "task i has done n episodes" (absolute counts, throttled), so a lost
or late report never skews the bar; a finished task always counts in full.

- ``"local"``: ``concurrent.futures.ProcessPoolExecutor`` (spawned workers, progress through a
  ``multiprocessing`` queue), or the calling process when ``workers == 1``;
- ``"ray"``: one Ray task per (setup, agent, seed) and a small actor that collects progress.
  Ray is imported only here and only then (``pip install "safe-shield[ray]"``). On a
  multi-node cluster the output folder should be on a shared file system, so that checkpoints
  survive a task moving to another node; the rows come back to the driver either way.
"""

from __future__ import annotations

import multiprocessing
import os
import queue as queue_module
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

from ..lp.backends import silence_highs_banner
from .runner import CHECKPOINT_EVERY, Task, run_task

__all__ = ["BACKENDS", "TaskFailure", "import_ray", "run_tasks"]

#: The ``backend=`` values of :func:`run_tasks`.
BACKENDS = ("local", "ray")

#: Minimum seconds between two progress reports of one task.
REPORT_INTERVAL = 0.25


class TaskFailure(RuntimeError):
    """One or more tasks raised; ``failures`` maps each failed task to its traceback text.

    The other tasks ran to the end; the failed ones resume from their last checkpoint when the
    experiment is run again.
    """

    def __init__(self, failures: dict[Task, str]) -> None:
        self.failures = failures
        first_task, first_trace = next(iter(failures.items()))
        super().__init__(
            f"{len(failures)} task(s) failed; first: {first_task}\n{first_trace}"
        )


class _Throttle:
    """Forward ``done`` counts to ``send(index, done)`` at most every REPORT_INTERVAL s."""

    def __init__(self, send: Callable[[int, int], None], index: int, total: int) -> None:
        self.send, self.index, self.total = send, index, total
        self.last = -float("inf")

    def __call__(self, done: int) -> None:
        now = time.monotonic()
        if done >= self.total or now - self.last >= REPORT_INTERVAL:
            self.send(self.index, done)
            self.last = now


class _Bar:
    """The episode progress bar (or nothing), fed absolute per-task counts."""

    def __init__(self, enabled: bool, total: int, initial: int, tasks: Sequence[Task]) -> None:
        self.tasks = tasks
        self.done = [0] * len(tasks)
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="episode",
                            dynamic_ncols=True, smoothing=0.1, desc="episodes")

    def report(self, index: int, done: int) -> None:
        done = min(done, self.tasks[index].episodes)
        delta = done - self.done[index]
        if delta > 0:
            self.done[index] = done
            if self.bar is not None:
                self.bar.update(delta)

    def finished(self, index: int) -> None:
        self.report(index, self.tasks[index].episodes)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _task_kwargs(task: Task, out_dir: Path, checkpoint_every: int) -> dict[str, Any]:
    return {"setup_key": task.setup, "agent_name": task.agent, "seed": task.seed,
            "episodes": task.episodes, "out_dir": out_dir, "preset": task.preset,
            "checkpoint_every": checkpoint_every}


# --- in-process -------------------------------------------------------------------------------

def _run_inline(tasks: Sequence[Task], out_dir: Path, bar: _Bar,
                checkpoint_every: int) -> list[list[tuple]]:
    silence_highs_banner()
    results: list[list[tuple]] = []
    failures: dict[Task, str] = {}
    for i, task in enumerate(tasks):
        try:
            results.append(run_task(**_task_kwargs(task, out_dir, checkpoint_every),
                                    progress=_Throttle(bar.report, i, task.episodes)))
        except Exception:
            failures[task] = traceback.format_exc()
            results.append([])
            continue
        bar.finished(i)
    if failures:
        raise TaskFailure(failures)
    return results


# --- local process pool -----------------------------------------------------------------------

_worker_queue: Any = None


def _init_worker(progress_queue: Any) -> None:
    global _worker_queue
    _worker_queue = progress_queue
    silence_highs_banner()


def _send_to_queue(index: int, done: int) -> None:
    _worker_queue.put((index, done))


def _local_entry(index: int, task: Task, out_dir: Path, checkpoint_every: int) -> list[tuple]:
    return run_task(**_task_kwargs(task, out_dir, checkpoint_every),
                    progress=_Throttle(_send_to_queue, index, task.episodes))


def _run_pool(tasks: Sequence[Task], out_dir: Path, workers: int, bar: _Bar,
              checkpoint_every: int) -> list[list[tuple]]:
    # Spawned, not forked, workers: the parent may hold threads (tqdm's monitor, BLAS pools).
    context = multiprocessing.get_context("spawn")
    progress_queue = context.Queue()
    results: list[list[tuple]] = [[] for _ in tasks]
    failures: dict[Task, str] = {}

    def drain() -> None:
        while True:
            try:
                index, done = progress_queue.get_nowait()
            except queue_module.Empty:
                return
            bar.report(index, done)

    with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=context,
                             initializer=_init_worker, initargs=(progress_queue,)) as pool:
        futures = {pool.submit(_local_entry, i, task, out_dir, checkpoint_every): i
                   for i, task in enumerate(tasks)}
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            drain()
            for future in finished:
                i = futures[future]
                error = future.exception()
                if error is None:
                    results[i] = future.result()
                    bar.finished(i)
                else:
                    failures[tasks[i]] = "".join(traceback.format_exception(error))
    drain()
    if failures:
        raise TaskFailure(failures)
    return results


# --- Ray --------------------------------------------------------------------------------------

def import_ray() -> Any:
    """``import ray``, or an ImportError that says how to install it."""
    try:
        import ray
    except ImportError as error:
        raise ImportError(
            'the Ray backend needs the `ray` extra: pip install "safe-shield[ray]"'
        ) from error
    return ray


def _ray_entry(index: int, task: Task, out_dir: Path, checkpoint_every: int,
               counter: Any) -> list[tuple]:
    silence_highs_banner()

    def send(i: int, done: int) -> None:
        counter.report.remote(i, done)  # fire and forget

    return run_task(**_task_kwargs(task, out_dir, checkpoint_every),
                    progress=_Throttle(send, index, task.episodes))


class _ProgressCounter:
    """Ray actor body: the latest episode count of every task."""

    def __init__(self) -> None:
        self.done: dict[int, int] = {}

    def report(self, index: int, done: int) -> None:
        self.done[index] = max(self.done.get(index, 0), done)

    def snapshot(self) -> dict[int, int]:
        return dict(self.done)


def _run_ray(tasks: Sequence[Task], out_dir: Path, address: str | None, bar: _Bar,
             checkpoint_every: int) -> list[list[tuple]]:
    ray = import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        if address is None:
            ray.init(include_dashboard=False)
        else:
            ray.init(address=address)
    try:
        counter = ray.remote(num_cpus=0)(_ProgressCounter).remote()
        remote_entry = ray.remote(num_cpus=1)(_ray_entry)
        # Absolute path: a Ray worker's working directory is not the driver's.
        refs = {remote_entry.remote(i, task, out_dir.resolve(), checkpoint_every, counter): i
                for i, task in enumerate(tasks)}
        results: list[list[tuple]] = [[] for _ in tasks]
        failures: dict[Task, str] = {}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=len(pending), timeout=0.25)
            for index, done in ray.get(counter.snapshot.remote()).items():
                bar.report(index, done)
            for ref in ready:
                i = refs[ref]
                try:
                    results[i] = ray.get(ref)
                except Exception as error:  # RayTaskError wraps the task's exception
                    failures[tasks[i]] = str(error)
                else:
                    bar.finished(i)
        ray.kill(counter)
    finally:
        if started_here:
            ray.shutdown()
    if failures:
        raise TaskFailure(failures)
    return results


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
    """Run ``tasks`` on ``backend``; return each task's rows, in the order of ``tasks``.

    ``workers`` (local backend; default ``os.cpu_count()``) is the pool size, 1 meaning this
    process. ``address`` is the Ray cluster to join (default: start a local Ray). The progress
    bar counts ``total`` episodes (default: those of ``tasks``), ``initial`` of them done
    before. Raises :class:`TaskFailure` after the other tasks finished if any task raised.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose from {BACKENDS}")
    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"`workers` must be >= 1, got {workers}")
    out = Path(out_dir)
    if total is None:
        total = initial + sum(t.episodes for t in tasks)
    bar = _Bar(progress, total, initial, tasks)
    try:
        if not tasks:
            return []
        if backend == "ray":
            return _run_ray(tasks, out, address, bar, checkpoint_every)
        if workers == 1 or len(tasks) == 1:
            return _run_inline(tasks, out, bar, checkpoint_every)
        return _run_pool(tasks, out, workers, bar, checkpoint_every)
    finally:
        bar.close()
