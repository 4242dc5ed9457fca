"""The names this module held before it was split, for importers not moved yet.

Their homes: :mod:`.metrics` (violations, final value, intervals), :mod:`.results_csv`
(results CSV files), :mod:`.summary` (the reproduction's summary), :mod:`.figure` (Figure 3),
:mod:`.compare_results` (:class:`CompareRun` and the comparison's files) and
:mod:`.compare_plot` (the comparison's figure). New code imports from those.
"""

from __future__ import annotations

from .compare_plot import plot_compare
from .compare_results import (
    COMPARE_EPISODE_COLUMNS,
    COMPARE_MC_EPISODE_COLUMNS,
    COMPARE_MC_SUMMARY_COLUMNS,
    COMPARE_SUMMARY_COLUMNS,
    MONTE_CARLO_NOTE,
    CompareRun,
    format_compare,
    read_compare,
    write_compare,
)
from .figure import plot
from .metrics import count_violations, final_value, mean_interval
from .results_csv import CSV_KIND, CSV_VERSION, read_csv, write_csv
from .summary import SUMMARY_COLUMNS, format_summary, summarize

__all__ = [
    "COMPARE_EPISODE_COLUMNS",
    "COMPARE_MC_EPISODE_COLUMNS",
    "COMPARE_MC_SUMMARY_COLUMNS",
    "COMPARE_SUMMARY_COLUMNS",
    "CSV_KIND",
    "CSV_VERSION",
    "MONTE_CARLO_NOTE",
    "SUMMARY_COLUMNS",
    "CompareRun",
    "count_violations",
    "final_value",
    "format_compare",
    "format_summary",
    "mean_interval",
    "plot",
    "plot_compare",
    "read_compare",
    "read_csv",
    "summarize",
    "write_compare",
    "write_csv",
]
