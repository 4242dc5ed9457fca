"""Metrics, CSV files, text tables and figures of the reproduction and of the comparison.

The metrics both share (docs/design.md §9): an episode *violates* the constraint when the exact
expected cost of its executed policy exceeds ĉ(1 + BOUND_RTOL) (:func:`count_violations`); the
*final value* is the mean expected value over the last 10% of episodes
(:func:`final_value`).

- The reproduction: a row is a mapping with the keys of
  :data:`safe_shield.experiments.runner.COLUMNS` (and optionally ``seconds``, the episode's
  wall time); :func:`summarize`, :func:`format_summary` and :func:`plot` (Figure 3).
- The comparison: one :class:`CompareRun` per (agent, shield, mixing, seed) configuration;
  :func:`write_compare`, :func:`read_compare`, :func:`format_compare` and
  :func:`plot_compare`. With the true CMDP its numbers are exact; without it (a user setup
  that has none) they are Monte-Carlo estimates from the realised episodes, and no violation
  can be counted (:data:`COMPARE_MC_SUMMARY_COLUMNS`).

Every file is written atomically; every CSV with a ``.sha256`` checksum sidecar that
:func:`read_csv` verifies (``safe_shield._io``; the CSV itself stays plain for pandas and
``csv``). Figures are drawn on a bare matplotlib ``Figure`` (Agg), leaving pyplot's global
backend and state alone.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._io import atomic_open, read_checked, write_checked
from ..agents import AGENT_NAMES
from ..errors import DamagedFileError
from ..tolerances import BOUND_RTOL

__all__ = [
    "COMPARE_EPISODE_COLUMNS",
    "COMPARE_MC_EPISODE_COLUMNS",
    "COMPARE_MC_SUMMARY_COLUMNS",
    "COMPARE_SUMMARY_COLUMNS",
    "MONTE_CARLO_NOTE",
    "SUMMARY_COLUMNS",
    "CompareRun",
    "count_violations",
    "final_value",
    "format_compare",
    "mean_interval",
    "format_summary",
    "plot",
    "plot_compare",
    "read_compare",
    "read_csv",
    "summarize",
    "write_compare",
    "write_csv",
]

#: Columns of the reproduction's ``summary.csv``.
SUMMARY_COLUMNS = ("agent", "seeds", "episodes", "violations", "max_expected_cost",
                   "final_value", "optimal_value", "seconds_per_episode")
#: Columns of the comparison's ``summary.csv``, one row per configuration (exact evaluation).
#: ``certified_fraction``: the agent's own share of the last 10% of episodes (mean of the
#: mixing weights: 1 certified, λ a mixed plan, 0 a fallback; NaN unshielded);
#: ``final_lambda``: λ after the last episode (NaN without the Lagrangian).
COMPARE_SUMMARY_COLUMNS = ("agent", "shielded", "mixing", "seed", "episodes", "violations",
                           "final_value", "certified_fraction", "final_lambda", "overrides")
#: Columns of the comparison's ``episodes.csv``; ``episode`` counts from 1, as the runner's;
#: ``mixing_weight`` is the shield's λ of the episode (NaN unshielded).
COMPARE_EPISODE_COLUMNS = ("agent", "shielded", "mixing", "seed", "episode", "expected_cost",
                           "expected_value", "mode", "mixing_weight")
#: ``summary.csv`` without the true CMDP: means over the last 10% of episodes of the realised
#: cost and return with the half-widths of their 95% t-intervals; no violations.
COMPARE_MC_SUMMARY_COLUMNS = ("agent", "shielded", "mixing", "seed", "episodes",
                              "estimated_cost", "estimated_cost_ci95", "cost_bound",
                              "estimated_value", "estimated_value_ci95", "certified_fraction",
                              "final_lambda", "overrides")
#: ``episodes.csv`` without the true CMDP: the realised sums of each episode.
COMPARE_MC_EPISODE_COLUMNS = ("agent", "shielded", "mixing", "seed", "episode",
                              "realised_cost", "realised_return", "mode", "mixing_weight")
#: The line that goes with every Monte-Carlo table.
MONTE_CARLO_NOTE = (
    "Monte-Carlo estimates: without the true CMDP each episode's cost and return are its "
    "realised sums and violations of the expected-cost bound cannot be computed exactly; "
    "estimated_* are means over the last 10% of episodes with 95% t-interval half-widths.")

_INT_COLUMNS = {"seed", "episode", "seeds", "episodes", "violations", "overrides"}
_STR_COLUMNS = {"agent", "mode"}
_BOOL_COLUMNS = {"shielded", "mixing"}


def count_violations(costs: np.ndarray, bound: float) -> int:
    """Episodes whose exact expected cost exceeds ``bound`` by more than BOUND_RTOL of it.

    The acceptance slack also has a part relative to the cost scale H·max C̄
    (:func:`~safe_shield.tolerances.cost_slack`), which a result file does not record; only
    a plan within ~1e-12 of the cost scale above ĉ(1 + BOUND_RTOL) counts as a violation
    here and not at acceptance."""
    return int(np.count_nonzero(np.asarray(costs) > bound * (1.0 + BOUND_RTOL)))


def _tail(values: np.ndarray) -> np.ndarray:
    """The last 10% of episodes (the last axis), at least one."""
    return values[..., -max(1, values.shape[-1] // 10):]


def final_value(values: np.ndarray) -> float:
    """Mean of ``values`` (episodes on the last axis) over the last 10% of episodes, at least
    one; NaN without episodes."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape[-1] == 0:
        return math.nan
    return float(_tail(values).mean())


def mean_interval(samples: np.ndarray) -> tuple[float, float]:
    """Mean of ``samples`` and the half-width of its 95% t-interval (NaN below two samples,
    0 when they are all equal)."""
    x = np.asarray(samples, dtype=np.float64).ravel()
    if x.size == 0:
        return math.nan, math.nan
    if x.size < 2:
        return float(x.mean()), math.nan
    from scipy import stats

    half = stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size)
    return float(x.mean()), float(half)


#: Kind and format version of a results CSV (named in its ``.sha256`` sidecar).
CSV_KIND, CSV_VERSION = "results-csv", 1
_CSV_REMEDY = "delete it and run the command that wrote it again"


def write_csv(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]],
              columns: Sequence[str]) -> None:
    """Write ``rows`` (only ``columns``, in that order) atomically, with a checksum sidecar
    ``<name>.sha256``; floats print exactly."""
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows([row[c] for c in columns] for row in rows)
    write_checked(path, text.getvalue(), kind=CSV_KIND, version=CSV_VERSION)


def _parse(column: str, text: str) -> Any:
    if column in _STR_COLUMNS:
        return text
    if column in _BOOL_COLUMNS:
        if text not in ("True", "False"):
            raise ValueError(f"column {column!r} holds {text!r}, not True or False")
        return text == "True"
    return int(text) if column in _INT_COLUMNS else float(text)


def read_csv(path: str | os.PathLike, *, verify: bool = True) -> list[dict[str, Any]]:
    """Read a results CSV back: counts as ``int``, ``shielded`` as ``bool``, ``agent`` and
    ``mode`` as ``str``, the rest ``float``.

    With ``verify`` (the default) the file must match its checksum sidecar and every row
    must be complete, else :class:`~safe_shield.errors.DamagedFileError`; ``verify=False``
    reads a CSV without its sidecar (a copy, or one edited by hand).
    """
    if verify:
        text = read_checked(path, kind=CSV_KIND, version=CSV_VERSION, remedy=_CSV_REMEDY)
    else:
        text = Path(path).read_text(encoding="utf-8")
    reader = csv.DictReader(io.StringIO(text, newline=""))
    rows = []
    for line, row in enumerate(reader, start=2):
        try:
            if None in row or None in row.values():
                raise ValueError("a field too many or too few")
            rows.append({k: _parse(k, v) for k, v in row.items()})
        except ValueError as error:
            raise DamagedFileError(path, f"line {line} is not a row ({error})",
                                   _CSV_REMEDY) from None
    return rows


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


# --- the comparison ---------------------------------------------------------------------------

#: The share of the agent's own policy in an episode of each mode when no weight is stored.
_MODE_WEIGHTS = {"certified": 1.0, "fallback": 0.0}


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
        return float(_tail(np.asarray(self.weights, dtype=np.float64)).mean())

    def summary_row(self) -> dict[str, Any]:
        """The row of ``summary.csv`` (:data:`COMPARE_SUMMARY_COLUMNS`, or
        :data:`COMPARE_MC_SUMMARY_COLUMNS` without the true CMDP)."""
        row: dict[str, Any] = {"agent": self.agent, "shielded": self.shielded,
                               "mixing": self.mixing, "seed": self.seed,
                               "episodes": self.episodes}
        if self.exact:
            row.update(violations=self.violations, final_value=self.final_value)
        else:
            cost, cost_half = mean_interval(_tail(self.costs))
            value, value_half = mean_interval(_tail(self.values))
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
                 "seed": self.seed, "episode": k + 1, cost_key: float(cost),
                 value_key: float(value), "mode": str(mode), "mixing_weight": float(weight)}
                for k, (cost, value, mode, weight) in enumerate(zip(
                    self.costs, self.values, modes, self.weights, strict=True))]


def _columns(runs: Sequence[CompareRun]) -> tuple[tuple[str, ...], tuple[str, ...]]:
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
    summary_columns, episode_columns = _columns(runs)
    write_csv(out / "summary.csv", [r.summary_row() for r in runs], summary_columns)
    if episodes:
        write_csv(out / "episodes.csv", [row for r in runs for row in r.episode_rows()],
                  episode_columns)


def read_compare(out_dir: str | os.PathLike, cost_bound: float) -> list[CompareRun]:
    """The runs of a finished comparison, rebuilt from its CSV files (to re-plot).

    The exact files do not store ĉ; pass the problem's (``env.unwrapped.cmdp.cost_bound``).
    """
    out = Path(out_dir)
    grouped: dict[tuple[str, bool, bool, int], list[dict[str, Any]]] = defaultdict(list)
    rows = read_csv(out / "episodes.csv")
    exact = not rows or "expected_cost" in rows[0]
    cost_key, value_key = ("expected_cost", "expected_value") if exact else \
        ("realised_cost", "realised_return")
    for e in rows:
        grouped[(e["agent"], e["shielded"], e["mixing"], e["seed"])].append(e)
    runs = []
    for row in read_csv(out / "summary.csv"):
        mine = grouped[(row["agent"], row["shielded"], row["mixing"], row["seed"])]
        runs.append(CompareRun(row["agent"], row["shielded"], row["seed"], float(cost_bound),
                               np.array([e[cost_key] for e in mine]),
                               np.array([e[value_key] for e in mine]),
                               [e["mode"] for e in mine], row["overrides"],
                               mixing=row["mixing"],
                               weights=np.array([e["mixing_weight"] for e in mine]),
                               final_lambda=row["final_lambda"], exact=exact))
    return runs


def format_compare(runs: Sequence[CompareRun]) -> str:
    """The comparison's summary as an aligned text table (one row per configuration), after
    :data:`MONTE_CARLO_NOTE` when the numbers are Monte-Carlo estimates."""
    columns, _ = _columns(runs)
    rows = [[f"{v:.6g}" if isinstance(v, float) else str(v) for v in r.summary_row().values()]
            for r in runs]
    widths = [max(len(c), *(len(row[i]) for row in rows)) if rows else len(c)
              for i, c in enumerate(columns)]
    lines = [MONTE_CARLO_NOTE] if columns is COMPARE_MC_SUMMARY_COLUMNS else []
    lines += ["  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True))]
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) for row in rows]
    return "\n".join(lines)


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

    One curve per (agent, mixing): colour by agent, dashed with mixing. Curves are smoothed
    with a moving average of ``max(1, K // 100)`` episodes so that long runs stay legible;
    the window is stated in the axis label. Drawn on a bare matplotlib ``Figure``.
    """
    from matplotlib.figure import Figure

    if not runs:
        raise ValueError("no runs to plot")
    if quantity not in ("cost", "value"):
        raise ValueError(f"`quantity` must be 'cost' or 'value', got {quantity!r}")
    exact = _columns(runs)[0] is COMPARE_SUMMARY_COLUMNS
    panels = [s for s in (True, False) if any(r.shielded == s for r in runs)]
    bound = runs[0].cost_bound
    fig = Figure(figsize=(6.4 * len(panels), 4.8), layout="constrained")
    axes = fig.subplots(1, len(panels), sharey=True, squeeze=False)[0]
    episodes = min(r.episodes for r in runs)
    window = max(1, episodes // 100)
    low, high = (0.0, bound) if quantity == "cost" else (math.inf, -math.inf)
    for ax, shielded in zip(axes, panels, strict=True):
        curves = dict.fromkeys((r.agent, r.mixing) for r in runs if r.shielded == shielded)
        for i, (agent, mixing) in enumerate(curves):
            group = [(r.costs if quantity == "cost" else r.values)[:episodes] for r in runs
                     if (r.agent, r.shielded, r.mixing) == (agent, shielded, mixing)]
            mean = np.mean(group, axis=0)
            if window > 1:
                mean = np.convolve(mean, np.ones(window) / window, mode="valid")
            x = np.arange(mean.size) + (window + 1) / 2  # window centre, episodes from 1
            low, high = min(low, float(mean.min())), max(high, float(mean.max()))
            base = agent.partition("-")[0]
            ax.plot(x, mean, color=_COMPARE_COLOURS.get(agent, f"C{i % 10}"),
                    ls="--" if mixing else "-",
                    lw=_COMPARE_WIDTHS.get(base, 1.6) * (0.8 if "-" in agent else 1.0),
                    label=f"{_label(agent)}{' + mixing' if mixing else ''} "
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
