"""The user's own environment end to end: ``--setup module:function`` for compare and
reproduce, Monte-Carlo estimates without the true CMDP, messages that point to the fix, and
no hidden heavy work (slow builds, plans and resets are logged)."""

from __future__ import annotations

import logging
import math
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from safe_shield import AbstractSafetyModel, InvalidModelError, TabularCMDP
from safe_shield.cli import build_parser, main
from safe_shield.experiments import builders
from safe_shield.experiments.compare_results import (
    COMPARE_MC_EPISODE_COLUMNS,
    COMPARE_MC_SUMMARY_COLUMNS,
    COMPARE_SUMMARY_COLUMNS,
    MONTE_CARLO_NOTE,
)
from safe_shield.experiments.results_csv import read_csv
from safe_shield.experiments.user_setup import SetupError, parse_setup_args

ROOT = Path(__file__).resolve().parents[1]
LAKE = "safe_shield.experiments.toy_text:frozenlake4x4"

USER_MODULE = '''
from safe_shield.experiments.toy_text import frozenlake4x4
from safe_shield.experiments.user_setup import UserSetup


def lake_without_model(horizon: int = 8, reward_range: tuple | None = (0.0, 1.0)):
    """FrozenLake 4x4 whose true CMDP the user does not know."""
    known = frozenlake4x4(horizon=horizon)
    return UserSetup("lake, CMDP unknown", known.env, known.model, None, reward_range)


def lake_without_rewards(horizon: int = 8):
    return lake_without_model(horizon, None)
'''


@pytest.fixture()
def user_dir(tmp_path, monkeypatch):
    """A working directory holding the user's setup module, with the repository's examples
    importable (a fresh clone run from its root)."""
    (tmp_path / "my_lake_setups.py").write_text(textwrap.dedent(USER_MODULE))
    monkeypatch.syspath_prepend(str(ROOT))
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    sys.modules.pop("my_lake_setups", None)


# --- --setup-arg --------------------------------------------------------------------------------

def test_setup_arguments_are_parsed_as_numbers_and_booleans():
    assert parse_setup_args(["horizon=50", "cost_bound=0.1", "slippery=false", "rainy=True",
                             "map_name=8x8", "name=none"]) == \
        {"horizon": 50, "cost_bound": 0.1, "slippery": False, "rainy": True,
         "map_name": "8x8", "name": None}
    assert isinstance(parse_setup_args(["horizon=50"])["horizon"], int)


@pytest.mark.parametrize(("pairs", "match"), [
    (["horizon"], "not key=value"),
    (["2x=3"], "not a keyword name"),
    (["horizon=5", "horizon=6"], "given twice"),
])
def test_bad_setup_arguments_are_named(pairs, match):
    with pytest.raises(SetupError, match=match):
        parse_setup_args(pairs)


def test_cli_setup_options(capsys):
    args = build_parser().parse_args(["compare", "--setup", LAKE, "--setup-arg", "horizon=8",
                                      "--setup-arg", "slippery=false", "--mixing", "on,off"])
    assert (args.setup, args.setup_arg, args.mixing) == (LAKE, ["horizon=8", "slippery=false"],
                                                         [True, False])
    with pytest.raises(SystemExit) as info:
        main(["compare", "--setup", LAKE, "--setup-arg", "horizon"])
    assert info.value.code == 2 and "not key=value" in capsys.readouterr().err
    assert main(["compare", "--setup", LAKE, "--env", "AlwaysSafe/Simple-v0"]) == 2
    assert "not both" in capsys.readouterr().err
    assert main(["compare", "--setup", LAKE, "--setup-arg", "horizon=8",
                 "--setup-arg", "horizon=9"]) == 2
    assert "given twice" in capsys.readouterr().err


def test_an_env_without_model_points_to_setup(tmp_path, capsys):
    argv = ["compare", "--env", "FrozenLake-v1", "--agents", "ppo", "--seeds", "1",
            "--episodes", "2", "--out", str(tmp_path), "--no-progress"]
    try:
        code = main(argv)
    except ValueError as error:  # before the CLI turns errors into messages
        message = str(error)
    else:
        assert code != 0
        message = capsys.readouterr().err
    assert "FrozenLake-v1" in message and "--setup module:function" in message
    assert "safe_shield.experiments.toy_text:frozenlake4x4" in message
    assert not (tmp_path / "summary.csv").exists()


# --- compare on a user setup ------------------------------------------------------------------

def test_compare_on_a_setup_with_its_cmdp_is_exact(tmp_path, capsys, monkeypatch):
    pytest.importorskip("stable_baselines3")
    monkeypatch.syspath_prepend(str(ROOT))
    out = tmp_path / "lake"
    argv = ["compare", "--setup", LAKE, "--setup-arg", "horizon=8", "--agents",
            "ppo,alwayssafe", "--shield", "on,off", "--seeds", "1", "--episodes", "6",
            "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert MONTE_CARLO_NOTE not in printed
    rows = read_csv(out / "summary.csv")
    assert tuple(rows[0]) == COMPARE_SUMMARY_COLUMNS and len(rows) == 4
    for row in rows:
        if row["shielded"] or row["agent"] == "alwayssafe":
            assert row["violations"] == 0, row
    config = (out / "config.json").read_text()
    assert LAKE in config and '"horizon": 8' in config


def test_compare_without_the_cmdp_reports_monte_carlo_estimates(user_dir, capsys):
    pytest.importorskip("stable_baselines3")
    argv = ["compare", "--setup", "my_lake_setups:lake_without_model", "--agents",
            "ppo,alwayssafe", "--shield", "on,off", "--seeds", "1", "--episodes", "30",
            "--out", "mc", "--no-progress"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert MONTE_CARLO_NOTE in printed and "cannot be computed exactly" in printed
    summary = read_csv(user_dir / "mc" / "summary.csv")
    assert tuple(summary[0]) == COMPARE_MC_SUMMARY_COLUMNS and "violations" not in summary[0]
    episodes = read_csv(user_dir / "mc" / "episodes.csv")
    assert tuple(episodes[0]) == COMPARE_MC_EPISODE_COLUMNS
    from scipy import stats

    for row in summary:
        mine = [e for e in episodes if (e["agent"], e["shielded"]) ==
                (row["agent"], row["shielded"])]
        # Realised sums of per-step costs C̄ = P(hole | s, a) in [0, 2/3] and rewards in {0, 1}.
        costs = np.array([e["realised_cost"] for e in mine])
        returns = np.array([e["realised_return"] for e in mine])
        assert len(mine) == 30 and (costs >= 0).all() and (costs <= 8 * 2 / 3 + 1e-12).all()
        assert set(returns) <= {0.0, 1.0}
        for key, values in (("estimated_cost", costs[-3:]), ("estimated_value", returns[-3:])):
            half = stats.t.ppf(0.975, 2) * values.std(ddof=1) / math.sqrt(3)
            assert row[key] == pytest.approx(values.mean(), abs=1e-12)
            assert row[f"{key}_ci95"] == pytest.approx(half, abs=1e-12)
        assert row["cost_bound"] == 0.05


def test_alwayssafe_without_the_cmdp_needs_the_reward_range(user_dir):
    from safe_shield.experiments.compare import run_configuration

    with pytest.raises(SetupError, match="reward_range"):
        run_configuration(None, "alwayssafe", True, 0, 2,
                          setup="my_lake_setups:lake_without_rewards")


def test_alwayssafe_time_is_estimated_and_a_long_one_said_up_front(caplog):
    from safe_shield.experiments.problem import alwayssafe_estimate, load_problem, warn_if_long

    # S·A·(1 + ⌈log2(K·H)⌉) = 2·1·(1 + 4) = 10 plans at most, once per episode at most.
    assert alwayssafe_estimate(2, 1, 2, 5)[0] == 5
    assert alwayssafe_estimate(2, 1, 2, 1000)[0] == 2 * (1 + 11)
    sys.path.insert(0, str(ROOT))
    try:
        lake = load_problem(setup=LAKE)
        taxi = load_problem(setup="safe_shield.experiments.toy_text:taxi")
    finally:
        sys.path.remove(str(ROOT))
    with caplog.at_level(logging.WARNING, logger="safe_shield"):
        assert not warn_if_long(lake, 200)
        assert warn_if_long(taxi, 200)
    (record,) = [r for r in caplog.records if "AlwaysSafe" in r.getMessage()]
    assert "S=500" in record.getMessage() and "A=6" in record.getMessage()
    assert "H=50" in record.getMessage() and "min per configuration" in record.getMessage()


# --- reproduce on a user setup ------------------------------------------------------------------

def test_reproduce_runs_the_paper_agents_on_a_setup_with_its_cmdp(tmp_path, capsys,
                                                                   monkeypatch):
    from safe_shield.agents import AGENT_NAMES

    monkeypatch.syspath_prepend(str(ROOT))
    argv = ["reproduce", "--setup", LAKE, "--setup-arg", "horizon=3", "--episodes", "2",
            "--seeds", "1", "--workers", "1", "--out", str(tmp_path), "--no-progress"]
    assert main(argv) == 0
    assert f"user setup {LAKE}" in capsys.readouterr().out
    summary = read_csv(tmp_path / "frozenlake4x4" / "summary.csv")
    assert [r["agent"] for r in summary] == list(AGENT_NAMES)
    assert all(r["violations"] == 0 for r in summary if r["agent"] != "OptCMDP")
    assert (tmp_path / "frozenlake4x4" / "figure.png").is_file()


def test_reproduce_refuses_a_setup_without_its_cmdp(user_dir, capsys):
    assert main(["reproduce", "--setup", "my_lake_setups:lake_without_model", "--episodes", "2",
                 "--out", "r", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "safe-shield compare --setup" in err[0]
    with pytest.raises(SystemExit) as info:
        main(["reproduce", "--setup", LAKE])
    assert info.value.code == 2 and "--episodes" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["reproduce", "simple", "--setup", LAKE, "--episodes", "2"])
    assert info.value.code == 2


# --- from_cmdp points to the fix ----------------------------------------------------------------

def _taxi(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT))
    from safe_shield.experiments.toy_text import taxi_cost, taxi_position_phi

    env = gym.make("Taxi-v4", max_episode_steps=20)
    return env, TabularCMDP.from_env(env, taxi_cost(env), cost_bound=0.5), taxi_position_phi(env)


def test_irrelevance_error_says_a_terminal_state_needs_its_own_abstract_state(monkeypatch):
    env, cmdp, phi = _taxi(monkeypatch)
    # State 0: taxi at R with the passenger delivered there (absorbing); state 1: the taxi at
    # R, the passenger waiting there for G. South moves state 1 and not state 0.
    assert cmdp.terminal[0] and not cmdp.terminal[1]
    with pytest.raises(InvalidModelError) as info:
        AbstractSafetyModel.from_cmdp(cmdp, phi)
    message = str(info.value)
    assert "ground states 0 and 1 share abstract state 0" in message
    assert "reach abstract state 0 with probability 1 and 0" in message
    assert "state 0 is terminal (absorbing" in message and "state 1 is not" in message
    assert "give the terminal states their own abstract state" in message


def test_irrelevance_error_says_where_the_episode_ends(monkeypatch):
    env, cmdp, phi = _taxi(monkeypatch)
    phi = phi.copy()
    phi[cmdp.terminal] = phi.max() + 1  # the fix the first message suggests
    with pytest.raises(InvalidModelError) as info:
        AbstractSafetyModel.from_cmdp(cmdp, phi)
    message = str(info.value)
    # State 16 carries the passenger for R, whose drop-off there ends the episode; state 1's
    # drop-off does nothing.
    assert "ground states 1 and 16 share abstract state 0" in message
    assert "under action 5 the episode ends" in message
    assert "probability 0 from state 1 and 1 from state 16" in message
    assert "continuing_cmdp" in message


def test_a_cost_mismatch_with_a_terminal_state_is_named():
    # State 0 (live) costs 1 under both actions and moves to state 1, terminal (zero cost).
    t = np.zeros((2, 2, 2))
    t[:, :, 1] = 1.0
    cmdp = TabularCMDP(t, np.zeros((2, 2)), [[1.0, 1.0], [0.0, 0.0]], [1.0, 0.0], 2, 1.0,
                       [False, True])
    with pytest.raises(InvalidModelError, match=r"action 0 costs 1 and 0; state 1 is terminal"):
        AbstractSafetyModel.from_cmdp(cmdp, np.zeros(2, dtype=int))


def test_an_irrelevance_error_without_terminal_states_has_no_hint():
    t = np.zeros((2, 1, 2))
    t[0, 0, 0] = t[1, 0, 1] = 1.0
    cmdp = TabularCMDP(t, np.zeros((2, 1)), [[1.0], [0.0]], [0.5, 0.5], 2, 1.0)
    with pytest.raises(InvalidModelError) as info:
        AbstractSafetyModel.from_cmdp(cmdp, np.zeros(2, dtype=int))
    assert "costs 1 and 0" in str(info.value) and "terminal" not in str(info.value)


# --- no hidden heavy work -----------------------------------------------------------------------

def test_slow_builds_plans_and_resets_are_logged_with_time_and_size(monkeypatch, caplog):
    from safe_shield.config import DEFAULT_CONFIDENCE
    from safe_shield.experiments.rollout import run_episode
    from safe_shield.experiments.user_setup import load_setup

    monkeypatch.syspath_prepend(str(ROOT))
    setup = load_setup(LAKE, horizon=8)
    confidence = DEFAULT_CONFIDENCE.replace(planned_episodes=10)
    with caplog.at_level(logging.INFO, logger="safe_shield"):
        # At the default threshold (1 s) nothing here is slow: no false alarm.
        learner = builders.make_learner(confidence, "AlwaysSafe-alpha-tight", setup.cmdp,
                                        setup.model, seed=0)
        shield = builders.make_shield(confidence, setup.env, setup.model, learner, seed=0)
        run_episode(shield, learner, seed=0)
        assert not caplog.records
        monkeypatch.setattr(builders, "SLOW_SECONDS", 0.0)
        monkeypatch.setattr(builders, "_reported", set())
        builders.make_shield(confidence, setup.env, setup.model, learner, seed=0)
        run_episode(shield, learner)
        run_episode(shield, learner)
    messages = [(r.levelno, r.getMessage()) for r in caplog.records]
    build = [m for m in messages if m[1].startswith("building the shield")]
    assert build and build[0][0] == logging.WARNING
    assert "states=16, abstract_states=12, actions=4, horizon=8" in build[0][1]
    resets = [m for m in messages if "AlwaysSafe-alpha-tight: shield reset" in m[1]]
    # The first of a kind is a warning, the next ones information.
    assert len(resets) == 2 and [level for level, _ in resets] == [logging.WARNING,
                                                                   logging.INFO]
    assert " took " in resets[0][1] and "states=16, actions=4, horizon=8" in resets[0][1]


def test_log_if_slow_reports_only_above_the_threshold(monkeypatch, caplog):
    monkeypatch.setattr(builders, "_reported", set())
    with caplog.at_level(logging.INFO, logger="safe_shield"):
        assert not builders.log_if_slow("solve", 0.5, states=3)
        assert builders.log_if_slow("solve", 2.5, states=3, plan_seconds=None)
    (record,) = caplog.records
    assert record.getMessage() == "solve took 2.50 s (states=3)"
