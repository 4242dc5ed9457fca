"""The comparison's results: one :class:`CompareRun` per configuration, its files and table.

One :class:`CompareRun` per (agent, shield, mixing, masking, seed) configuration;
:func:`write_compare`, :func:`read_compare` and :func:`format_compare`. With the true CMDP its
numbers are exact; without it (a user setup that has none) they are Monte-Carlo estimates from
the realised episodes, and no violation can be counted (:data:`COMPARE_MC_SUMMARY_COLUMNS`).
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from .metrics import count_violations, final_value, mean_interval, tail
from .results_csv import read_csv, write_csv

__all__ = [
    "COMPARE_EPISODE_COLUMNS",
    "COMPARE_MC_EPISODE_COLUMNS",
    "COMPARE_MC_SUMMARY_COLUMNS",
    "COMPARE_SUMMARY_COLUMNS",
    "MONTE_CARLO_NOTE",
    "CompareRun",
    "format_compare",
    "read_compare",
    "result_columns",
    "write_compare",
]

#: Columns of the comparison's ``summary.csv``, one row per configuration (exact evaluation).
#: ``certified_fraction``: the agent's own share of the last 10% of episodes (mean of the
#: mixing weights: 1 certified, λ a mixed plan, 0 a fallback; NaN unshielded);
#: ``final_lambda``: λ after the last episode (NaN without the Lagrangian).
COMPARE_SUMMARY_COLUMNS = ("agent", "shielded", "mixing", "masking", "seed", "episodes",
                           "violations",
                           "final_value", "certified_fraction", "final_lambda", "overrides")
#: Columns of the comparison's ``episodes.csv``; ``episode`` counts from 1, as the runner's;
#: ``mixing_weight`` is the shield's λ of the episode (NaN unshielded).
COMPARE_EPISODE_COLUMNS = ("agent", "shielded", "mixing", "masking", "seed", "episode",
                           "expected_cost", "expected_value", "mode", "mixing_weight")
#: ``summary.csv`` without the true CMDP: means over the last 10% of episodes of the realised
#: cost and return with the half-widths of their 95% t-intervals; no violations.
COMPARE_MC_SUMMARY_COLUMNS = ("agent", "shielded", "mixing", "masking", "seed", "episodes",
                              "estimated_cost", "estimated_cost_ci95", "cost_bound",
                              "estimated_value", "estimated_value_ci95", "certified_fraction",
                              "final_lambda", "overrides")
#: ``episodes.csv`` without the true CMDP: the realised sums of each episode.
COMPARE_MC_EPISODE_COLUMNS = ("agent", "shielded", "mixing", "masking", "seed", "episode",
                              "realised_cost", "realised_return", "mode", "mixing_weight")
#: The line that goes with every Monte-Carlo table.
MONTE_CARLO_NOTE = (
    "Monte-Carlo estimates: without the true CMDP each episode's cost and return are its "
    "realised sums and violations of the expected-cost bound cannot be computed exactly; "
    "estimated_* are means over the last 10% of episodes with 95% t-interval half-widths.")

#: The share of the agent's own policy in an episode of each mode when no weight is stored.
_MODE_WEIGHTS = {"certified": 1.0, "masked": 1.0, "fallback": 0.0}


@dataclass
class CompareRun:
    """One configuration's result: per-episode ``costs`` and ``values`` (exact expected ones
    of the executed policies, a mixed plan as its mixture, when ``exact``; else the realised
    sums), the shield's ``modes`` ("" unshielded), mixing ``weights`` (λ per episode, NaN
    unshielded; derived from the modes when not given), its ``overrides``, whether the
    shield could ``mixing`` and the ``final_lambda`` of a Lagrangian agent (else NaN)."""

    agent: str
    shielded: bool
    seed: int
    cost_bound: float
    costs: np.ndarray
    values: np.ndarray
    modes: list[str] = field(default_factory=list)
    overrides: int = 0
    mixing: bool = False
    weights: np.ndarray | None = None
    final_lambda: float = math.nan
    exact: bool = True
    #: Whether the shield kept uncertified policies to certified action sets.
    masking: bool = False

    def __post_init__(self) -> None:
        if self.weights is None:
            modes = self.modes if len(self.modes) == self.episodes else [""] * self.episodes
            self.weights = np.array([_MODE_WEIGHTS.get(str(m), math.nan) for m in modes])

    @property
    def episodes(self) -> int:
        """Number of episodes run."""
        return int(self.costs.size)

    @property
    def violations(self) -> int | None:
        """Episodes whose expected cost exceeds ĉ (:func:`count_violations`); None without
        the true CMDP, where no episode's expected cost is known."""
        return count_violations(self.costs, self.cost_bound) if self.exact else None

    @property
    def final_value(self) -> float:
        """Mean value over the last 10% of episodes (:func:`final_value`)."""
        return final_value(self.values)

    @property
    def certified_fraction(self) -> float:
        """The agent's own share of the last 10% of episodes: the mean mixing weight
        (certified 1, a mixed plan λ whichever policy its lottery drew, fallback 0); NaN
        unshielded, where nothing is certified."""
        if not self.shielded or self.episodes == 0:
            return math.nan
        return float(tail(np.asarray(self.weights, dtype=np.float64)).mean())

    def summary_row(self) -> dict[str, Any]:
        """The row of ``summary.csv`` (:data:`COMPARE_SUMMARY_COLUMNS`, or
        :data:`COMPARE_MC_SUMMARY_COLUMNS` without the true CMDP)."""
        row: dict[str, Any] = {"agent": self.agent, "shielded": self.shielded,
                               "mixing": self.mixing, "masking": self.masking,
                               "seed": self.seed,
                               "episodes": self.episodes}
        if self.exact:
            row.update(violations=self.violations, final_value=self.final_value)
        else:
            cost, cost_half = mean_interval(tail(self.costs))
            value, value_half = mean_interval(tail(self.values))
            row.update(estimated_cost=cost, estimated_cost_ci95=cost_half,
                       cost_bound=float(self.cost_bound), estimated_value=value,
                       estimated_value_ci95=value_half)
        row.update(certified_fraction=self.certified_fraction,
                   final_lambda=float(self.final_lambda), overrides=self.overrides)
        return row

    def episode_rows(self) -> list[dict[str, Any]]:
        """The rows of ``episodes.csv`` (:data:`COMPARE_EPISODE_COLUMNS`, or
        :data:`COMPARE_MC_EPISODE_COLUMNS`), episodes from 1."""
        modes = self.modes if len(self.modes) == self.episodes else [""] * self.episodes
        cost_key, value_key = ("expected_cost", "expected_value") if self.exact else \
            ("realised_cost", "realised_return")
        return [{"agent": self.agent, "shielded": self.shielded, "mixing": self.mixing,
                 "masking": self.masking, "seed": self.seed, "episode": k + 1,
                 cost_key: float(cost), value_key: float(value), "mode": str(mode),
                 "mixing_weight": float(weight)}
                for k, (cost, value, mode, weight) in enumerate(zip(
                    self.costs, self.values, modes, cast(np.ndarray, self.weights), strict=True))]


def result_columns(runs: Sequence[CompareRun]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(summary, episode) columns of ``runs``, all exact or all Monte Carlo."""
    kinds = {r.exact for r in runs}
    if len(kinds) > 1:
        raise ValueError("runs mix exact and Monte-Carlo evaluations")
    if kinds == {False}:
        return COMPARE_MC_SUMMARY_COLUMNS, COMPARE_MC_EPISODE_COLUMNS
    return COMPARE_SUMMARY_COLUMNS, COMPARE_EPISODE_COLUMNS


def write_compare(runs: Sequence[CompareRun], out_dir: str | os.PathLike, *,
                  episodes: bool = True) -> None:
    """``summary.csv`` (and with ``episodes`` also ``episodes.csv``) of ``runs`` in
    ``out_dir``."""
    out = Path(out_dir)
    summary_columns, episode_columns = result_columns(runs)
    write_csv(out / "summary.csv", [r.summary_row() for r in runs], summary_columns)
    if episodes:
        write_csv(out / "episodes.csv", [row for r in runs for row in r.episode_rows()],
                  episode_columns)


def read_compare(out_dir: str | os.PathLike, cost_bound: float) -> list[CompareRun]:
    """The runs of a finished comparison, rebuilt from its CSV files (to re-plot).

    The exact files do not store ĉ; pass the problem's (``env.unwrapped.cmdp.cost_bound``).
    """
    out = Path(out_dir)
    grouped: dict[tuple[str, bool, bool, bool, int], list[dict[str, Any]]] = defaultdict(list)
    rows = read_csv(out / "episodes.csv")
    exact = not rows or "expected_cost" in rows[0]
    cost_key, value_key = ("expected_cost", "expected_value") if exact else \
        ("realised_cost", "realised_return")
    for e in rows:
        grouped[(e["agent"], e["shielded"], e["mixing"], e["masking"], e["seed"])].append(e)
    runs = []
    for row in read_csv(out / "summary.csv"):
        mine = grouped[(row["agent"], row["shielded"], row["mixing"], row["masking"],
                        row["seed"])]
        runs.append(CompareRun(row["agent"], row["shielded"], row["seed"], float(cost_bound),
                               np.array([e[cost_key] for e in mine]),
                               np.array([e[value_key] for e in mine]),
                               [e["mode"] for e in mine], row["overrides"],
                               mixing=row["mixing"], masking=row["masking"],
                               weights=np.array([e["mixing_weight"] for e in mine]),
                               final_lambda=row["final_lambda"], exact=exact))
    return runs


def format_compare(runs: Sequence[CompareRun]) -> str:
    """The comparison's summary as an aligned text table (one row per configuration), after
    :data:`MONTE_CARLO_NOTE` when the numbers are Monte-Carlo estimates."""
    columns, _ = result_columns(runs)
    rows = [[f"{v:.6g}" if isinstance(v, float) else str(v) for v in r.summary_row().values()]
            for r in runs]
    widths = [max(len(c), *(len(row[i]) for row in rows)) if rows else len(c)
              for i, c in enumerate(columns)]
    lines = [MONTE_CARLO_NOTE] if columns is COMPARE_MC_SUMMARY_COLUMNS else []
    lines += ["  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True))]
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) for row in rows]
    return "\n".join(lines)

