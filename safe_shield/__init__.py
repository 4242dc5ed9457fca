"""safe_shield: reinforcement learning that never violates its safety constraint while it learns.

The AlwaysSafe method (Simão, Jansen, Spaan, AAMAS 2021): a known abstract model of the
safety-relevant dynamics certifies, every episode, the worst-case expected cost of the policy
a learner proposes; uncertified policies are replaced by the abstract policy π_A.

Importing the package registers the environments with gymnasium: the paper's
``AlwaysSafe/Simple-v0``, ``AlwaysSafe/Factored-v0`` and ``AlwaysSafe/CliffWalking-v0``, and
``AlwaysSafe/SlipperyRobot-v0`` (by entry point: no env module is imported until an env is
made).
"""

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

from safe_shield_envs import register_envs as _register_envs

from .abstraction import AbstractSafetyModel
from .certify import Certificate, worst_case_cost
from .cmdp import TabularCMDP
from .confidence import ConfidenceSet
from .config import DEFAULT_CONFIDENCE, ConfidenceConfig, Preset
from .counts import TransitionCounts
from .errors import (
    DamagedFileError,
    InfeasibleBoundError,
    InvalidModelError,
    InvalidPolicyError,
    InvalidTransitionError,
    ProgramTooLargeError,
    ReplayWarning,
    SolverError,
    StateMismatchError,
)
from .evaluation import Evaluation, evaluate
from .monitor import MismatchMonitor, ModelMismatchError, ModelMismatchWarning
from .planning import Solution, solve
from .shield import EpisodeMode, PolicyProvider, SafeWrapper, SharedStatistics, ShieldStatistics

__all__ = [
    "DEFAULT_CONFIDENCE",
    "AbstractSafetyModel",
    "Certificate",
    "ConfidenceConfig",
    "ConfidenceSet",
    "DamagedFileError",
    "EpisodeMode",
    "Evaluation",
    "InfeasibleBoundError",
    "InvalidModelError",
    "InvalidPolicyError",
    "InvalidTransitionError",
    "MismatchMonitor",
    "ModelMismatchError",
    "ModelMismatchWarning",
    "PolicyProvider",
    "Preset",
    "ProgramTooLargeError",
    "ReplayWarning",
    "SafeWrapper",
    "SharedStatistics",
    "ShieldStatistics",
    "Solution",
    "SolverError",
    "StateMismatchError",
    "TabularCMDP",
    "TransitionCounts",
    "evaluate",
    "solve",
    "worst_case_cost",
]

try:  # the version is written once, in pyproject.toml
    __version__ = _version("safe-shield")
except PackageNotFoundError:  # a source tree on sys.path without an install
    __version__ = "0+unknown"

_register_envs()
