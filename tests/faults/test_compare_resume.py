"""`safe-shield compare` resumes like `reproduce`: a finished configuration is kept in its own
sealed result file, skipped on a re-run, and summary.csv is rebuilt from all of them; a folder
of other settings is refused. The kill is a real SIGKILL of a real CLI process."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safe_shield.experiments.compare import run_compare
from safe_shield.experiments.configurations import Configuration

ROOT = Path(__file__).resolve().parents[2]
FACTORED = "AlwaysSafe/Factored-v0"
SEEDS, EPISODES = 4, 600


def _summary(out: Path) -> list[dict[str, str]]:
    with open(out / "summary.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def _compare(out: Path) -> list[str]:
    return [sys.executable, "-m", "safe_shield.cli", "compare", "--env", FACTORED, "--agents",
            "alwayssafe", "--shield", "on", "--seeds", str(SEEDS), "--episodes", str(EPISODES),
            "--out", str(out), "--workers", "1", "--no-progress"]


def test_killed_compare_resumes_without_rerunning_finished_configurations(tmp_path: Path):
    """Before: nothing but summary.csv was written before the end, and a re-run started over,
    rewriting summary.csv with fewer rows than had finished."""
    out = tmp_path / "compare"
    results = [out / "runs" / f"alwayssafe__shield-on__mixing-on__seed{seed}.run"
               for seed in range(SEEDS)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get(
        "PYTHONPATH", "")])}
    proc = subprocess.Popen(_compare(out), cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not results[0].exists():
            if proc.poll() is not None:
                pytest.fail(f"ended before a result file appeared: {proc.stderr.read()}")
            assert time.monotonic() < deadline
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    done = [p for p in results if p.exists()]
    assert 1 <= len(done) < SEEDS, "the kill came too late to test resumption"
    stamps = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in done}
    # The kill may land between a result file and the summary rebuilt from it.
    before = _summary(out) if (out / "summary.csv").exists() else []
    assert len(before) in (len(done) - 1, len(done))

    rerun = subprocess.run(_compare(out), cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    # Not re-run, not rewritten.
    assert {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in done} == stamps
    assert all(p.exists() for p in results)
    after = _summary(out)
    assert [int(r["seed"]) for r in after] == list(range(SEEDS))
    assert after[:len(before)] == before  # the finished rows, unchanged
    assert not list(out.rglob("*.tmp"))
    assert results == [Configuration(FACTORED, "alwayssafe", True, seed, EPISODES).result_path(
        out) for seed in range(SEEDS)]


def test_compare_rerun_adds_configurations_and_rebuilds_the_summary(tmp_path: Path):
    first = run_compare(FACTORED, agents=("alwayssafe",), shields=(True, False), seeds=1,
                        episodes=15, out_dir=tmp_path, progress=False)
    kept = Configuration(FACTORED, "alwayssafe", False, 0, 15).result_path(tmp_path)
    stamp = kept.stat().st_mtime_ns
    second = run_compare(FACTORED, agents=("alwayssafe",), shields=(True, False), seeds=2,
                         episodes=15, out_dir=tmp_path, progress=False)
    assert kept.stat().st_mtime_ns == stamp
    assert len(second) == 4 and len(_summary(tmp_path)) == 4
    # The configurations of the first run come back as they were computed.
    old = {(r.agent, r.shielded, r.seed): r for r in first}
    for run in second:
        if run.seed == 0:
            assert run.costs.tolist() == old[(run.agent, run.shielded, 0)].costs.tolist()
            assert run.modes == old[(run.agent, run.shielded, 0)].modes
            assert run.overrides == old[(run.agent, run.shielded, 0)].overrides


@pytest.mark.parametrize("other", [{"episodes": 16}, {"fallback": "least-cost"},
                                   {"env_id": "AlwaysSafe/Simple-v0"}])
def test_compare_refuses_a_folder_of_other_settings(tmp_path: Path, other: dict):
    settings = {"env_id": FACTORED, "episodes": 15, "fallback": "optimistic"}
    run_compare(agents=("alwayssafe",), shields=(True,), seeds=1, out_dir=tmp_path,
                progress=False, **settings)
    with pytest.raises(ValueError, match="another configuration"):
        run_compare(agents=("alwayssafe",), shields=(True,), seeds=1, out_dir=tmp_path,
                    progress=False, **{**settings, **other})
