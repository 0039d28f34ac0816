"""The QP shield: OSQP against cvxpy, soundness by independent kernels, the SEM fallback, and acceleration
overrides in both envs."""

import re
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import highway_env  # noqa: F401
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import shieldpis
import shieldpis.shields.qp as qp
from proofs_tests.conftest import at_least
from shieldpis import Scene, make_shield
from shieldpis.geometry.sat import TOUCH_TOL
from shieldpis.predict import joint_rollout
from shieldpis.shields.base import base_result, pairwise_separation
from shieldpis.testing import assert_idempotent, assert_safe_input_unchanged, assert_sound, env_scenes, scenes
from shieldpis.wrappers import ShieldWrapper

from .handmade import _cav, _hv, _scene
from .test_scene import EXAMPLE

N, DT = 24, 1 / 15
# OSQP runs at eps 1e-8, CLARABEL at gap tolerances 1e-9. The objective 1/2 |a - a_ref|^2 is 1-strongly convex,
# so a feasible profile whose objective is eps above the optimum lies within sqrt(2 eps) of it: objectives
# that agree to OBJ_ATOL bound the profiles' distance by about 1e-3 m/s2 (interior-point answers at
# degenerate bounds such as v = 0 sit 1e-4 away from the exact vertex)
# Objectives agree to OBJ_ATOL rather than 5e-7: OSQP's point may sit up to ~1e-7 m outside a zero-room row
# (its tolerances are on the scaled problem), and with multipliers of order 10 that is ~1e-6 of objective below
# the optimum (a `thorough` instance: 6.5e-8 m outside, 5.7e-7 below, profiles 3e-5 m/s2 apart). The profile
# check at AGREE_ATOL stays the tighter statement.
OBJ_ATOL = 2e-6  # [(m/s2)^2]
AGREE_ATOL = 1e-3  # [m/s2]
BORDER = 1e-4  # [m] instances whose feasibility flips within this much room are borderline


# ------------------------------------------------------------------------------------ OSQP vs cvxpy


@st.composite
def instances(draw):
    f = st.floats
    v0 = draw(f(0.0, 30.0))
    a_lin = np.array(draw(st.lists(f(-8.0, 5.0), min_size=N, max_size=N)))
    v_lin = v0 + DT * np.concatenate([[0.0], np.cumsum(a_lin)])
    a_ref = np.array(draw(st.lists(f(-12.0, 8.0), min_size=N, max_size=N)))
    k = np.arange(1, N + 1) * DT
    inf = np.full(N, np.inf)
    lead = draw(f(-1.0, 40.0)) - draw(f(-5.0, 15.0)) * k if draw(st.booleans()) else inf
    headway = lead + draw(f(-5.0, 30.0)) if draw(st.booleans()) else inf
    follow = draw(f(-40.0, 2.0)) + draw(f(-10.0, 10.0)) * k if draw(st.booleans()) else -inf
    stop = draw(f(0.0, 60.0)) if draw(st.booleans()) else np.inf
    return qp.QPInstance(a_ref, v_lin, lead, headway, follow, stop, DT, qp.TIME_HEADWAY,
                         qp.stop_headway(30.0, qp.A_MIN), (qp.A_MIN, qp.A_MAX), (0.0, 30.0))


def _loosened(inst, by):
    return replace(inst, lead_room=inst.lead_room + by, lead_headway_room=inst.lead_headway_room + by,
                   follow_room=inst.follow_room - by, stop_room=inst.stop_room + by,
                   v_bounds=(inst.v_bounds[0] - by, inst.v_bounds[1] + by))


def _assert_agree(solver, inst):
    status, a, _ = solver.solve(inst)
    cvx_status, a_cvx = qp.solve_cvxpy(inst)
    if (a is None) != (a_cvx is None):  # only a borderline instance may be judged differently
        assert qp.solve_cvxpy(_loosened(inst, BORDER))[1] is not None and qp.solve_cvxpy(
            _loosened(inst, -BORDER))[1] is None, f"OSQP {status!r} but cvxpy {cvx_status!r}"
        return status
    assert status in ("solved", "primal infeasible"), status
    if a is not None:
        objective = [0.5 * float(np.sum((x - inst.a_ref) ** 2)) for x in (a, a_cvx)]
        assert abs(objective[0] - objective[1]) <= OBJ_ATOL * max(1.0, objective[1]), objective
        np.testing.assert_allclose(a, a_cvx, atol=AGREE_ATOL)
    return status


@settings(max_examples=at_least(80), deadline=None)
@given(instances())
def test_osqp_and_cvxpy_agree_on_random_instances(inst):
    _assert_agree(qp.OSQPSolver(N, DT, qp.TIME_HEADWAY, qp.stop_headway(30.0, qp.A_MIN)), inst)


def test_an_instance_the_reference_solver_gives_up_on_is_judged_as_borderline():
    """A CAV standing still with a follower row 4.9e-11 m above ds_1 = 0: infeasible by a hair, which OSQP
    solves within its tolerance and CLARABEL gives up on (``solver_error``, found by the ``thorough`` run).
    The comparison then checks that the instance is borderline: feasible loosened by 1e-4 m, infeasible
    tightened by as much."""
    a_ref = np.zeros(N)
    a_ref[8:11] = -1.0
    inst = qp.QPInstance(a_ref, np.zeros(N + 1), np.full(N, np.inf), np.full(N, np.inf),
                         np.full(N, float.fromhex("0x1.b25e160a5eb5fp-35")), np.inf, DT, qp.TIME_HEADWAY,
                         qp.stop_headway(30.0, qp.A_MIN), (qp.A_MIN, qp.A_MAX), (0.0, 30.0))
    status, a = qp.solve_cvxpy(inst)  # here: ("solver_error", None), where it raised before
    assert status != "optimal" or a is not None
    solver = qp.OSQPSolver(N, DT, qp.TIME_HEADWAY, qp.stop_headway(30.0, qp.A_MIN))
    assert _assert_agree(solver, inst) in ("solved", "primal infeasible")


def _full_braking_instance():
    return qp.QPInstance(np.zeros(N), np.full(N + 1, 11.0), np.round(5.8 - 0.7 * np.arange(N), 10),
                         np.full(N, np.inf), np.full(N, -np.inf), np.inf, DT, qp.TIME_HEADWAY,
                         qp.stop_headway(30.0, qp.A_MIN), (qp.A_MIN, qp.A_MAX), (0.0, 30.0))


def test_osqp_solves_a_leader_closing_in_that_needs_full_braking():
    """Found by the ``thorough`` run: a CAV at 11 m/s whose leader row closes by 0.7 m per sample (room 5.8 m
    down to -10.3 m), so the optimum brakes at a_min over most of the horizon. CLARABEL solves it; OSQP at
    eps 1e-8 runs out of its 20,000 iterations (polishing does not help: it runs only after convergence).
    The active-set refinement from OSQP's last dual iterate finds the exact optimum."""
    inst = _full_braking_instance()
    assert qp.solve_cvxpy(inst)[0] == "optimal"
    solver = qp.OSQPSolver(N, DT, qp.TIME_HEADWAY, qp.stop_headway(30.0, qp.A_MIN))
    assert _assert_agree(solver, inst) == "solved"
    assert solver.refined, "OSQP converged by itself: this test no longer covers the refinement"
    a = solver.solve(inst)[1]
    np.testing.assert_allclose(a[:15], qp.A_MIN, atol=1e-9)  # brakes fully for 1 s, then eases off


def test_without_the_refinement_osqp_gives_up_on_the_full_braking_instance(monkeypatch):
    """The refinement is what solves it: without it the solver reports OSQP's own status and no profile."""
    monkeypatch.setattr(qp, "active_set_refinement", lambda *args, **kw: None)
    status, a, iters = qp.OSQPSolver(N, DT, qp.TIME_HEADWAY, qp.stop_headway(30.0, qp.A_MIN)).solve(
        _full_braking_instance())
    assert (status, a, iters) == ("maximum iterations reached", None, qp.OSQP_SETTINGS["max_iter"])


def _kkt_optimal(solver, inst, x):
    """x is feasible for inst's rows to 1e-7 and within AGREE_ATOL of cvxpy's optimum."""
    lo, hi = solver.bounds(inst)
    ax = solver.a @ x
    assert np.all(ax <= hi + 1e-7 * np.maximum(1, np.abs(hi))) and np.all(ax >= lo - 1e-7 * np.maximum(1, np.abs(lo)))
    status, a_cvx = qp.solve_cvxpy(inst)
    if a_cvx is None:  # only a borderline instance
        assert qp.solve_cvxpy(_loosened(inst, BORDER))[1] is not None, status
        return
    objective = [0.5 * float(np.sum((z - inst.a_ref) ** 2)) for z in (x, a_cvx)]
    assert abs(objective[0] - objective[1]) <= OBJ_ATOL * max(1.0, objective[1]), objective
    np.testing.assert_allclose(x, a_cvx, atol=AGREE_ATOL)


@settings(max_examples=at_least(60), deadline=None)
@given(instances())
def test_the_active_set_refinement_returns_the_optimum_or_nothing(inst):
    """Started from no dual information at all (the hardest start), whatever the refinement returns is the
    QP's optimum as cvxpy finds it, and it returns nothing for an instance cvxpy finds infeasible (unless
    borderline)."""
    solver = qp.OSQPSolver(N, DT, qp.TIME_HEADWAY, qp.stop_headway(30.0, qp.A_MIN))
    lo, hi = solver.bounds(inst)
    if np.any(lo > hi):
        return
    x = qp.active_set_refinement(solver.a, lo, hi, inst.a_ref, np.zeros(4 * N + 1))
    if x is not None:
        _kkt_optimal(solver, inst, x)


def test_the_active_set_refinement_finds_the_optimum_from_a_zero_dual_on_most_feasible_instances():
    """The refinement is not a no-op that always gives up: from y = 0 it finds the optimum of at least 95% of
    the feasible random instances."""
    solver = qp.OSQPSolver(N, DT, qp.TIME_HEADWAY, qp.stop_headway(30.0, qp.A_MIN))
    found = feasible = 0
    for seed in range(120):
        inst = _random_instance(seed)
        if solver.solve(inst)[1] is None:
            continue
        feasible += 1
        lo, hi = solver.bounds(inst)
        x = qp.active_set_refinement(solver.a, lo, hi, inst.a_ref, np.zeros(4 * N + 1))
        if x is not None:
            found += 1
            _kkt_optimal(solver, inst, x)
    assert feasible >= 40 and found >= 0.95 * feasible, (found, feasible)


def test_one_warm_started_solver_agrees_with_cvxpy_across_a_stream_of_instances():
    """One OSQP set-up, updated and warm-started from instance to instance (as in the shield), and both
    outcomes represented."""
    solver = qp.OSQPSolver(N, DT, qp.TIME_HEADWAY, qp.stop_headway(30.0, qp.A_MIN))
    seen = set()
    for seed in range(40):
        seen.add(_assert_agree(solver, _random_instance(seed)))
    assert seen == {"solved", "primal infeasible"}


def _random_instance(seed):
    rng = np.random.default_rng(seed)
    v0 = rng.uniform(5, 30)
    a_lin = rng.uniform(-6, 4, N)
    v_lin = v0 + DT * np.concatenate([[0.0], np.cumsum(a_lin)])
    k = np.arange(1, N + 1) * DT
    lead = rng.uniform(-1, 30) - rng.uniform(0, 20) * k
    return qp.QPInstance(rng.uniform(-10, 6, N), v_lin, lead, lead + rng.uniform(-10, 20), np.full(N, -np.inf),
                         np.inf, DT, qp.TIME_HEADWAY, qp.stop_headway(30.0, qp.A_MIN), (qp.A_MIN, qp.A_MAX),
                         (0.0, 30.0))


def test_osqp_and_cvxpy_agree_on_the_instances_of_reference_env_decisions(monkeypatch):
    from shieldpis.bench import _decision_scenes

    captured = []
    original = qp.OSQPSolver.solve

    def recording(self, inst):
        captured.append((self.key, inst))
        return original(self, inst)

    monkeypatch.setattr(qp.OSQPSolver, "solve", recording)
    shield = make_shield("qp")
    for _, scene, proposal, _ in _decision_scenes(30, 0):
        shield.correct(scene, proposal)
    monkeypatch.undo()
    assert len(captured) >= 5
    for key, inst in captured:
        _assert_agree(qp.OSQPSolver(*key), inst)


# ---------------------------------------------------------------------------------- soundness


def _closing_on_a_slow_leader(*more, **actions):
    """cav0 at 25 m/s proposing FASTER 17 m behind an HV at 12 m/s (the QP brakes it), with ``more`` vehicles
    proposing ``actions``."""
    return _scene([_cav(200.0, 0.0, 25.0, ["a", "b", 0], target_speed=25.0),
                   _hv("hv0", 222.0, 0.0, 12.0, ["a", "b", 0]), *more], {"cav0": 3, **actions})


def _too_fast_for_the_merge_end():
    """cav0 at 25 m/s 22 m before the merge-lane end's obstacle: no profile within the braking bound stops."""
    return _scene([_cav(395.0, 4.0, 25.0, ["b", "c", 1])], {"cav0": 1})


def _proposal(scene, codes):
    return {cid: codes[k] for k, cid in enumerate(scene.cav_ids)}


def proposals():
    return st.lists(st.integers(0, 4), min_size=6, max_size=6)


def _recheck(scene, result):
    """Independent of the shield's own bookkeeping: the result's trajectories are the joint roll-out of its
    actions and overrides, and every certified CAV is SAT-separated from everything at every sample (and
    python-fcl agrees, in assert_sound); shieldpis.verify too, once it exists."""
    own = joint_rollout(scene, result.actions, result.horizon, accelerations=result.accelerations)
    np.testing.assert_array_equal(result.trajectories.states, own.states)
    sep, _ = pairwise_separation(scene, own)
    for c, cid in enumerate(scene.cav_ids):
        if result.certificates[cid].certified:
            assert sep[c].min() > result.safety_distance + TOUCH_TOL
            assert not own.crashed[scene.cav_indices[c]].any()
    try:
        from shieldpis.verify import verify
    except ImportError:
        return
    assert not verify(scene, result), "shieldpis.verify found violations in a certified result"


@settings(max_examples=at_least(40), deadline=None)
@given(st.one_of(env_scenes(), scenes(min_cavs=1, max_cavs=4, max_hvs=4)), proposals())
def test_every_certified_qp_result_passes_sat_and_fcl(scene, codes):
    result = assert_sound(make_shield("qp"), scene, _proposal(scene, codes))
    if result.extra.get("fallback") is None:
        _recheck(scene, result)


@settings(max_examples=at_least(25), deadline=None)
@given(st.one_of(env_scenes(), scenes(min_cavs=1, max_cavs=3, max_hvs=2)), proposals())
def test_a_safe_proposal_comes_back_unchanged(scene, codes):
    result = assert_safe_input_unchanged(make_shield("qp"), scene, _proposal(scene, codes))
    assume(result is not None)
    assert result.intervened == [] and result.accelerations is None


@settings(max_examples=at_least(25), deadline=None)
@given(st.one_of(env_scenes(), scenes(min_cavs=1, max_cavs=3, max_hvs=2)), proposals())
def test_correcting_a_certified_qp_correction_changes_nothing(scene, codes):
    assert_idempotent(make_shield("qp"), scene, _proposal(scene, codes))


def test_interventions_on_reference_env_decisions_are_certified_profiles_or_reported_fallbacks():
    from shieldpis.bench import _decision_scenes

    shield = make_shield("qp")
    profiles = 0
    for _, scene, proposal, _ in _decision_scenes(40, 1):
        result = assert_sound(shield, scene, proposal)
        if result.extra.get("fallback") == "sem":
            assert result.extra["fallback_reason"] and all(
                c.fallback.startswith("sem") for c in result.certificates.values())
        elif result.extra.get("fallback") == "alternative":  # the QP path on another action certifies all
            assert result.certified and result.extra["fallback_reason"] and result.extra["alternative"]
            _recheck(scene, result)
        elif result.accelerations:
            profiles += 1
            assert result.certified
            _recheck(scene, result)
            for acc in result.accelerations.values():
                assert len(acc) == N and min(acc) >= qp.A_MIN - 1e-6 and max(acc) <= qp.A_MAX + 1e-6
    assert profiles >= 1


# ---------------------------------------------------------------------------------- behaviour


def test_a_cav_closing_on_a_slow_leader_gets_the_closest_safe_profile():
    scene = _closing_on_a_slow_leader()
    result = make_shield("qp").correct(scene)
    assert result.certified and result.actions == {"cav0": 3} and result.intervened == ["cav0"]
    acc = np.array(result.accelerations["cav0"])
    assert acc.min() < 0  # it brakes where FASTER would accelerate
    _recheck(scene, result)
    report = result.extra["qp"]["cav0"]
    assert report["solves"][-1]["status"] == "solved" and not report["dropped_lane_change"]
    assert report["solves"][-1]["refined"] is False  # OSQP solved it: the refinement did not run


def test_a_certified_profile_proposed_again_is_kept_as_it_is():
    """A result with a profile, proposed again with it (``accelerations=``), comes back unchanged: the joint
    roll-out of actions and profiles is conflict-free, so no QP runs and nothing counts as an intervention."""
    scene = _closing_on_a_slow_leader()
    shield = make_shield("qp")
    first = shield.correct(scene)
    assert first.certified and first.accelerations
    again = shield.correct(scene, first.actions, accelerations=first.accelerations)
    assert again.actions == first.actions and again.accelerations == first.accelerations
    assert again.certified and again.intervened == [] and again.extra["passes"] == 0
    assert again.proposed_accelerations == first.accelerations
    assert again.to_dict()["proposed_accelerations"] == first.accelerations
    assert again.to_dict()["accelerations"] == first.to_dict()["accelerations"] == first.accelerations
    np.testing.assert_array_equal(again.trajectories.states, first.trajectories.states)
    _recheck(scene, again)


def test_a_proposed_profile_in_conflict_is_the_qps_reference():
    """IDLE with a proposed full-throttle profile into a slow leader: the QP corrects the profile (the
    minimal deviation from the proposed one, not from IDLE's speed controller) and the result is certified."""
    scene = _scene([_cav(200.0, 0.0, 25.0, ["a", "b", 0], target_speed=25.0),
                    _hv("hv0", 225.0, 0.0, 12.0, ["a", "b", 0])], {"cav0": 1})
    shield = make_shield("qp")
    throttle = [qp.A_MAX] * N
    result = shield.correct(scene, accelerations={"cav0": throttle})
    assert result.certified and result.intervened == ["cav0"] and result.actions == {"cav0": 1}
    acc = np.array(result.accelerations["cav0"])
    assert acc.min() < 0 and abs(acc[-1] - qp.A_MAX) < 1e-6  # brakes early, back to the proposed throttle
    assert result.extra["qp"]["cav0"]["dropped_lane_change"] is False
    plain = shield.correct(scene)  # IDLE under its speed controller: a correction further from the throttle
    plain_acc = np.array(plain.accelerations["cav0"]) if plain.accelerations else np.zeros(N)
    assert np.sum((acc - qp.A_MAX) ** 2) < np.sum((plain_acc - qp.A_MAX) ** 2)
    _recheck(scene, result)
    assert_sound(shield, scene, {"cav0": 1})


@pytest.mark.parametrize("accelerations, message", [
    ([1.0] * N, "accelerations: must be a mapping"),
    ({"cav9": [0.0] * N}, "accelerations.cav9: no CAV has this id"),
    ({"cav0": [0.0] * (N - 1)}, "accelerations.cav0: must be 24 finite numbers"),
    ({"cav0": [float("nan")] * N}, "accelerations.cav0[0]: must be a finite number"),
    ({"cav0": [0.0] * 5 + [float("inf")] * (N - 5)}, "accelerations.cav0[5]: must be a finite number"),
    ({"cav0": ["fast"] * N}, "accelerations.cav0[0]: must be a number"),
    ({"cav0": "fast"}, "accelerations.cav0: must be a list of 24 finite numbers"),
    ({"cav0": [0.0] * 3 + [-50.0] * (N - 3)}, "accelerations.cav0[3]: -50.0 m/s2 is outside the shield's limits"),
    ({"cav0": [-9.0 - 1e-9] * N}, "accelerations.cav0[0]: -9.000000001 m/s2 is outside the shield's limits"),
    ({"cav0": [6.5] * N}, "accelerations.cav0[0]: 6.5 m/s2 is outside the shield's limits"),
    ({"cav0": [0] * 7 + [10 ** 400] + [0] * (N - 8)}, "accelerations.cav0[7]: must be a finite number"),
])
def test_proposed_profile_errors_name_the_field(accelerations, message):
    scene = _scene([_cav(200.0, 0.0, 25.0, ["a", "b", 0])], {"cav0": 1})
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        make_shield("qp").correct(scene, accelerations=accelerations)


def test_an_sem_fallback_that_leaves_a_cav_uncertified_tries_its_other_actions():
    """A CAV standing 6 m behind an HV that brakes for the merge-lane end: IDLE's QP is infeasible, the SEM
    rejects LANE_LEFT under its own speed controller and leaves the CAV uncertified; LANE_LEFT with a QP
    profile is safe, and is the result (found by the fallback-honesty property on a clean run)."""
    from shieldpis import Scene

    scene = Scene.from_dict({"schema": "shieldpis.scene/1", "road": "paper-merge", "vehicles": [
        {"id": "hv0", "kind": "hv", "style": "normal", "x": 417.5, "y": 0.0, "heading": 0.0, "speed": 2.0,
         "length": 5.0, "width": 2.0, "lane": ["b", "c", 0], "target_lane": ["b", "c", 0], "target_speed": 2.0},
        {"id": "hv1", "kind": "hv", "style": "normal", "x": 417.5, "y": 4.0, "heading": 0.0, "speed": 11.0,
         "length": 5.0, "width": 1.8, "lane": ["b", "c", 1], "target_lane": ["b", "c", 1], "target_speed": 0.0},
        {"id": "cav0", "kind": "cav", "x": 411.5, "y": 4.0, "heading": 0.0, "speed": 0.0, "length": 5.0,
         "width": 2.0, "lane": ["b", "c", 1], "target_lane": ["b", "c", 1], "target_speed": 10.0}]})
    assert not make_shield("sem").correct(scene, {"cav0": 1}).certified
    result = assert_sound(make_shield("qp"), scene, {"cav0": 1})
    assert result.certified and result.actions == {"cav0": 0} and result.accelerations
    assert result.extra["fallback"] == "alternative" and result.extra["alternative"] == {"cav0": "LANE_LEFT"}
    assert "IDLE" in result.extra["fallback_reason"] and result.intervened == ["cav0"]
    _recheck(scene, result)


def test_a_certified_correction_through_a_dropped_lane_change_is_a_fixed_point():
    """A CAV standing on the merge lane while an HV passes: LANE_LEFT's QP is infeasible and the dropped lane
    change ends at IDLE with a certified profile; proposing that IDLE again must give IDLE again, though IDLE's
    own QP (linearised on its own roll-out) is infeasible (found by the thorough profile)."""
    from shieldpis import Scene

    scene = Scene.from_dict({"schema": "shieldpis.scene/1", "road": "paper-merge", "vehicles": [
        {"id": "cav0", "kind": "cav", "x": 401.5, "y": 4.0, "heading": 0.0, "speed": 0.0, "length": 5.0,
         "width": 2.0, "lane": ["b", "c", 1], "target_lane": ["b", "c", 1], "target_speed": 30.0},
        {"id": "hv0", "kind": "hv", "style": "normal", "x": 388.5, "y": 0.0, "heading": 0.0, "speed": 23.0,
         "length": 5.0, "width": 2.0, "lane": ["b", "c", 0], "target_lane": ["b", "c", 0], "target_speed": 21.0,
         "delta": 3.5}]})
    first = assert_idempotent(make_shield("qp"), scene, {"cav0": 0})
    assert first.certified and first.actions == {"cav0": 1}
    again = make_shield("qp").correct(scene, first.actions)
    assert again.certified and again.extra["linearised_on"] == {"cav0": "LANE_LEFT"}
    _recheck(scene, again)


def test_an_infeasible_qp_falls_back_to_the_sem_and_says_so():
    """At 25 m/s, 22 m before the obstacle at the merge-lane end, no profile within the braking bound stops in
    time: OSQP reports infeasible, the result is the SEM's, and every certificate names the fallback."""
    scene = _too_fast_for_the_merge_end()
    result = make_shield("qp").correct(scene)
    sem = make_shield("sem").correct(scene)
    assert result.extra["fallback"] == "sem" and "infeasible" in result.extra["fallback_reason"]
    assert result.actions == sem.actions and result.accelerations is None and result.shield == "qp"
    assert result.certificates["cav0"].fallback.startswith("sem")
    assert result.extra["qp"]["cav0"]["solves"] == [
        {**result.extra["qp"]["cav0"]["solves"][0], "action": "IDLE", "status": "primal infeasible"}]
    assert result.certified == sem.certified
    assert result.extra["rollouts"] == 1 and result.extra["passes"] == 1  # the QP's own count, before the SEM
    assert result.extra["sem"]["priority_order"] == ["cav0"] and result.extra["sem"]["rollouts"] >= 1
    assert_sound(make_shield("qp"), scene, {"cav0": 1})


def test_the_sem_fallback_corrects_the_given_proposal():
    """The fallback is the SEM on the proposal passed to ``correct``, not on the scene's own actions."""
    scene = _too_fast_for_the_merge_end()
    result = make_shield("qp").correct(scene, {"cav0": 3})
    assert result.extra["fallback"] == "sem" and result.proposed == {"cav0": 3}
    assert result.actions == make_shield("sem").correct(scene, {"cav0": 3}).actions


@pytest.mark.parametrize("name", ["qp", "sem"])
def test_timing_set_after_construction_is_what_the_shield_predicts_with(name):
    """The wrapper sets ``dt`` and ``frames_per_decision`` on a built shield: its next correction predicts
    with them (a cached simulator of the old timing is not reused)."""
    scene = _closing_on_a_slow_leader()
    shield = make_shield(name)
    shield.correct(scene)
    shield.dt, shield.frames_per_decision = 0.1, 2
    got = shield.correct(scene)
    want = make_shield(name, dt=0.1, frames_per_decision=2).correct(scene)
    assert got.actions == want.actions and got.accelerations == want.accelerations
    np.testing.assert_array_equal(got.trajectories.states, want.trajectories.states)
    assert got.trajectories.dt == 0.1 and got.trajectories.states.shape[1] == 8 * 2 + 1


def test_a_lane_change_without_a_feasible_profile_is_dropped_and_solved_again():
    """LANE_LEFT from the merge lane into a vehicle alongside on the main line has no profile; IDLE has."""
    scene = _scene([_cav(350.0, 4.0, 25.0, ["b", "c", 1]), _hv("hv0", 350.0, 0.0, 25.0, ["b", "c", 0])],
                   {"cav0": 0})
    result = make_shield("qp").correct(scene)
    solves = result.extra["qp"]["cav0"]["solves"]
    assert [(s["action"], s["status"]) for s in solves] == [("LANE_LEFT", "primal infeasible"), ("IDLE", "solved")]
    assert result.extra["qp"]["cav0"]["dropped_lane_change"]
    assert result.actions == {"cav0": 1} and result.certified and "fallback" not in result.extra
    assert all(set(s) == {"action", "status", "iterations", "refined", "solve_ms", "pass"} for s in solves)
    assert all(isinstance(s["iterations"], int) and s["iterations"] > 0 for s in solves)  # OSQP ran both
    assert result.extra["passes"] == 1 and result.extra["rollouts"] == 2
    _recheck(scene, result)


def test_same_seed_same_result():
    scene = Scene.from_dict(EXAMPLE)
    one = make_shield("qp", seed=3).correct(scene, {"cav0": 3})
    two = make_shield("qp", seed=3).correct(scene, {"cav0": 3})
    assert one.actions == two.actions and one.accelerations == two.accelerations


def test_config_errors_name_the_key():
    for key, value in (("time_headway", -1.0), ("a_min", 1.0), ("a_max", "x"), ("max_passes", 0),
                       ("prediction_model", "constant-velocity"), ("hard_gap", float("nan")), ("seed", 1.5),
                       ("max_passes", 11), ("time_headway", 10.5), ("standstill_distance", True),
                       ("standstill_distance", 50.5), ("hard_gap", 50.5), ("a_min", -50.5), ("a_max", 50.5)):
        with pytest.raises(ValueError, match=f"^{key}: "):
            make_shield("qp", **{key: value})
    with pytest.raises(ValueError, match="a_min: must be below a_max"):
        make_shield("qp", a_min=0.0, a_max=0.0)


def test_config_bounds_are_inclusive():
    shield = make_shield("qp", time_headway=10.0, standstill_distance=0.0, hard_gap=50.0, a_min=-50.0, a_max=50.0,
                         max_passes=10)
    assert (shield.time_headway, shield.standstill_distance, shield.hard_gap, shield.a_bounds, shield.max_passes) == (
        10.0, 0.0, 50.0, (-50.0, 50.0), 10)
    assert make_shield("qp", max_passes=1).max_passes == 1


def test_equal_bounds_are_a_feasible_qp():
    """Rows whose lower and upper bounds coincide (a fixed acceleration) are an equality, not a crossing:
    OSQP solves it, and the solution is that acceleration."""
    v_lin = 20.0 + DT * np.arange(N + 1)
    inf = np.full(N, np.inf)
    inst = qp.QPInstance(np.zeros(N), v_lin, inf, inf, -inf, np.inf, DT, 1.0, 1.0, (1.0, 1.0), (0.0, 40.0))
    status, a, _ = qp.OSQPSolver(N, DT, 1.0, 1.0).solve(inst)
    assert status == "solved"
    np.testing.assert_allclose(a, 1.0, atol=1e-6)


# ---------------------------------------------------------------------------------- env overrides


def test_reference_env_applies_overrides_as_the_joint_rollout_does():
    env = gym.make(shieldpis.ENV_ID, config={"mode": "hard", "traffic": "heterogeneous"})
    env.reset(seed=3)
    n = len(env.unwrapped.controlled_vehicles)
    for _ in range(3):
        env.step((1,) * n)
    scene = Scene.from_highway_env(env)
    acc = {"cav0": [-5.0] * N, "cav1": [3.0, -2.0, 1.0] + [0.0] * (N - 3)}
    predicted = joint_rollout(scene, None, accelerations=acc)
    env.unwrapped.set_acceleration_overrides({0: acc["cav0"][:3], "cav1": acc["cav1"][:3]})
    env.step((1,) * n)
    now = Scene.from_highway_env(env)
    np.testing.assert_array_equal(predicted.states[:, 3], np.stack([now.x, now.y, now.heading, now.speed], -1))
    assert now.speed[0] < scene.speed[0]  # the override, not the speed controller, drove cav0
    # one step only: the next step is the controllers' again
    before = Scene.from_highway_env(env)
    env.step((1,) * n)
    free = joint_rollout(before, None, horizon=1)
    after = Scene.from_highway_env(env)
    np.testing.assert_array_equal(free.states[:, 3], np.stack([after.x, after.y, after.heading, after.speed], -1))


def test_override_errors_name_the_field():
    env = gym.make(shieldpis.ENV_ID, config={"n_cavs": 2})
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"accelerations\[0\]: must be 3 finite"):
        env.unwrapped.set_acceleration_overrides({0: [1.0, 2.0]})
    with pytest.raises(ValueError, match=r"accelerations\['cav5'\]"):
        env.unwrapped.set_acceleration_overrides({"cav5": [1.0] * 3})
    with pytest.raises(ValueError, match=r"accelerations\[1\]"):
        env.unwrapped.set_acceleration_overrides({1: [1.0, float("nan"), 0.0]})


def _first_profile_step(env, seeds=range(30)):
    """Step the wrapped env under a seeded random policy until the shield returns overrides; returns (scene
    before, result, the env's info) or None."""
    for seed in seeds:
        _, info = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        for _ in range(60):
            action = tuple(int(rng.choice(np.flatnonzero(m))) for m in info["action_mask"])
            scene = Scene.from_highway_env(env)
            _, _, terminated, truncated, info = env.step(action)
            if env.last_result.accelerations:
                return scene, env.last_result, info
            if terminated or truncated:
                break
    return None


def test_wrapper_passes_qp_overrides_to_the_reference_env_and_the_env_does_what_was_predicted():
    env = ShieldWrapper(gym.make(shieldpis.ENV_ID, config={"mode": "hard"}), "qp")
    found = _first_profile_step(env)
    assert found is not None, "no qp profile in 30 seeded episodes"
    scene, result, info = found
    now = Scene.from_highway_env(env)
    frames = env.shield.frames_per_decision
    np.testing.assert_array_equal(result.trajectories.states[:, frames],
                                  np.stack([now.x, now.y, now.heading, now.speed], -1))
    k = [f"cav{j}" for j in range(len(info["shield"]["accelerations"]))]
    for j, cid in enumerate(k):
        reported = info["shield"]["accelerations"][j]
        assert (reported is None) == (cid not in result.accelerations)
        if reported is not None:
            assert list(reported) == result.accelerations[cid][:frames]


class _FixedProfile:
    """A test shield: keeps the proposal and overrides every CAV with a fixed profile (braking then
    accelerating), as a shield returning overrides would."""

    name = "fixed-profile"
    frames_per_decision, dt, horizon = 3, 1 / 15, 2

    def correct(self, scene, actions=None):
        from shieldpis.predict import cav_actions

        proposed = cav_actions(scene, actions)
        t = self.horizon * self.frames_per_decision
        acc = {cid: list(np.linspace(-4.0, 2.0, t)) for cid in scene.cav_ids}
        traj = joint_rollout(scene, proposed, self.horizon, frames_per_decision=self.frames_per_decision, dt=self.dt,
                             accelerations=acc)
        return base_result(self.name, scene, proposed, proposed, traj, 0.0, "repeat", "idm-mobil", self.horizon, 0.0,
                           accelerations=acc)


@pytest.mark.parametrize("env_id, config", [("merge-v0", {}), ("highway-v0", {"vehicles_count": 8})])
def test_wrapper_applies_overrides_on_highway_envs_own_envs(env_id, config):
    env = ShieldWrapper(gym.make(env_id, config=config), _FixedProfile())
    env.reset(seed=4)
    scene = Scene.from_highway_env(env)
    env.step(1)
    result = env.last_result
    now = Scene.from_highway_env(env)
    frames = env.shield.frames_per_decision
    np.testing.assert_allclose(result.trajectories.states[:, frames],
                               np.stack([now.x, now.y, now.heading, now.speed], -1), atol=1e-9)
    free = joint_rollout(scene, None, 1, frames_per_decision=frames, dt=env.shield.dt)
    assert not np.allclose(free.states[:, -1], result.trajectories.states[:, frames])  # the override acted
    assert "step" not in vars(env.unwrapped.controlled_vehicles[0])  # the hook is gone after the step


# ---------------------------------------------------------------------------------- compare


def test_compare_on_a_handful_of_episodes(tmp_path):
    from shieldpis.cli import main
    from shieldpis.compare import compare, format_compare, plot_compare

    report = compare(episodes=2, seed=5, shields=("none", "qp", "no-such-shield"), progress=False)
    rows = {r["shield"]: r for r in report["rows"]}
    assert set(rows) == {"none", "qp"} and "no-such-shield" in report["skipped"][0]
    assert rows["none"]["mean_acceleration_deviation"] == 0.0 and rows["none"]["intervention_rate"] == 0.0
    for r in rows.values():
        assert 0 <= r["collision_rate"] <= 1 and 0 <= r["intervention_rate"] <= 1 and r["mean_cav_speed"] > 0
    assert rows["qp"]["mean_acceleration_deviation"] >= 0
    lines = format_compare(report)
    assert any(line.startswith("qp ") for line in lines) and lines[-1].startswith("note: no-such-shield")
    plot_compare(report, str(tmp_path / "compare.png"))
    assert (tmp_path / "compare.png").stat().st_size > 1000
    assert main(["compare", "--episodes", "1", "--shield", "none", "--json", "--no-progress"]) == 0


def test_compare_cli_bad_input_is_one_line(capsys):
    from shieldpis.cli import main

    assert main(["compare", "--plot", "/no/such/folder/x.png", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "plot:" in err


def test_the_constraint_rows_of_a_hand_made_instance():
    """build_instance on hand-made trajectories, every row computed by hand: a CAV at 20 m/s; o0 a leader
    45 m ahead at 20 m/s (contact and headway rows); o1 a vehicle standing 20 m ahead of the CAV's last
    sample (contact rows with the closing speed, and the stopping row, relaxed to what the linearisation
    has); o2 a follower 10 m behind that enters the CAV's corridor at sample 1 (it was beside at sample 0)."""
    scene = _scene([_cav(100.0, 0.0, 20.0, ["a", "b", 0])], {"cav0": 1})
    k = np.arange(N + 1)
    x = 100.0 + 20.0 * DT * k
    lin = np.stack([x, np.zeros(N + 1), np.zeros(N + 1), np.full(N + 1, 20.0)], -1)
    others = np.zeros((3, N + 1, 4))
    others[0, :, 0], others[0, :, 3] = x + 50.0, 20.0
    others[1, :, 0] = x[-1] + 25.0  # standing: bumper gap 20 m at sample N
    others[2, :, 0], others[2, :, 3] = x - 15.0, 20.0
    others[2, 0, 1] = 4.0  # beside at sample 0, behind on the CAV's lane after
    close = np.zeros((1, N + 1, 4))  # o3: like o2, 1 m behind and slower (it opens the gap: no extra room)
    close[0, :, 0], close[0, :, 3], close[0, 0, 1] = x - 6.0, 15.0, 4.0
    others = np.concatenate([others, close])
    inst = qp.build_instance(scene, 0, lin, np.zeros(N), others, np.full((4, 2), [5.0, 2.0]), DT)
    gap1 = x[-1] + 20.0 - x[1:]  # o1's bumper gap at samples 1 .. N
    np.testing.assert_allclose(inst.lead_room, np.minimum(45.0 - qp.HARD_GAP, gap1 - qp.HARD_GAP - 20.0 * DT),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(inst.lead_headway_room, 45.0 - 2.0 + max(2.0 + 20.0 - 45.0, 0.0), rtol=0, atol=1e-9)
    # o2: max(0.5 - 10, min(2 + 20 - 10, 0)) = 0; o3: max(0.5 + 0 - 1, min(2 + 15 - 1, 0)) = 0
    np.testing.assert_allclose(inst.follow_room, 0.0, rtol=0, atol=1e-9)
    t_s = 30.0 / (2 * 9.0)
    assert inst.stop_headway == pytest.approx(t_s)
    assert inst.stop_room == pytest.approx(20.0 - 2.0 + max(2.0 + t_s * 20.0 - 20.0, 0.0))
    assert inst.v_bounds == (0.0, 30.0) and inst.a_bounds == (qp.A_MIN, qp.A_MAX)
    far = others[2:3].copy()  # o2 alone, 30 m behind: its headway allows ds down to 2 + 20 - 30 = -8 m
    far[0, :, 0] = x - 35.0
    alone = qp.build_instance(scene, 0, lin, np.zeros(N), far, np.full((1, 2), [5.0, 2.0]), DT)
    np.testing.assert_allclose(alone.follow_room, -8.0, rtol=0, atol=1e-9)


def test_only_a_standing_leader_makes_a_stopping_row():
    """A leader 45 m ahead moving at 20 m/s has contact and headway rows but no stopping row; the same leader
    standing still at the end of the horizon has one."""
    scene = _scene([_cav(100.0, 0.0, 20.0, ["a", "b", 0])], {"cav0": 1})
    x = 100.0 + 20.0 * DT * np.arange(N + 1)
    lin = np.stack([x, np.zeros(N + 1), np.zeros(N + 1), np.full(N + 1, 20.0)], -1)
    leader = np.zeros((1, N + 1, 4))
    leader[0, :, 0], leader[0, :, 3] = x + 50.0, 20.0
    moving = qp.build_instance(scene, 0, lin, np.zeros(N), leader, np.full((1, 2), [5.0, 2.0]), DT)
    assert np.all(np.isfinite(moving.lead_room)) and np.all(np.isfinite(moving.lead_headway_room))
    assert moving.stop_room == np.inf
    leader[0, -1, 3] = 0.0  # standing at sample N
    standing = qp.build_instance(scene, 0, lin, np.zeros(N), leader, np.full((1, 2), [5.0, 2.0]), DT)
    assert standing.stop_room == pytest.approx(45.0 - 2.0 + max(2.0 + standing.stop_headway * 20.0 - 45.0, 0.0))


def test_the_exact_cav_states_handed_on_are_the_joint_roll_outs_with_a_pending_impact():
    """The states of a decided CAV that the QP hands to the CAVs after it are its joint roll-out, with and
    without an acceleration profile, also for a CAV with a pending collision displacement in x and y."""
    scene = _scene([_cav(100.0, 0.0, 20.0, ["a", "b", 0], impact=[0.4, 0.3])], {"cav0": 1})
    shield = make_shield("qp")
    profile = np.full(N, -2.0)
    for action, acc in ((1, None), (3, profile), (0, None)):
        want = joint_rollout(scene, {"cav0": action}, accelerations=None if acc is None else {"cav0": acc})
        np.testing.assert_array_equal(shield._cav_states(scene, 0, action, acc), want.states[0])
    assert want.states[0, 1, 1] == pytest.approx(0.3)  # the displacement's y, applied at the first frame


@settings(max_examples=at_least(20), deadline=None)
@given(scenes(min_cavs=2, max_cavs=4, max_hvs=3))
def test_the_qp_decides_cavs_in_the_sems_priority_order(scene):
    """The QP shield takes the CAVs in the SEM's priority order, highest first: along its order the SEM's
    noise-free priorities never rise by more than the tie noise could make up (6 noise standard deviations;
    the noise itself is drawn whenever priorities are, so its draws differ between the two shields)."""
    prio = make_shield("sem", noise_std=0.0).priorities(scene)
    order = [scene.cav_ids.index(cid) for cid in
             make_shield("qp", seed=7).correct(scene, scene.actions).extra["priority_order"]]
    assert sorted(order) == list(range(scene.n_cavs))
    tie = 6 * make_shield("sem").noise_std
    for first, then in zip(order, order[1:]):
        assert prio[first] >= prio[then] - tie, (order, prio)


def test_a_standing_queue_of_cavs_moves_off_together_in_one_pass():
    """Three standing CAVs queue in one lane (cav0 at the front), cav3 and an HV beside them; all propose
    LANE_LEFT. The lane changes are infeasible, and each CAV's QP is built on the exact, profiled
    trajectory of the CAV ahead of it (decided first): the three move off together, and the QP certifies
    every CAV in one pass. Linearised on the CAV ahead's unprofiled roll-out instead, the QPs leave the queue in
    conflict and the SEM fallback certifies nobody."""
    scene = Scene.from_json(Path(__file__).parent / "data" / "qp_queue_scene.json")
    result = make_shield("qp").correct(scene, scene.actions)
    assert result.extra["priority_order"] == ["cav0", "cav1", "cav2", "cav3"]
    assert all(cert.certified and cert.fallback is None for cert in result.certificates.values())
    assert result.extra["passes"] == 1
    profiles = result.to_dict()["accelerations"]
    assert all(profiles[cid][0] > 1.0 for cid in ("cav0", "cav1", "cav2"))  # all three move off at once
    assert_sound(make_shield("qp"), scene, scene.actions, result)


def test_crossing_bounds_are_reported_infeasible_without_osqp():
    """A leader and a follower that leave no room between them (ds_k <= -1 m ahead, ds_k >= 0 behind): the
    rows cross, and the solver says ``primal infeasible`` after 0 iterations."""
    v_lin = np.full(N + 1, 20.0)
    inf = np.full(N, np.inf)
    inst = qp.QPInstance(np.zeros(N), v_lin, np.full(N, -1.0), inf, np.zeros(N), np.inf, DT, 1.0, 1.0,
                         (qp.A_MIN, qp.A_MAX), (0.0, 40.0))
    assert qp.OSQPSolver(N, DT, 1.0, 1.0).solve(inst) == ("primal infeasible", None, 0)


def test_an_instance_without_other_vehicles_has_no_rows_to_keep():
    scene = _scene([_cav(100.0, 0.0, 20.0, ["a", "b", 0])], {"cav0": 1})
    lin = np.zeros((N + 1, 4))
    lin[:, 0], lin[:, 3] = 100.0 + 20.0 * DT * np.arange(N + 1), 20.0
    inst = qp.build_instance(scene, 0, lin, np.zeros(N), np.zeros((0, N + 1, 4)), np.zeros((0, 2)), DT)
    assert np.all(np.isinf(inst.lead_room)) and np.all(np.isinf(inst.lead_headway_room))
    assert np.all(inst.follow_room == -np.inf) and inst.stop_room == np.inf


def test_a_solver_refuses_an_instance_of_another_size():
    inf = np.full(N, np.inf)
    inst = qp.QPInstance(np.zeros(N), np.full(N + 1, 20.0), inf, inf, -inf, np.inf, DT, 1.0, 1.0,
                         (qp.A_MIN, qp.A_MAX), (0.0, 40.0))
    with pytest.raises(ValueError, match="^" + re.escape("instance: its (N, dt, T_h, T_s) differ from the solver's")):
        qp.OSQPSolver(N, DT, 2.0, 1.0).solve(inst)


def test_a_vehicle_crashed_in_the_rollout_continues_at_constant_velocity_for_the_qp():
    """``_uncrashed``: from its last sample before the crash, a vehicle hit during the roll-out moves on at
    its speed and heading there (x, y advance, heading and speed stay); one crashed from the start is left."""
    from shieldpis.predict import Trajectories

    states = np.zeros((2, 5, 4))
    states[0, :, 0] = [0.0, 1.0, 2.0, 2.2, 2.3]
    states[0, :, 1] = [0.0, 0.5, 1.0, 1.0, 1.0]
    states[0, :, 2], states[0, :, 3] = [0.3, 0.25, 0.3, 1.0, 1.2], [10.0, 10.0, 10.0, 3.0, 0.0]  # spun by the hit
    states[1, :, 0] = 50.0
    crashed = np.zeros((2, 5), dtype=bool)
    crashed[0, 3:] = True  # becomes crashed at sample 3
    crashed[1] = True  # crashed from the start
    traj = Trajectories(("a", "b"), states, crashed, np.zeros((2, 5), int), np.zeros((2, 5), int), 0.1, "idm-mobil")
    out = qp._uncrashed(traj, np.array([False, True]))
    k = np.arange(1, 3) * 0.1
    np.testing.assert_allclose(out[0, 3:, 0], 2.0 + 10.0 * np.cos(0.3) * k)
    np.testing.assert_allclose(out[0, 3:, 1], 1.0 + 10.0 * np.sin(0.3) * k)
    np.testing.assert_array_equal(out[0, 3:, 2], 0.3)
    np.testing.assert_array_equal(out[0, 3:, 3], 10.0)
    np.testing.assert_array_equal(out[0, :3], states[0, :3])
    np.testing.assert_array_equal(out[1], states[1])


def test_a_cavs_own_states_under_a_profile_are_its_joint_rollout():
    """``QPShield._cav_states`` (the exact trajectory handed to the CAVs after it) applies the profile, as
    the joint roll-out does for a CAV that meets nobody; the result's trajectories carry the lanes too."""
    scene = _scene([_cav(100.0, 0.0, 20.0, ["a", "b", 0], target_speed=20.0)], {"cav0": 1})
    shield = make_shield("qp")
    profile = np.linspace(-3.0, 2.0, N)
    own = shield._cav_states(scene, 0, 1, profile)
    joint = joint_rollout(scene, {"cav0": 1}, accelerations={"cav0": profile.tolist()})
    np.testing.assert_array_equal(own, joint.states[0])
    result = shield.correct(scene, accelerations={"cav0": profile.tolist()})
    np.testing.assert_array_equal(result.trajectories.lane, joint.lane)


def test_osqp_and_cvxpy_agree_where_the_speed_bound_binds_at_the_first_sample():
    """At 39.9 m/s, a reference that accelerates at 6 m/s2 for one interval and then brakes: v <= 40 binds at
    sample 1 only, and both formulations hold it there (the bounds cover v_1 .. v_N)."""
    v_lin = np.full(N + 1, 39.9)
    inf = np.full(N, np.inf)
    a_ref = np.full(N, -9.0)
    a_ref[0] = 6.0
    inst = qp.QPInstance(a_ref, v_lin, inf, inf, -inf, np.inf, DT, 1.0, 1.0, (qp.A_MIN, qp.A_MAX), (0.0, 40.0))
    status, a, _ = qp.OSQPSolver(N, DT, 1.0, 1.0).solve(inst)
    c_status, c_a = qp.solve_cvxpy(inst)
    assert status == "solved" and c_status == "optimal"
    np.testing.assert_allclose(a, c_a, atol=AGREE_ATOL)
    assert a[0] == pytest.approx(0.1 / DT, abs=1e-4) and np.allclose(a[1:], -9.0, atol=1e-4)


def test_the_active_set_refinement_never_holds_a_row_at_an_infinite_bound():
    """A dual iterate with the wrong sign everywhere (negative at rows with no lower bound, positive at rows
    with no upper bound) holds no row at an infinite bound: the answer is the one found from y = 0."""
    inst = _full_braking_instance()
    solver = qp.OSQPSolver(N, DT, qp.TIME_HEADWAY, qp.stop_headway(30.0, qp.A_MIN))
    lo, hi = solver.bounds(inst)
    want = qp.active_set_refinement(solver.a, lo, hi, inst.a_ref, np.zeros(4 * N + 1))
    assert want is not None
    for y in (np.where(np.isfinite(lo), 0.0, -1.0), np.where(np.isfinite(hi), 0.0, 1.0)):
        assert y.any()
        got = qp.active_set_refinement(solver.a, lo, hi, inst.a_ref, y)
        assert got is not None and np.all(np.isfinite(got))
        np.testing.assert_allclose(got, want, atol=1e-9)


def test_a_row_no_profile_moves_is_judged_exactly():
    """Found by a ``thorough`` run: a standing CAV whose follower row asks ds_1 >= 1.2e-7 m. ds_1 is 0 for
    every profile (it depends on v_0 only), so the instance is infeasible; OSQP ran to max_iter on it. Such a
    row is now judged before OSQP, like crossing bounds; within bounds that contain 0 it changes nothing."""
    a_ref = np.zeros(N)
    a_ref[[7, 10]], a_ref[[9, 16]] = 7.0, 1.0
    inst = qp.QPInstance(a_ref, np.zeros(N + 1), np.full(N, np.inf), np.full(N, np.inf),
                         np.full(N, 1.1920929e-07), np.inf, DT, qp.TIME_HEADWAY,
                         qp.stop_headway(30.0, qp.A_MIN), (qp.A_MIN, qp.A_MAX), (0.0, 30.0))
    solver = qp.OSQPSolver(N, DT, qp.TIME_HEADWAY, qp.stop_headway(30.0, qp.A_MIN))
    assert solver.zero_row.sum() == 1  # the ds_1 row
    assert solver.solve(inst) == ("primal infeasible", None, 0)
    assert _assert_agree(solver, inst) == "primal infeasible"
    fine = replace(inst, follow_room=np.full(N, -1.0))  # the same row, 0 within its bounds
    assert _assert_agree(solver, fine) == "solved"


def test_the_qp_keeps_its_configured_hard_gap_to_the_leader():
    """hard_gap is the bumper gap the QP keeps to its leader at every sample: with 4 m instead of the default
    0.5 m the CAV closing on a slow leader brakes harder, and its roll-out never comes within 4 m."""
    scene = _closing_on_a_slow_leader()
    default, wide = make_shield("qp").correct(scene), make_shield("qp", hard_gap=4.0).correct(scene)
    for result, gap in ((default, 0.5), (wide, 4.0)):
        assert result.certified and result.extra.get("fallback") is None and result.accelerations
        states = result.trajectories.states
        assert (states[1, :, 0] - states[0, :, 0] - 5.0).min() >= gap - 1e-6
        _recheck(scene, result)
    assert (states[1, :, 0] - states[0, :, 0] - 5.0).min() < 4.0 + 2.0  # the wide gap binds
    assert min(wide.accelerations["cav0"]) < min(default.accelerations["cav0"]) - 1.0


def test_a_qp_whose_final_roll_out_certifies_nobody_falls_back_and_says_why():
    """A CAV with a pending impact is crashed from sample 1 on, whatever it is told: every CAV's QP solves,
    but the final joint roll-out certifies nobody, so the result is the SEM's, with the reason naming the CAV
    (found by a search over the testing strategies)."""
    scene = _scene([_cav(0.0, 0.0, 0.0, ["a", "b", 0], target_speed=10.0, impact=[0.0, 0.0])], {"cav0": 0})
    result = make_shield("qp").correct(scene)
    assert [s["status"] for s in result.extra["qp"]["cav0"]["solves"]][:1] == ["solved"]
    assert result.extra["fallback"] == "sem" and not result.certified
    assert result.extra["fallback_reason"] == "the final joint roll-out does not certify cav0"
    cert = result.certificates["cav0"]
    assert cert.first_conflict[0] == 1 and cert.reason == "crashed under the simulator's collision rule"
    assert cert.fallback.startswith("sem")


def test_the_qp_shields_defaults_are_the_documented_ones():
    shield = make_shield("qp")
    assert (shield.time_headway, shield.standstill_distance, shield.hard_gap, shield.a_bounds, shield.max_passes) == (
        1.0, 2.0, 0.5, (-9.0, 6.0), 2)


def test_sem_fallback_certificates_name_the_sems_own_fallback_after_sem():
    """After a fallback to the SEM every certificate's ``fallback`` is ``"sem"``, followed by the SEM's own
    fallback label where it had one (here its brake fallback)."""
    scene = _too_fast_for_the_merge_end()
    infeasible, sem = make_shield("qp").correct(scene), make_shield("sem").correct(scene)
    own = sem.certificates["cav0"].fallback
    assert infeasible.certificates["cav0"].fallback == ("sem" if own is None else f"sem, {own}")
    impact = _scene([_cav(0.0, 0.0, 0.0, ["a", "b", 0], target_speed=10.0, impact=[0.0, 0.0])], {"cav0": 0})
    assert make_shield("qp").correct(impact).certificates["cav0"].fallback == "sem, brake: IDLE"
    two = _scene([_cav(100.0, 0.0, 20.0, ["a", "b", 0], impact=[0.0, 0.0]),
                  _cav(300.0, 0.0, 20.0, ["a", "b", 0], id="cav1")], {"cav0": 0, "cav1": 1})
    result = make_shield("qp").correct(two)
    assert result.extra["fallback"] == "sem" and result.certificates["cav1"].fallback == "sem"


def test_an_alternative_changes_one_cav_and_keeps_the_sems_other_actions():
    """All five CAVs propose LANE_LEFT; the SEM leaves cav3 and cav4 on the ramp uncertified, cav4 at SLOWER.
    The QP's alternative changes cav3 alone (to IDLE) with every other CAV at the SEM's action, cav4's SLOWER
    included, and certifies all (found by searching the strategies for scenes where the starting point of
    the single changes matters)."""
    scene = Scene.from_json(Path(__file__).parent / "data" / "alternative_scene.json")
    sem = make_shield("sem").correct(scene)
    assert sem.actions["cav4"] == 4 and not sem.certificates["cav3"].certified
    result = assert_sound(make_shield("qp"), scene, scene.actions)
    assert result.certified and result.extra["fallback"] == "alternative"
    assert result.extra["alternative"] == {"cav3": "IDLE"}
    assert result.actions == {**sem.actions, "cav3": 1}
    _recheck(scene, result)


def test_a_faster_follower_close_behind_widens_the_follower_row_by_its_opening_speed():
    """A follower 0.2 m behind at 25 m/s, the CAV at 20 m/s: highway-env flags contact one frame ahead, so the
    row asks the hard gap plus the follower's 5 m/s times dt: ds_k >= 0.5 + 5 dt - 0.2 m."""
    scene = _scene([_cav(100.0, 0.0, 20.0, ["a", "b", 0])], {"cav0": 1})
    x = 100.0 + 20.0 * DT * np.arange(N + 1)
    lin = np.stack([x, np.zeros(N + 1), np.zeros(N + 1), np.full(N + 1, 20.0)], -1)
    follower = np.zeros((1, N + 1, 4))
    follower[0, :, 0], follower[0, :, 3], follower[0, 0, 1] = x - 5.2, 25.0, 4.0  # beside at sample 0
    inst = qp.build_instance(scene, 0, lin, np.zeros(N), follower, np.full((1, 2), [5.0, 2.0]), DT)
    np.testing.assert_allclose(inst.follow_room, qp.HARD_GAP + 5.0 * DT - 0.2, rtol=0, atol=1e-9)


def test_the_qp_keeps_its_configured_acceleration_bounds():
    """The CAV closing on a slow leader brakes at up to 5.3 m/s2 under the default bounds; with a_min = -4 the
    profile stays within -4 m/s2 (or the QP is infeasible and the SEM decides)."""
    scene = _closing_on_a_slow_leader()
    assert min(make_shield("qp").correct(scene).accelerations["cav0"]) < -5.0
    result = make_shield("qp", a_min=-4.0, a_max=3.0).correct(scene)
    if result.accelerations:
        acc = np.array(result.accelerations["cav0"])
        assert acc.min() >= -4.0 - 1e-6 and acc.max() <= 3.0 + 1e-6
    else:
        assert result.extra["fallback"] == "sem" and "infeasible" in result.extra["fallback_reason"]


def test_the_qps_sem_fallback_predicts_with_the_qps_timing():
    """A QP shield built with dt = 0.1 s and 2 frames per decision that falls back to the SEM returns the SEM's
    decision at that timing (its internal SEM is built with it)."""
    scene = _too_fast_for_the_merge_end()  # infeasible: falls back
    timing = {"dt": 0.1, "frames_per_decision": 2}
    result = make_shield("qp", **timing).correct(scene)
    assert result.extra["fallback"] == "sem"
    assert result.trajectories.dt == 0.1 and result.trajectories.states.shape[1] == 8 * 2 + 1
    np.testing.assert_array_equal(result.trajectories.states,
                                  make_shield("sem", **timing).correct(scene, result.actions).trajectories.states)


def test_a_conflict_free_cav_first_in_the_order_does_not_stop_the_qp_of_the_cavs_after_it():
    """cav1 on the merge lane comes first in the priority order and is in no conflict; cav0 after it closes on
    a slow leader and gets its QP profile in the same pass (no fallback)."""
    scene = _closing_on_a_slow_leader(_cav(380.0, 4.0, 10.0, ["b", "c", 1], id="cav1", target_speed=10.0),
                                      cav1=4)
    result = make_shield("qp").correct(scene)
    assert result.extra["priority_order"] == ["cav1", "cav0"]
    assert result.certified and result.extra.get("fallback") is None
    assert list(result.accelerations) == ["cav0"] and result.extra["passes"] == 1
    _recheck(scene, result)


def test_a_second_pass_linearises_a_decided_cav_on_its_profiles_roll_out():
    """Two CAVs standing at the merge-lane end beside a queue propose LANE_LEFT; both are corrected to IDLE
    with profiles over two passes. In the second pass, cav0 (decided in the first, action unchanged) is
    linearised on the roll-out of its first-pass profile (docs/shield-qp.md), not on its reference roll-out
    under IDLE's own speed controller, which leads to another profile (-0.21, -0.88, ... m/s2 for cav0). A
    regression pin of the profile this rule gives (found by searching the strategies for scenes where the
    rule matters); the result is certified either way, the final joint roll-out being checked exactly."""
    scene = Scene.from_json(Path(__file__).parent / "data" / "second_pass_scene.json")
    result = assert_sound(make_shield("qp"), scene, {"cav0": 0, "cav1": 0})
    assert result.certified and result.extra.get("fallback") is None and result.extra["passes"] == 2
    assert result.actions == {"cav0": 1, "cav1": 1}
    np.testing.assert_allclose(result.accelerations["cav0"][:4], [1.21, 0.30, -0.42, -0.97], rtol=0, atol=0.01)
    np.testing.assert_allclose(result.accelerations["cav1"][:4], [5.12, 3.77, 2.63, 1.68], rtol=0, atol=0.01)
    _recheck(scene, result)
