"""A comparison's configurations and their result files.

A :class:`Configuration` is one (agent, shield, mixing, seed) job of ``safe-shield compare``;
its finished run is written to ``runs/<agent>__shield-<on__mixing-on|on__mixing-off|off>__
seed<k>.run`` atomically (:func:`write_result`), so that a re-run reads it back
(:func:`read_result`) instead of training it again.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from .._io import read_sealed, write_sealed
from ..config import DEFAULT_CONFIDENCE, ConfidenceConfig
from ..errors import DamagedFileError, ResultsMismatchError
from .compare_results import CompareRun
from .problem import SetupArgs, sorted_setup_args

__all__ = ["Configuration", "read_result", "write_result"]

#: Kind and format version of a configuration's result file. Version 2: mixing weights,
#: final λ and the evaluation (exact or Monte Carlo) per configuration.
_RESULT_KIND, _RESULT_VERSION = "compare-run", 2
_RESULT_REMEDY = "delete it to re-run that configuration"


@dataclass(frozen=True)
class Configuration:
    """One (agent, shield, mixing, seed) configuration of a comparison: an executor job. Its
    confidence sets are built as ``confidence`` says (default
    :data:`~safe_shield.config.DEFAULT_CONFIDENCE`), planned over ``episodes``.

    The problem is ``env_id`` or, when ``setup`` is given (``"module:function"``), that user
    setup called with ``setup_args`` (then ``env_id`` is None)."""

    env_id: str | None
    agent: str
    shielded: bool
    seed: int
    episodes: int
    confidence: ConfidenceConfig | None = None
    fallback: str = "least-cost"
    mixing: bool | None = None  # None: on when shielded, as SafeWrapper
    setup: str | None = None
    setup_args: SetupArgs = ()
    #: Certified action sets (shielded only); they take the place of mixing.
    masking: bool = False

    def __post_init__(self) -> None:
        if self.masking and not self.shielded:
            raise ValueError("masking is the shield's: an unshielded configuration has none")
        if self.mixing is None or self.masking:
            object.__setattr__(self, "mixing", self.shielded and not self.masking)
        if self.confidence is None:
            object.__setattr__(self, "confidence", DEFAULT_CONFIDENCE.replace(
                planned_episodes=int(self.episodes)))
        object.__setattr__(self, "setup_args", sorted_setup_args(self.setup_args))

    def result_path(self, out_dir: str | os.PathLike) -> Path:
        """Where the finished configuration's result goes."""
        shield = "off" if not self.shielded else "on__masking" if self.masking else \
            "on__mixing-" + ("on" if self.mixing else "off")
        return Path(out_dir) / "runs" / f"{self.agent}__shield-{shield}__seed{self.seed}.run"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able fields."""
        assert self.confidence is not None
        problem: dict[str, Any] = {"env_id": self.env_id} if self.setup is None else \
            {"setup": self.setup, "setup_args": dict(self.setup_args)}
        return {**problem, "agent": self.agent, "shielded": bool(self.shielded),
                "mixing": bool(self.mixing), "seed": int(self.seed),
                "episodes": int(self.episodes), "confidence": self.confidence.to_dict(),
                "fallback": self.fallback,
                # Only when on: results written before masking existed keep matching.
                **({"masking": True} if self.masking else {})}


def write_result(path: str | os.PathLike, config: Configuration, run: CompareRun) -> None:
    """Write ``run``, the result of ``config``, to ``path`` atomically: JSON (floats exact)
    sealed with its format version and checksum (``safe_shield._io``)."""
    modes = [str(getattr(m, "value", m)) for m in run.modes]
    payload = {"configuration": config.to_dict(), "cost_bound": float(run.cost_bound),
               "exact": bool(run.exact), "costs": [float(c) for c in run.costs],
               "values": [float(v) for v in run.values], "modes": modes,
               "weights": [float(w) for w in cast(np.ndarray, run.weights)],
               "overrides": int(run.overrides),
               "final_lambda": float(run.final_lambda)}
    write_sealed(path, json.dumps(payload).encode("utf-8"), kind=_RESULT_KIND,
                 version=_RESULT_VERSION)


def read_result(path: str | os.PathLike, config: Configuration) -> CompareRun:
    """The verified result :func:`write_result` stored for ``config``.

    A damaged file (checksum, format version, episode count) raises
    :class:`~safe_shield.errors.DamagedFileError`; the result of another configuration
    ``ValueError``.
    """
    payload = read_sealed(path, kind=_RESULT_KIND, version=_RESULT_VERSION,
                          remedy=_RESULT_REMEDY)
    try:
        data = json.loads(payload.decode("utf-8"))
        stored, bound = data["configuration"], float(data["cost_bound"])
        exact = bool(data["exact"])
        costs = np.array(data["costs"], dtype=np.float64)
        values = np.array(data["values"], dtype=np.float64)
        weights = np.array(data["weights"], dtype=np.float64)
        modes, overrides = [str(m) for m in data["modes"]], int(data["overrides"])
        final_lambda = float(data["final_lambda"])
    except (ValueError, KeyError, TypeError) as error:
        raise DamagedFileError(path, f"verified but not a comparison result ({error!r})",
                               _RESULT_REMEDY) from None
    if stored != config.to_dict():
        raise ResultsMismatchError(
            f"{path} holds the result of another configuration ({stored}), not "
            f"{config.to_dict()}; delete it to re-run that configuration")
    n = config.episodes
    if costs.shape != (n,) or values.shape != (n,) or weights.shape != (n,) \
            or len(modes) != n or math.isnan(bound):
        raise DamagedFileError(path, f"{costs.size} costs, {values.size} values, "
                                     f"{weights.size} weights and {len(modes)} modes for {n} "
                                     "episodes", _RESULT_REMEDY)
    return CompareRun(config.agent, config.shielded, config.seed, bound, costs, values, modes,
                      overrides, mixing=bool(config.mixing), masking=config.masking,
                      weights=weights, final_lambda=final_lambda, exact=exact)
