"""A rollout's policy lag (the updates the learner had made when it ran, beyond the version it
acted with) is known once the learner's progress covers the rollout's time; the staleness
gauge is set then. Fresh-clone run Q2 of stop 31: a held run's actors took all their steps
before the learner's first report, their train rows had no lag yet, and the gauge never had
a value (the dashboard's "Parameter staleness" panel stayed empty while the run was held)."""
from __future__ import annotations

import types

import pytest

from services.launch.driver import DistributedRun


class Gauges:
    def __init__(self):
        self.staleness: list[float] = []

    def set_staleness(self, versions: float) -> None:
        self.staleness.append(versions)


def _driver(metrics) -> types.SimpleNamespace:
    return types.SimpleNamespace(_learner_progress=[], _unlagged=[], _lag_sum=0.0, _lag_n=0, metrics=metrics)


def test_rollouts_before_the_learners_first_report_get_their_lag_and_the_gauge_when_it_comes():
    gauges = Gauges()
    d = _driver(gauges)
    d._unlagged = [{"time": 1.0, "param_version": 0}, {"time": 2.0, "param_version": 0}]
    DistributedRun._policy_lag(d)  # no report from the learner yet: nothing is known
    assert gauges.staleness == [] and len(d._unlagged) == 2
    d._learner_progress = [[5.0, 2], [6.0, 4]]  # its first report, after both rollouts
    DistributedRun._policy_lag(d)
    assert gauges.staleness == [0.0] and d._unlagged == [] and d._lag_n == 2  # it had not moved then


def test_a_rollout_waits_for_the_progress_that_covers_its_time():
    gauges = Gauges()
    d = _driver(gauges)
    d._learner_progress = [[6.0, 4], [7.0, 6]]
    d._unlagged = [{"time": 6.5, "param_version": 2}, {"time": 9.0, "param_version": 6}]
    DistributedRun._policy_lag(d)
    # At 6.5 s the learner was at 5 updates (between its reports): 3 beyond version 2.
    assert gauges.staleness == [pytest.approx(3.0)] and [r["time"] for r in d._unlagged] == [9.0]
    d._learner_progress = d._learner_progress + [[10.0, 9]]
    DistributedRun._policy_lag(d)
    assert gauges.staleness[-1] == pytest.approx(2.0) and d._unlagged == []  # 8 at 9 s, acted with 6
    assert d._lag_sum == pytest.approx(5.0) and d._lag_n == 2
