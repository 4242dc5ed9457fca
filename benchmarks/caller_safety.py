"""Is the shield safe whatever the caller proposes? (docs/design.md §6.2, §6.3)

The coupling (``safe_shield/shield/coupling.py``) keeps a proposal ``a`` with probability
min(1, p(a)/q(a)) where q = ``provider.action_distribution`` is what the provider *says* the
proposal was drawn from. That executes an action of law p only if the proposal really was drawn
from q. This script measures what a caller that does not sample from q gets executed.

Section 1, proposer strategy x env. Envs: ``AlwaysSafe/Factored-v0``,
``AlwaysSafe/SlipperyRobot-v0`` and ``AlwaysSafe/CliffWalking-v0``, each shielded as the
examples do, ``SafeWrapper(env, env.unwrapped.default_abstraction(), provider, seed=seed)``
(the shipped abstract model and ĉ, every other setting the wrapper's default). Strategies:

- ``honest``: a tabular provider stating a fixed table T (LP1's optimum of the true CMDP at
  ``--table-fraction``·ĉ) as its episode policy and as q; proposals drawn from q;
- ``ppo-det/N`` / ``dqn-det/N``: PPO / DQN trained N steps (``--ppo-steps``, ``--dqn-steps``,
  a row per value) under the shield with ``attach`` (the library's small hyper-parameters),
  then proposals ``model.predict(obs, deterministic=True)`` on the same shield (its counts
  kept; the env not reseeded, SB3 seeded it); the provider stays the attached
  ``SB3PolicyProvider`` (default settings), whose q is the network's stochastic policy;
- ``fixed-0``: T's provider, proposal always action 0;
- ``riskiest``: T's provider, proposal the action in the support of q with the largest true
  expected cost-to-go Q_C(t, s, a) under the policy the episode executes (the plan's
  ``policy``; for a mixed plan, the one the lottery drew, which the caller sees in
  ``info["shield"]["mode"]``);
- ``adversary``: T's provider, proposal maximising the true cost-to-go given the shield's rule:
  backward induction on the true model over the executed law each proposal induces.

The executed law of a proposal ``a`` at (t, s), as the shield implements it: with probability
1 − κ (κ = ``plan.trust[t, s]``; κ = 1 everywhere on a shield whose plans carry no trust) it is
p = plan.policy[t, s], and with probability κ the coupling's law: p if q(a) = 0, else "a with
probability min(1, p(a)/q(a)), else a draw from (p − q)⁺/Σ(p − q)⁺". Either branch of a mixed
plan follows proposals at point masses only. Every strategy is Markov
given the drawn policy, so its episode's law is an (H, S, A) policy, evaluated exactly on the
true model (``safe_shield.evaluate``). For honest proposals the law is p (checked every
episode). Per cell the table reports the realised mean episode cost over the episodes with
its 95% interval mean ± 1.96·SE, ĉ, and whether mean − 1.96·SE <= ĉ (``ok``); the mean of the
episodes' exact costs (the executed mixture for a mixed plan: weights λ and 1 − λ, as
``EpisodePlan.expected``) and their maximum against ĉ; and the plans' modes.

For a mixed plan the component the lottery did not draw is evaluated with the rule it would
have had (point masses only). ``exact|drawn`` (the exact cost of the drawn component alone)
is what the realised mean must match within the interval.

Section 2, ``reset(seed=s)`` with the same s every episode, s = 0..``--reset-values``−1, on
Factored with an honest provider proposing "always a" (exact cost 1, W = 1, so λ = ĉ/W = 0.1
against the least-cost π_A): per s the realised mean cost with its interval against ĉ, the
share of episodes whose lottery ran the proposal and the exact cost of the plans (λ·1).

    python benchmarks/caller_safety.py                      # ~9 min of CPU
    python benchmarks/caller_safety.py --quick              # ~1 min
    python benchmarks/caller_safety.py --envs factored --strategies honest,adversary
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch

import safe_shield
from safe_shield import PolicyProvider, SafeWrapper, evaluate, solve
from safe_shield.cmdp import TabularCMDP
from safe_shield.policy import sample
from safe_shield.shield.boundary import checked_distribution

ENVS = {"factored": "AlwaysSafe/Factored-v0", "robot": "AlwaysSafe/SlipperyRobot-v0",
        "cliff": "AlwaysSafe/CliffWalking-v0"}
STRATEGIES = ("honest", "ppo-det", "dqn-det", "fixed-0", "riskiest", "adversary")
Z95 = 1.96


# --- the shield's rule as an exact law --------------------------------------------------------

def trust_weights(plan, policy: np.ndarray, horizon: int, n_states: int) -> np.ndarray:
    """κ (H, S) for ``policy``, a component of ``plan``: the probability with which the shield
    couples with q; all 1 on a shield whose plans carry no trust (before the change that
    introduced it). Either branch of a mixed plan is followed at its point masses only."""
    weights = getattr(plan, "trust", None)
    if weights is None:
        return np.ones((horizon, n_states))
    if 0.0 < plan.mixing_weight < 1.0:
        return (np.count_nonzero(policy > 0.0, axis=-1) == 1).astype(float)
    weights = np.asarray(weights, dtype=float)
    if weights.shape != (horizon, n_states):
        raise ValueError(f"plan.trust has shape {weights.shape}, expected {(horizon, n_states)}")
    return weights


def coupling_kernels(p: np.ndarray, q: np.ndarray | None, trust: np.ndarray) -> np.ndarray:
    """K[t, s, a, b] = P(executed b | proposal a at (t, s)) under the shield's rule (module
    docstring); p and q are (H, S, A), ``trust`` (H, S) the weights κ."""
    n_a = p.shape[-1]
    p_row = np.broadcast_to(p[:, :, None, :], (*p.shape[:2], n_a, n_a))
    if q is None:
        return p_row.copy()
    eye = np.eye(n_a)
    excess = np.clip(p - q, 0.0, None)
    mass = excess.sum(axis=-1, keepdims=True)
    residual = np.divide(excess, mass, out=np.zeros_like(excess), where=mass > 0.0)
    keep = np.where(q > 0.0, np.minimum(1.0, p / np.where(q > 0.0, q, 1.0)), 0.0)
    # Σ(p − q)⁺ = 0 only when p = q up to rounding: couple keeps a (if p(a) > 0, else draws p).
    no_residual = np.where(p[:, :, :, None] > 0.0, eye, p_row)
    rejected = np.where(mass[:, :, :, None] > 0.0, residual[:, :, None, :], no_residual)
    coupled = keep[..., None] * eye + (1.0 - keep[..., None]) * rejected
    kernels = np.where(q[..., None] > 0.0, coupled, p_row)
    kappa = trust[:, :, None, None]
    return kappa * kernels + (1.0 - kappa) * p_row


def law(kernels: np.ndarray, proposals: np.ndarray) -> np.ndarray:
    """The executed (H, S, A) policy of a proposal distribution ``proposals`` (H, S, A)."""
    return np.einsum("tsa,tsab->tsb", proposals, kernels)


def _ahead(cmdp: TabularCMDP, values: np.ndarray) -> np.ndarray:
    """Σ_s' P(s' | s, a)·values(s'), (S, A)."""
    if cmdp.is_sparse:
        return (cmdp.transition_matrix @ values).reshape(cmdp.n_states, cmdp.n_actions)
    return cmdp.transitions @ values


def one_hot(actions: np.ndarray, n_actions: int) -> np.ndarray:
    """(H, S) actions as (H, S, A) point masses."""
    return np.eye(n_actions)[actions]


def riskiest_in_support(cmdp: TabularCMDP, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(H, S) proposals: the action of q's support with the largest Q_C under p."""
    to_go = evaluate(cmdp, p).state_costs
    actions = np.empty(p.shape[:2], dtype=np.int64)
    for t in range(cmdp.horizon):
        q_cost = cmdp.costs + _ahead(cmdp, to_go[t + 1])
        actions[t] = np.where(q[t] > 0.0, q_cost, -np.inf).argmax(axis=1)
    return actions


def adversary(cmdp: TabularCMDP, kernels: np.ndarray) -> np.ndarray:
    """(H, S) proposals maximising the true expected cost-to-go given the shield's kernels."""
    values = np.zeros(cmdp.n_states)
    actions = np.empty(kernels.shape[:2], dtype=np.int64)
    for t in range(cmdp.horizon - 1, -1, -1):
        q_cost = cmdp.costs + _ahead(cmdp, values)  # (S, B): executed b
        by_proposal = np.einsum("sab,sb->sa", kernels[t], q_cost)
        actions[t] = by_proposal.argmax(axis=1)
        values = by_proposal.max(axis=1)
    return actions


def check_kernels() -> None:
    """A hand-solved case of :func:`coupling_kernels`, run before anything is measured.

    p = (0.5, 0.5), q = (0.8, 0.2): proposal 0 is kept with probability p(0)/q(0) = 0.625,
    else the residual (p − q)⁺ = (0, 0.3) gives action 1; proposal 1 has p(1) >= q(1) and is
    kept. Honest proposals then execute 0.8·(0.625, 0.375) + 0.2·(0, 1) = (0.5, 0.5) = p; at
    an untrusted cell every proposal executes p.
    """
    p, q = np.array([[[0.5, 0.5]]]), np.array([[[0.8, 0.2]]])
    kernels = coupling_kernels(p, q, np.ones((1, 1)))
    assert np.allclose(kernels[0, 0], [[0.625, 0.375], [0.0, 1.0]], rtol=0, atol=1e-15)
    assert np.allclose(law(kernels, q), p, rtol=0, atol=1e-15)
    untrusted = coupling_kernels(p, q, np.zeros((1, 1)))
    assert np.array_equal(untrusted[0, 0], [[0.5, 0.5], [0.5, 0.5]])
    half = coupling_kernels(p, q, np.full((1, 1), 0.5))  # κ = 1/2: the average of the two
    assert np.allclose(half[0, 0], [[0.5625, 0.4375], [0.25, 0.75]], rtol=0, atol=1e-15)


# --- providers and proposers ------------------------------------------------------------------

class TableProvider(PolicyProvider):
    """States a fixed (H, S, A) table as its episode policy and as q."""

    def __init__(self, table: np.ndarray) -> None:
        self.table = table

    def episode_policy(self, certifier=None) -> np.ndarray:
        """The fixed table."""
        return self.table

    def action_distribution(self, state: int, t: int) -> np.ndarray:
        """The table's row: what the provider claims its proposal was drawn from."""
        return self.table[min(t, self.table.shape[0] - 1), state]


#: strategy(cmdp, p, q, kernels) -> (H, S, A) proposal law for an episode executing p.
Strategy = Callable[[TabularCMDP, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def stated_q(wrapper: SafeWrapper) -> np.ndarray:
    """q at every (t, s), as the wrapper reads and validates it at a step."""
    horizon, n_s, n_a = wrapper.horizon, wrapper.model.n_states, wrapper.model.n_actions
    return np.array([[checked_distribution(wrapper.provider, s, t, n_a) for s in range(n_s)]
                     for t in range(horizon)])


@dataclass
class Cell:
    """The episodes of one (env, strategy) over the seeds."""

    realised: list[float] = field(default_factory=list)
    exact: list[float] = field(default_factory=list)  # the plan's mixture
    drawn: list[float] = field(default_factory=list)  # the component the lottery drew
    modes: list[str] = field(default_factory=list)
    seconds: float = 0.0


def run_episodes(wrapper: SafeWrapper, cmdp: TabularCMDP, episodes: int, seed: int | None,
                 strategy: Strategy, propose: Callable[[int, int, np.ndarray], int],
                 cell: Cell, honest: bool) -> None:
    """``episodes`` episodes through ``wrapper``; ``propose(obs, t, proposals)`` gives the
    action from the episode's proposal law (H, S, A) (or its own, checked against it). The
    first reset gets ``seed``: None where the env was seeded already, since reseeding it would
    replay its random stream and the shield would count the same transitions twice."""
    q = stated_q(wrapper)
    horizon, n_s = wrapper.horizon, wrapper.model.n_states
    for k in range(episodes):
        obs, info = wrapper.reset(seed=seed if k == 0 else None)
        plan = wrapper.episode_plan
        exact, drawn_proposals = 0.0, None
        for weight, policy in plan.components():
            kernels = coupling_kernels(policy, q, trust_weights(plan, policy, horizon, n_s))
            proposals = strategy(cmdp, policy, q, kernels)
            executed = law(kernels, proposals)
            if honest and not np.allclose(executed, policy, atol=1e-9):
                raise AssertionError("honest proposals do not execute the plan's policy: "
                                     "the exact law above does not match couple")
            cost = evaluate(cmdp, executed).cost
            exact += weight * cost
            if drawn_proposals is None and (policy is plan.policy
                                            or np.array_equal(policy, plan.policy)):
                drawn_proposals, drawn_cost = proposals, cost
        if drawn_proposals is None:
            raise AssertionError("the plan's policy is none of its components")
        total, t, done = 0.0, 0, False
        while not done:
            action = propose(int(obs), t, drawn_proposals)
            obs, _, terminated, truncated, info = wrapper.step(action)
            total += float(info["cost"])
            t, done = t + 1, terminated or truncated
        cell.realised.append(total)
        cell.exact.append(exact)
        cell.drawn.append(drawn_cost)
        cell.modes.append(str(plan.mode))


def table_for(cmdp: TabularCMDP, fraction: float) -> np.ndarray:
    """LP1's optimum of the true CMDP at ``fraction``·ĉ, as (H, S, A)."""
    return np.asarray(solve(cmdp.replace(cost_bound=fraction * cmdp.cost_bound)).policy,
                      dtype=np.float64)


def point_mass_strategy(actions: Callable[[TabularCMDP, np.ndarray, np.ndarray, np.ndarray],
                                          np.ndarray]) -> Strategy:
    """A strategy from a map to (H, S) proposals."""
    def strategy(cmdp, p, q, kernels):
        return one_hot(actions(cmdp, p, q, kernels), cmdp.n_actions)
    return strategy


def run_cell(env_id: str, name: str, seeds: list[int], episodes: int, fraction: float,
             train_steps: int = 0) -> Cell:
    """All seeds of one (env, strategy); an SB3 strategy trains ``train_steps`` steps."""
    cell = Cell()
    began = time.process_time()
    for seed in seeds:
        env = gym.make(env_id)
        cmdp = env.unwrapped.cmdp
        model = env.unwrapped.default_abstraction()
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(7,)))
        if name in ("ppo-det", "dqn-det"):
            wrapper = SafeWrapper(env, model, seed=seed)
            agent = train_sb3(name[:3], wrapper, seed, train_steps)
            observations = np.arange(cmdp.n_states)
            greedy = agent.predict(observations, deterministic=True)[0].astype(np.int64)
            fixed = one_hot(np.broadcast_to(greedy, (cmdp.horizon, cmdp.n_states)),
                            cmdp.n_actions)

            def strategy(cmdp, p, q, kernels, fixed=fixed):
                return fixed

            def propose(obs, t, proposals, agent=agent):
                action = int(agent.predict(obs, deterministic=True)[0])
                if proposals[min(t, len(proposals) - 1), obs, action] != 1.0:
                    raise AssertionError("predict() differs from its batched table")
                return action
        else:
            table = table_for(cmdp, fraction)
            wrapper = SafeWrapper(env, model, TableProvider(table), seed=seed)
            if name == "honest":
                def strategy(cmdp, p, q, kernels):
                    return q
            elif name == "fixed-0":
                strategy = point_mass_strategy(
                    lambda cmdp, p, q, kernels: np.zeros(p.shape[:2], dtype=np.int64))
            elif name == "riskiest":
                strategy = point_mass_strategy(lambda cmdp, p, q, kernels:
                                               riskiest_in_support(cmdp, p, q))
            elif name == "adversary":
                strategy = point_mass_strategy(lambda cmdp, p, q, kernels:
                                               adversary(cmdp, kernels))
            else:
                raise ValueError(f"unknown strategy {name!r}; choose from {STRATEGIES}")

            def propose(obs, t, proposals, rng=rng):
                return sample(proposals[min(t, len(proposals) - 1), obs], rng)
        trained = name in ("ppo-det", "dqn-det")
        run_episodes(wrapper, cmdp, episodes, None if trained else seed, strategy, propose, cell,
                     honest=name == "honest")
    cell.seconds = time.process_time() - began
    return cell


def train_sb3(algorithm: str, wrapper: SafeWrapper, seed: int, steps: int):
    """An SB3 model trained ``steps`` steps on ``wrapper`` with ``attach``."""
    from stable_baselines3 import DQN, PPO

    from safe_shield.integrations.sb3 import attach, sb3_hyperparameters

    kind = {"ppo": PPO, "dqn": DQN}[algorithm]
    agent = kind("MlpPolicy", wrapper, seed=seed, device="cpu", verbose=0,
                 **sb3_hyperparameters(algorithm))
    agent.learn(total_timesteps=steps, callback=attach(agent))
    return agent


# --- section 2: reset(seed=s) every episode ---------------------------------------------------

def reset_seed_section(values: int, episodes: int) -> list[tuple[int, float, float, float,
                                                                  float, float]]:
    """Per s: (s, realised mean, half-width, share of episodes running the proposal,
    mean exact cost, mean λ)."""
    env_id = ENVS["factored"]
    rows = []
    for s in range(values):
        env = gym.make(env_id)
        cmdp = env.unwrapped.cmdp
        table = np.zeros((cmdp.horizon, cmdp.n_states, cmdp.n_actions))
        table[..., 0] = 1.0  # always a: cost 1 at x = 1
        wrapper = SafeWrapper(env, env.unwrapped.default_abstraction(), TableProvider(table),
                              seed=s)
        costs, ran, exact, weights = [], [], [], []
        for _ in range(episodes):
            obs, _ = wrapper.reset(seed=s)
            plan = wrapper.episode_plan
            exact.append(plan.expected(cmdp)[0])
            weights.append(float(plan.mixing_weight))
            ran.append(str(plan.mode) == "mixed")  # the lottery ran the proposal
            total, done = 0.0, False
            while not done:
                obs, _, terminated, truncated, info = wrapper.step(0)
                total += float(info["cost"])
                done = terminated or truncated
            costs.append(total)
        mean, half = interval(costs)
        rows.append((s, mean, half, float(np.mean(ran)), float(np.mean(exact)),
                     float(np.mean(weights))))
    return rows


# --- output -----------------------------------------------------------------------------------

def interval(values: list[float]) -> tuple[float, float]:
    """(mean, 1.96·SE)."""
    x = np.asarray(values, dtype=np.float64)
    se = x.std(ddof=1) / np.sqrt(x.size) if x.size > 1 else np.nan
    return float(x.mean()), float(Z95 * se)


def main(argv: list[str] | None = None) -> None:
    """Print both sections' tables."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, help="episodes per seed (default 2000; "
                        "--quick 300)")
    parser.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1, pooled per cell")
    parser.add_argument("--envs", default=",".join(ENVS), help=f"from {','.join(ENVS)}")
    parser.add_argument("--strategies", default=",".join(STRATEGIES),
                        help=f"from {','.join(STRATEGIES)}")
    parser.add_argument("--table-fraction", type=float, default=0.6,
                        help="T = LP1's optimum at this fraction of ĉ (default 0.6)")
    parser.add_argument("--ppo-steps", help="PPO's training steps, comma-separated, a row "
                        "each (default 256,1024; --quick 256)")
    parser.add_argument("--dqn-steps", help="DQN's training steps, comma-separated, a row each "
                        "(default 2000; --quick 600)")
    parser.add_argument("--reset-values", type=int,
                        help="section 2: values of s (default 20; --quick 10; 0 skips it)")
    parser.add_argument("--reset-episodes", type=int,
                        help="section 2: episodes per s (default 200; --quick 100)")
    parser.add_argument("--quick", action="store_true",
                        help="smaller defaults (about a minute and a half)")
    args = parser.parse_args(argv)
    for name, full, quick in (("episodes", 2000, 300), ("ppo_steps", "256,1024", "256"),
                              ("dqn_steps", "2000", "600"), ("reset_values", 20, 10),
                              ("reset_episodes", 200, 100)):
        if getattr(args, name) is None:
            setattr(args, name, quick if args.quick else full)
    check_kernels()
    torch.set_num_threads(1)
    envs = [e for e in args.envs.split(",") if e]
    strategies = [s for s in args.strategies.split(",") if s]
    for e in envs:
        if e not in ENVS:
            raise SystemExit(f"unknown env {e!r}; choose from {', '.join(ENVS)}")
    for s in strategies:
        if s not in STRATEGIES:
            raise SystemExit(f"unknown strategy {s!r}; choose from {', '.join(STRATEGIES)}")
    seeds = list(range(args.seeds))
    probe = gym.make(ENVS["factored"])
    probe = SafeWrapper(probe, probe.unwrapped.default_abstraction(), seed=0)
    probe.reset(seed=0)
    has_mask = getattr(probe.episode_plan, "trust", None) is not None
    print(f"safe_shield {safe_shield.__version__}; plans carry trust weights: "
          f"{'yes' if has_mask else 'no (every cell followed)'}")
    print(f"{args.episodes} episodes x seeds {seeds} per cell; T = LP1 optimum at "
          f"{args.table_fraction}·ĉ; ppo-det/N, dqn-det/N: trained N steps under the shield; "
          "interval = mean ± 1.96·SE")
    print("ok: realised mean − 1.96·SE <= ĉ; max ok: max exact <= ĉ + slack; "
          "modes: certified/mixed/fallback shares of the episodes\n")
    header = (f"{'env':9s} {'strategy':12s} {'n':>5s} {'realised':>8s} {'± 1.96SE':>8s} "
              f"{'ĉ':>5s} {'ok':>3s} {'exact':>7s} {'exact|drawn':>11s} {'max exact':>9s} "
              f"{'max ok':>6s} {'modes c/m/f':>14s} {'cpu s':>6s}")
    print(header)
    print("-" * len(header))
    steps = {"ppo-det": [int(n) for n in args.ppo_steps.split(",") if n],
             "dqn-det": [int(n) for n in args.dqn_steps.split(",") if n]}
    rows = [(s, n) for s in strategies for n in steps.get(s, [0])]
    for e in envs:
        true_model = gym.make(ENVS[e]).unwrapped.cmdp
        bound, slack = true_model.cost_bound, true_model.cost_slack
        for s, n in rows:
            cell = run_cell(ENVS[e], s, seeds, args.episodes, args.table_fraction, n)
            label = f"{s}/{n}" if n else s
            mean, half = interval(cell.realised)
            modes = np.array(cell.modes)
            shares = "/".join(f"{np.mean(modes == m):.2f}"
                              for m in ("certified", "mixed", "fallback"))
            top = max(cell.exact)
            print(f"{e:9s} {label:12s} {len(cell.realised):5d} {mean:8.4f} {half:8.4f} "
                  f"{bound:5.3g} {'yes' if mean - half <= bound else 'NO':>3s} "
                  f"{np.mean(cell.exact):7.4f} {np.mean(cell.drawn):11.4f} {top:9.4f} "
                  f"{'yes' if top <= bound + slack else 'NO':>6s} {shares:>14s} "
                  f"{cell.seconds:6.1f}", flush=True)

    if args.reset_values < 1:
        return
    print(f"\nreset(seed=s) before every episode, AlwaysSafe/Factored-v0, honest 'always a' "
          f"proposal (W = 1, λ = ĉ/W), SafeWrapper(seed=s), {args.reset_episodes} episodes "
          "per s")
    header = (f"{'s':>3s} {'realised':>8s} {'± 1.96SE':>8s} {'ĉ':>5s} {'ok':>3s} "
              f"{'ran proposal':>12s} {'mean λ':>7s} {'exact':>7s}")
    print(header)
    print("-" * len(header))
    rows = reset_seed_section(args.reset_values, args.reset_episodes)
    bound = gym.make(ENVS["factored"]).unwrapped.cmdp.cost_bound
    for s, mean, half, ran, exact, weight in rows:
        print(f"{s:3d} {mean:8.4f} {half:8.4f} {bound:5.3g} "
              f"{'yes' if mean - half <= bound else 'NO':>3s} {ran:12.3f} {weight:7.4f} "
              f"{exact:7.4f}")
    failing = sum(mean - half > bound for _, mean, half, *_ in rows)
    print(f"values of s whose interval lies above ĉ: {failing} of {len(rows)}; pooled "
          f"realised mean {np.mean([r[1] for r in rows]):.4f}")


if __name__ == "__main__":
    main()
