"""Real signals to a real ``safe-shield reproduce`` with a pool of workers.

Each test starts ``python -m safe_shield.cli reproduce factored ... --workers 2`` in its own
session, waits for its two pool workers, signals it and then reads ``/proc`` (Linux) to see
which of the processes it started are still alive.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="reads /proc to find the pool's workers")

ROOT = Path(__file__).resolve().parents[2]
#: Long enough (about ten seconds on two cores) that every signal lands mid-run.
COMMAND = ["reproduce", "factored", "--seeds", "6", "--episodes", "600", "--no-progress"]


def _status(pid: int) -> dict[str, str]:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return {}
    return dict(line.split(":\t", 1) for line in text.splitlines() if ":\t" in line)


def _alive(pid: int) -> bool:
    """Running or sleeping; a zombie (exited, not yet reaped by its new parent) is dead."""
    state = _status(pid).get("State", "")
    return bool(state) and state[0] not in "ZX"


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and _status(int(entry.name)).get("PPid", "").strip() == str(pid):
            found.append(int(entry.name))
    return found


def _workers(pid: int) -> list[int]:
    """The pool's spawned workers among ``pid``'s children (not multiprocessing's tracker)."""
    workers = []
    for child in _children(pid):
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        except (FileNotFoundError, ProcessLookupError):
            continue
        if b"spawn_main" in cmdline and b"resource_tracker" not in cmdline:
            workers.append(child)
    return workers


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT), str(ROOT / "envs"), os.environ.get("PYTHONPATH", "")]))


def _interruptible() -> None:
    """In the child before exec: SIGINT back to its default. A test run launched in the
    background of a non-interactive shell inherits SIGINT ignored, and a command started so
    rightly keeps ignoring it; the test is about a command started from a terminal."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(out: Path, workers: int = 2) -> tuple[subprocess.Popen, list[int]]:
    """Start the command and wait until its workers run tasks; returns it and all children."""
    proc = subprocess.Popen([sys.executable, "-m", "safe_shield.cli", *COMMAND, "--workers",
                             str(workers), "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env(),
                            start_new_session=True, preexec_fn=_interruptible)
    deadline = time.monotonic() + 60
    while len(_workers(proc.pid)) < (workers if workers > 1 else 0):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the pool's workers never started"
        time.sleep(0.05)
    # Both workers have started importing; once the first task finished they all run tasks.
    runs = out / "factored" / "runs"
    while not (runs.is_dir() and any(runs.glob("*.csv"))):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no task finished"
        time.sleep(0.05)
    return proc, _children(proc.pid)


def _wait_gone(pids: list[int], seconds: float) -> list[int]:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        alive = [p for p in pids if _alive(p)]
        if not alive:
            return []
        time.sleep(0.05)
    return [p for p in pids if _alive(p)]


def _cleanup(proc: subprocess.Popen, pids: list[int]) -> None:
    for pid in [proc.pid, *pids]:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)
    proc.communicate()


def test_workers_die_with_a_killed_parent(tmp_path: Path) -> None:
    proc, children = _start(tmp_path / "out")
    try:
        assert len(children) >= 2  # the workers (and multiprocessing's resource tracker)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        survivors = _wait_gone(children, 3.0)
        assert survivors == [], f"children {survivors} outlived their parent"
    finally:
        _cleanup(proc, children)


@pytest.mark.parametrize(("signum", "whole_group", "code", "workers"), [
    (signal.SIGINT, True, 130, 2),   # Ctrl-C in a terminal: the whole foreground group
    (signal.SIGINT, False, 130, 2),
    (signal.SIGTERM, False, 143, 2),  # kill, a batch system's timeout
    (signal.SIGTERM, False, 143, 1),  # the tasks run in the command's own process
])
def test_a_signal_stops_the_run_promptly_with_one_line(tmp_path: Path, signum: int,
                                                      whole_group: bool, code: int,
                                                      workers: int) -> None:
    out = tmp_path / "out"
    proc, children = _start(out, workers)
    try:
        finished = {p: p.stat().st_mtime_ns for p in (out / "factored" / "runs").glob("*.csv")}
        sent = time.monotonic()
        if whole_group:
            os.killpg(proc.pid, signum)
        else:
            os.kill(proc.pid, signum)
        _, err = proc.communicate(timeout=10)
        took = time.monotonic() - sent
        assert took < 3.0, f"exited {took:.1f} s after the signal"
        assert proc.returncode == code, err
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1, err
        assert "Traceback" not in err
        assert "re-run the same command" in lines[0] and "finished tasks are kept" in lines[0]
        assert _wait_gone(children, 3.0) == []
    finally:
        _cleanup(proc, children)
    if signum == signal.SIGTERM and workers == 2:
        # What the line promises: the same command finishes the run, keeping finished tasks.
        again = subprocess.run([sys.executable, "-m", "safe_shield.cli", *COMMAND,
                                "--workers", "2", "--out", str(out)], capture_output=True,
                               text=True, env=_env(), timeout=300)
        assert again.returncode == 0, again.stderr
        assert {p: p.stat().st_mtime_ns for p in finished} == finished
        episodes = (out / "factored" / "episodes.csv").read_text().splitlines()
        tasks = len(list((out / "factored" / "runs").glob("*.csv")))
        assert tasks % 6 == 0 and len(episodes) == 1 + tasks * 600
