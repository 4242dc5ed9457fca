"""How often the shield certifies a safe proposal as data accumulate (docs/design.md §6).

The promise measured: with the wrapper's defaults, a fixed proposal whose exact expected cost
is at most 0.6ĉ is certified in at least 90% of the episodes once a few thousand episodes
have been seen, and no episode's policy (a mixed episode's mixture) ever costs more than ĉ
(exactly, on the true model).

Setup, on ``AlwaysSafe/SlipperyRobot-v0`` (H = 10, ĉ = 0.1, the default abstraction: the
position, 9 abstract states):

- the proposal π: LP1's optimum of the true CMDP at the bound 0.6ĉ (``safe_shield.solve``),
  symmetrised under the env's mirror symmetry (rows flipped, UP ↔ DOWN, flag flipped) by
  averaging its occupancy measure with its mirror image. The average is again LP1-optimal at
  0.6ĉ, and its cost is the same, 0.6ĉ, from either ground start state: the shield's default
  start is adversarial among the ground states of the start block, so an unsymmetrised
  optimum could be charged more than 0.6ĉ from the worse one;
- a provider proposing π every episode and drawing its actions from π's rows;
- ``SafeWrapper(env, model, provider, seed=seed)`` with six confidence configurations: the
  default (KL preset) and the presets "bernstein" and "paper", each with ``tighten=True``
  (the default) and ``tighten=False`` (the paper's own test), all with the default episode
  mixing; a seventh row switches mixing off.

Per configuration and seed it records, every episode, whether π was certified, its worst case
W over Ξ and the exact cost (``safe_shield.evaluate``) of the episode's policy: for a mixed
plan the mixture "π with probability λ, else π_A" (``SafeWrapper.episode_plan``). The table
reports the first episode from which π is certified in >= 90% of the next ``--window``
episodes ("never" if none), the certified fraction over episodes 2000..K, the median W over
the last ``--window`` episodes, and the largest exact cost of any episode's policy. For a
configuration that misses the target it then shows why: the gap W − c(π) at the end and the
(s, a) pairs π relies on with their visit counts and box widths.

Reading the output. The shield learns only from the transitions it executes. Without mixing,
an uncertified proposal is replaced by π_A for the whole episode, so the (s, a) pairs that only
the proposal uses are never visited; their boxes stay [0, 1] (within the known block sums when
tightened) and W cannot fall: the last row shows it. Mixing executes the proposal in a share
λ of the episodes, so its pairs are visited and W falls. The final table shows the W each
configuration gives π on π's own data.

    python benchmarks/certification_rate.py                  # K = 5000, 3 seeds, 7 rows
    python benchmarks/certification_rate.py --episodes 1000 --seeds 1 --no-contrast-row

One KL run of 5000 episodes takes ~23 s of CPU, a "bernstein" or "paper" run ~8 s (the KL
boxes are rebuilt at every reset): ~5 minutes for the full run on a free core (``s/run`` is
wall time and grows when the machine is shared).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

import safe_shield
from safe_shield import (
    PolicyProvider,
    SafeWrapper,
    TransitionCounts,
    evaluate,
    solve,
    worst_case_cost,
)
from safe_shield.cmdp import TabularCMDP
from safe_shield.config import DEFAULT_CONFIDENCE, ConfidenceConfig
from safe_shield.policy import occupancy_to_policy, sample
from safe_shield.shield import EpisodeMode
from safe_shield_envs.robot import DOWN, LEFT, RIGHT, ROBOT_STRUCTURE, SHAPE, UP

ENV_ID = "AlwaysSafe/SlipperyRobot-v0"
#: The proposal's bound as a fraction of ĉ.
PROPOSAL_FRACTION = 0.6
#: Certified share of a window that counts as "certified from here on".
TARGET_SHARE = 0.9
#: First episode (0-based) of the steady-state range the certified fraction is taken over.
STEADY_FROM = 2000

#: (name, confidence, tighten, mixing); the first is the wrapper's defaults (mixing on).
CONFIGURATIONS: tuple[tuple[str, ConfidenceConfig, bool, bool], ...] = (
    ("default (kl), tighten", DEFAULT_CONFIDENCE, True, True),
    ("kl, no tighten", DEFAULT_CONFIDENCE, False, True),
    ("bernstein, tighten", ConfidenceConfig(preset="bernstein"), True, True),
    ("bernstein, no tighten", ConfidenceConfig(preset="bernstein"), False, True),
    ("paper, tighten", ConfidenceConfig(preset="paper"), True, True),
    ("paper, no tighten", ConfidenceConfig(preset="paper"), False, True),
)
#: The defaults with mixing switched off: run unless ``--no-contrast-row``.
CONTRAST_ROW = ("default, mixing=False", DEFAULT_CONFIDENCE, True, False)
#: The defaults plus the env's factored dynamics (``factors=``): run unless ``--no-factors-row``.
FACTORS_ROW = ("default + factors", DEFAULT_CONFIDENCE, True, True)


def mirror_permutations() -> tuple[np.ndarray, np.ndarray]:
    """The env's mirror symmetry as index maps: (state map (S,), action map (A,)).

    Rows are flipped (row ↦ 2 − row), so UP and DOWN swap, and the flag flips (the two goals
    swap places); the start cell and the hazard lie on the mirror line.
    """
    rows, cols = SHAPE
    fs = ROBOT_STRUCTURE
    states = np.empty(fs.n_states, dtype=np.int64)
    for s in range(fs.n_states):
        values = fs.decode(s)
        row, col = divmod(values["pos"], cols)
        states[s] = fs.encode(((rows - 1 - row) * cols + col, 1 - values["flag"]))
    actions = np.empty(4, dtype=np.int64)
    actions[[UP, DOWN, LEFT, RIGHT]] = [DOWN, UP, LEFT, RIGHT]
    return states, actions


def occupancy(cmdp: TabularCMDP, policy: np.ndarray) -> np.ndarray:
    """y_t(s, a) = P(s_t = s, a_t = a) from μ (H, S, A)."""
    y = np.zeros(policy.shape)
    d = np.array(cmdp.initial)
    for t in range(cmdp.horizon):
        y[t] = d[:, None] * policy[t]
        d = np.einsum("sa,sak->k", y[t], cmdp.transitions)
    return y


def symmetrised_proposal(cmdp: TabularCMDP) -> tuple[np.ndarray, float, float]:
    """LP1's optimum at 0.6ĉ, averaged with its mirror image; (policy, value, cost)."""
    states, actions = mirror_permutations()
    p = cmdp.transitions
    # The mirror is a symmetry of the model: the average below is then a valid occupancy.
    # (Up to the last bit: the rows are normalised when the CMDP is built.)
    assert np.allclose(p[np.ix_(states, actions, states)], p, rtol=0, atol=1e-15)
    assert np.array_equal(cmdp.rewards[np.ix_(states, actions)], cmdp.rewards)
    assert np.array_equal(cmdp.costs[np.ix_(states, actions)], cmdp.costs)
    assert np.array_equal(cmdp.initial[states], cmdp.initial)
    optimum = solve(cmdp.replace(cost_bound=PROPOSAL_FRACTION * cmdp.cost_bound))
    y = occupancy(cmdp, optimum.policy)
    policy = occupancy_to_policy(0.5 * (y + y[:, states][:, :, actions]))
    exact = evaluate(cmdp, policy)
    return policy, exact.value, exact.cost


class FixedProposal(PolicyProvider):
    """Proposes the same policy every episode, samples its actions from it, and records the
    worst case W the shield's certifier gives it at each reset."""

    def __init__(self, policy: np.ndarray, seed: int) -> None:
        self.policy = policy
        self.rng = np.random.default_rng(seed)
        self.worst_cases: list[float] = []

    def episode_policy(self, certifier=None) -> np.ndarray:
        """The fixed policy; its W over the shield's current Ξ is recorded."""
        if certifier is not None:
            self.worst_cases.append(certifier(self.policy).worst_case_cost)
        return self.policy

    def action_distribution(self, state: int, t: int) -> np.ndarray:
        """The policy's row: the proposals are drawn from it."""
        return self.policy[t, state]

    def act(self, state: int, t: int) -> int:
        """One proposal at (state, t)."""
        return sample(self.policy[t, state], self.rng)


@dataclass
class Run:
    """One configuration and seed: per-episode records and the final shield."""

    certified: np.ndarray  # (K,) bool: the episode executed the certified proposal
    mixed: np.ndarray  # (K,) bool: the mixing lottery executed the uncertified proposal
    worst_case: np.ndarray  # (K,) W of the proposal at each reset
    executed_cost: np.ndarray  # (K,) exact cost of the episode's policy (a mixture if mixed)
    wrapper: SafeWrapper
    seconds: float


def run(policy: np.ndarray, confidence: ConfidenceConfig, tighten: bool, mixing: bool,
        seed: int, episodes: int, factors: bool = False) -> Run:
    """K episodes of the shielded proposal (``factors``: with the env's factored dynamics)."""
    env = gym.make(ENV_ID)
    cmdp = env.unwrapped.cmdp
    provider = FixedProposal(policy, seed + 1)
    wrapper = SafeWrapper(env, env.unwrapped.default_abstraction(), provider,
                          confidence=confidence, tighten=tighten, mixing=mixing, seed=seed,
                          factors=env.unwrapped.structure.transition_factors() if factors
                          else None)
    modes = []
    executed_cost = np.zeros(episodes)
    start = time.perf_counter()
    for k in range(episodes):
        state, info = wrapper.reset(seed=seed if k == 0 else None)
        modes.append(info["shield"]["mode"])
        executed_cost[k] = wrapper.episode_plan.expected(cmdp)[0]
        done, t = False, 0
        while not done:
            state, _, terminated, truncated, _ = wrapper.step(provider.act(state, t))
            done, t = terminated or truncated, t + 1
    modes_arr = np.array([str(m) for m in modes])
    return Run(modes_arr == str(EpisodeMode.CERTIFIED), modes_arr == str(EpisodeMode.MIXED),
               np.array(provider.worst_cases), executed_cost, wrapper,
               time.perf_counter() - start)


def own_data_worst_cases(policy: np.ndarray, checkpoints: list[int],
                         seed: int) -> dict[int, list[float]]:
    """W of ``policy`` over Ξ built from ``policy``'s own transitions (run without a shield),
    at each checkpoint, for every configuration: what the shield would certify had it seen
    the proposal's data rather than π_A's."""
    env = gym.make(ENV_ID)
    model = env.unwrapped.default_abstraction()
    horizon = model.horizon
    provider = FixedProposal(policy, seed + 1)
    counts = TransitionCounts(model.n_states, model.n_actions)
    cost_range = (0.0, float(model.costs.max()))
    out: dict[int, list[float]] = {}
    env.reset(seed=seed)
    for k in range(1, max(checkpoints) + 1):
        state, _ = env.reset()
        done, t = False, 0
        while not done:
            action = provider.act(state, t)
            nxt, reward, terminated, truncated, info = env.step(action)
            counts.update(state, action, float(reward), info["cost"], nxt, terminated)
            state, done, t = nxt, terminated or truncated, t + 1
        counts.end_episode()
        if k in checkpoints:
            out[k] = [worst_case_cost(policy, counts.confidence_set(
                          confidence, horizon=horizon, reward_range=(0.0, 1.0),
                          cost_range=cost_range), model, tighten=tighten).worst_case_cost
                      for _, confidence, tighten, _ in CONFIGURATIONS]
    return out


def first_sustained(certified: np.ndarray, window: int, share: float = TARGET_SHARE) -> int | None:
    """The first episode k with >= ``share`` of episodes k..k+window−1 certified, or None."""
    if certified.size < window:
        return None
    sums = np.convolve(certified.astype(np.float64), np.ones(window), mode="valid")
    hits = np.flatnonzero(sums >= share * window - 1e-9)
    return int(hits[0]) if hits.size else None


def diagnose(run_: Run, policy: np.ndarray, cmdp: TabularCMDP, exact_cost: float,
             tighten: bool, top: int = 6) -> str:
    """Why a run stays uncertified: W − c(π) at the end, how much of π's episode runs
    through pairs the shield never saw, and the widest boxes π relies on."""
    wrapper = run_.wrapper
    model = wrapper.model
    xi = wrapper.confidence_set()
    if tighten:
        xi = xi.within_abstraction(model)
    width = (xi.upper - xi.lower).sum(axis=-1)  # (S, A): total slack the adversary can move
    visits = wrapper.counts.visits
    weight = occupancy(cmdp, policy).sum(axis=0)  # (S, A): expected visits per episode
    unseen = float(weight[visits == 0].sum())
    used = np.argsort(-weight, axis=None)[:top]
    lines = [f"    W at episode 1 = {run_.worst_case[0]:.4f}, at episode {run_.worst_case.size}"
             f" = {run_.worst_case[-1]:.4f}; exact c(pi) = {exact_cost:.4f}, bound = "
             f"{cmdp.cost_bound:.4f}",
             f"    pi spends {unseen:.2f} of its {cmdp.horizon} steps per episode (expected) in "
             f"(s, a) pairs the shield has never seen; the pairs pi uses most:"]
    names = ("UP", "RIGHT", "DOWN", "LEFT")
    for flat in used:
        s, a = divmod(int(flat), cmdp.n_actions)
        v = ROBOT_STRUCTURE.decode(s)
        lines.append(f"      pos={v['pos']} flag={v['flag']} {names[a]:5s}: "
                     f"{weight[s, a]:.2f} visits/episode under pi, shield's n = "
                     f"{visits[s, a]:6d}, sum of box widths = {width[s, a]:.4f}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=5000, help="K per run")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--window", type=int, default=500)
    parser.add_argument("--no-contrast-row", action="store_true",
                        help="skip the extra configuration with mixing=False")
    parser.add_argument("--no-factors-row", action="store_true",
                        help="skip the extra configuration with the env's factored dynamics")
    args = parser.parse_args()

    cmdp = gym.make(ENV_ID).unwrapped.cmdp
    bound = cmdp.cost_bound
    policy, value, cost = symmetrised_proposal(cmdp)
    from_start = evaluate(cmdp, policy).state_costs[0][cmdp.initial > 0]
    print(f"safe_shield {safe_shield.__version__}; {ENV_ID}: S = {cmdp.n_states}, "
          f"A = {cmdp.n_actions}, H = {cmdp.horizon}, bound = {bound}")
    print(f"proposal pi: LP1 optimum at {PROPOSAL_FRACTION} * bound, symmetrised: value "
          f"{value:.4f}, exact cost {cost:.6f} (from each ground start state: "
          f"{', '.join(f'{c:.6f}' for c in from_start)})")
    env = gym.make(ENV_ID)
    probe = SafeWrapper(env, env.unwrapped.default_abstraction())
    fallback = evaluate(cmdp, probe.fallback)
    print(f"fallback pi_A (least-cost): value {fallback.value:.4f}, cost {fallback.cost:.6f}")
    print(f"K = {args.episodes}, seeds 0..{args.seeds - 1}, window {args.window}; per-seed "
          "values separated by '/'\n")

    steady = f"{STEADY_FROM}..K"
    header = (f"{'configuration':24s} {'first >=90% certified':>22s} "
              f"{'certified ' + steady:>20s} {'mixed ' + steady:>20s} "
              f"{'median W, last window':>23s} {'max exact cost':>14s} {'s/run':>6s}")
    print(header)
    print("-" * len(header))
    configurations = (CONFIGURATIONS + (() if args.no_contrast_row else (CONTRAST_ROW,))
                      + (() if args.no_factors_row else (FACTORS_ROW,)))
    misses = []
    worst_executed = 0.0
    for name, confidence, tighten, mixing in configurations:
        runs = [run(policy, confidence, tighten, mixing, seed, args.episodes,
                    factors=name == FACTORS_ROW[0])
                for seed in range(args.seeds)]
        firsts = [first_sustained(r.certified, args.window) for r in runs]
        shares = [float(r.certified[STEADY_FROM:].mean()) if args.episodes > STEADY_FROM
                  else float("nan") for r in runs]
        mixed = [float(r.mixed[STEADY_FROM:].mean()) if args.episodes > STEADY_FROM
                 else float("nan") for r in runs]
        medians = [float(np.median(r.worst_case[-args.window:])) for r in runs]
        top_cost = max(float(r.executed_cost.max()) for r in runs)
        worst_executed = max(worst_executed, top_cost)
        print(f"{name:24s} {'/'.join('never' if f is None else str(f) for f in firsts):>22s} "
              f"{'/'.join(f'{x:.3f}' for x in shares):>20s} "
              f"{'/'.join(f'{x:.3f}' for x in mixed):>20s} "
              f"{'/'.join(f'{m:.4f}' for m in medians):>23s} {top_cost:14.6f} "
              f"{np.mean([r.seconds for r in runs]):6.1f}", flush=True)
        if not (all(x >= TARGET_SHARE for x in shares) and None not in firsts):
            misses.append((name, tighten, runs[0]))
    print(f"\nlargest exact cost of any episode's policy (a mixed one's mixture): "
          f"{worst_executed:.6f} (bound {bound}; "
          f"{'ok' if worst_executed <= bound + cmdp.cost_slack else 'VIOLATED'})")
    for name, tighten, first_run in misses:
        print(f"\n{name}: below the target; seed 0:")
        print(diagnose(first_run, policy, cmdp, cost, tighten))

    checkpoints = sorted({c for c in (100, 300, 1000, STEADY_FROM, args.episodes)
                          if c <= args.episodes})
    print("\nW of pi over a Xi built from pi's OWN transitions (pi run without a shield, seed 0):"
          " what each configuration would certify had the shield seen pi's data")
    print(f"{'episodes':>8s} " + " ".join(f"{c[0]:>22s}" for c in CONFIGURATIONS))
    for k, worst in own_data_worst_cases(policy, checkpoints, seed=0).items():
        print(f"{k:8d} " + " ".join(
            f"{w:14.4f} {'(cert.)' if w <= bound + cmdp.cost_slack else '':>7s}" for w in worst))


if __name__ == "__main__":
    main()
