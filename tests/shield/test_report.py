"""What the shield reports: :class:`EpisodeMode` behaves as its string value, and
:class:`EpisodeReport` / :class:`ShieldStatistics` add up hand-written steps."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from safe_shield.certify import Certificate
from safe_shield.shield import EpisodeMode, EpisodeReport, ShieldStatistics
from safe_shield.shield.decision import decide
from safe_shield.shield.report import StepReport

FALLBACK = np.tile([1.0, 0.0], (2, 6, 1))


def test_episode_mode_is_its_string_value() -> None:
    assert [m.value for m in EpisodeMode] == ["certified", "fallback", "mixed", "masked"]
    for mode in EpisodeMode:
        assert mode == mode.value and EpisodeMode(mode.value) is mode
        assert str(mode) == f"{mode}" == mode.value
        assert json.dumps({"mode": mode}) == f'{{"mode": "{mode.value}"}}'
        assert {mode} == {mode.value}  # hashes as the string
        assert pickle.loads(pickle.dumps(mode)) is mode
    with pytest.raises(ValueError):
        EpisodeMode("greedy")


def _report() -> EpisodeReport:
    plan = decide(None, None, FALLBACK, 0.04, 0.1, mixing=False, rng=np.random.default_rng(0))
    return EpisodeReport(plan, 0.1)


def test_episode_report_builds_info_shield() -> None:
    report = _report()
    # A plan straight from decide() has no caller bound yet (the wrapper sets it).
    base = {"mode": "fallback", "worst_case_cost": 0.04, "caller_worst_case_cost": None,
            "cost_bound": 0.1, "mixing_weight": 0.0, "guarantee_void": False}
    assert report.info() == base
    steps = [StepReport(0, 0, 0.0, 1.0), StepReport(1, 0, 0.5, -2.0), StepReport(1, 1, 1.0, 0.25)]
    for step in steps:
        report.record(step)
    assert report.info(steps[1]) == {**base, "proposed": 1, "executed": 0, "overridden": True}
    assert report.info(steps[2], last=True) == {
        **base, "proposed": 1, "executed": 1, "overridden": False,
        "episode": {"steps": 3, "overrides": 1, "cost": 1.5, "reward": -0.75},
    }
    report.guarantee_void = True  # the monitor found the model wrong
    assert report.info()["guarantee_void"] is True


def test_statistics_record_steps_and_episodes_by_mode() -> None:
    stats = ShieldStatistics()
    report = _report()
    for step in (StepReport(0, 1, 1.0, 2.0), StepReport(1, 1, 0.5, -1.0)):
        stats.record_step(step)
    stats.record(report)
    certificate = Certificate(0.05, 0.1, True, "recursion", 0.0)
    certified = EpisodeReport(decide(FALLBACK, certificate, FALLBACK, 0.04, 0.1, mixing=False,
                                     rng=np.random.default_rng(0)), 0.1)
    stats.record(certified)
    assert stats == ShieldStatistics(episodes=2, certified_episodes=1, mixed_episodes=0,
                                     fallback_episodes=1, steps=2, overrides=1,
                                     cumulative_cost=1.5, cumulative_reward=1.0)
    void = _report()
    void.guarantee_void = True  # begun after the model was found wrong
    stats.record(void)
    assert stats.void_episodes == 1 and stats.episodes == 3
