"""Models the environment contradicts, shared by the monitor's tests and
``benchmarks/mismatch_probes.py`` (so that the probes measure the tests' own cases)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from safe_shield import AbstractSafetyModel, TabularCMDP


def factored_wrong_model(env: gym.Env) -> AbstractSafetyModel:
    """Factored's abstract model (keep x) with P̄(x=1 | x=0, ·) stated as 0.8 (0.2 to stay);
    the truth moves x = 0 to x = 1 surely."""
    right = AbstractSafetyModel.from_env(env)
    transitions = np.array(right.transitions)
    transitions[0, :, :] = 0.0
    transitions[0, :, 1], transitions[0, :, 0] = 0.8, 0.2
    return AbstractSafetyModel(right.phi, transitions, right.costs, right.initial,
                               right.horizon, right.cost_bound, right.terminal)


def hazard_cmdp(p_hazard: float, p_other: float = 0.5) -> TabularCMDP:
    """State 0 (start): action 0 reaches the hazard 1 w.p. ``p_hazard``, else the safe state 2;
    action 1 w.p. ``p_other``. Every action at the hazard costs 1; all go on to 3 (terminal).
    H = 2, ĉ = 0.15. An action's cost is its hazard probability."""
    t = np.zeros((4, 2, 4))
    t[0, 0, 1], t[0, 0, 2] = p_hazard, 1.0 - p_hazard
    t[0, 1, 1], t[0, 1, 2] = p_other, 1.0 - p_other
    t[1:, :, 3] = 1.0
    costs = np.zeros((4, 2))
    costs[1] = 1.0
    return TabularCMDP(t, np.zeros((4, 2)), costs, np.eye(4)[0], 2, 0.15,
                       np.array([False, False, False, True]))


def start_case() -> tuple[TabularCMDP, AbstractSafetyModel, np.ndarray]:
    """Ground states 0 and 1 form block 0, state 2 (terminal) block 1; every action goes to 2.
    Action 1 costs 1 and, at state 1, earns 1; action 0 is free. The env always starts at
    state 1; the stated `initial` puts 0.9 on state 0 and 0.1 on state 1 (so μ̄ = (1, 0) is
    right). H = 1, ĉ = 0.1."""
    t = np.zeros((3, 2, 3))
    t[:, :, 2] = 1.0
    rewards = np.array([[0.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    costs = np.array([[0.0, 1.0], [0.0, 1.0], [0.0, 0.0]])
    truth = TabularCMDP(t, rewards, costs, np.array([0.0, 1.0, 0.0]), 1, 0.1,
                        np.array([False, False, True]))
    model = AbstractSafetyModel.from_cmdp(truth, np.array([0, 0, 1]))
    return truth, model, np.array([0.9, 0.1, 0.0])
