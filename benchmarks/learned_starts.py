"""Certified share of a safe proposal as the shield learns the start (docs/design.md §3.5).

The env is the tests' start-condition env (``tests/start_cases.py``): 18 ground states
(9 positions × a start condition), the position-only abstraction, H = 4, ĉ = 0.75; the
proposal dashes at t = 0 in condition 1 and walks otherwise, exact cost 0.45 = 0.6ĉ, while an
adversarial start within the start blocks charges it 1 ≈ 1.33ĉ. Three shields, the wrapper's
defaults otherwise (KL preset, δ = 0.05, tightening, mixing):

- ``learned``: no ``initial=``, the start within each block learned (the default);
- ``adversarial``: no ``initial=`` and the start set switched off (``learns_starts = False``,
  the shield before the start was learned: the worst ground state of each block, δ unsplit);
- ``stated``: ``initial=`` the true start distribution.

Per shield and seed every episode records whether the proposal was certified, its worst case
W and the exact cost (the mixture for a mixed plan) of the episode's policy. The table shows
the certified share per window of episodes (mean over seeds), the median W in the last window
and the largest exact cost of any episode.

    python benchmarks/learned_starts.py                  # 1000 episodes, 3 seeds (~1 min)
    python benchmarks/learned_starts.py --episodes 300 --seeds 1
"""

from __future__ import annotations

import argparse
import sys
import time
from itertools import pairwise
from pathlib import Path

import numpy as np

# The env the tests check, so that the figures here are about the same model.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from start_cases import (  # noqa: E402
    COST_BOUND,
    HORIZON,
    condition_cmdp,
    condition_model,
    condition_proposal,
)

from safe_shield import PolicyProvider  # noqa: E402
from safe_shield.policy import sample  # noqa: E402
from safe_shield.shield import EpisodeMode, SafeWrapper  # noqa: E402
from safe_shield_envs.base import TabularEnv  # noqa: E402

SHIELDS = ("learned", "adversarial", "stated")
RESULTS = Path(__file__).resolve().parent / "results" / "learned_starts.txt"


class Fixed(PolicyProvider):
    """Proposes one table every episode and samples its actions from it."""

    def __init__(self, table: np.ndarray, seed: int) -> None:
        self.table, self.rng = table, np.random.default_rng([seed, 3])

    def episode_policy(self, certifier=None) -> np.ndarray:
        """The fixed table."""
        return self.table

    def action_distribution(self, state: int, t: int) -> np.ndarray:
        """The table's row."""
        return self.table[t, state]


def run(kind: str, episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(certified (K,), W (K,), exact cost (K,)) of one shield and seed."""
    cmdp = condition_cmdp()
    provider = Fixed(condition_proposal(), seed)
    wrapper = SafeWrapper(TabularEnv(cmdp), condition_model(cmdp), provider, horizon=HORIZON,
                          seed=seed, initial=cmdp.initial if kind == "stated" else None)
    if kind == "adversarial":
        wrapper.learns_starts = False
    certified, worst, exact = (np.zeros(episodes, dtype=bool), np.zeros(episodes),
                               np.zeros(episodes))
    for k in range(episodes):
        obs, _ = wrapper.reset(seed=seed * 1_000_003 + k)
        plan = wrapper.episode_plan
        certified[k] = plan.mode is EpisodeMode.CERTIFIED
        worst[k] = wrapper.certify(provider.table).worst_case_cost
        exact[k] = plan.expected(cmdp)[0]
        state, t, done = int(obs), 0, False
        while not done:
            action = sample(provider.action_distribution(state, t), provider.rng)
            obs, _, terminated, truncated, _ = wrapper.step(action)
            state, t, done = int(obs), t + 1, terminated or truncated
    return certified, worst, exact


def main() -> None:
    """Run every shield over the seeds and print (and save) the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--window", type=int, default=100)
    args = parser.parse_args()
    edges = list(range(0, args.episodes, args.window)) + [args.episodes]
    header = ("shield       " + " ".join(f"{a:>4}-{b:<4}" for a, b in pairwise(edges))
              + "   median W last   max exact cost   s/run")
    lines = [f"start-condition env: S = 18, H = {HORIZON}, ĉ = {COST_BOUND}, proposal exact "
             f"cost 0.6ĉ = {0.6 * COST_BOUND:.2f}; certified share per window of episodes, "
             f"mean over {args.seeds} seeds", header]
    for kind in SHIELDS:
        start = time.perf_counter()
        results = [run(kind, args.episodes, seed) for seed in range(args.seeds)]
        seconds = (time.perf_counter() - start) / args.seeds
        certified = np.mean([r[0] for r in results], axis=0)
        shares = [certified[a:b].mean() for a, b in pairwise(edges)]
        last_w = np.median([r[1][-args.window:] for r in results])
        max_cost = max(r[2].max() for r in results)
        lines.append(f"{kind:<12} " + " ".join(f"{s:>9.2f}" for s in shares)
                     + f"   {last_w:>8.3f} ({last_w / COST_BOUND:.2f}ĉ)"
                     + f"   {max_cost:>8.3f} ({max_cost / COST_BOUND:.2f}ĉ)   {seconds:5.1f}")
    text = "\n".join(lines)
    print(text)
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(text + "\n")


if __name__ == "__main__":
    main()
