"""Per-decision time budgets (``time_budget_ms``): every shield stops searching when its budget runs out and
still answers honestly.

The properties force the budget to run out after a drawn number of the shield's own checks (a Deadline whose
``allows`` says no from the k-th question on), so they do not depend on how fast this machine is; each result
is then checked by :func:`shieldpis.testing.assert_sound` (trajectories re-derived with the numpy kernel,
certificates by python-fcl). A budget that never runs out changes nothing, and a real one on a large scene
stops the search and says so.
"""

from __future__ import annotations

import gymnasium as gym
import highway_env  # noqa: F401
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import shieldpis.shields.qp as qp_module
import shieldpis.shields.sem as sem_module
from shieldpis.bench import scale_scene, scale_scene_dict
from shieldpis.shields.base import Deadline, make_shield
from shieldpis.testing import assert_sound, dense_scenes, proposals
from shieldpis.wrappers import INFO_KEYS, ShieldWrapper

SHIELDS = ("sem", "fcl", "qp")


class RunsOutAfter(Deadline):
    """A budget that allows the first ``k`` pieces of work and none after them."""

    def __init__(self, k: int) -> None:
        super().__init__(1.0)
        self.left = k

    def allows(self, cost_s: float) -> bool:
        self.left -= 1
        if self.left >= 0:
            return True
        self.exhausted = True
        return False


class RefusesTheSearch(Deadline):
    """A budget with no time for the first search asked for, and time for everything after it (the brakes'
    roll-out)."""

    def __init__(self) -> None:
        super().__init__(1.0)

    def allows(self, cost_s: float) -> bool:
        if self.exhausted:
            return True
        self.exhausted = True
        return False


def _correct_running_out(shield, scene, actions, k: int):
    """``shield.correct`` whose budget runs out after ``k`` pieces of work."""
    if shield.name == "qp":  # the qp shield starts its own deadline, which its SEM fallback then shares
        original = qp_module.Deadline
        qp_module.Deadline = lambda budget: RunsOutAfter(k)
        try:
            return shield.correct(scene, actions)
        finally:
            qp_module.Deadline = original
    return shield.correct(scene, actions, deadline=RunsOutAfter(k))


@pytest.mark.parametrize("name", SHIELDS)
def test_time_budget_is_checked_by_name(name):
    for bad in (0, -1.0, float("nan"), float("inf"), True, "10", 1e9):
        with pytest.raises(ValueError, match=r"^time_budget_ms: "):
            make_shield(name, time_budget_ms=bad)


@pytest.mark.parametrize("name", SHIELDS)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data(), k=st.integers(0, 6))
def test_a_budget_that_runs_out_still_answers_honestly(name, data, k):
    scene = data.draw(dense_scenes())
    actions = data.draw(proposals(scene))
    shield = make_shield(name, time_budget_ms=1000.0)
    result = _correct_running_out(shield, scene, actions, k)
    assert_sound(shield, scene, actions, result=result)  # every certificate it reports, it has
    report = result.extra["time_budget"]
    assert set(report) == {"time_budget_ms", "exhausted", "undecided", "late"}
    for cid in report["undecided"]:  # those it had no time for: said so, never certified by a search
        fallback = result.certificates[cid].fallback or ""
        assert fallback.startswith("time budget") or "time budget" in fallback


@pytest.mark.parametrize("name", SHIELDS)
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data())
def test_a_budget_that_does_not_run_out_changes_nothing(name, data):
    scene = data.draw(dense_scenes())
    actions = data.draw(proposals(scene))
    free = make_shield(name).correct(scene, actions)
    timed = _correct_running_out(make_shield(name, time_budget_ms=1000.0), scene, actions, 10**6)
    assert timed.actions == free.actions
    assert timed.certificates == free.certificates
    assert timed.accelerations == free.accelerations
    assert np.array_equal(timed.trajectories.states, free.trajectories.states)
    assert timed.extra["time_budget"]["exhausted"] is False and "time_budget" not in free.extra


def test_the_budget_brakes_the_cavs_it_has_no_time_for():
    """With no time for any search, every CAV in conflict takes its lowest set-point, and the certificate is
    that joint roll-out's: on the paper road scene below some of them become certified by braking alone."""
    scene = scale_scene(10, 0)
    actions = scale_scene_dict(10, 0)["actions"]
    shield = make_shield("sem", time_budget_ms=1000.0)
    result = shield.correct(scene, actions, deadline=RefusesTheSearch())
    report = result.extra["time_budget"]
    assert report["exhausted"] and report["undecided"]
    assert result.extra["rollouts"] == 2  # the proposal's and the brakes' roll-outs, no candidate
    for cid in report["undecided"]:
        assert result.certificates[cid].fallback.startswith("time budget: ")
        c = scene.cav_ids.index(cid)
        lowest = sem_module.set_points(scene, c, np.arange(5))
        avail = sem_module.available_actions(scene)[c]
        assert lowest[result.actions[cid]] == lowest[avail].min()
    assert_sound(shield, scene, actions, result=result)


@pytest.mark.parametrize("name", SHIELDS)
def test_a_real_budget_stops_a_long_search(name):
    """On 30 CAVs among 30 HVs, a full decision takes far longer than 2 ms on any machine; with a 2 ms budget
    the shield stops searching, says so, and its answer is sound."""
    scene = scale_scene(30, 0)
    actions = scale_scene_dict(30, 0)["actions"]
    shield = make_shield(name, time_budget_ms=2.0)
    result = shield.correct(scene, actions)
    report = result.extra["time_budget"]
    assert report["exhausted"]
    assert report["late"] == (result.timing_ms > 2.0)
    assert not result.certified  # no time to resolve every conflict of this scene
    assert_sound(shield, scene, actions, result=result)


def test_the_wrapper_reports_out_of_time_from_reset_and_step():
    env = ShieldWrapper(gym.make("merge-v0"), "qp", time_budget_ms=0.001)
    obs, info = env.reset(seed=0)
    assert tuple(info["shield"]) == INFO_KEYS and info["shield"]["out_of_time"] is False
    for _ in range(5):
        obs, _, terminated, truncated, info = env.step(np.int64(3))
        assert tuple(info["shield"]) == INFO_KEYS
        assert info["shield"]["out_of_time"] is env.last_result.extra["time_budget"]["exhausted"]
        if terminated or truncated:
            break
    env.close()


def test_budgeted_shields_are_kept_scene_by_scene_in_the_fast_env():
    from shieldpis.shields.batch import batchable

    assert batchable(make_shield("sem"))
    assert not batchable(make_shield("sem", time_budget_ms=10.0))


@pytest.mark.parametrize("name", SHIELDS)
def test_prepare_changes_no_decision(name):
    """The wrapper prepares the shield at every reset; an episode's decisions are those of an unprepared
    shield."""
    runs = []
    for prepare in (False, True):
        env = ShieldWrapper(gym.make("merge-v0"), name)
        if not prepare:
            env.shield.prepare = None
        obs, info = env.reset(seed=3)
        steps = []
        for k in range(12):
            obs, _, terminated, truncated, info = env.step([3, 0, 4, 2, 1, 3][k % 6])
            r = env.last_result
            steps.append((r.actions, r.certificates, r.accelerations))
            if terminated or truncated:
                break
        env.close()
        runs.append(steps)
    assert runs[0] == runs[1]
