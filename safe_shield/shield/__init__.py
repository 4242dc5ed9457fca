"""The shield: :class:`SafeWrapper` and what it is made of.

- :mod:`.wrapper`: :class:`SafeWrapper`, the gymnasium wrapper (checks, reset/step, state).
- :mod:`.decision`: the pure episode decision (:class:`EpisodePlan`, :class:`EpisodeMode`),
  with the mixing proof.
- :mod:`.fallback`: the fallbacks π_A (least-cost, optimistic, a table, the provider's offer).
- :mod:`.coupling`: the maximal coupling of proposed and executed actions.
- :mod:`.report`: :class:`EpisodeReport` (``info["shield"]``) and :class:`ShieldStatistics`.
- :mod:`.provider`: :class:`PolicyProvider`, the interface a learner offers the shield.
"""

from .decision import EpisodeMode, EpisodePlan
from .fallback import FALLBACKS
from .provider import Certifier, PolicyProvider
from .report import EpisodeReport, ShieldStatistics
from .wrapper import SafeWrapper

__all__ = [
    "FALLBACKS",
    "Certifier",
    "EpisodeMode",
    "EpisodePlan",
    "EpisodeReport",
    "PolicyProvider",
    "SafeWrapper",
    "ShieldStatistics",
]
