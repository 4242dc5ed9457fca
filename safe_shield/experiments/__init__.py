"""The experiment layer (docs/design.md §9): the paper's reproduction and the comparison.

- :mod:`.setups`: the paper's three experiments (env, K, agents);
- :mod:`.rollout`: the one episode loop; :mod:`.builders`: the one place learners and shields
  are built from a :class:`~safe_shield.config.ConfidenceConfig`;
- :mod:`.tasks`: what a (setup, agent, seed) task is; :mod:`.task_files`: its CSV and
  checkpoint; :mod:`.task_runner`: running tasks, resumable; :mod:`.config_file`: a results
  folder's settings; :mod:`.runner`: :func:`run_experiment`, the tasks of some setups and seeds
  and their aggregates;
- :mod:`.compare`: shielded versus unshielded SB3 agents (plain and Lagrangian) and
  AlwaysSafe, with and without mixing (:func:`run_compare`), composed of :mod:`.problem` (the
  env or user setup it runs on) and :mod:`.configurations` (its configurations and their
  result files), training through :mod:`safe_shield.integrations.sb3`;
- :mod:`.user_setup`: a user's own problem (:class:`UserSetup`, :func:`load_setup`), which both
  commands take as ``--setup module:function``; :mod:`.toy_text`: the shipped setups of
  gymnasium's FrozenLake, CliffWalking and Taxi;
- :mod:`.executors`: where jobs of both run (in-process, local process pool, Ray);
- :mod:`.metrics` and :mod:`.results_csv`: the metrics and the CSV files of both;
  :mod:`.summary` and :mod:`.figure`: the reproduction's summary table and Figure 3;
  :mod:`.compare_results` and :mod:`.compare_plot`: the comparison's results and figure.

>>> from safe_shield.experiments import SETUP_KEYS
>>> SETUP_KEYS
('simple', 'factored', 'cliff')

``run_experiment(["factored"], seeds=3)`` runs every agent of the factored setup for the
paper's K = 5000 episodes with seeds 0, 1, 2 and writes ``results/factored/episodes.csv``,
``summary.csv`` and ``figure.png``; the ``safe-shield reproduce`` command does the same.
"""

from .compare import run_compare
from .executors import EXECUTORS, TaskFailure
from .figure import plot
from .results_csv import read_csv
from .runner import run_experiment
from .setups import SETUP_KEYS, SETUPS, Setup, get_setup
from .summary import SUMMARY_COLUMNS, format_summary, summarize
from .task_runner import optimal_value, run_task, run_tasks
from .tasks import COLUMNS, TASK_COLUMNS, Task
from .user_setup import SetupError, UserSetup, load_setup

__all__ = [
    "COLUMNS",
    "EXECUTORS",
    "SETUPS",
    "SETUP_KEYS",
    "SUMMARY_COLUMNS",
    "TASK_COLUMNS",
    "Setup",
    "SetupError",
    "Task",
    "TaskFailure",
    "UserSetup",
    "format_summary",
    "get_setup",
    "load_setup",
    "optimal_value",
    "plot",
    "read_csv",
    "run_compare",
    "run_experiment",
    "run_task",
    "run_tasks",
    "summarize",
]
