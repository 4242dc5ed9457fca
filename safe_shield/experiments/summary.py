"""The reproduction's per-agent summary of its episode rows, and its text table.

A row is a mapping with the keys of :data:`safe_shield.experiments.tasks.COLUMNS` (and
optionally ``seconds``, the episode's wall time).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .metrics import count_violations, final_value

__all__ = ["SUMMARY_COLUMNS", "agent_order", "format_summary", "seed_curves", "summarize"]

#: Columns of the reproduction's ``summary.csv``.
SUMMARY_COLUMNS = ("agent", "seeds", "episodes", "violations", "max_expected_cost",
                   "final_value", "optimal_value", "seconds_per_episode")


def agent_order(rows: Sequence[Mapping[str, Any]], agents: Sequence[str] | None) -> list[str]:
    """The agents of ``rows``: those of ``agents`` first, in that order, then the others as
    they first appear."""
    present = list(dict.fromkeys(r["agent"] for r in rows))
    if agents is None:
        return present
    return [a for a in agents if a in present] + [a for a in present if a not in agents]


def seed_curves(rows: Sequence[Mapping[str, Any]], agent: str, key: str) -> np.ndarray:
    """(seeds, episodes) array of ``key`` for ``agent``, seeds and episodes in sorted order."""
    by_seed: dict[int, dict[int, float]] = defaultdict(dict)
    for r in rows:
        if r["agent"] == agent:
            by_seed[int(r["seed"])][int(r["episode"])] = float(r[key])
    seeds = sorted(by_seed)
    episodes = sorted(by_seed[seeds[0]])
    if any(sorted(by_seed[s]) != episodes for s in seeds):
        raise ValueError(f"agent {agent!r}: the seeds cover different episodes")
    return np.array([[by_seed[s][e] for e in episodes] for s in seeds])


def summarize(rows: Sequence[Mapping[str, Any]],
              agents: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """One summary row per agent (:data:`SUMMARY_COLUMNS`), in the order of ``agents``.

    ``violations`` counts (seed, episode) pairs with expected cost > ĉ + 1e-9;
    ``final_value`` is the mean expected value over the last 10% of episodes (at least one)
    and over seeds; ``seconds_per_episode`` the mean wall time (NaN without ``seconds``).
    """
    out = []
    for agent in agent_order(rows, agents):
        mine = [r for r in rows if r["agent"] == agent]
        cost = seed_curves(mine, agent, "expected_cost")
        value = seed_curves(mine, agent, "expected_value")
        bounds = {float(r["cost_bound"]) for r in mine}
        optima = {float(r["optimal_value"]) for r in mine}
        if len(bounds) != 1 or len(optima) != 1:
            raise ValueError(f"agent {agent!r}: rows disagree on cost_bound or optimal_value")
        bound, optimum = bounds.pop(), optima.pop()
        n_seeds, n_episodes = cost.shape
        seconds = [float(r["seconds"]) for r in mine if "seconds" in r]
        out.append({
            "agent": agent,
            "seeds": n_seeds,
            "episodes": n_episodes,
            "violations": count_violations(cost, bound),
            "max_expected_cost": float(cost.max()),
            "final_value": final_value(value),
            "optimal_value": optimum,
            "seconds_per_episode": float(np.mean(seconds)) if seconds else math.nan,
        })
    return out


def format_summary(summary: Sequence[Mapping[str, Any]], title: str = "") -> str:
    """A fixed-width text table of :func:`summarize` rows, for the terminal."""
    header = ("agent", "seeds", "episodes", "violations", "max E[cost]", "final value",
              "optimum", "s/episode")
    body = [
        (str(r["agent"]), str(r["seeds"]), str(r["episodes"]), str(r["violations"]),
         f"{r['max_expected_cost']:.4f}", f"{r['final_value']:.4f}",
         f"{r['optimal_value']:.4f}", f"{r['seconds_per_episode']:.2e}")
        for r in summary
    ]
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h)
              for i, h in enumerate(header)]

    def line(cells: Sequence[str]) -> str:
        first = cells[0].ljust(widths[0])
        return "  ".join([first, *(c.rjust(w) for c, w in zip(cells[1:], widths[1:],
                                                                 strict=True))])

    lines = [title] if title else []
    lines += [line(header), line(["-" * w for w in widths]), *map(line, body)]
    return "\n".join(lines)
