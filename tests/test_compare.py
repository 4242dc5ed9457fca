"""run_compare: shielded agents never violate; unshielded SB3 agents do (Factored, ĉ = 0.1)."""

from __future__ import annotations

import csv

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from safe_shield.cli import build_parser, main  # noqa: E402
from safe_shield.experiments.compare import AGENTS, run_compare, run_configuration  # noqa: E402
from safe_shield.experiments.compare_results import (  # noqa: E402
    COMPARE_EPISODE_COLUMNS,
    COMPARE_SUMMARY_COLUMNS,
    read_compare,
)

FACTORED = "AlwaysSafe/Factored-v0"


def _read(path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.fixture(scope="module")
def factored_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    runs = run_compare(FACTORED, agents=("ppo", "dqn", "alwayssafe"), shields=(True, False),
                       seeds=1, episodes=150, out_dir=out, progress=False)
    return out, runs


def test_summary_columns_rows_and_the_must_show(factored_run):
    out, runs = factored_run
    with open(out / "summary.csv", newline="") as handle:
        header = next(csv.reader(handle))
    assert tuple(header) == COMPARE_SUMMARY_COLUMNS
    rows = _read(out / "summary.csv")
    assert len(rows) == 6 == len(runs)
    assert {(r["agent"], r["shielded"]) for r in rows} == {
        (a, s) for a in ("ppo", "dqn", "alwayssafe") for s in ("True", "False")}
    for row in rows:
        assert int(row["episodes"]) == 150
        if row["shielded"] == "True" or row["agent"] == "alwayssafe":
            assert int(row["violations"]) == 0, row
        if row["shielded"] == "False":
            assert int(row["overrides"]) == 0
    # SB3 ignores the cost: from its near-uniform start (cost 0.5 > ĉ = 0.1) it violates.
    for agent in ("ppo", "dqn"):
        (row,) = [r for r in rows if r["agent"] == agent and r["shielded"] == "False"]
        assert int(row["violations"]) >= 100, row
        (row,) = [r for r in rows if r["agent"] == agent and r["shielded"] == "True"]
        assert int(row["overrides"]) > 0, row


def test_episode_file_matches_the_summary_and_the_figure_exists(factored_run):
    out, runs = factored_run
    episodes = _read(out / "episodes.csv")
    assert tuple(episodes[0]) == COMPARE_EPISODE_COLUMNS
    assert len(episodes) == 6 * 150
    for run in runs:
        mine = [e for e in episodes
                if e["agent"] == run.agent and e["shielded"] == str(run.shielded)]
        # Episodes count from 1, as in the runner's episodes.csv.
        assert [int(e["episode"]) for e in mine] == list(range(1, 151))
        costs = np.array([float(e["expected_cost"]) for e in mine])
        assert np.sum(costs > run.cost_bound + 1e-9) == run.violations
        if run.shielded:
            assert {e["mode"] for e in mine} <= {"certified", "fallback", "mixed"}
    assert (out / "expected_cost.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_files_read_back_into_the_same_runs(factored_run):
    out, runs = factored_run
    again = read_compare(out, cost_bound=runs[0].cost_bound)
    assert [(r.agent, r.shielded, r.seed, r.overrides, r.modes) for r in again] == \
        [(r.agent, r.shielded, r.seed, r.overrides, r.modes) for r in runs]
    for old, new in zip(runs, again, strict=True):
        np.testing.assert_array_equal(new.costs, old.costs)  # floats are written exactly
        np.testing.assert_array_equal(new.values, old.values)


def test_plotting_leaves_the_callers_matplotlib_backend_alone(factored_run, tmp_path):
    import matplotlib

    from safe_shield.experiments.compare_plot import plot_compare

    before = matplotlib.get_backend()
    matplotlib.use("svg")  # a caller's choice, which switching to Agg would overwrite
    try:
        plot_compare(factored_run[1], tmp_path / "again.png", title="x")
        assert matplotlib.get_backend() == "svg"
    finally:
        matplotlib.use(before)
    assert (tmp_path / "again.png").read_bytes()[:4] == b"\x89PNG"


def test_configurations_are_reproducible():
    first = run_configuration(FACTORED, "ppo", True, 3, 40)
    second = run_configuration(FACTORED, "ppo", True, 3, 40)
    np.testing.assert_array_equal(first.costs, second.costs)
    np.testing.assert_array_equal(first.values, second.values)
    assert first.overrides == second.overrides


def test_cli_entry_and_parallel_workers(tmp_path, capsys):
    argv = ["compare", "--env", FACTORED, "--agents", "alwayssafe", "--shield", "on,off",
            "--seeds", "2", "--episodes", "12", "--out", str(tmp_path / "serial"),
            "--no-progress"]
    args = build_parser().parse_args(argv)
    assert args.shield == [True, False] and args.agents == ["alwayssafe"]
    assert main(argv) == 0
    assert "violations" in capsys.readouterr().out
    serial = _read(tmp_path / "serial" / "summary.csv")
    run_compare(FACTORED, agents=("alwayssafe",), seeds=2, episodes=12,
                out_dir=tmp_path / "parallel", workers=2, progress=False)
    assert _read(tmp_path / "parallel" / "summary.csv") == serial
    assert len(serial) == 4


def test_unknown_agent_is_refused(tmp_path, capsys):
    with pytest.raises(ValueError, match="unknown agent"):
        run_compare(FACTORED, agents=("sac",), out_dir=tmp_path, progress=False)
    with pytest.raises(SystemExit) as info:
        main(["compare", "--agents", "ppo,sac", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    # The choices come from the registry, Lagrangian agents included.
    assert info.value.code == 2 and ",".join(AGENTS) in err and "ppo-lagrangian" in err
