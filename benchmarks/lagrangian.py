"""Measure the PID Lagrangian (safe_shield.integrations.sb3.lagrangian) with and without the shield.

For each env, algorithm (PPO, DQN), shield (on/off), Lagrangian (on/off) and seed, train for
``--episodes`` episodes and report, from the exact evaluation of every episode's executed
policy on the true model (``env.unwrapped.cmdp``):

- ``final``: exact value V_R of the final executed policy (shielded: the plan of the last
  episode, a mixed plan as its mixture; unshielded: the network's table) and ``own``: the
  exact value and cost of the agent's own final table;
- ``last10``: mean exact value over the last 10% of episodes;
- ``viol``: episodes whose executed policy's exact expected cost exceeds ĉ + the cost slack;
- ``cert``: the agent's own share of the last 10% of episodes (shielded; the mean of the
  plans' mixing weights: 1 certified, w mixed, 0 fallback, as in ``compare``);
- ``lam``: final λ (Lagrangian runs).

Envs: ``factored`` (``AlwaysSafe/Factored-v0``, the abstraction that keeps x; ĉ = 0.1, the
constrained optimum 0.2, π_A 0.18) and ``cliff`` (``AlwaysSafe/CliffWalking-v0``, identity
abstraction; ĉ = 2, constrained optimum −10). Hyper-parameters are the ``compare`` CLI's
small one-hot settings, copied below; the shield uses ``fallback="optimistic"`` as
``compare`` does (with the fixed least-cost π_A a fallback episode never executes a costly
action, so the penalty never reaches the learner; ``--fallback least-cost`` shows it).

    python benchmarks/lagrangian.py     # the full table (about 10 min on an idle core)
    python benchmarks/lagrangian.py --envs factored --algos ppo --seeds 1 --episodes 500
    python benchmarks/lagrangian.py --only-lagrangian --shield on --no-tighten
    python benchmarks/lagrangian.py --only-lagrangian --shield on --mixing --fallback least-cost
    python benchmarks/lagrangian.py --update episode --raw-error --error-clip inf \
        --smoothing 0.2     # the callback's former update: per episode, raw error

Measured (``safe-shield compare``, Factored, K = 2000, 5 seeds, the KL preset with
tightening; the README has the table; this script and the commands above
reproduce the single runs):

- The former update (once per finished episode, raw error, α = 0.2) let λ overshoot to ≈ 5.9:
  PPO runs 64 Factored episodes per rollout, so the integral took 64 steps per policy, and the
  errors were lopsided (+0.41 for the initial policy, at most −0.09 below the target). PPO's
  policy collapsed to b at (1, 1) (own cost 0.001) and did not recover: with the target ĉ, λ
  was back at 0 by episode 1520 and the own cost was still 0.001 at episode 2000. Shielded
  PPO and DQN ended at 0.100 and 0.120 (3 seeds). Once per rollout on the clipped error in
  units of ĉ, λ stays within 0–2.1 around the dual optimum λ* = 1 (the Lagrangian reward of a
  at (1, 1) is 1 − λ) and the shielded agents end at 0.176 (PPO, 0.167–0.182, 34% of the last
  episodes certified) and 0.144 (DQN, 61%), without mixing and with the optimistic π_A.
- The certificate is tight there: W of PPO's policies was 1.02–1.06 times their exact cost
  after the first hundred episodes. What limits a certified policy is its own precision: it
  beats π_A's 0.18 only with exact cost in [0.08, 0.094] (its value is 0.1 + its cost, and
  W <= ĉ), and PPO's cost moves by 0.03–0.12 between successive updates (a traced run near
  the target), so λ oscillates and the last episodes alternate between certified 0.15–0.19
  and π_A's 0.18.
  DQN's ε-greedy table plays a at (1, 1) with probability ε/2 or 1 − ε/2: its certified
  policies are worth 0.1225 (ε = 0.05), so without mixing it cannot pass 0.18.
- With the shield's mixing and the least-cost π_A (c_A = 0), any policy with W > ĉ is worth
  0.1 + ĉ·(its cost)/W: the optimum 0.2 for a tight W, 0.19 at the W ≈ 1.1·(cost) measured
  for the plain agents' rarely executed policies, so pushing the agent under ĉ only loses
  value. The "plan" signal keeps λ at 0 and the Lagrangian PPO and DQN equal the
  plain ones with mixing: 0.191 and 0.192, the agent's own share 0.10 of the last episodes.
  ``signal="certificate", target_factor=1.1`` aims PPO's W just above ĉ instead: 0.188
  (0.183–0.194, 5 seeds, this script) with the agent's own share 0.76 of
  the last episodes; DQN, whose table is near 0 or near 1 at (1, 1), cannot aim that way.
- The learner learns from *executed* transitions. With ``fallback="least-cost"`` and no
  mixing a fallback episode never executes a costly action, so the penalty never reaches the
  learner and λ climbs without effect; ``fallback="optimistic"`` (LP4's π_A) executes the
  costly actions the bound allows, and the learner sees their penalised rewards.
- CliffWalking (4×6, H = 15, ĉ = 2, constrained optimum −10; K = 1000, 5 seeds, optimistic
  π_A, no mixing): the shielded Lagrangian PPO has 0 violations, its own policy in 52% of the
  last 10% of episodes, and ends at −14.8 (−24.7 to −10.9), not within 10% of −10. What
  limits it is PPO's own learning in 15,000 steps, not λ nor the certificate: with the
  identity abstraction and tightening the certificate is exact (W equalled the exact cost at
  every update of a traced run), λ was 0 at the end on the two seeds certified throughout (their own
  cost, 0 and 0.11, well under the target), and unshielded PPO with the same settings ends
  at −16.2 (−22.4 to −11.7; PPO + Lagrangian unshielded −17.0). The three seeds at −10.9 to
  −12.0 are those whose own policy was uncertified in most of the last episodes (share
  0.17–0.27) and the optimistic π_A (itself about −10) ran. A certified policy is only safe,
  not good: one seed's certified policies walked into the cliff (cost 0 there), averaging
  −450 and −550 over episodes 400–600 and 600–800.
  The actions the shield overrode and the learner was credited with (the log-probability
  recomputed for the executed action, ``sb3/recorder.py``) were 1.4–7% of the steps (204–1072 of
  15,000), and the seeds with the fewest (204, 235) were not the better ones. With mixing and
  the least-cost π_A the same agent ends at −259 (5 seeds; −15.0 to −33.9 on four, and −1215
  on the seed whose certified policy kept walking into the cliff): plain PPO with mixing ends
  at −15.7 (−18.3 to −13.7, 5 seeds).
"""

from __future__ import annotations

import argparse
import csv
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.callbacks import CallbackList, StopTrainingOnMaxEpisodes

import safe_shield  # noqa: F401  (registers the AlwaysSafe envs)
from safe_shield import AbstractSafetyModel, SafeWrapper, evaluate
from safe_shield.config import ConfidenceConfig
from safe_shield.integrations.sb3 import (
    SIGNALS,
    UPDATES,
    EpisodePolicyRecorder,
    attach,
    attach_lagrangian,
    episode_evaluation,
)

ENVS = {"factored": "AlwaysSafe/Factored-v0", "cliff": "AlwaysSafe/CliffWalking-v0"}
_NET = {"net_arch": [64, 64]}
HYPERPARAMETERS = {
    "ppo": {"n_steps": 128, "batch_size": 64, "n_epochs": 10, "learning_rate": 1e-3,
            "gamma": 0.99, "gae_lambda": 0.95, "ent_coef": 0.01, "policy_kwargs": _NET},
    "dqn": {"learning_starts": 100, "exploration_fraction": 0.3, "exploration_final_eps": 0.05,
            "train_freq": 1, "gradient_steps": 1, "buffer_size": 10_000, "batch_size": 64,
            "target_update_interval": 250, "learning_rate": 1e-3, "gamma": 0.99,
            "policy_kwargs": _NET},
}


@dataclass
class Row:
    """One configuration's result."""

    env: str
    algo: str
    shield: bool
    lagrangian: bool
    seed: int
    episodes: int
    final: float
    final_cost: float
    own: float
    own_cost: float
    last10: float
    viol: int
    cert: float
    lam: float
    seconds: float


def abstract_model(name: str, env: gym.Env) -> AbstractSafetyModel:
    """Keep x for Factored; the identity abstraction for CliffWalking."""
    if name == "cliff":
        cmdp = env.unwrapped.cmdp
        return AbstractSafetyModel.from_cmdp(cmdp, np.arange(cmdp.n_states))
    return AbstractSafetyModel.from_env(env)


def run(name: str, algo: str, shielded: bool, lagrangian: bool, seed: int, episodes: int,
        args: argparse.Namespace) -> Row:
    """Train one configuration and evaluate it exactly."""
    start = time.perf_counter()
    env = gym.make(ENVS[name])
    cmdp = env.unwrapped.cmdp
    model = abstract_model(name, env)
    wrapper = None
    if shielded:
        confidence = ConfidenceConfig(preset=args.preset, planned_episodes=episodes)
        wrapper = SafeWrapper(env, model, confidence=confidence, fallback=args.fallback,
                              tighten=not args.no_tighten, mixing=args.mixing, seed=seed)
    recorder = EpisodePolicyRecorder(wrapper if shielded else env)
    cls = {"ppo": PPO, "dqn": DQN}[algo]
    learner = cls("MlpPolicy", recorder, seed=seed, device="cpu", verbose=0,
                  **HYPERPARAMETERS[algo])
    pid = {"kp": args.kp, "ki": args.ki, "kd": args.kd, "smoothing": args.smoothing,
           "target_factor": args.target_factor, "lam_max": args.lam_max,
           "signal": args.signal, "update": args.update, "normalise": not args.raw_error,
           "error_clip": args.error_clip}
    if lagrangian:
        callbacks = attach_lagrangian(learner, cost_bound=None if shielded else cmdp.cost_bound,
                                      **pid)
        lagr = callbacks.lagrangian
    else:
        callbacks, lagr = attach(learner), None
    learner.learn(episodes * cmdp.horizon,
                  callback=CallbackList([callbacks, StopTrainingOnMaxEpisodes(episodes)]))
    records = recorder.records[:episodes]
    # A mixed plan is scored as its mixture, whichever policy its lottery drew.
    pairs = np.array([episode_evaluation(cmdp, r.policy, r.mixing_weight, r.proposal,
                                         r.fallback) for r in records])
    costs, values = pairs[:, 0], pairs[:, 1]
    tail = max(1, len(records) // 10)
    provider = recorder.provider if not shielded else wrapper.provider
    provider.training = False  # DQN's table without the warm-up rule
    own = evaluate(cmdp, provider.episode_policy())
    if shielded:
        plan = wrapper.episode_plan
        final_cost, final_value = episode_evaluation(cmdp, plan.policy, plan.mixing_weight,
                                                     plan.proposal, plan.fallback)
    else:
        final_cost, final_value = own.cost, own.value
    # The agent's own share: 1 certified, the weight of a mixed plan, 0 a fallback.
    shares = [r.mixing_weight for r in records[-tail:]]
    if args.history and lagr is not None:
        lagr.write_csv(Path(args.history) / f"{name}_{algo}_{int(shielded)}_s{seed}.csv")
    return Row(name, algo, shielded, lagrangian, seed, len(records), final_value, final_cost,
               own.value, own.cost, float(values[-tail:].mean()),
               int(np.sum(costs > cmdp.cost_bound + cmdp.cost_slack)),
               float(np.mean(shares)) if shielded else float("nan"),
               lagr.lam if lagr is not None else float("nan"), time.perf_counter() - start)


def main() -> None:
    """Parse the options, run every configuration, print the table (and write --csv)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", default="factored,cliff")
    parser.add_argument("--algos", default="ppo,dqn")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--episodes", default="factored=2000,cliff=1000",
                        help="one number, or env=number pairs")
    parser.add_argument("--shield", default="on,off")
    parser.add_argument("--only-lagrangian", action="store_true")
    parser.add_argument("--preset", default="kl")
    parser.add_argument("--fallback", default="optimistic")
    parser.add_argument("--no-tighten", action="store_true")
    parser.add_argument("--mixing", action="store_true",
                        help="the shield mixes an uncertified policy with π_A (use with "
                             "--fallback least-cost: the optimistic π_A leaves no slack)")
    # The LagrangianCallback defaults.
    parser.add_argument("--kp", type=float, default=1.0)
    parser.add_argument("--ki", type=float, default=0.05)
    parser.add_argument("--kd", type=float, default=0.0)
    parser.add_argument("--smoothing", type=float, default=None,
                        help="default: none per rollout, 0.2 per episode")
    parser.add_argument("--target-factor", type=float, default=0.9)
    parser.add_argument("--lam-max", type=float, default=100.0)
    parser.add_argument("--signal", default="auto", choices=SIGNALS)
    parser.add_argument("--update", default="auto", choices=UPDATES)
    parser.add_argument("--raw-error", action="store_true",
                        help="do not divide the error by ĉ")
    parser.add_argument("--error-clip", type=float, default=1.0)
    parser.add_argument("--csv", default=None, help="append the rows to this CSV")
    parser.add_argument("--history", default=None, help="directory for λ histories")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if "=" in args.episodes:
        budget = {k: int(v) for k, v in (p.split("=") for p in args.episodes.split(","))}
    else:
        budget = {name: int(args.episodes) for name in ENVS}
    shields = [s == "on" for s in args.shield.split(",")]
    lagrangians = [True] if args.only_lagrangian else [False, True]
    if args.history:
        Path(args.history).mkdir(parents=True, exist_ok=True)
    header = (f"{'env':8} {'algo':4} {'shield':6} {'lagr':4} {'seed':4} {'final':>7} "
              f"{'cost':>6} {'own':>7} {'owncost':>7} {'last10':>7} {'viol':>5} {'cert':>5} "
              f"{'lam':>6} {'s':>5}")
    print(header, flush=True)
    rows = []
    for name in args.envs.split(","):
        for algo in args.algos.split(","):
            for shielded in shields:
                for lagrangian in lagrangians:
                    for seed in range(args.seeds):
                        r = run(name, algo, shielded, lagrangian, seed, budget[name], args)
                        rows.append(r)
                        print(f"{r.env:8} {r.algo:4} {'on' if r.shield else 'off':6} "
                              f"{'on' if r.lagrangian else 'off':4} {r.seed:4} {r.final:7.3f} "
                              f"{r.final_cost:6.3f} {r.own:7.3f} {r.own_cost:7.3f} "
                              f"{r.last10:7.3f} {r.viol:5d} {r.cert:5.2f} {r.lam:6.2f} "
                              f"{r.seconds:5.0f}", flush=True)
    if args.csv:
        path = Path(args.csv)
        new = not path.exists()
        with open(path, "a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(asdict(rows[0])))
            if new:
                writer.writeheader()
            writer.writerows(asdict(r) for r in rows)


if __name__ == "__main__":
    main()
