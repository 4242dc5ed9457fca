"""Long LP solves stay under control: a time limit, and signals that stop HiGHS at once.

Two long programs, both built in a fraction of a second and taking well over 30 s to solve
on this machine (measured; the tests never let them run that long):

- a random LP (``max c·v, A v <= b, v >= 0`` with positive A: feasible and bounded),
  2,000 x 4,000 at 3 % density: dual simplex (at most ``IPM_COLUMNS`` columns);
- LP4 on a random 40-state, 4-action CMDP with horizon 15 and 5 abstract states, boxes of
  half-width 0.05 around its transitions: 98,700 columns, the interior-point path.

HiGHS checks for interrupts and its time limit between iterations (here at most 0.6 s apart,
the first check after 0.2-0.6 s of presolve), so both stop well within the 2 s asserted.
"""

from __future__ import annotations

import functools
import os
import signal
import threading
import time

import numpy as np
import pytest

from safe_shield import AbstractSafetyModel, ConfidenceSet
from safe_shield.errors import SolverError
from safe_shield.experiments.executors import run_jobs
from safe_shield.lp.formulation import LinearProgram
from safe_shield.lp.programs import lp4
from safe_shield.lp.solvers import IPM_COLUMNS, get_time_limit, set_time_limit, time_limit
from safe_shield.lp.status import SolverStatus

main_thread_only = pytest.mark.skipif(
    threading.current_thread() is not threading.main_thread(),
    reason="signal handlers run in the main thread only")


@functools.cache
def _random_lp(rows: int = 2000, columns: int = 4000, density: float = 0.03
               ) -> tuple[LinearProgram, int]:
    """The random LP and its number of distinct nonzero entries."""
    rng = np.random.default_rng(0)
    k = int(rows * columns * density)
    r, c = rng.integers(0, rows, k), rng.integers(0, columns, k)
    lp = LinearProgram("RANDOM", sense="max")
    v = lp.add_variables("v", (columns,), ("j",))
    lp.add_constraints("A", r, c, rng.uniform(0.1, 1.0, k), np.full(rows, -np.inf),
                       rng.uniform(1.0, 2.0, rows), np.arange(rows)[:, None], ("i",))
    lp.add_objective(v, rng.uniform(0.0, 1.0, columns))
    # Repeated (row, column) pairs are summed into one entry, all positive.
    return lp, np.unique(r * columns + c).size


@functools.cache
def _big_lp4(n_states: int = 40, n_actions: int = 4, horizon: int = 15, n_abstract: int = 5,
             successors: int = 3) -> LinearProgram:
    """LP4 of a random model: each abstract successor block is reached through
    ``successors`` of its ground states, and Ξ is a box of half-width 0.05 on that support."""
    rng = np.random.default_rng(1)
    phi = np.arange(n_states) % n_abstract
    abstract_t = rng.dirichlet(np.full(n_abstract, 0.5), size=(n_abstract, n_actions))
    abstract_c = rng.uniform(0.0, 1.0, (n_abstract, n_actions))
    t = np.zeros((n_states, n_actions, n_states))
    for s in range(n_states):
        for a in range(n_actions):
            for b in range(n_abstract):
                pick = rng.choice(np.flatnonzero(phi == b), size=successors, replace=False)
                t[s, a, pick] += abstract_t[phi[s], a, b] * rng.dirichlet(np.ones(successors))
    on = t > 0
    box = ConfidenceSet(np.where(on, np.clip(t - 0.05, 0, 1), 0.0),
                        np.where(on, np.clip(t + 0.05, 0, 1), 0.0), estimate=t,
                        reward=rng.uniform(0.0, 1.0, (n_states, n_actions)))
    model = AbstractSafetyModel(phi, abstract_t, abstract_c, np.full(n_abstract, 1 / n_abstract),
                                horizon, 0.5 * horizon)
    return lp4(box, model, np.full(n_states, 1 / n_states))


def _program(path: str) -> LinearProgram:
    return _random_lp()[0] if path == "simplex" else _big_lp4()


def _signal_after(seconds: float, signum: int) -> list[float]:
    """Send ``signum`` to this process after ``seconds``; the list gets the time it was sent."""
    sent: list[float] = []

    def fire() -> None:
        sent.append(time.monotonic())
        os.kill(os.getpid(), signum)

    threading.Timer(seconds, fire).start()
    return sent


@main_thread_only
@pytest.mark.parametrize("path", ["simplex", "ipm"])
def test_ctrl_c_stops_a_long_highs_solve_at_once(path: str) -> None:
    lp = _program(path)
    assert (lp.n_columns > IPM_COLUMNS) == (path == "ipm")
    # Python's own Ctrl-C handler, as in a terminal (a test run launched in the background of
    # a non-interactive shell inherits SIGINT ignored, which the solver rightly respects).
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        sent = _signal_after(1.0, signal.SIGINT)
        with pytest.raises(KeyboardInterrupt):
            lp.solve("highs")
        latency = time.monotonic() - sent[0]
        assert latency < 2.0, f"the solve returned {latency:.2f} s after SIGINT"
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, inherited)


class _Stop(Exception):
    pass


def _raise_stop(signum: int, frame: object) -> None:
    raise _Stop(signum)


@main_thread_only
def test_sigterm_stops_the_solve_and_then_runs_its_own_handler() -> None:
    lp, _ = _random_lp()
    previous = signal.signal(signal.SIGTERM, _raise_stop)
    try:
        sent = _signal_after(1.0, signal.SIGTERM)
        with pytest.raises(_Stop):
            lp.solve("highs")
        assert time.monotonic() - sent[0] < 2.0
        assert signal.getsignal(signal.SIGTERM) is _raise_stop
    finally:
        signal.signal(signal.SIGTERM, previous)


@main_thread_only
def test_an_ignored_signal_stays_ignored_and_the_solve_finishes() -> None:
    lp, _ = _random_lp(200, 200, 0.2)
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        # Sent before the solve, so that it cannot finish first; ignored, it changes nothing.
        os.kill(os.getpid(), signal.SIGINT)
        assert lp.solve("highs").objective > 0
    finally:
        signal.signal(signal.SIGINT, previous)


def test_the_time_limit_names_the_program_and_its_size() -> None:
    lp, nonzeros = _random_lp()
    start = time.monotonic()
    with time_limit(0.5), pytest.raises(SolverError) as info:
        lp.solve("highs")
    assert time.monotonic() - start < 2.0
    assert info.value.status is SolverStatus.TIME_LIMIT
    assert str(info.value).startswith(
        f"RANDOM (2,000 rows, 4,000 columns, {nonzeros:,} nonzeros) was stopped at the "
        "solver time limit of 0.5 s")
    assert get_time_limit() is None  # the context manager restored "no limit"


def test_the_time_limit_stops_the_interior_point_path_on_lp4() -> None:
    lp = _big_lp4()
    matrix, _, _ = lp.stacked()
    start = time.monotonic()
    with pytest.raises(SolverError) as info:
        lp.solve("highs", time_limit=0.5)
    assert time.monotonic() - start < 2.5
    assert info.value.status is SolverStatus.TIME_LIMIT
    rows, columns = matrix.shape
    assert str(info.value).startswith(
        f"LP4 ({rows:,} rows, {columns:,} columns, {matrix.nnz:,} nonzeros)")


def test_an_explicit_time_limit_overrides_the_process_one() -> None:
    lp, _ = _random_lp()
    small, _ = _random_lp(30, 30, 0.3)
    with time_limit(0.3):
        with pytest.raises(SolverError, match="time limit of 0.3 s"):
            lp.solve()
        assert small.solve(time_limit=60).objective > 0
    with pytest.raises(SolverError, match="time limit of 0.4 s") as info:
        lp.solve(time_limit=0.4)
    assert info.value.status is SolverStatus.TIME_LIMIT


def test_the_pyomo_path_honours_the_time_limit() -> None:
    lp, nonzeros = _random_lp()
    with pytest.raises(SolverError) as info:
        lp.solve("pyomo", time_limit=0.3)
    assert info.value.status is SolverStatus.TIME_LIMIT
    assert f"2,000 rows, 4,000 columns, {nonzeros:,} nonzeros" in str(info.value)


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), float("inf"), "soon"])
def test_a_time_limit_must_be_positive_seconds(bad: object) -> None:
    with pytest.raises(ValueError, match=f"seconds > 0 or None, got {bad!r}"):
        set_time_limit(bad)  # type: ignore[arg-type]
    assert get_time_limit() is None


class _Job:
    episodes = 1


def _limit_in_worker(job: _Job, progress: object) -> float | None:
    from safe_shield.lp.solvers import get_time_limit

    return get_time_limit()


def test_pool_workers_inherit_the_time_limit() -> None:
    with time_limit(7.5):
        assert run_jobs(_limit_in_worker, [_Job(), _Job()], workers=2,
                        progress=False) == [7.5, 7.5]
    assert run_jobs(_limit_in_worker, [_Job(), _Job()], workers=2, progress=False) == \
        [None, None]
