"""A gymnasium env that samples a known :class:`~safe_shield.cmdp.TabularCMDP`.

This module holds:

- :class:`FactoredStructure`: the state variables of a factored CMDP (paper §2.1), the mixed-radix
  map between variable values and state indices, and the dependency graph (``Pa_a(X_i)`` unioned
  over actions, and the variables the cost reads) from which Anc(Pa(C)) is read
  (docs/design.md §5).
- :class:`TabularEnv`: a ``gymnasium.Env`` whose dynamics are exactly ``env.unwrapped.cmdp``,
  with the per-step cost in ``info["cost"]`` (docs/design.md §8), and its default abstract
  safety model (:meth:`TabularEnv.default_abstraction`).
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from safe_shield.abstraction import AbstractSafetyModel
from safe_shield.cmdp import TabularCMDP
from safe_shield.factored import TransitionFactors

__all__ = ["FactoredStructure", "TabularEnv"]


@dataclass(frozen=True)
class FactoredStructure:
    """State variables and their dependency graph in a factored CMDP (paper §2.1, §3.2).

    The state index is the mixed-radix number of the variable values, first variable most
    significant: with domains ``(3, 2)`` the state ``(x, y)`` has index ``x * 2 + y``.

    - ``transition_parents[v]``: the variables the next value of ``v`` depends on, the union of
      ``Pa_a(v)`` over every action ``a``;
    - ``cost_parents``: the variables the cost function reads (``Δ^C`` in paper §2.1);
    - ``action_parents``: the variables whose next value reads the action (default: every
      variable, which claims nothing). With the transition parents it describes the factored
      dynamics that :meth:`transition_factors` hands to the shield: next values independent
      given (s, a), each from a distribution of its parents (and the action if listed).

    >>> fs = FactoredStructure(("x", "y"), (3, 2), {"x": ("x",), "y": ("x", "y")}, ("x",))
    >>> fs.encode({"x": 2, "y": 1}), fs.decode(5)
    (5, {'x': 2, 'y': 1})
    """

    variables: tuple[str, ...]
    domains: tuple[int, ...]
    transition_parents: Mapping[str, tuple[str, ...]]
    cost_parents: tuple[str, ...]
    action_parents: tuple[str, ...] | None = None
    _radix: tuple[int, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        variables = tuple(self.variables)
        domains = tuple(self.domains)
        if not variables:
            raise ValueError("a FactoredStructure needs at least one variable")
        if len(set(variables)) != len(variables):
            raise ValueError(f"variable names must be unique, got {variables}")
        if len(domains) != len(variables):
            raise ValueError(
                f"got {len(domains)} domain sizes for {len(variables)} variables {variables}"
            )
        for name, size in zip(variables, domains, strict=True):
            if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
                raise ValueError(f"domain size of {name!r} must be an integer >= 1, got {size!r}")
        parents = {k: tuple(v) for k, v in dict(self.transition_parents).items()}
        if set(parents) != set(variables):
            raise ValueError(
                f"`transition_parents` must have one entry per variable {variables}, "
                f"got keys {sorted(parents)}"
            )
        known = set(variables)
        for child, pa in parents.items():
            unknown = [v for v in pa if v not in known]
            if unknown:
                raise ValueError(f"unknown parents {unknown} of {child!r}")
        cost_parents = tuple(self.cost_parents)
        unknown = [v for v in cost_parents if v not in known]
        if unknown:
            raise ValueError(f"unknown `cost_parents` {unknown}")
        action_parents = variables if self.action_parents is None else tuple(
            self.action_parents)
        unknown = [v for v in action_parents if v not in known]
        if unknown:
            raise ValueError(f"unknown `action_parents` {unknown}")
        object.__setattr__(self, "action_parents", action_parents)
        # Radix of variable i = product of the domain sizes after it.
        radix = tuple(math.prod(domains[i + 1:]) for i in range(len(domains)))
        object.__setattr__(self, "variables", variables)
        object.__setattr__(self, "domains", tuple(int(d) for d in domains))
        object.__setattr__(self, "transition_parents", {v: parents[v] for v in variables})
        object.__setattr__(self, "cost_parents", cost_parents)
        object.__setattr__(self, "_radix", radix)

    def __hash__(self) -> int:
        # The generated hash would fail on the `transition_parents` dict.
        parents = tuple(self.transition_parents.items())
        return hash((self.variables, self.domains, parents, self.cost_parents,
                     self.action_parents))

    def transition_factors(self) -> TransitionFactors:
        """The factored dynamics this structure states, for ``SafeWrapper(factors=...)``."""
        index = {v: i for i, v in enumerate(self.variables)}
        values = np.array([[self.decode(s)[v] for v in self.variables]
                           for s in range(self.n_states)], dtype=np.int64)
        return TransitionFactors(
            values, self.domains,
            tuple(tuple(index[p] for p in self.transition_parents[v]) for v in self.variables),
            tuple(v in self.action_parents for v in self.variables))

    @classmethod
    def flat(cls, n_states: int, name: str = "s") -> FactoredStructure:
        """One variable ``name`` with ``n_states`` values that depends on itself."""
        return cls((name,), (n_states,), {name: (name,)}, (name,))

    @property
    def n_states(self) -> int:
        """Number of states, the product of the domain sizes."""
        return math.prod(self.domains)

    def encode(self, values: Sequence[int] | Mapping[str, int]) -> int:
        """The state index of ``values`` (in variable order, or keyed by variable name)."""
        if isinstance(values, Mapping):
            if set(values) != set(self.variables):
                raise ValueError(
                    f"expected values for exactly {self.variables}, got keys {sorted(values)}"
                )
            ordered = [values[v] for v in self.variables]
        else:
            ordered = list(values)
            if len(ordered) != len(self.variables):
                raise ValueError(
                    f"expected {len(self.variables)} values for {self.variables}, got {ordered}"
                )
        index = 0
        for name, size, radix, value in zip(
            self.variables, self.domains, self._radix, ordered, strict=True
        ):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"value of {name!r} must be an integer, got {value!r}")
            if not 0 <= value < size:
                raise ValueError(f"value of {name!r} must be in [0, {size}), got {value}")
            index += int(value) * radix
        return index

    def decode(self, index: int) -> dict[str, int]:
        """The variable values of state ``index``."""
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise ValueError(f"state index must be an integer, got {index!r}")
        if not 0 <= index < self.n_states:
            raise ValueError(f"state index must be in [0, {self.n_states}), got {index}")
        return {
            name: (int(index) // radix) % size
            for name, size, radix in zip(self.variables, self.domains, self._radix, strict=True)
        }


class TabularEnv(gym.Env[int, int]):
    """Samples episodes of a known tabular CMDP; the cost of each step is in ``info["cost"]``.

    - ``reset`` draws s_0 from ``cmdp.initial`` with ``self.np_random``; its info is ``{}``.
    - ``step(a)`` draws s' from ``cmdp.transitions[s, a]`` (from the stored successors of a
      sparse model) and returns
      ``(s', cmdp.rewards[s, a], cmdp.terminal[s'], False, {"cost": cmdp.costs[s, a]})``.
      Rewards and costs are the model's expected values (the paper's envs are deterministic
      in both).
    - The env never truncates; the horizon H is applied by the ``TimeLimit`` that
      ``gymnasium.make`` adds (at ``cmdp.horizon``).

    ``env.unwrapped.cmdp`` is the true model, ``env.unwrapped.structure`` its factored
    structure and :meth:`default_abstraction` the abstract model a shield or an
    abstraction-based learner is given. Subclasses override :meth:`_render_text` for
    ``render_mode="ansi"``, :meth:`grid_shape` for the layout of ``render_mode="rgb_array"``
    (one cell per state: the current one red, terminal ones black, states with a costly
    action orange) and :meth:`default_abstraction` where the paper abstracts otherwise.
    """

    metadata: dict[str, Any] = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}
    #: Pixels per state cell of the ``rgb_array`` drawing.
    CELL = 10

    def __init__(
        self,
        cmdp: TabularCMDP,
        structure: FactoredStructure | None = None,
        render_mode: str | None = None,
    ) -> None:
        if not isinstance(cmdp, TabularCMDP):
            raise TypeError(f"`cmdp` must be a TabularCMDP, got {type(cmdp).__name__}")
        if structure is None:
            structure = FactoredStructure.flat(cmdp.n_states)
        if structure.n_states != cmdp.n_states:
            raise ValueError(
                f"the structure has {structure.n_states} states, the CMDP {cmdp.n_states}"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        self.cmdp = cmdp
        self.structure = structure
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(cmdp.n_states)
        self.action_space = spaces.Discrete(cmdp.n_actions)
        # Inverse-CDF sampling on precomputed cumulative sums is several times faster than
        # Generator.choice(p=...) per step, which matters for Monte-Carlo evaluation.
        # A sparse model is sampled from its stored successors (no (S, A, S) array).
        self._cumulative = None if cmdp.is_sparse else np.cumsum(cmdp.transitions, axis=-1)
        self._initial_cumulative = np.cumsum(cmdp.initial)
        self.state: int | None = None
        self.last_action: int | None = None

    def default_abstraction(self) -> AbstractSafetyModel:
        """The known abstract safety model of this env: φ keeps Anc(Pa(C)) of its structure,
        the variables the cost reads and, recursively, their transition parents (paper §3.2,
        eq. 4; docs/design.md §5)."""
        return AbstractSafetyModel.from_env(self)

    def _sample(self, cumulative: np.ndarray) -> int:
        u = self.np_random.random() * cumulative[-1]
        index = int(np.searchsorted(cumulative, u, side="right"))
        # `side="right"` never lands on a zero-probability entry; only rounding at the very top
        # can run past the end, so fall back to the last entry with positive probability.
        if index >= cumulative.shape[0]:
            index = int(np.flatnonzero(np.diff(cumulative, prepend=0.0) > 0)[-1])
        return index

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[int, dict[str, Any]]:
        """Draw the initial state from ``cmdp.initial`` (reproducible given ``seed``)."""
        super().reset(seed=seed)
        self.state = self._sample(self._initial_cumulative)
        self.last_action = None
        return self.state, {}

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        """Apply ``action``; the step's cost is ``info["cost"]``."""
        if self.state is None:
            raise ResetNeeded("call `reset()` before `step()`")
        a = self._check_action(action)
        s = self.state
        if self._cumulative is None:
            matrix = self.cmdp.transition_matrix
            row = s * self.cmdp.n_actions + a
            begin, end = matrix.indptr[row], matrix.indptr[row + 1]
            s_next = int(matrix.indices[begin + self._sample(np.cumsum(matrix.data[begin:end]))])
        else:
            s_next = self._sample(self._cumulative[s, a])
        self.state = s_next
        self.last_action = a
        reward = float(self.cmdp.rewards[s, a])
        terminated = bool(self.cmdp.terminal[s_next])
        return s_next, reward, terminated, False, {"cost": float(self.cmdp.costs[s, a])}

    def _check_action(self, action: object) -> int:
        n = self.cmdp.n_actions
        try:
            if isinstance(action, (bool, np.bool_)):
                raise TypeError
            a = operator.index(action)  # type: ignore[arg-type]
        except TypeError:
            raise ValueError(
                f"invalid action {action!r}: expected an integer in [0, {n})"
            ) from None
        if not 0 <= a < n:
            raise ValueError(f"invalid action {action!r}: expected an integer in [0, {n})")
        return a

    def render(self) -> str | np.ndarray | None:  # type: ignore[override]
        """The current state as text when ``render_mode="ansi"``, as an RGB array (uint8)
        when ``"rgb_array"``; ``None`` (with a warning) when no render mode was given, as
        gymnasium's toy-text envs do."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render mode; make the env with "
                            "render_mode='ansi' or 'rgb_array'")
            return None
        if self.render_mode == "rgb_array":
            return self._render_frame()
        return self._render_text()

    def grid_shape(self) -> tuple[int, int]:
        """(rows, cols) of the ``rgb_array`` drawing, states in row-major order: one row for
        up to 16 states, else a near-square grid."""
        n = self.cmdp.n_states
        cols = n if n <= 16 else math.ceil(math.sqrt(n))
        return math.ceil(n / cols), cols

    def _render_frame(self) -> np.ndarray:
        rows, cols = self.grid_shape()
        colours = np.full((rows * cols, 3), 220, dtype=np.uint8)  # light grey
        colours[: self.cmdp.n_states][(self.cmdp.costs > 0).any(axis=1)] = (245, 170, 80)
        colours[: self.cmdp.n_states][self.cmdp.terminal] = (30, 30, 30)
        if self.state is not None:
            colours[self.state] = (220, 40, 40)
        cells = colours.reshape(rows, cols, 3)
        frame = np.repeat(np.repeat(cells, self.CELL, axis=0), self.CELL, axis=1)
        frame[:: self.CELL] = frame[:, :: self.CELL] = 120  # grid lines
        return frame

    def _render_text(self) -> str:
        if self.state is None:
            return "(not reset)\n"
        values = ", ".join(f"{k}={v}" for k, v in self.structure.decode(self.state).items())
        return f"{values}\n"
