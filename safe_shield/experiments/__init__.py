"""Reproduce the paper's experiments (§5, Figure 3): setups, resumable runner, reports.

>>> from safe_shield.experiments import SETUP_KEYS
>>> SETUP_KEYS
('simple', 'factored', 'cliff')

``run_experiment(["factored"], seeds=3)`` runs every agent of the factored setup for the
paper's K = 5000 episodes with seeds 0, 1, 2 and writes ``results/factored/episodes.csv``,
``summary.csv`` and ``figure.png``; the ``safe-shield reproduce`` command does the same.
"""

from .report import SUMMARY_COLUMNS, format_summary, plot, read_csv, summarize
from .runner import COLUMNS, TASK_COLUMNS, Task, optimal_value, run_experiment, run_task
from .setups import SETUP_KEYS, SETUPS, Setup, get_setup

__all__ = [
    "COLUMNS",
    "SETUPS",
    "SETUP_KEYS",
    "SUMMARY_COLUMNS",
    "TASK_COLUMNS",
    "Setup",
    "Task",
    "format_summary",
    "get_setup",
    "optimal_value",
    "plot",
    "read_csv",
    "run_experiment",
    "run_task",
    "summarize",
]
