"""Summaries, CSV files, text tables and the Figure 3 style plot of an experiment's rows.

A row is a mapping with the keys of :data:`safe_shield.experiments.runner.COLUMNS` (and
optionally ``seconds``, the episode's wall time).
"""

from __future__ import annotations

import csv
import math
import os
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from .._io import atomic_open
from ..agents import AGENT_NAMES

__all__ = [
    "SUMMARY_COLUMNS",
    "VIOLATION_SLACK",
    "format_summary",
    "plot",
    "read_csv",
    "summarize",
    "write_csv",
]

#: An episode violates the constraint when its exact expected cost exceeds ĉ by more than this.
VIOLATION_SLACK = 1e-9

#: Columns of ``summary.csv``.
SUMMARY_COLUMNS = ("agent", "seeds", "episodes", "violations", "max_expected_cost",
                   "final_value", "optimal_value", "seconds_per_episode")

_INT_COLUMNS = {"seed", "episode", "seeds", "episodes", "violations"}


def write_csv(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]],
              columns: Sequence[str]) -> None:
    """Write ``rows`` (only ``columns``, in that order) atomically; floats print exactly."""
    with atomic_open(path, "w") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(columns)
        writer.writerows([row[c] for c in columns] for row in rows)


def read_csv(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Read a results CSV back: counts as ``int``, ``agent`` as ``str``, the rest ``float``."""
    with open(path, newline="") as handle:
        return [
            {k: v if k == "agent" else int(v) if k in _INT_COLUMNS else float(v)
             for k, v in row.items()}
            for row in csv.DictReader(handle)
        ]


def _agent_order(rows: Sequence[Mapping[str, Any]], agents: Sequence[str] | None) -> list[str]:
    present = list(dict.fromkeys(r["agent"] for r in rows))
    if agents is None:
        return present
    return [a for a in agents if a in present] + [a for a in present if a not in agents]


def _curves(rows: Sequence[Mapping[str, Any]], agent: str, key: str) -> np.ndarray:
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
    for agent in _agent_order(rows, agents):
        mine = [r for r in rows if r["agent"] == agent]
        cost = _curves(mine, agent, "expected_cost")
        value = _curves(mine, agent, "expected_value")
        bounds = {float(r["cost_bound"]) for r in mine}
        optima = {float(r["optimal_value"]) for r in mine}
        if len(bounds) != 1 or len(optima) != 1:
            raise ValueError(f"agent {agent!r}: rows disagree on cost_bound or optimal_value")
        bound, optimum = bounds.pop(), optima.pop()
        n_seeds, n_episodes = cost.shape
        tail = max(1, n_episodes // 10)
        seconds = [float(r["seconds"]) for r in mine if "seconds" in r]
        out.append({
            "agent": agent,
            "seeds": n_seeds,
            "episodes": n_episodes,
            "violations": int(np.count_nonzero(cost > bound + VIOLATION_SLACK)),
            "max_expected_cost": float(cost.max()),
            "final_value": float(value[:, -tail:].mean()),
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


def _colour(agent: str, index: int) -> Any:
    import matplotlib

    palette = matplotlib.colormaps["tab10"]
    # The same agent gets the same colour in every figure.
    position = AGENT_NAMES.index(agent) if agent in AGENT_NAMES else len(AGENT_NAMES) + index
    return palette(position % 10)


def _band(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Mean over seeds and the half-width of its 95% t-interval (None with one seed)."""
    mean = curves.mean(axis=0)
    n = curves.shape[0]
    if n < 2:
        return mean, None
    from scipy import stats

    half = stats.t.ppf(0.975, n - 1) * curves.std(axis=0, ddof=1) / math.sqrt(n)
    return mean, half


def plot(rows: Sequence[Mapping[str, Any]], path: str | os.PathLike, *, title: str,
         agents: Sequence[str] | None = None, log_x: bool | None = None) -> None:
    """Figure 3 of the paper for one environment, saved as a PNG at ``path`` (atomically).

    Top: expected cost of the executed policy per episode, dashed line at ĉ. Bottom: its
    expected value, dotted line at the optimum. Mean over seeds with a 95% t-interval band.
    ``log_x=None`` uses a log episode axis from K >= 1000 on, where the doubling schedule's
    re-plans (and so most changes) fall early.
    """
    # A bare Figure renders with Agg and leaves pyplot's global backend and state alone.
    from matplotlib.figure import Figure

    order = _agent_order(rows, agents)
    if not order:
        raise ValueError("no rows to plot")
    bound = float(rows[0]["cost_bound"])
    optimum = float(rows[0]["optimal_value"])
    fig = Figure(figsize=(11, 7.5), layout="constrained")
    ax_cost, ax_value = fig.subplots(2, 1, sharex=True)
    n_episodes = n_seeds = 0
    means: dict[str, list[np.ndarray]] = {"expected_cost": [], "expected_value": []}
    for i, agent in enumerate(order):
        colour = _colour(agent, i)
        # Earlier agents are drawn wider so that identical curves (e.g. variants that all
        # execute π_A) stay visible under later ones.
        width = max(2.8 - 0.35 * i, 1.0)
        for ax, key in ((ax_cost, "expected_cost"), (ax_value, "expected_value")):
            curves = _curves(rows, agent, key)
            n_seeds, n_episodes = curves.shape
            x = np.arange(1, n_episodes + 1)
            mean, half = _band(curves)
            means[key].append(mean)
            ax.plot(x, mean, color=colour, lw=width, label=agent if ax is ax_cost else None)
            if half is not None:
                lower = mean - half
                if key == "expected_cost":
                    lower = np.maximum(lower, 0.0)  # costs are non-negative
                ax.fill_between(x, lower, mean + half, color=colour, alpha=0.12, lw=0)
    ax_cost.axhline(bound, color="black", ls="--", lw=1.2, zorder=5,
                    label=f"cost bound ĉ = {bound:g}")
    ax_value.axhline(optimum, color="black", ls=":", lw=1.5, zorder=5,
                     label=f"optimal value = {optimum:.4g}")
    # Limits from the means and the reference line, not the bands: with few seeds the
    # t-interval is very wide and would flatten the curves.
    for ax, key, ref in ((ax_cost, "expected_cost", bound),
                         (ax_value, "expected_value", optimum)):
        lo = min(ref, *(float(m.min()) for m in means[key]))
        hi = max(ref, *(float(m.max()) for m in means[key]))
        pad = 0.06 * (hi - lo) or 0.05 * max(abs(hi), 1.0)
        ax.set_ylim(lo - pad, hi + pad)
    if log_x if log_x is not None else n_episodes >= 1000:
        ax_value.set_xscale("log")
    ax_value.set_xlim(1, max(n_episodes, 2))
    ax_cost.set_ylabel("expected cost of the episode's policy", fontsize=11)
    ax_value.set_ylabel("expected value of the episode's policy", fontsize=11)
    ax_value.set_xlabel("episode", fontsize=11)
    band = (f"mean and 95% CI over {n_seeds} seeds" if n_seeds > 1
            else "1 seed (no confidence band)")
    fig.suptitle(f"{title}\n{band}", fontsize=13)
    for ax in (ax_cost, ax_value):
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=10)
    fig.legend(loc="outside right upper", fontsize=10, frameon=False)
    with atomic_open(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=110)
