"""run_compare: shielded agents never violate; unshielded SB3 agents do (Factored, ĉ = 0.1)."""

from __future__ import annotations

import argparse
import csv

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from safe_shield.experiments.compare import (  # noqa: E402
    EPISODE_COLUMNS,
    SUMMARY_COLUMNS,
    add_compare_parser,
    compare_main,
    run_compare,
    run_configuration,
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
    assert tuple(header) == SUMMARY_COLUMNS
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
    assert tuple(episodes[0]) == EPISODE_COLUMNS
    assert len(episodes) == 6 * 150
    for run in runs:
        mine = [e for e in episodes
                if e["agent"] == run.agent and e["shielded"] == str(run.shielded)]
        costs = np.array([float(e["expected_cost"]) for e in mine])
        assert np.sum(costs > run.cost_bound + 1e-9) == run.violations
        if run.shielded:
            assert {e["mode"] for e in mine} <= {"certified", "fallback"}
    assert (out / "expected_cost.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_configurations_are_reproducible():
    first = run_configuration(FACTORED, "ppo", True, 3, 40)
    second = run_configuration(FACTORED, "ppo", True, 3, 40)
    np.testing.assert_array_equal(first.costs, second.costs)
    np.testing.assert_array_equal(first.values, second.values)
    assert first.overrides == second.overrides


def test_cli_entry_and_parallel_workers(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_compare_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["compare", "--env", FACTORED, "--agents", "alwayssafe",
                              "--shield", "on,off", "--seeds", "2", "--episodes", "12",
                              "--out", str(tmp_path / "serial"), "--no-progress"])
    assert args.func is compare_main and args.shield == [True, False]
    assert compare_main(args) == 0
    assert "violations" in capsys.readouterr().out
    serial = _read(tmp_path / "serial" / "summary.csv")
    run_compare(FACTORED, agents=("alwayssafe",), seeds=2, episodes=12,
                out_dir=tmp_path / "parallel", workers=2, progress=False)
    assert _read(tmp_path / "parallel" / "summary.csv") == serial
    assert len(serial) == 4


def test_unknown_agent_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown agent"):
        run_compare(FACTORED, agents=("sac",), out_dir=tmp_path, progress=False)
