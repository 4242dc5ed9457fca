"""What one reproduction task is: its (setup, agent, seed), its seeds and its rows' columns.

A :class:`Task` is one (setup, agent, seed) run of K episodes; a paper setup is named by its
key, a user setup by a :class:`UserSource`. :func:`derive_seeds` gives a run's independent env
and agent streams; :func:`seed_list` the seeds of a count or a list.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..abstraction import AbstractSafetyModel
from ..cmdp import TabularCMDP
from ..config import DEFAULT_CONFIDENCE, ConfidenceConfig
from .user_setup import SetupError, load_setup

__all__ = ["COLUMNS", "TASK_COLUMNS", "Task", "UserSource", "derive_seeds",
           "planned_confidence", "seed_list"]

#: Columns of ``episodes.csv``. ``episode`` counts from 1 (the paper's k = 1..K).
COLUMNS = ("agent", "seed", "episode", "expected_cost", "expected_value", "cost_bound",
           "optimal_value")
#: Columns of a per-task CSV: :data:`COLUMNS`, the episode's wall time ``seconds``, whether the
#: agent re-planned at its start (``replanned``, 0/1) and then the solver seconds the agent
#: reported (``plan_seconds``: ``last_plan["seconds"]``, NaN when not re-planned or not
#: reported). Timings are not reproducible, hence kept out of ``episodes.csv``.
TASK_COLUMNS = (*COLUMNS, "seconds", "replanned", "plan_seconds")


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

