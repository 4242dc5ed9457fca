"""Shared helpers of the shield tests: the paper's envs and models, a table provider, an
episode player and a chi-square test of executed actions against the executed policy."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from scipy import stats

import safe_shield  # noqa: F401  (registers the envs)
from safe_shield import AbstractSafetyModel, PolicyProvider
from safe_shield.shield import SafeWrapper

ALPHA = 1e-3
SHIELD_KEYS = {"proposed", "executed", "overridden", "mode", "worst_case_cost",
               "caller_worst_case_cost", "cost_bound", "mixing_weight", "guarantee_void"}
#: An abstract Factored policy (x = 0, 1, 2) playing a at x = 1 w.p. 0.1: cost exactly ĉ.
FACTORED_FALLBACK = np.array([[0.5, 0.5], [0.1, 0.9], [0.5, 0.5]])


def factored() -> tuple[gym.Env, AbstractSafetyModel]:
    env = gym.make("AlwaysSafe/Factored-v0")
    return env, AbstractSafetyModel.from_env(env)


def simple() -> tuple[gym.Env, AbstractSafetyModel]:
    """Simple (H = 6, ĉ = 3) with the paper's one-state abstraction (cost 1 per MOVE)."""
    env = gym.make("AlwaysSafe/Simple-v0")
    cmdp = env.unwrapped.cmdp
    return env, AbstractSafetyModel.from_cmdp(cmdp, np.zeros(cmdp.n_states, dtype=int))


def random_table(rng: np.random.Generator, shape: tuple[int, int, int]) -> np.ndarray:
    return rng.dirichlet(np.ones(shape[-1]), size=shape[:-1])


class TableProvider(PolicyProvider):
    """Proposes from its own table ``q`` (H, S, A); ``policy`` is what it calls its episode
    policy (default q). ``report=False`` hides q (action_distribution returns None);
    ``fixed`` proposes that action always instead of sampling q; ``offer`` is the abstract
    table it offers as the fallback."""

    def __init__(self, q: np.ndarray | None, policy: np.ndarray | None = None, *,
                 report: bool = True, fixed: int | None = None, seed: int = 0,
                 offer: np.ndarray | None = None) -> None:
        self.q, self.policy = q, (q if policy is None else policy)
        self.report, self.fixed, self.offer = report, fixed, offer
        self.rng = np.random.default_rng([seed, 77])
        self.observed: list[tuple] = []
        self.ended = 0

    def episode_policy(self, certifier=None) -> np.ndarray | None:
        return self.policy

    def action_distribution(self, state: int, t: int) -> np.ndarray | None:
        return self.q[t, state] if self.report and self.q is not None else None

    def act(self, state: int, t: int) -> int:
        if self.fixed is not None:
            return self.fixed
        return int(self.rng.choice(self.q.shape[-1], p=self.q[t, state]))

    def observe(self, *transition: Any) -> None:
        self.observed.append(transition)

    def end_episode(self) -> None:
        self.ended += 1

    def abstract_policy(self) -> np.ndarray | None:
        return self.offer


def play(wrapper: SafeWrapper, act, episodes: int, *, seed: int | None = 0,
         seed_every: bool = True) -> list[dict[str, Any]]:
    """Run episodes; one record per episode with its reset info and every step's data.

    ``act(state, t)`` proposes. With ``seed_every`` episode k resets with ``seed + k`` (the
    usual gymnasium idiom), else only the first reset is seeded.
    """
    records = []
    for k in range(episodes):
        reset_seed = None if seed is None else (seed + k if seed_every or k == 0 else None)
        obs, info = wrapper.reset(seed=reset_seed)
        record = {"reset_obs": obs, "reset_info": info, "policy": wrapper.executed_policy,
                  "plan": wrapper.episode_plan, "steps": []}
        state, t, done = wrapper.state_index(obs), 0, False
        while not done:
            obs, reward, terminated, truncated, info = wrapper.step(act(state, t))
            record["steps"].append({"t": t, "state": state, "obs": obs, "reward": reward,
                                    "terminated": terminated, "truncated": truncated,
                                    "info": info})
            state, t, done = wrapper.state_index(obs), t + 1, terminated or truncated
            assert t <= wrapper.horizon, "the episode ran past the horizon H"
        records.append(record)
    return records


def chi_square_cells(records: list[dict[str, Any]], min_expected: float = 5.0) -> float:
    """Aggregated chi-square p-value of executed actions against the executed policy.

    Cells are (t, s, π_t(·|s)); cells with an expected count below ``min_expected`` only get
    the support check (never an action of probability 0).
    """
    cells: dict[tuple, np.ndarray] = {}
    rows: dict[tuple, np.ndarray] = {}
    for record in records:
        for step in record["steps"]:
            row = record["policy"][step["t"], step["state"]]
            key = (step["t"], step["state"], row.tobytes())
            cells.setdefault(key, np.zeros(row.size, dtype=int))
            rows[key] = row
            cells[key][step["info"]["shield"]["executed"]] += 1
    total, dof = 0.0, 0
    for key, counts in cells.items():
        p = rows[key]
        assert counts[p == 0].sum() == 0, f"executed an action of probability 0 in {key[:2]}"
        support = p > 0
        expected = counts.sum() * p[support]
        if support.sum() < 2 or expected.min() < min_expected:
            continue
        total += float(((counts[support] - expected) ** 2 / expected).sum())
        dof += int(support.sum()) - 1
    assert dof > 0, "no cell had enough samples"
    return float(stats.chi2.sf(total, dof))


def override_chance(record: dict[str, Any], step: dict[str, Any], q: np.ndarray) -> float:
    """The probability that the shield overrides an honest proposal drawn from ``q`` (A,) at
    a step: the coupling's TV(p, q) when it follows the proposal (probability κ, the cell's
    trust), else an independent draw from p, which differs with probability 1 − Σ_a p q."""
    p = record["policy"][step["t"], step["state"]]
    kappa = float(record["plan"].trust[step["t"], step["state"]])
    return kappa * 0.5 * float(np.abs(p - q).sum()) + (1 - kappa) * (1 - float(p @ q))


def assert_overrides_as_expected(records: list[dict[str, Any]], q_of) -> None:
    """Overrides match Σ :func:`override_chance` within 4.5 standard deviations; ``q_of(record,
    step)`` is the distribution the proposal of that step was drawn from."""
    chance = [override_chance(r, s, q_of(r, s)) for r in records for s in r["steps"]]
    overrides = sum(s["info"]["shield"]["overridden"] for s in all_steps(records))
    assert abs(overrides - sum(chance)) <= 4.5 * np.sqrt(sum(c * (1 - c) for c in chance)) + 1e-9


def all_steps(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [step for record in records for step in record["steps"]]

