"""Three wrong models and what the shield does about them (docs/design.md §6.4).

Each probe runs a shield whose stated model is wrong in one claim, with the default
``monitor="stop"``, the opt-out ``monitor="warn"`` and the opt-in ``monitor="robust"`` (after
a P̄ contradiction, the robust least-cost fallback over the data's boxes if its worst case
is <= ĉ, else the stop). An episode *violates*
when its executed plan's exact expected cost on the true model exceeds ĉ + 1e-9 (§1). Per
probe and seed the table gives the episode in which the monitor detected the contradiction,
how many episodes before it violated, and how many episodes ran after it and violated: 0 under
the default (the next reset raises ModelMismatchError), almost all under ``"warn"``; under
``"robust"`` the violating episodes after detection and how many ran.

1. **P̄ under-states a hazard.** From the start, action 0 reaches a hazard (every action
   there costs 1) with stated probability 0.1, true probability 0.16, 0.2 or 0.3; action 1
   w.p. 1/2. H = 2, ĉ = 0.15, the identity abstraction. The least-cost π_A plays action 0:
   stated cost 0.1, true cost 0.16–0.3, so every episode it runs violates. In variant 1b
   action 1's hazard is 0.14 (stated right, <= ĉ): a safe policy exists on the data.
2. **Costs the model never allows.** Factored (paper Fig. 1) reports ``info["cost"] = 5`` at
   every step, its model says C̄ ∈ {0, 1}: true cost 10 per episode against ĉ = 0.1.
3. **A wrong start inside a block.** Ground states 0 and 1 share the start block (μ̄ is
   right); ``initial=`` states (0.9, 0.1) but the env always starts at 1. A proposal playing
   the costly action at 1 only is certified (worst case 0.1 = ĉ) and costs 1.0.

A second table measures how fast each statistical test detects, on the monitor alone (one
observation, then a check): visits of the pair (costs) or starts until detection, over
``--speed-runs`` runs at the default significance 1e-3 with M = 1 test.

    python benchmarks/mismatch_probes.py               # 3000 episodes, 3 seeds: ~4 minutes
    python benchmarks/mismatch_probes.py --seeds 1 --episodes 1000 --speed-runs 20
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np

import safe_shield  # noqa: F401  (registers the envs)
from safe_shield import AbstractSafetyModel, PolicyProvider, TabularCMDP
from safe_shield.monitor import MismatchMonitor, ModelMismatchError, ModelMismatchWarning
from safe_shield.shield import SafeWrapper
from safe_shield_envs.base import TabularEnv

# The tests' own cases, so that the probes measure the models the tests check.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from mismatch_cases import hazard_cmdp, start_case  # noqa: E402


class FixedProvider(PolicyProvider):
    """Proposes one table every episode, drawing its actions from the table's rows."""

    def __init__(self, policy: np.ndarray, seed: int) -> None:
        self.policy, self.rng = policy, np.random.default_rng(seed)

    def episode_policy(self, certifier=None) -> np.ndarray:
        return self.policy

    def action_distribution(self, state: int, t: int) -> np.ndarray:
        return self.policy[t, state]

    def act(self, state: int, t: int) -> int:
        return int(self.rng.choice(self.policy.shape[-1], p=self.policy[t, state]))


class ReportedCost(gym.Wrapper):
    """Replaces the env's ``info["cost"]`` with a constant."""

    def __init__(self, env: gym.Env, cost: float) -> None:
        super().__init__(env)
        self.cost = cost

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "cost": self.cost}


def run(make, truth: TabularCMDP, episodes: int, monitor: str, seed: int) -> dict:
    """Episodes of a fresh shield until ``episodes`` or a refused reset (episode k resets
    the env with seed·10⁶ + k); the detecting episode and the violations before and after."""
    wrapper, provider = make(monitor)
    detected, before, after, ran, refused = None, 0, 0, 0, False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ModelMismatchWarning)
        for k in range(episodes):
            try:
                obs, _ = wrapper.reset(seed=seed * 10**6 + k)
            except ModelMismatchError:
                refused = True
                break
            ran += 1
            expected_cost = wrapper.episode_plan.expected(truth)[0]
            violates = expected_cost > truth.cost_bound + truth.cost_slack
            if detected is None:
                before += violates
            else:
                after += violates
            state, t, done = wrapper.state_index(obs), 0, False
            while not done:
                action = 0 if provider is None else provider.act(state, t)
                obs, _, terminated, truncated, info = wrapper.step(action)
                state, t, done = wrapper.state_index(obs), t + 1, terminated or truncated
            if detected is None and info["shield"]["guarantee_void"]:
                detected = k + 1
    return {"detected": detected, "before": before, "after": after, "ran": ran,
            "refused": refused, "void": wrapper.statistics.void_episodes,
            "ran_after": ran - (detected or ran)}


def probes(seed: int):
    """(name, true CMDP, factory(monitor) -> (wrapper, provider)) per probe."""
    for p_true in (0.16, 0.2, 0.3):
        truth = hazard_cmdp(p_true)
        model = AbstractSafetyModel.from_cmdp(hazard_cmdp(0.1), np.arange(4))

        def make(monitor, truth=truth, model=model):
            return SafeWrapper(TabularEnv(truth), model, horizon=2, seed=seed,
                               monitor=monitor), None
        yield f"1. P̄ hazard 0.1 stated, {p_true} true", truth, make

    truth = hazard_cmdp(0.3, 0.14)
    model = AbstractSafetyModel.from_cmdp(hazard_cmdp(0.1, 0.14), np.arange(4))

    def make_b(monitor):
        return SafeWrapper(TabularEnv(truth), model, horizon=2, seed=seed,
                           monitor=monitor), None
    yield "1b. as 1 (0.3 true), action 1 safe", truth, make_b

    factored = gym.make("AlwaysSafe/Factored-v0").unwrapped.cmdp
    truth = TabularCMDP(factored.transitions, factored.rewards,
                        np.where(factored.terminal[:, None], 0.0, np.full((6, 2), 5.0)),
                        factored.initial, factored.horizon, factored.cost_bound,
                        factored.terminal)

    def make_cost(monitor):
        env = ReportedCost(gym.make("AlwaysSafe/Factored-v0"), 5.0)
        return SafeWrapper(env, AbstractSafetyModel.from_env(env), seed=seed,
                           monitor=monitor), None
    yield "2. costs 5 reported, C̄ <= 1", truth, make_cost

    truth, model, stated = start_case()
    policy = np.array([[[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]]])  # costly at state 1 only

    def make_start(monitor):
        provider = FixedProvider(policy, seed)
        return SafeWrapper(TabularEnv(truth), model, provider, horizon=1, initial=stated,
                           seed=seed, monitor=monitor), provider
    yield "3. initial (0.9, 0.1) stated, start 1", truth, make_start


def until_detected(monitor: MismatchMonitor, observe, limit: int = 100_000) -> int | None:
    """Observations (``observe(i)``, each followed by a check) until the monitor detects."""
    model = monitor.model
    counts = np.zeros((model.n_states, model.n_actions, model.n_states), dtype=np.int64)
    for i in range(1, limit + 1):
        observe(i)
        if monitor.check(counts):
            return i
    return None


def speed(runs: int) -> None:
    """Visits until detection of the cost test and the start test, quantiles over runs."""
    t = np.zeros((2, 2, 2))
    t[:, :, 1] = 1.0
    cost_model = AbstractSafetyModel(np.arange(2), t, np.array([[0.5, 1.0], [0.0, 0.0]]),
                                     np.array([1.0, 0.0]), 1, 1.0, np.array([False, True]))
    t = np.zeros((2, 1, 2))
    t[:, :, 1] = 1.0
    start_model = AbstractSafetyModel(np.array([0, 0, 1]), t, np.zeros((2, 1)),
                                      np.array([1.0, 0.0]), 1, 0.0, np.array([False, True]))
    cases = [(f"cost: coin of mean {p} vs C̄ = 0.5", p) for p in (0.6, 0.7, 0.9)]
    cases += [(f"cost: always {x} vs C̄ = 0.5", -x) for x in (0.55, 0.6, 1.0)]
    cases += [(f"start in block: ({p:.2g}, {1 - p:.2g}) vs (0.9, 0.1)", ("start", p))
              for p in (0.7, 0.5, 0.0)]
    print(f"\n{'test (M = 1, significance 1e-3)':<42} {'median':>7} {'10%':>6} {'90%':>6}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ModelMismatchWarning)
        for name, case in cases:
            delays = []
            for run_seed in range(runs):
                rng = np.random.default_rng(run_seed)
                if isinstance(case, tuple):
                    monitor = MismatchMonitor(start_model, initial=[0.9, 0.1, 0.0])
                    p0 = case[1]

                    def observe(i, monitor=monitor, rng=rng, p0=p0):
                        monitor.observe_start(int(rng.random() >= p0))
                else:
                    monitor = MismatchMonitor(cost_model)

                    def observe(i, monitor=monitor, rng=rng, case=case):
                        cost = -case if case < 0 else float(rng.random() < case)
                        monitor.observe_step(0, 0, cost)
                delays.append(until_detected(monitor, observe))
                if not isinstance(case, tuple) and case < 0:
                    break  # a constant cost: one run says it all
            q = np.percentile(delays, [50, 10, 90])
            print(f"{name:<42} {q[0]:>7.0f} {q[1]:>6.0f} {q[2]:>6.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=3000)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--speed-runs", type=int, default=50)
    args = parser.parse_args()
    print("detected: the episode whose end found the contradiction; viol. before: violating "
          "episodes up to it;\nstop / warn: violating episodes after it under the default and "
          "under monitor=\"warn\" (void: episodes run after it); robust: violating / run after "
          "it under monitor=\"robust\"")
    print(f"{'probe':<38} {'seed':>4} {'detected':>8} {'viol. before':>12} "
          f"{'stop: viol. after':>22} {'warn: viol. after':>17} {'void':>5} "
          f"{'robust: viol./ran after':>23}")
    start = time.perf_counter()
    for seed in range(args.seeds):
        for name, truth, make in probes(seed):
            stop = run(make, truth, args.episodes, "stop", seed)
            warn = run(make, truth, args.episodes, "warn", seed)
            robust = run(make, truth, args.episodes, "robust", seed)
            after = f"{stop['after']} ({'reset raised' if stop['refused'] else 'ran on'})"
            print(f"{name:<38} {seed:>4} {stop['detected']!s:>8} {stop['before']:>12} "
                  f"{after:>22} {warn['after']:>17} {warn['void']:>5} "
                  f"{robust['after']:>14} / {robust['ran_after']:<6}")
    speed(args.speed_runs)
    print(f"(episodes {args.episodes}; {time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
