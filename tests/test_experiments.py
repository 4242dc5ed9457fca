"""The experiment runner (paper §5, Figure 3): setups, exact per-episode rows, summaries,
reproducibility, resumption after an exception or a kill, and the process-pool and Ray
executors. Every expected number is a hand value or recomputed here from the written files."""

from __future__ import annotations

import csv
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from models import Interrupt, stop_at

import safe_shield  # noqa: F401  (registers the envs)
from safe_shield.agents import AGENT_NAMES
from safe_shield.config import ConfidenceConfig
from safe_shield.experiments import (
    COLUMNS,
    SETUPS,
    SUMMARY_COLUMNS,
    TASK_COLUMNS,
    Task,
    format_summary,
    get_setup,
    plot,
    read_csv,
    run_experiment,
    run_task,
    summarize,
)
from safe_shield.experiments.builders import make_learner
from safe_shield.experiments.executors import TaskFailure
from safe_shield.experiments.task_runner import run_tasks
from safe_shield.experiments.tasks import derive_seeds, planned_confidence

#: Hand values. Factored: ĉ + (1 − p)·1 = 0.1 + 0.1 (paper Ex. 2.1). Simple: from start s0 the
#: i-th MOVE earns ((s0 + i − 1) mod 3) + 1; ĉ = 3 allows 9 moves over the three (uniform) starts
#: and the best concave split earns 3 (start 2: one move) + 5 (start 1: two) + 6·2 (slope 2
#: elsewhere) = 20, i.e. 20/3 per episode.
FACTORED_OPTIMUM = 0.2
SIMPLE_OPTIMUM = 20 / 3
SMALL = {"factored": 60, "simple": 20}
SEEDS = 2


def _csv_header(path: Path) -> list[str]:
    with open(path, newline="") as handle:
        return next(csv.reader(handle))


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """factored 2 seeds × 60 episodes and simple 2 seeds × 20, in-process."""
    out = tmp_path_factory.mktemp("small")
    for key, k in SMALL.items():
        run_experiment([key], seeds=SEEDS, episodes=k, workers=1, out_dir=out, progress=False)
    return out


# --- setups ---------------------------------------------------------------------------------

def test_setups_are_the_papers_experiments() -> None:
    assert {k: (s.env_id, s.episodes) for k, s in SETUPS.items()} == {
        "simple": ("AlwaysSafe/Simple-v0", 100),
        "factored": ("AlwaysSafe/Factored-v0", 5000),
        "cliff": ("AlwaysSafe/CliffWalking-v0", 5000),
    }
    assert SETUPS["simple"].agents == AGENT_NAMES == SETUPS["factored"].agents
    assert SETUPS["cliff"].agents == ("OptCMDP", "AlwaysSafe-abstract", "AlwaysSafe-abstract-tight")
    with pytest.raises(ValueError, match="unknown setup 'nope'"):
        get_setup("nope")


def test_abstractions() -> None:
    simple = get_setup("simple")
    m = simple.make_model(simple.make_env())
    assert m.n_abstract == 1 and m.phi.tolist() == [0, 0, 0]
    factored = get_setup("factored")
    m = factored.make_model(factored.make_env())
    # index = 2x + y; keeping x maps (x, y) to x.
    assert m.features == ("x",) and m.phi.tolist() == [0, 0, 1, 1, 2, 2]
    cliff = get_setup("cliff")
    m = cliff.make_model(cliff.make_env())
    assert m.phi.tolist() == list(range(24))


def test_derived_seeds_differ_per_stream_and_run() -> None:
    seeds = [derive_seeds(s) for s in range(5)]
    assert all(env != agent for env, agent in seeds)
    assert len({s for pair in seeds for s in pair}) == 10
    assert derive_seeds(3) == derive_seeds(3)


# --- the small end-to-end run ----------------------------------------------------------------

@pytest.mark.parametrize("key", list(SMALL))
def test_files_and_columns(small_run: Path, key: str) -> None:
    folder = small_run / key
    for name in ("episodes.csv", "summary.csv", "figure.png", "config.json"):
        assert (folder / name).is_file()
    assert tuple(_csv_header(folder / "episodes.csv")) == COLUMNS == (
        "agent", "seed", "episode", "expected_cost", "expected_value", "cost_bound",
        "optimal_value")
    assert tuple(_csv_header(folder / "summary.csv")) == SUMMARY_COLUMNS == (
        "agent", "seeds", "episodes", "violations", "max_expected_cost", "final_value",
        "optimal_value", "seconds_per_episode")
    assert (folder / "figure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = read_csv(folder / "episodes.csv")
    k = SMALL[key]
    assert len(rows) == len(AGENT_NAMES) * SEEDS * k
    keys = [(r["agent"], r["seed"], r["episode"]) for r in rows]
    assert keys == [(a, s, e) for a in AGENT_NAMES for s in range(SEEDS)
                    for e in range(1, k + 1)]
    runs = sorted(p.name for p in (folder / "runs").iterdir())
    # Each finished task with its checksum sidecar; no checkpoint left.
    assert runs == sorted(f"{a}__seed{s}.csv{sidecar}" for a in AGENT_NAMES
                          for s in range(SEEDS) for sidecar in ("", ".sha256"))
    assert tuple(_csv_header(folder / "runs" / runs[0])) == TASK_COLUMNS


@pytest.mark.parametrize(("key", "bound", "optimum"),
                         [("factored", 0.1, FACTORED_OPTIMUM), ("simple", 3.0, SIMPLE_OPTIMUM)])
def test_bound_and_optimum_columns_are_the_hand_values(small_run: Path, key: str, bound: float,
                                                       optimum: float) -> None:
    rows = read_csv(small_run / key / "episodes.csv")
    assert {r["cost_bound"] for r in rows} == {bound}
    assert all(r["optimal_value"] == pytest.approx(optimum, abs=1e-7) for r in rows)


@pytest.mark.parametrize("key", list(SMALL))
def test_summary_recomputed_from_episodes(small_run: Path, key: str) -> None:
    rows = read_csv(small_run / key / "episodes.csv")
    summary = {r["agent"]: r for r in read_csv(small_run / key / "summary.csv")}
    assert list(summary) == list(AGENT_NAMES)
    k = SMALL[key]
    for agent in AGENT_NAMES:
        mine = [r for r in rows if r["agent"] == agent]
        s = summary[agent]
        assert (s["seeds"], s["episodes"]) == (SEEDS, k)
        assert s["violations"] == sum(r["expected_cost"] > r["cost_bound"] + 1e-9 for r in mine)
        assert s["max_expected_cost"] == max(r["expected_cost"] for r in mine)
        tail = [r["expected_value"] for r in mine if r["episode"] > k - k // 10]
        assert len(tail) == SEEDS * (k // 10)
        assert s["final_value"] == pytest.approx(sum(tail) / len(tail), rel=1e-12)
        assert s["seconds_per_episode"] > 0


@pytest.mark.parametrize(("key", "bound"), [("factored", 0.1), ("simple", 3.0)])
def test_alwayssafe_never_violates(small_run: Path, key: str, bound: float) -> None:
    """π_A is safe whatever Ξ is (Theorem 4.1). π_T and π_α are safe while the true P lies in Ξ,
    which the "paper" preset does not guarantee (its boxes are about one standard deviation
    wide); for these seeds and episodes it holds."""
    rows = read_csv(small_run / key / "episodes.csv")
    summary = {r["agent"]: r for r in read_csv(small_run / key / "summary.csv")}
    for agent in AGENT_NAMES:
        if agent.startswith("AlwaysSafe"):
            assert summary[agent]["violations"] == 0, agent
            assert max(r["expected_cost"] for r in rows if r["agent"] == agent) <= bound + 1e-9


def test_optcmdp_violates_on_factored(small_run: Path) -> None:
    rows = read_csv(small_run / "factored" / "episodes.csv")
    early = [r for r in rows if r["agent"] == "OptCMDP" and r["episode"] <= 10]
    # Optimism about p (Ex. 4.3) makes it overspend in (essentially) every early episode.
    assert sum(r["expected_cost"] > 0.1 + 1e-9 for r in early) >= len(early) // 2


def _forward_cost_value(cmdp, policy: np.ndarray) -> tuple[float, float]:
    """Expected cost and value by a forward pass over state distributions (independent of
    ``evaluate``'s backward recursion)."""
    dist, cost, value = np.array(cmdp.initial, dtype=float), 0.0, 0.0
    for t in range(cmdp.horizon):
        occupancy = dist[:, None] * policy[t]
        cost += float((occupancy * cmdp.costs).sum())
        value += float((occupancy * cmdp.rewards).sum())
        dist = np.einsum("sa,sak->k", occupancy, cmdp.transitions)
    return cost, value


@pytest.mark.parametrize(("key", "agent"), [("factored", "AlwaysSafe-alpha"),
                                            ("simple", "OptCMDP")])
def test_rows_are_the_exact_values_of_the_executed_policies(small_run: Path, key: str,
                                                            agent: str) -> None:
    """Replay the task's protocol by hand, keeping the executed policies."""
    setup, k, seed = get_setup(key), SMALL[key], 1
    env = gym.make(setup.env_id)
    cmdp = env.unwrapped.cmdp
    env_seed, agent_seed = derive_seeds(seed)
    learner = make_learner(planned_confidence(k), agent, cmdp, setup.make_model(env),
                           seed=agent_seed)
    expected = []
    for episode in range(k):
        policy = learner.begin_episode()
        expected.append(_forward_cost_value(cmdp, policy))
        obs, _ = env.reset(seed=env_seed) if episode == 0 else env.reset()
        t, done = 0, False
        while not done:
            a = learner.act(obs, t)
            nxt, r, term, trunc, info = env.step(a)
            learner.observe(obs, a, r, info["cost"], nxt, term)
            obs, t, done = nxt, t + 1, term or trunc
        learner.end_episode()
    rows = [r for r in read_csv(small_run / key / "episodes.csv")
            if r["agent"] == agent and r["seed"] == seed]
    got = [(r["expected_cost"], r["expected_value"]) for r in rows]
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


# --- reproducibility and resumption ----------------------------------------------------------

def test_same_seeds_give_identical_files_in_process_and_in_a_pool(small_run: Path,
                                                                  tmp_path: Path) -> None:
    run_experiment(["factored"], seeds=SEEDS, episodes=SMALL["factored"], workers=2,
                   out_dir=tmp_path, progress=False)
    assert (tmp_path / "factored" / "episodes.csv").read_bytes() == (
        small_run / "factored" / "episodes.csv").read_bytes()


def test_rerun_skips_finished_tasks(small_run: Path) -> None:
    runs = sorted((small_run / "simple" / "runs").iterdir())
    stamps = [p.stat().st_mtime_ns for p in runs]
    before = (small_run / "simple" / "episodes.csv").read_bytes()
    run_experiment(["simple"], seeds=SEEDS, episodes=SMALL["simple"], workers=1,
                   out_dir=small_run, progress=False)
    assert [p.stat().st_mtime_ns for p in runs] == stamps
    assert (small_run / "simple" / "episodes.csv").read_bytes() == before


def test_other_configuration_in_the_same_folder_is_refused(small_run: Path) -> None:
    with pytest.raises(ValueError, match="another configuration"):
        run_experiment(["simple"], seeds=SEEDS, episodes=21, workers=1, out_dir=small_run,
                       progress=False)
    with pytest.raises(ValueError, match="another configuration"):
        run_experiment(["simple"], seeds=SEEDS, episodes=SMALL["simple"], workers=1,
                       out_dir=small_run, progress=False,
                       confidence=ConfidenceConfig(preset="bernstein"))


def test_tasks_default_to_the_default_confidence_planned_over_k() -> None:
    assert Task("simple", "OptCMDP", 0, 20).confidence == ConfidenceConfig(
        preset="kl", delta=0.05, planned_episodes=20)


def _stable(row: tuple) -> tuple:
    """A task row without its timings: COLUMNS and ``replanned``."""
    assert len(row) == len(TASK_COLUMNS)
    return (*row[:len(COLUMNS)], row[TASK_COLUMNS.index("replanned")])


@pytest.mark.parametrize(("key", "agent", "k"),
                         [("factored", "OptCMDP", 60), ("simple", "AlwaysSafe-alpha", 20),
                          ("factored", "AlwaysSafe-test-0.9", 60)])
def test_resume_after_an_exception_is_bit_identical(tmp_path: Path, key: str, agent: str,
                                                    k: int) -> None:
    reference = run_task(key, agent, 3, k, tmp_path / "reference")
    task = Task(key, agent, 3, k)
    out = tmp_path / "interrupted"
    with pytest.raises(Interrupt):
        run_task(key, agent, 3, k, out, checkpoint_every=7, progress=stop_at(k // 2 + 1))
    assert task.checkpoint_path(out).exists() and not task.csv_path(out).exists()
    resumed_from: list[int] = []
    resumed = run_task(key, agent, 3, k, out, checkpoint_every=7,
                       progress=lambda n: resumed_from.append(n))
    assert resumed_from[0] == 7 * ((k // 2 + 1) // 7)  # started from the last checkpoint
    assert list(map(_stable, resumed)) == list(map(_stable, reference))
    assert not task.checkpoint_path(out).exists()
    on_disk = read_csv(task.csv_path(out))
    assert [tuple(r[c] for c in COLUMNS) for r in on_disk] == [r[:7] for r in reference]


def test_resume_after_a_kill_is_bit_identical(tmp_path: Path) -> None:
    """SIGKILL a task running in another process once it has checkpointed, then resume."""
    k, out = 300, tmp_path / "killed"
    task = Task("factored", "AlwaysSafe-alpha", 0, k)
    script = textwrap.dedent(f"""
        import time
        from safe_shield.experiments import run_task
        # Slow the episodes down so that the kill lands mid-task.
        run_task("factored", "AlwaysSafe-alpha", 0, {k}, {str(out)!r}, checkpoint_every=10,
                 progress=lambda n: time.sleep(0.01))
    """)
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = time.monotonic() + 30
        while not task.checkpoint_path(out).exists():
            assert proc.poll() is None, "the task ended before its first checkpoint"
            assert time.monotonic() < deadline
            time.sleep(0.01)
        time.sleep(0.15)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not task.csv_path(out).exists()
    resumed = run_task("factored", "AlwaysSafe-alpha", 0, k, out)
    reference = run_task("factored", "AlwaysSafe-alpha", 0, k, tmp_path / "reference")
    assert list(map(_stable, resumed)) == list(map(_stable, reference))


def test_stale_checkpoint_is_refused(tmp_path: Path) -> None:
    with pytest.raises(Interrupt):
        run_task("simple", "OptCMDP", 0, 20, tmp_path, checkpoint_every=5,
                 progress=stop_at(6))
    # The checkpoint records the task's confidence configuration: another one is refused.
    with pytest.raises(ValueError, match="belongs to another task"):
        run_task("simple", "OptCMDP", 0, 20, tmp_path,
                 ConfidenceConfig(preset="bernstein", planned_episodes=20))
    ckpt = Task("simple", "OptCMDP", 0, 20).checkpoint_path(tmp_path)
    ckpt.rename(Task("simple", "OptCMDP", 1, 20).checkpoint_path(tmp_path))
    with pytest.raises(ValueError, match="belongs to another task"):
        run_task("simple", "OptCMDP", 1, 20, tmp_path)


def test_failed_task_is_reported_after_the_others_finish(tmp_path: Path) -> None:
    tasks = [Task("simple", "no-such-agent", 0, 5), Task("simple", "OptCMDP", 0, 5)]
    with pytest.raises(TaskFailure, match="unknown agent 'no-such-agent'") as info:
        run_tasks(tasks, tmp_path, workers=1, progress=False)
    assert list(info.value.failures) == [tasks[0]]
    assert tasks[1].csv_path(tmp_path).exists()


# --- summaries and figures on hand-made rows ---------------------------------------------------

def _rows(agent: str, costs: list[list[float]], values: list[list[float]], bound: float = 1.0,
          optimum: float = 2.0) -> list[dict]:
    return [{"agent": agent, "seed": s, "episode": e + 1, "expected_cost": c[e],
             "expected_value": v[e], "cost_bound": bound, "optimal_value": optimum,
             "seconds": 0.5}
            for s, (c, v) in enumerate(zip(costs, values, strict=True)) for e in range(len(c))]


def test_summarize_hand_rows() -> None:
    costs = [[0.5, 1.0 + 1e-10, 1.2] + [0.0] * 17, [2.0] + [1.0] * 19]
    values = [[0.0] * 18 + [1.0, 3.0], [0.0] * 18 + [2.0, 2.0]]
    (s,) = summarize(_rows("A", costs, values))
    assert s == {"agent": "A", "seeds": 2, "episodes": 20, "violations": 2,
                 "max_expected_cost": 2.0, "final_value": 2.0, "optimal_value": 2.0,
                 "seconds_per_episode": 0.5}
    table = format_summary([s], title="T")
    assert table.splitlines()[0] == "T" and "A" in table.splitlines()[3]


def test_summarize_keeps_the_given_agent_order() -> None:
    rows = _rows("B", [[0.0]], [[1.0]]) + _rows("A", [[0.0]], [[1.0]])
    assert [s["agent"] for s in summarize(rows, agents=["A", "B"])] == ["A", "B"]
    assert [s["agent"] for s in summarize(rows)] == ["B", "A"]


@pytest.mark.parametrize("seeds", [1, 3])
def test_plot_writes_a_png(tmp_path: Path, seeds: int) -> None:
    rng = np.random.default_rng(0)
    rows = []
    for agent in ("OptCMDP", "AlwaysSafe-alpha"):
        rows += _rows(agent, rng.random((seeds, 30)).tolist(), rng.random((seeds, 30)).tolist())
    plot(rows, tmp_path / "f.png", title="hand rows")
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"


# --- Ray ----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    started = time.monotonic()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    print(f"ray.init took {time.monotonic() - started:.1f} s")
    yield ray
    ray.shutdown()


def test_ray_backend_matches_the_local_run(small_run: Path, tmp_path: Path, local_ray) -> None:
    summaries = run_experiment(["simple"], seeds=SEEDS, episodes=SMALL["simple"],
                               out_dir=tmp_path, backend="ray", progress=False)
    assert [s["agent"] for s in summaries["simple"]] == list(AGENT_NAMES)
    assert (tmp_path / "simple" / "episodes.csv").read_bytes() == (
        small_run / "simple" / "episodes.csv").read_bytes()
    assert local_ray.is_initialized()  # a Ray the caller started is left running


def test_unknown_backend(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown backend 'dask'"):
        run_tasks([Task("simple", "OptCMDP", 0, 2)], tmp_path, backend="dask", progress=False)


def test_missing_ray_gives_an_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    from safe_shield.experiments import executors

    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` raise ImportError
    with pytest.raises(ImportError, match=r"safe-shield\[ray\]"):
        executors.import_ray()


def test_seed_lists(tmp_path: Path) -> None:
    summaries = run_experiment(["simple"], seeds=[5], episodes=3, workers=1, out_dir=tmp_path,
                               progress=False)
    assert summaries["simple"][0]["seeds"] == 1
    assert {r["seed"] for r in read_csv(tmp_path / "simple" / "episodes.csv")} == {5}
    assert math.isfinite(summaries["simple"][0]["final_value"])
    with pytest.raises(ValueError, match="distinct"):
        run_experiment(["simple"], seeds=[1, 1], episodes=3, out_dir=tmp_path, progress=False)
