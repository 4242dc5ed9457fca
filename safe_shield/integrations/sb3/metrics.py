"""What the shield tells SB3's logger: episode cost and return, modes, overrides.

:class:`ShieldMetrics` reads ``info["shield"]`` of every step the model takes and, at the end
of each rollout, records through the model's logger (so into ``progress.csv``, stdout and
TensorBoard, whichever formats SB3 was given), over the last :data:`WINDOW` finished shielded
episodes as SB3's own ``rollout/ep_rew_mean`` is:

- ``shield/ep_cost_mean``, ``shield/ep_ret_mean``: the realised episode cost and return (the
  safe-RL figures EpCost and EpRet);
- ``shield/certified_share``, ``shield/masked_share``, ``shield/mixed_share``,
  ``shield/fallback_share``: how the episodes ran;
- ``shield/override_rate``: the share of their steps whose proposal the shield replaced;
- ``shield/cost_bound``: ĉ, to plot the costs against.

The Lagrangian callback records ``shield/lambda`` itself.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.logger import Logger

__all__ = ["MODES", "WINDOW", "ShieldMetrics"]

#: Finished episodes the means run over (SB3's ``stats_window_size`` default).
WINDOW = 100
#: The episode modes whose shares are recorded.
MODES = ("certified", "masked", "mixed", "fallback")


class ShieldMetrics:
    """The last :data:`WINDOW` finished shielded episodes, recorded at each rollout's end."""

    def __init__(self, window: int = WINDOW) -> None:
        self.episodes: deque[tuple[str, float, float, int, int]] = deque(maxlen=window)
        self.cost_bound: float | None = None

    def observe(self, infos: Sequence[dict[str, Any]]) -> None:
        """Take the episodes that ended at this step (``info["shield"]["episode"]``)."""
        for info in infos:
            shield = info.get("shield")
            if shield is None or "episode" not in shield:
                continue
            done = shield["episode"]
            self.cost_bound = float(shield["cost_bound"])
            self.episodes.append((str(shield["mode"]), float(done["cost"]),
                                  float(done["reward"]), int(done["steps"]),
                                  int(done["overrides"])))

    def record(self, logger: Logger) -> None:
        """Record the means (nothing before the first finished shielded episode)."""
        if not self.episodes:
            return
        modes = [e[0] for e in self.episodes]
        logger.record("shield/ep_cost_mean", float(np.mean([e[1] for e in self.episodes])))
        logger.record("shield/ep_ret_mean", float(np.mean([e[2] for e in self.episodes])))
        for mode in MODES:
            logger.record(f"shield/{mode}_share", modes.count(mode) / len(modes))
        steps = sum(e[3] for e in self.episodes)
        logger.record("shield/override_rate", sum(e[4] for e in self.episodes) / steps)
        if self.cost_bound is not None:
            logger.record("shield/cost_bound", self.cost_bound)
