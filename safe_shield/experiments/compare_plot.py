"""The comparison's learning curves: shield on and off side by side, mean over seeds.

Drawn on a bare matplotlib ``Figure`` (Agg), leaving pyplot's global backend and state alone,
and written atomically.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from .._io import atomic_open
from .compare_results import COMPARE_SUMMARY_COLUMNS, CompareRun, result_columns

__all__ = ["plot_compare"]


_COMPARE_COLOURS = {"ppo": "tab:blue", "ppo-lagrangian": "tab:cyan", "a2c": "tab:purple",
                    "a2c-lagrangian": "tab:pink", "dqn": "tab:orange",
                    "dqn-lagrangian": "tab:red", "alwayssafe": "tab:green"}
_COMPARE_WIDTHS = {"ppo": 2.6, "a2c": 1.8, "dqn": 2.2, "alwayssafe": 3.0}
_COMPARE_LABELS = {"ppo": "PPO", "a2c": "A2C", "dqn": "DQN", "alwayssafe": "AlwaysSafe (π_α)"}


def _label(agent: str) -> str:
    base, _, variant = agent.partition("-")
    name = _COMPARE_LABELS.get(base, base)
    return f"{name}-Lagrangian" if variant == "lagrangian" else _COMPARE_LABELS.get(agent,
                                                                                    agent)


def plot_compare(runs: Sequence[CompareRun], path: str | os.PathLike, *, title: str = "",
                 quantity: str = "cost", optimum: float | None = None) -> None:
    """Learning curves, mean over seeds, shield on and off side by side: the expected cost
    per episode with ĉ dotted (``quantity="cost"``), or the expected value (``"value"``,
    with the ``optimum`` dotted if given); the realised ones, marked so, without the true
    CMDP.

    One curve per (agent, mixing, masking): colour by agent, dashed with mixing, dotted with
    masking. Curves are smoothed
    with a moving average of ``max(1, K // 100)`` episodes so that long runs stay legible;
    the window is stated in the axis label. Drawn on a bare matplotlib ``Figure``.
    """
    from matplotlib.figure import Figure

    if not runs:
        raise ValueError("no runs to plot")
    if quantity not in ("cost", "value"):
        raise ValueError(f"`quantity` must be 'cost' or 'value', got {quantity!r}")
    exact = result_columns(runs)[0] is COMPARE_SUMMARY_COLUMNS
    panels = [s for s in (True, False) if any(r.shielded == s for r in runs)]
    bound = runs[0].cost_bound
    fig = Figure(figsize=(6.4 * len(panels), 4.8), layout="constrained")
    axes = fig.subplots(1, len(panels), sharey=True, squeeze=False)[0]
    episodes = min(r.episodes for r in runs)
    window = max(1, episodes // 100)
    low, high = (0.0, bound) if quantity == "cost" else (math.inf, -math.inf)
    for ax, shielded in zip(axes, panels, strict=True):
        curves = dict.fromkeys((r.agent, r.mixing, r.masking) for r in runs
                               if r.shielded == shielded)
        for i, (agent, mixing, masking) in enumerate(curves):
            group = [(r.costs if quantity == "cost" else r.values)[:episodes] for r in runs
                     if (r.agent, r.shielded, r.mixing, r.masking)
                     == (agent, shielded, mixing, masking)]
            mean = np.mean(group, axis=0)
            if window > 1:
                mean = np.convolve(mean, np.ones(window) / window, mode="valid")
            x = np.arange(mean.size) + (window + 1) / 2  # window centre, episodes from 1
            low, high = min(low, float(mean.min())), max(high, float(mean.max()))
            base = agent.partition("-")[0]
            ax.plot(x, mean, color=_COMPARE_COLOURS.get(agent, f"C{i % 10}"),
                    ls=":" if masking else "--" if mixing else "-",
                    lw=_COMPARE_WIDTHS.get(base, 1.6) * (0.8 if "-" in agent else 1.0),
                    label=f"{_label(agent)}{' + mixing' if mixing else ''}"
                          f"{' + masking' if masking else ''} "
                          f"({len(group)} seed{'s' if len(group) > 1 else ''})")
        if quantity == "cost":
            ax.axhline(bound, color="black", ls=":", lw=1.2, zorder=3, label=f"ĉ = {bound:g}")
        elif optimum is not None:
            ax.axhline(optimum, color="black", ls=":", lw=1.2, zorder=3,
                       label=f"optimum = {optimum:.4g}")
            low, high = min(low, optimum), max(high, optimum)
        ax.set_title(f"shield {'on' if shielded else 'off'}")
        smooth = f", moving average of {window}" if window > 1 else ""
        ax.set_xlabel(f"episode{smooth}")
        ax.grid(alpha=0.3)
    what = {("cost", True): "expected cost of the executed policy",
            ("value", True): "expected value of the executed policy",
            ("cost", False): "realised episode cost (Monte Carlo)",
            ("value", False): "realised episode return (Monte Carlo)"}[(quantity, exact)]
    axes[0].set_ylabel(what)
    pad = 0.05 * ((high - low) or max(abs(high), 1.0))
    axes[0].set_ylim(low - pad, high + pad)  # curves at 0 stay visible
    legend: dict[str, Any] = {}
    for ax in axes:  # one legend below the panels, so that it hides no curve
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    fig.legend(legend.values(), legend.keys(), loc="outside lower center",
               ncol=min(len(legend), 4), fontsize=9, frameon=False)
    if title:
        fig.suptitle(f"{title}: {what} per episode (mean over seeds)")
    with atomic_open(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=120)
