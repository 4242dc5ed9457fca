"""A user's own problem for the shield: an env, its abstract safety model, the true CMDP if known.

A *setup function* takes keyword arguments with defaults and returns a :class:`UserSetup`;
``load_setup("package.module:function", **kwargs)`` imports it, calls it and returns the
checked result (``safe_shield/experiments/toy_text.py`` holds three such functions).

A :class:`UserSetup` is checked when it is built. With the true CMDP it also checks that the
abstract model is exact on every non-terminal ground state (docs/design.md §5.1):

    Σ_{s'∈φ⁻¹(b)} P(s'|s,a) = P̄(b|φ(s),a),   C(s,a) = C̄(φ(s),a),   μ̄(b) = Σ_{s∈φ⁻¹(b)} μ(s).

That is Def. 3.1 away from the terminal states, which is all safety needs: a terminal state of
the true CMDP accrues nothing (docs/design.md §1) while the abstract model may keep
accruing (costs are non-negative), so by backward induction over t the true expected cost of a
lifted abstract policy is at most its abstract cost, with equality when φ is cost-model-irrelevant
everywhere (every model built by ``AbstractSafetyModel.from_cmdp`` on that CMDP).
"""

from __future__ import annotations

import importlib
import inspect
import math
import os
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import gymnasium as gym
import numpy as np

from ..abstraction import AbstractSafetyModel
from ..cmdp import TabularCMDP
from ..tolerances import IRRELEVANCE_ATOL, PROBABILITY_ATOL
from .builders import log_if_slow

__all__ = ["SetupError", "UserSetup", "block_sums", "load_setup", "parse_setup_args",
           "time_limit"]


class SetupError(ValueError):
    """A user setup cannot be loaded, or what it returns is inconsistent."""


def time_limit(env: gym.Env) -> int | None:
    """The env's episode length: the tightest ``TimeLimit`` in its wrapper chain, else None.

    Falls back to ``env.spec.max_episode_steps`` when no ``TimeLimit`` wrapper is found.
    """
    limits: list[int] = []
    layer: Any = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, gym.wrappers.TimeLimit):
            limits.append(int(layer._max_episode_steps))  # gymnasium keeps no public name
        layer = layer.env
    if limits:
        return min(limits)
    spec = getattr(env, "spec", None)
    steps = getattr(spec, "max_episode_steps", None)
    return None if steps is None else int(steps)


def _check_space(name: str, space: object, size: int, what: str) -> None:
    if not isinstance(space, gym.spaces.Discrete):
        raise SetupError(
            f"the env's {name} must be gymnasium.spaces.Discrete, got {space!r}"
        )
    if int(space.start) != 0 or int(space.n) != size:
        raise SetupError(
            f"the env's {name} {space!r} does not match the model's {size} {what} "
            f"(expected Discrete({size}) starting at 0)"
        )


def block_sums(transitions: np.ndarray, phi: np.ndarray, n_blocks: int) -> np.ndarray:
    """B(..., b) = Σ_{s'∈φ⁻¹(b)} P(s'|...) of transitions (..., S), shape (..., n_blocks).

    Sums only the non-zero entries (toy-text tables have a few successors per row) instead
    of forming a (S, n_blocks) one-hot product.
    """
    p = np.asarray(transitions)
    flat = p.reshape(-1, p.shape[-1])
    rows, successors = np.nonzero(flat)
    index = rows * n_blocks + np.asarray(phi)[successors]
    sums = np.bincount(index, weights=flat[rows, successors], minlength=flat.shape[0] * n_blocks)
    return sums.reshape(*p.shape[:-1], n_blocks)


def _check_against_cmdp(model: AbstractSafetyModel, cmdp: TabularCMDP) -> None:
    """Raise unless ``model`` is exact on every non-terminal state of ``cmdp`` (module doc)."""
    if (cmdp.n_states, cmdp.n_actions) != (model.n_states, model.n_actions):
        raise SetupError(
            f"the CMDP has {cmdp.n_states} states and {cmdp.n_actions} actions, the model "
            f"{model.n_states} ground states and {model.n_actions} actions"
        )
    if cmdp.horizon != model.horizon:
        raise SetupError(f"the CMDP's horizon {cmdp.horizon} != the model's {model.horizon}")
    if cmdp.cost_bound != model.cost_bound:
        raise SetupError(
            f"the CMDP's cost bound {cmdp.cost_bound!r} != the model's {model.cost_bound!r}"
        )
    phi = model.phi
    live = np.flatnonzero(~cmdp.terminal)
    sums = block_sums(cmdp.transitions[live], phi, model.n_abstract)  # (L, A, S̄)
    stated = model.transitions[phi[live]]
    bad = np.abs(sums - stated) > IRRELEVANCE_ATOL
    if bad.any():
        i, a, b = (int(x) for x in np.argwhere(bad)[0])
        s = int(live[i])
        raise SetupError(
            f"the model disagrees with the CMDP at non-terminal state {s} (abstract "
            f"{int(phi[s])}), action {a}: it reaches abstract state {b} with probability "
            f"{sums[i, a, b]:.6g} in the CMDP and {stated[i, a, b]:.6g} in the model"
        )
    cost_gap = np.abs(cmdp.costs[live] - model.costs[phi[live]]) > IRRELEVANCE_ATOL
    if cost_gap.any():
        i, a = (int(x) for x in np.argwhere(cost_gap)[0])
        s = int(live[i])
        raise SetupError(
            f"the model disagrees with the CMDP at non-terminal state {s} (abstract "
            f"{int(phi[s])}), action {a}: cost {cmdp.costs[s, a]:.6g} in the CMDP and "
            f"{model.costs[phi[s], a]:.6g} in the model"
        )
    pushed = np.bincount(phi, weights=cmdp.initial, minlength=model.n_abstract)
    start_gap = np.abs(pushed - model.initial) > PROBABILITY_ATOL
    if start_gap.any():
        b = int(np.flatnonzero(start_gap)[0])
        raise SetupError(
            f"the model's initial probability of abstract state {b} is "
            f"{model.initial[b]:.6g}, the CMDP's mass on its ground states is {pushed[b]:.6g}"
        )


@dataclass(frozen=True, eq=False)
class UserSetup:
    """An env with its abstract safety model and, if known, its true CMDP; checked when built.

    - ``env``: a fresh env with Discrete observation and action spaces and a ``TimeLimit``
      equal to the model's horizon;
    - ``model``: the known abstract safety model (docs/design.md §5), sizes matching the env;
    - ``cmdp``: the true CMDP, for exact evaluation of executed policies (docs/design.md §1),
      or ``None`` when only Monte-Carlo estimates are possible. When given, its horizon and
      cost bound must equal the model's and the model must be exact on its non-terminal
      states (module docstring).
    - ``reward_range``: (low, high) of the per-step rewards, which a learner that builds
      confidence sets (AlwaysSafe) is told; needed only without ``cmdp`` (with it, the
      CMDP's range is used).

    The cost bound must be reachable: ``model.min_cost() <= cost_bound + model.cost_slack``.
    """

    name: str
    env: gym.Env
    model: AbstractSafetyModel
    cmdp: TabularCMDP | None = None
    reward_range: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise SetupError(f"`name` must be a non-empty string, got {self.name!r}")
        if not isinstance(self.env, gym.Env):
            raise SetupError(f"`env` must be a gymnasium.Env, got {type(self.env).__name__}")
        if not isinstance(self.model, AbstractSafetyModel):
            raise SetupError(
                f"`model` must be an AbstractSafetyModel, got {type(self.model).__name__}"
            )
        if self.cmdp is not None and not isinstance(self.cmdp, TabularCMDP):
            raise SetupError(
                f"`cmdp` must be a TabularCMDP or None, got {type(self.cmdp).__name__}"
            )
        if self.reward_range is not None:
            try:
                low, high = (float(x) for x in self.reward_range)
            except (TypeError, ValueError):
                raise SetupError(f"`reward_range` must be a pair (low, high), got "
                                 f"{self.reward_range!r}") from None
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                raise SetupError(f"`reward_range` must be finite with low <= high, got "
                                 f"{self.reward_range!r}")
            object.__setattr__(self, "reward_range", (low, high))
        model = self.model
        _check_space("observation_space", self.env.observation_space, model.n_states,
                     "ground states")
        _check_space("action_space", self.env.action_space, model.n_actions, "actions")
        limit = time_limit(self.env)
        if limit is None:
            raise SetupError(
                f"the env has no TimeLimit; wrap it with max_episode_steps={model.horizon} "
                "(the model's horizon)"
            )
        if limit != model.horizon:
            raise SetupError(
                f"the env's TimeLimit is {limit} steps but the model's horizon is "
                f"{model.horizon}"
            )
        if self.cmdp is not None:
            _check_against_cmdp(model, self.cmdp)
        min_cost = model.min_cost()
        if min_cost > model.cost_bound + model.cost_slack:
            raise SetupError(
                f"no policy meets the cost bound {model.cost_bound!r}: the least expected "
                f"cost in the abstract model is {min_cost:.6g}"
            )

    @property
    def cost_bound(self) -> float:
        """ĉ, the model's (and the CMDP's) cost bound."""
        return self.model.cost_bound

    @property
    def horizon(self) -> int:
        """H, the model's horizon and the env's TimeLimit."""
        return self.model.horizon


def _parse(spec: object) -> tuple[str, str]:
    example = "expected 'module:function', e.g. 'safe_shield.experiments.toy_text:frozenlake8x8'"
    if not isinstance(spec, str):
        raise SetupError(f"setup spec must be a string, got {spec!r}; {example}")
    module, sep, function = spec.partition(":")
    if not sep or ":" in function:
        raise SetupError(f"bad setup spec {spec!r}: {example}")
    if not all(part.isidentifier() for part in module.split(".")):
        raise SetupError(f"bad setup spec {spec!r}: {module!r} is not a module name; {example}")
    if not function.isidentifier():
        raise SetupError(
            f"bad setup spec {spec!r}: {function!r} is not a function name; {example}"
        )
    return module, function


def _import(module_name: str, spec: str) -> ModuleType:
    """Import ``module_name``, with the working directory on sys.path for the import.

    An installed console script does not put the working directory on sys.path; a user's
    setup usually lives there (like ``examples/`` at the repository root).
    """
    cwd = os.getcwd()
    added = not any(os.path.abspath(p or os.curdir) == cwd for p in sys.path)
    if added:
        sys.path.insert(0, cwd)
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        missing = error.name or ""
        if module_name == missing or module_name.startswith(missing + "."):
            raise SetupError(
                f"setup {spec!r}: no module named {missing!r} (searched sys.path and the "
                f"working directory {cwd})"
            ) from error
        raise SetupError(
            f"setup {spec!r}: importing module {module_name!r} failed: it needs {missing!r}, "
            "which is not installed"
        ) from error
    except Exception as error:
        raise SetupError(
            f"setup {spec!r}: importing module {module_name!r} raised "
            f"{type(error).__name__}: {error}"
        ) from error
    finally:
        if added and cwd in sys.path:
            sys.path.remove(cwd)


def _functions(module: ModuleType) -> list[str]:
    return sorted(name for name, value in vars(module).items()
                  if inspect.isfunction(value) and not name.startswith("_")
                  and value.__module__ == module.__name__)


def load_setup(spec: str, **kwargs: Any) -> UserSetup:
    """Import ``module:function`` from ``spec``, call it with ``kwargs``, check the result.

    Raises :class:`SetupError` naming ``spec`` when the spec is malformed, the module or the
    function is missing, the function does not take ``kwargs``, raises, or returns anything
    but a consistent :class:`UserSetup` (see its checks); the original error is chained.
    """
    module_name, function_name = _parse(spec)
    module = _import(module_name, spec)
    function = getattr(module, function_name, None)
    if function is None:
        raise SetupError(
            f"setup {spec!r}: module {module_name!r} has no function {function_name!r}; "
            f"its functions: {', '.join(_functions(module)) or 'none'}"
        )
    if not callable(function):
        raise SetupError(
            f"setup {spec!r}: {function_name!r} is a {type(function).__name__}, not a function"
        )
    try:
        inspect.signature(function).bind(**kwargs)
    except TypeError as error:
        raise SetupError(
            f"setup {spec!r} does not accept the arguments {sorted(kwargs)}: {error}; its "
            f"signature is {function_name}{inspect.signature(function)}"
        ) from error
    except ValueError:  # no signature to inspect (some builtins): let the call decide
        pass
    began = time.perf_counter()
    try:
        result = function(**kwargs)
    except SetupError as error:
        raise SetupError(f"setup {spec!r}: {error}") from error
    except Exception as error:
        raise SetupError(f"setup {spec!r} raised {type(error).__name__}: {error}") from error
    if not isinstance(result, UserSetup):
        raise SetupError(
            f"setup {spec!r} returned {type(result).__name__}, not a UserSetup"
        )
    log_if_slow(f"loading setup {spec!r}", time.perf_counter() - began,
                states=result.model.n_states, abstract_states=result.model.n_abstract,
                actions=result.model.n_actions, horizon=result.horizon)
    return result


_BOOLS = {"true": True, "false": False, "yes": True, "no": False, "on": True, "off": False}


def _value(text: str) -> Any:
    """``text`` as an int, else a float, else a bool (true/false, yes/no, on/off), else
    itself (a string); ``none`` is None."""
    for parse in (int, float):
        try:
            return parse(text)
        except ValueError:
            pass
    lowered = text.strip().lower()
    if lowered in _BOOLS:
        return _BOOLS[lowered]
    if lowered == "none":
        return None
    return text


def parse_setup_args(pairs: Iterable[str]) -> dict[str, Any]:
    """Keyword arguments of a setup function from ``key=value`` strings (``--setup-arg``).

    Values become ints, floats or bools where they read as one (``horizon=50``,
    ``cost_bound=0.1``, ``slippery=false``), else stay strings. A pair without ``=``, a key
    that is not an identifier or a key given twice raises :class:`SetupError`.
    """
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = str(pair).partition("=")
        key = key.strip()
        if not sep:
            raise SetupError(f"setup argument {pair!r} is not key=value (e.g. horizon=50)")
        if not key.isidentifier():
            raise SetupError(f"setup argument {pair!r}: {key!r} is not a keyword name")
        if key in out:
            raise SetupError(f"setup argument {key!r} given twice ({out[key]!r} and {text!r})")
        out[key] = _value(text.strip())
    return out
