"""Figure 3 of the paper for one setup: expected cost and value per episode, by agent.

Drawn on a bare matplotlib ``Figure`` (Agg), leaving pyplot's global backend and state alone,
and written atomically.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .._io import atomic_open
from ..agents import AGENT_NAMES
from .summary import agent_order, seed_curves

__all__ = ["plot"]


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

    order = agent_order(rows, agents)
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
            curves = seed_curves(rows, agent, key)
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
