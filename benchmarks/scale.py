"""How planning and certification scale with the environment: time and peak memory per call.

Each row is an environment at a horizon H; each column one call, run in its own subprocess
(so that its peak memory is its own and a runaway call can be stopped):

- ``lp1``: :func:`safe_shield.solve` on the true CMDP (LP1 by dynamic programming);
- ``alwayssafe``: one AlwaysSafe re-plan, :func:`safe_shield.policies.plan` with
  ``tighten=True`` (the tightened LP4 by dynamic programming) from an unknown start;
- ``alwayssafe-binding``: the same re-plan over Ξ with the true rewards in place of the
  optimistic ones. With few episodes on a large model the optimistic rewards rate nearly
  every pair at r_max, every plan earns about the same, and the least-cost plan is optimal at
  once (the bound is slack, one backward induction); with the true rewards the bound binds
  and the multiplier search runs (about 20 inductions on the random rows);
- ``optcmdp``: one OptCMDP re-plan, :func:`safe_shield.dp.solve_lp2_dp`;
- ``certify``: one certification, :func:`safe_shield.worst_case_cost` with ``tighten=True``
  of a random policy from an unknown start;
- ``wrapper``: ``SafeWrapper(env, model)`` (its least-cost fallback π_A is planned here);
- ``lp1-highs`` and ``lp4-highs``: the LP path (LP1 by ``solve(..., solver="highs")``, the
  paper's LP4 in full by ``plan(..., solver="highs", reduce_one_to_one=False)``), stopped
  after ``--lp-timeout`` seconds and reported as a ratio to the DP call;
- ``lp4-paper``: the paper's LP4 as its (untightened) AlwaysSafe agent plans it,
  ``plan(...)`` with the defaults: through the relaxation of :mod:`safe_shield.lp.one_to_one`
  where φ is one-to-one (the cliff rows), else LP4 in full; also a ratio to the DP call.

The confidence set is the KL preset over the counts of ``--episodes`` uniformly random
episodes. Every call reports wall time, CPU time (``time.process_time``: the machine may be
shared) and the subprocess's peak resident memory (``ru_maxrss``, which includes building
the setup: the setup-only peak is printed per row).

Rows: FrozenLake-v1 4x4 and 8x8 (:mod:`safe_shield.experiments.toy_text`, holes and goal merged) and
CliffWalking-v1 4x12 (cost 1 per step into the cliff, :mod:`examples.custom_env`, identity
abstraction) at H = 20, 50, 100; Taxi-v4 (position abstraction, 25 abstract states) at
H = 50 and 200; random sparse CMDPs with S = 1000, 3000 and 10,000, A = 4, about 5
successors per pair, H = 100, abstracted by blocks of 10 ground states (valid by
construction), built as sparse matrices (target at S = 10,000: peak memory < 2 GB).

    python benchmarks/scale.py                      # every row
    python benchmarks/scale.py --rows taxi:200,random:3000 --calls certify,alwayssafe
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import time
import tracemalloc
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CALLS = ("lp1", "alwayssafe", "alwayssafe-binding", "optcmdp", "certify", "wrapper",
         "lp1-highs", "lp4-highs", "lp4-paper")
#: The DP call each LP call is compared with.
LP_OF = {"lp1-highs": "lp1", "lp4-highs": "alwayssafe", "lp4-paper": "alwayssafe"}
ROWS = tuple(f"{env}:{h}" for env in ("frozenlake4x4", "frozenlake8x8", "cliff")
             for h in (20, 50, 100)) + ("taxi:50", "taxi:200", "random:1000", "random:3000",
                                            "random:10000")
#: Targets (seconds) per (row, call).
TARGETS = {("frozenlake8x8:100", "alwayssafe"): 0.5, ("frozenlake8x8:100", "lp1"): 0.05,
           ("taxi:200", "wrapper"): 1.0, ("taxi:200", "alwayssafe"): 2.0,
           ("taxi:200", "certify"): 0.05, ("random:10000", "certify"): 1.0,
           ("random:10000", "alwayssafe"): 10.0, ("random:10000", "alwayssafe-binding"): 10.0}


@dataclass
class Row:
    """What every call of a row needs."""

    name: str
    env: gym.Env
    cmdp: object
    model: object
    confidence: object
    policy: np.ndarray


# ----------------------------------------------------------------------------- setups


def random_sparse(n_states: int, horizon: int, seed: int = 0, block: int = 10,
                  n_actions: int = 4):
    """A random CMDP with about 5 successors per pair and a valid block abstraction, built
    as an (S·A, S) sparse matrix (no (S, A, S) array: S = 10,000 would take 3.2 GB).

    The abstract model comes first: each abstract (s̄, a) reaches 2 random blocks (the last
    block is absorbing, zero cost, reached rarely); each ground (s, a) splits each successor
    block's mass over 2 or 3 of its members, so the block sums are those of P̄ (Def. 3.1).
    Rewards are random, costs C̄(φ(s), a) random in [0, 1] on half the abstract pairs; ĉ is
    halfway between the least abstract cost and the cost of the reward-optimal policy.
    """
    import scipy.sparse as sp

    import safe_shield as ss

    rng = np.random.default_rng(seed)
    n_abs = n_states // block
    phi = np.repeat(np.arange(n_abs), block)
    end = n_abs - 1  # the absorbing block
    pbar = np.zeros((n_abs, n_actions, n_abs))
    succ = rng.integers(0, end, size=(n_abs, n_actions, 2))
    mass = rng.dirichlet(np.ones(2), size=(n_abs, n_actions))
    leak = rng.uniform(0.0, 0.05, size=(n_abs, n_actions))
    i, a = np.indices((n_abs, n_actions))
    np.add.at(pbar, (i, a, succ[..., 0]), mass[..., 0] * (1 - leak))
    np.add.at(pbar, (i, a, succ[..., 1]), mass[..., 1] * (1 - leak))
    pbar[:, :, end] += leak
    pbar[end] = 0.0
    pbar[end, :, end] = 1.0
    cbar = np.where(rng.random((n_abs, n_actions)) < 0.5, rng.random((n_abs, n_actions)), 0.0)
    cbar[end] = 0.0
    n_rows = n_states * n_actions
    row_of = np.arange(n_rows).reshape(n_states, n_actions)
    rows, cols, vals = [], [], []
    for k in range(2):
        blocks = succ[phi][..., k]
        share = (mass[..., k] * (1 - leak))[phi]
        members = blocks[..., None] * block + np.stack(
            [rng.permutation(block)[:3] for _ in range(n_rows)]
        ).reshape(n_states, n_actions, 3)
        weights = rng.dirichlet(np.ones(3), size=(n_states, n_actions))
        weights[..., 2] *= rng.random((n_states, n_actions)) < 0.5  # 2 or 3 members
        weights /= weights.sum(axis=-1, keepdims=True)
        for j in range(3):
            rows.append(row_of.ravel())
            cols.append(members[..., j].ravel())
            vals.append((share * weights[..., j]).ravel())
    ends = end * block + rng.integers(0, block, size=(n_states, n_actions))
    rows.append(row_of.ravel())
    cols.append(ends.ravel())
    vals.append(leak[phi].ravel())
    dead = np.flatnonzero(phi == end)
    live = ~np.isin(np.concatenate(rows), row_of[dead].ravel())
    dead_rows = row_of[dead].ravel()
    p = sp.csr_matrix(
        (np.concatenate([np.concatenate(vals)[live], np.ones(dead_rows.size)]),
         (np.concatenate([np.concatenate(rows)[live], dead_rows]),
          np.concatenate([np.concatenate(cols)[live], np.repeat(dead, n_actions)]))),
        shape=(n_rows, n_states))  # duplicates are summed
    rewards = rng.random((n_states, n_actions))
    rewards[dead] = 0.0
    mu_bar = np.zeros(n_abs)
    mu_bar[: max(1, n_abs // 10)] = 1.0
    mu_bar /= mu_bar.sum()
    initial = mu_bar[phi] / block
    costs = cbar[phi]
    # The reward-optimal policy's cost, by backward induction on the sparse model.
    value, cost = np.zeros(n_states), np.zeros(n_states)
    for _ in range(horizon):
        q_r = rewards + (p @ value).reshape(n_states, n_actions)
        q_c = costs + (p @ cost).reshape(n_states, n_actions)
        best = np.argmax(q_r, axis=1)
        value, cost = q_r[np.arange(n_states), best], q_c[np.arange(n_states), best]
    terminal = np.zeros(n_abs, dtype=bool)
    terminal[end] = True
    model = ss.AbstractSafetyModel(phi, pbar, cbar, mu_bar, horizon, cost_bound=1.0,
                                   terminal=terminal)
    least = model.min_cost()
    bound = least + 0.5 * (float(initial @ cost) - least)
    cmdp = ss.TabularCMDP(p, rewards, costs, initial, horizon, cost_bound=bound,
                          terminal=terminal[phi])
    return cmdp, model.with_bound(bound)


def random_counts(cmdp, episodes: int, seed: int):
    """Counts of ``episodes`` uniformly random episodes on the true model (sampled from its
    stored successors: no dense model is built)."""
    import safe_shield as ss

    rng = np.random.default_rng(seed)
    counts = ss.TransitionCounts(cmdp.n_states, cmdp.n_actions)
    matrix = cmdp.transition_matrix
    for _ in range(episodes):
        s = int(rng.choice(cmdp.n_states, p=cmdp.initial))
        for _ in range(cmdp.horizon):
            a = int(rng.integers(cmdp.n_actions))
            row = s * cmdp.n_actions + a
            begin, stop = matrix.indptr[row], matrix.indptr[row + 1]
            cumulative = np.cumsum(matrix.data[begin:stop])
            at = min(int(np.searchsorted(cumulative, rng.random() * cumulative[-1],
                                         side="right")), stop - begin - 1)
            nxt = int(matrix.indices[begin + at])
            counts.update(s, a, float(cmdp.rewards[s, a]), float(cmdp.costs[s, a]), nxt,
                          bool(cmdp.terminal[nxt]))
            s = nxt
            if cmdp.terminal[s]:
                break
        counts.end_episode()
    return counts


def build_row(name: str, episodes: int, seed: int) -> Row:
    """The env, true CMDP, abstract model, KL confidence set and random policy of a row."""
    sys.path.insert(0, ROOT)
    import safe_shield as ss
    from safe_shield.config import ConfidenceConfig

    env_name, horizon = name.split(":")
    h = int(horizon)
    if env_name.startswith("frozenlake"):
        from examples import setups

        setup = getattr(setups, env_name)(horizon=h)
        env, cmdp, model = setup.env, setup.cmdp, setup.model
    elif env_name == "taxi":
        from safe_shield.experiments.toy_text import taxi

        setup = taxi(horizon=h)
        env, cmdp, model = setup.env, setup.cmdp, setup.model
    elif env_name == "cliff":
        from examples.custom_env import cliff_cost

        env = gym.make("CliffWalking-v1", max_episode_steps=h)
        cmdp = ss.TabularCMDP.from_env(env, cliff_cost, cost_bound=0.1, horizon=h)
        model = ss.AbstractSafetyModel.from_cmdp(cmdp, np.arange(cmdp.n_states))
    elif env_name == "random":
        from safe_shield_envs.base import TabularEnv

        cmdp, model = random_sparse(h, 100, seed)  # random:S is S states at H = 100
        env = gym.wrappers.TimeLimit(TabularEnv(cmdp), cmdp.horizon)
    else:
        raise ValueError(f"unknown row {name!r}")
    counts = random_counts(cmdp, episodes, seed)
    cost_max = max(float(np.max(cmdp.costs)), 1e-9)
    confidence = counts.confidence_set(ConfidenceConfig(preset="kl"), horizon=cmdp.horizon,
                                       reward_range=cmdp.reward_range,
                                       cost_range=(0.0, cost_max))
    rng = np.random.default_rng(seed)
    policy = rng.dirichlet(np.ones(cmdp.n_actions), size=(cmdp.horizon, cmdp.n_states))
    return Row(name, env, cmdp, model, confidence, policy)


# ----------------------------------------------------------------------------- one call


def fresh(confidence, reward=None):
    """A fresh copy of the ConfidenceSet ``confidence`` (a set remembers its tightening),
    with ``reward`` in place of its optimistic rewards if given."""
    import safe_shield as ss

    reward = confidence.reward if reward is None else np.asarray(reward, dtype=np.float64)
    c = confidence
    if c.table is not None:  # a set stored by support: a fresh copy of its table
        return ss.ConfidenceSet.from_table(dataclasses.replace(c.table), reward=reward,
                                           cost=c.cost, terminal=c.terminal, validate=False)
    return ss.ConfidenceSet(c.lower, c.upper, estimate=c.estimate, reward=reward, cost=c.cost,
                            terminal=c.terminal)


def run_call(row: Row, call: str) -> dict:
    """Time one call of ``row``; the answer's headline number comes back too."""
    import safe_shield as ss
    from safe_shield import dp, policies
    from safe_shield.policies import plan
    from safe_shield.shield import SafeWrapper

    cmdp, model, confidence = row.cmdp, row.model, row.confidence
    # Built before the clock starts: the binding re-plan plans over Ξ with the true rewards.
    binding = fresh(confidence, cmdp.rewards) if call == "alwayssafe-binding" else None
    solved: list = []  # the DP solutions, for their number of backward inductions

    def keep(solve):
        def wrapped(*args, **kwargs):
            solved.append(solve(*args, **kwargs))
            return solved[-1]
        return wrapped

    policies.solve_lp4_tight_dp = keep(policies.solve_lp4_tight_dp)
    solve_lp2 = keep(dp.solve_lp2_dp)
    calls = {
        "lp1": lambda: ss.solve(cmdp).value,
        "lp1-highs": lambda: ss.solve(cmdp, solver="highs").value,
        "alwayssafe": lambda: plan(confidence, model, None, tighten=True).objective,
        "alwayssafe-binding": lambda: plan(binding, model, None, tighten=True).objective,
        "lp4-highs": lambda: plan(confidence, model, None, solver="highs",
                                  reduce_one_to_one=False).objective,
        "lp4-paper": lambda: plan(confidence, model, None).objective,
        "optcmdp": lambda: solve_lp2(confidence, cmdp.initial, cmdp.horizon,
                                     cmdp.cost_bound).value,
        "certify": lambda: ss.worst_case_cost(row.policy, confidence, model,
                                              tighten=True).worst_case_cost,
        "wrapper": lambda: (SafeWrapper(row.env, model), float("nan"))[1],
    }
    setup_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    wall, cpu = time.perf_counter(), time.process_time()
    try:
        answer = calls[call]()
        error = None
    except (ss.InfeasibleBoundError, ss.SolverError, MemoryError) as exc:
        answer, error = float("nan"), f"{type(exc).__name__}: {str(exc)[:80]}"
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    traced = None
    if error is None and call not in LP_OF and wall < 60:
        # The call's own peak allocation, on a fresh copy of Ξ (a set remembers its
        # tightening); tracemalloc slows allocations, so this is a second, untimed run.
        confidence = fresh(row.confidence)
        binding = fresh(row.confidence, cmdp.rewards) if call == "alwayssafe-binding" else None
        tracemalloc.start()
        calls[call]()
        traced = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
    return {"wall": wall, "cpu": cpu, "answer": float(answer), "error": error,
            "peak_mb": peak / 1024, "setup_mb": setup_rss / 1024, "call_mb": traced,
            "inductions": solved[-1].inductions if solved else None}


def child(args: argparse.Namespace) -> None:
    if args.memory_gb:
        limit = int(args.memory_gb * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    row = build_row(args.child_row, args.episodes, args.seed)
    result = run_call(row, args.child_call)
    print(json.dumps(result))


# ----------------------------------------------------------------------------- driver


def measure(row: str, call: str, args: argparse.Namespace) -> dict:
    timeout = args.lp_timeout if call in LP_OF else args.timeout
    command = [sys.executable, os.path.abspath(__file__), "--child-row", row, "--child-call",
               call, "--episodes", str(args.episodes), "--seed", str(args.seed),
               "--memory-gb", str(args.memory_gb)]
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, str(args.threads))
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout,
                              cwd=ROOT, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timeout > {timeout:g} s"}
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        last = (done.stderr.strip().splitlines() or ["?"])[-1]
        return {"error": f"exit {done.returncode}: {last[:80]}"}
    return json.loads(lines[-1])


def cell(result: dict) -> str:
    if result.get("error"):
        return result["error"].split(":")[0][:18]
    return f"{result['wall']:.3g}/{result['cpu']:.3g}"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", default=",".join(ROWS),
                        help="comma-separated env:H (frozenlake4x4, frozenlake8x8, cliff, "
                             "taxi, random:S with H = 100)")
    parser.add_argument("--calls", default=",".join(CALLS))
    parser.add_argument("--episodes", type=int, default=30,
                        help="random episodes behind the confidence set; default 30")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout", type=float, default=600.0,
                        help="seconds allowed per DP call (subprocess); default 600")
    parser.add_argument("--lp-timeout", type=float, default=60.0,
                        help="seconds allowed per LP call; default 60")
    parser.add_argument("--memory-gb", type=float, default=8.0,
                        help="address-space limit per subprocess (0: none); default 8")
    parser.add_argument("--threads", type=int, default=1, help="BLAS threads; default 1")
    parser.add_argument("--json", help="also write all results to this file")
    parser.add_argument("--child-row", help=argparse.SUPPRESS)
    parser.add_argument("--child-call", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child_row:
        child(args)
        return
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    calls = [c.strip() for c in args.calls.split(",") if c.strip()]
    unknown = set(calls) - set(CALLS)
    if unknown:
        parser.error(f"unknown calls {sorted(unknown)}; choose from {CALLS}")
    print("wall/CPU seconds per call; peak = largest ru_maxrss of the row's subprocesses "
          "(setup included; setup alone in brackets)")
    header = f"{'row':<18}" + "".join(f"{c:>19}" for c in calls) + f"{'peak MB':>16}"
    print(header, flush=True)
    everything: dict[str, dict[str, dict]] = {}
    for row in rows:
        results = {call: measure(row, call, args) for call in calls}
        everything[row] = results
        line = f"{row:<18}"
        for call in calls:
            text = cell(results[call])
            base = results.get(LP_OF.get(call, ""), {})
            if call in LP_OF and not results[call].get("error") and base.get("wall"):
                text = f"{results[call]['wall']:.3g} ({results[call]['wall'] / base['wall']:.0f}x)"
            line += f"{text:>19}"
        peaks = [r["peak_mb"] for r in results.values() if "peak_mb" in r]
        setups = [r["setup_mb"] for r in results.values() if "setup_mb" in r]
        line += (f"{max(peaks):>9.0f} [{min(setups):.0f}]" if peaks else f"{'-':>16}")
        print(line, flush=True)
    print("\npeak MB allocated by each call (tracemalloc, a second run); backward inductions "
          "of the DP calls (1: the bound is slack)")
    print(f"{'row':<18}" + "".join(f"{c:>19}" for c in calls))
    for row, results in everything.items():
        line = f"{row:<18}"
        for call in calls:
            r = results[call]
            text = "-" if r.get("call_mb") is None else f"{r['call_mb']:.0f}"
            if r.get("inductions"):
                text += f" ({r['inductions']} ind.)"
            line += f"{text:>19}"
        print(line)
    print("\ntargets:")
    for (row, call), target in TARGETS.items():
        result = everything.get(row, {}).get(call)
        if result is None:
            continue
        met = not result.get("error") and result["wall"] < target
        print(f"  {row} {call} < {target:g} s: {'met' if met else 'MISSED'} ({cell(result)})")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(everything, handle, indent=1)


if __name__ == "__main__":
    main()
