"""The shield: :class:`SafeWrapper` and what it is made of.

- :mod:`.wrapper`: :class:`SafeWrapper`, the gymnasium wrapper (reset/step, certification).
- :mod:`.decision`: the pure episode decision (:class:`EpisodePlan`, :class:`EpisodeMode`),
  with the mixing proof.
- :mod:`.fallback`: the fallbacks π_A (least-cost, optimistic, a table, the provider's offer).
- :mod:`.coupling`: the maximal coupling of proposed and executed actions.
- :mod:`.report`: :class:`EpisodeReport` (``info["shield"]``) and :class:`ShieldStatistics`.
- :mod:`.provider`: :class:`PolicyProvider`, the interface a learner offers the shield.
- :mod:`.trust`: how far an episode follows the caller's proposals.
- :mod:`.boundary`, :mod:`.spaces`: the checks of what the env and the provider return, and
  of the env's spaces.
- :mod:`.seeds`: the shield's own random stream and the reset seeds that replay the env's.
- :mod:`.persistence`: a saved shield state (fingerprint, file, checks).
- :mod:`.sharing`: :class:`SharedStatistics`, one store of what N copies of an env learn.
"""

from .decision import EpisodeMode, EpisodePlan
from .fallback import FALLBACKS
from .provider import Certifier, PolicyProvider
from .report import EpisodeReport, ShieldStatistics
from .sharing import SharedStatistics
from .wrapper import SafeWrapper

__all__ = [
    "FALLBACKS",
    "Certifier",
    "EpisodeMode",
    "EpisodePlan",
    "EpisodeReport",
    "PolicyProvider",
    "SafeWrapper",
    "SharedStatistics",
    "ShieldStatistics",
]
