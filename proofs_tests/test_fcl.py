"""python-fcl geometry, the ``fcl`` shield and ``verify``: two kernels agree, the continuous check never misses
a pass-through, certified results survive the other kernel, doctored ones do not."""

import copy
import json
import subprocess
import sys
from dataclasses import replace

import fcl
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from proofs_tests.conftest import at_least
from shieldpis import Scene, make_shield
from shieldpis.geometry import fcl as gfcl
from shieldpis.geometry.sat import TOUCH_TOL, separation
from shieldpis.predict import Trajectories, joint_rollout
from shieldpis.testing import (
    assert_idempotent,
    assert_priority_respected,
    assert_safe_input_unchanged,
    assert_sound,
    env_scenes,
    scenes,
)
from shieldpis.verify import Violation, polygon_distance, verify

from .test_scene import EXAMPLE


def _random_boxes(rng, n, spread=6.0):
    """``n`` boxes near the origin (centres within +-spread m, any heading, car-like to elongated sizes)."""
    return np.column_stack([rng.uniform(-spread, spread, n), rng.uniform(-spread / 2, spread / 2, n),
                            rng.uniform(-np.pi, np.pi, n), rng.uniform(0.5, 8.0, n), rng.uniform(0.5, 3.0, n)])


# ------------------------------------------------------------------ two kernels, pairs of boxes


def test_sat_and_fcl_agree_on_overlap_for_100000_random_box_pairs():
    """Vectorised SAT vs one FCL query per pair. Touching is where floating point decides: pairs whose SAT
    separation lies within TOUCH_TOL (1e-9 m) of zero are excluded from the comparison and counted; 200
    pairs built to touch exactly (edge to edge) are added, and all of them land in that band."""
    rng = np.random.default_rng(20260101)
    a, b = _random_boxes(rng, 100_000), _random_boxes(rng, 100_000)
    # exactly touching pairs: b is a shifted copy of a, end to end along a's axis
    t = rng.integers(0, 100_000, 200)
    b[t] = a[t]
    b[t, 0] += a[t, 3] * np.cos(a[t, 2])
    b[t, 1] += a[t, 3] * np.sin(a[t, 2])
    sep = separation(a, b)
    sat = sep < 0
    objects = [(gfcl.box_object(p), gfcl.box_object(q)) for p, q in zip(a, b)]
    by_fcl = np.array([fcl.collide(p, q, fcl.CollisionRequest(), fcl.CollisionResult()) > 0 for p, q in objects])
    band = np.abs(sep) <= TOUCH_TOL
    assert band[t].all(), "the built touching pairs must be in the tolerance band"
    assert band.sum() < 300, f"{band.sum()} pairs in the band: the random pairs should almost never touch"
    agree = sat[~band] == by_fcl[~band]
    assert agree.all(), f"{(~agree).sum()} disagreements outside the band, e.g. {np.flatnonzero(~agree)[:5]}"
    assert 0.2 < sat.mean() < 0.8, "the pairs must mix overlapping and separate ones"


def test_distances_agree_and_bounds_are_lower_bounds():
    """FCL signed distance = the numpy polygon distance (overlap: minus the penetration); SAT separation and
    distance_bounds are lower bounds of it, and distance_bounds is exact for parallel boxes."""
    rng = np.random.default_rng(7)
    a, b = _random_boxes(rng, 4000), _random_boxes(rng, 4000)
    d_fcl = gfcl.distances(a, b)
    d_poly = polygon_distance(a, b)
    np.testing.assert_allclose(d_fcl, d_poly, atol=1e-9)
    sep, lower = gfcl.distance_bounds(a, b)
    assert np.all(sep <= d_fcl + 1e-9) and np.all(lower <= d_fcl + 1e-9) and np.all(lower >= sep)
    b[:, 2] = a[:, 2]  # parallel edges
    np.testing.assert_allclose(gfcl.distance_bounds(a, b)[1], gfcl.distances(a, b), atol=1e-9)


def test_min_distance_is_the_exact_minimum_with_few_queries():
    rng = np.random.default_rng(3)
    a, b = _random_boxes(rng, 300, spread=30.0), _random_boxes(rng, 300, spread=30.0)
    best, arg = gfcl.min_distance(a, b)
    exact = gfcl.distances(a, b)
    assert best == pytest.approx(exact.min(), abs=TOUCH_TOL) and exact[arg] == best
    assert gfcl.min_distance(np.empty((0, 5)), np.empty((0, 5))) == (float("inf"), -1)


def test_broadphase_finds_exactly_the_near_pairs():
    """The AABB-tree broadphase of one sample reports the same pairs as brute force, for several distances."""
    rng = np.random.default_rng(11)
    for _ in range(20):
        boxes = _random_boxes(rng, 14, spread=25.0)
        d = polygon_distance(boxes[:, None], boxes[None])
        for within in (0.0, 0.5, 3.0):
            brute = {(i, j) for i in range(14) for j in range(i + 1, 14) if d[i, j] <= within}
            assert {(i, j) for i, j, _ in gfcl.near_pairs(boxes, within)} == brute
    with pytest.raises(ValueError, match="^within:"):
        gfcl.near_pairs(boxes, -1.0)


# ------------------------------------------------------------------ continuous time


def _fine_contact(a0, a1, b0, b1, threshold=0.0, n=400):
    """Ground truth by brute force: any of n + 1 interpolated instants with the boxes within ``threshold``."""
    s = np.linspace(0.0, 1.0, n + 1)
    a = np.repeat(a0[None], n + 1, 0)
    b = np.repeat(b0[None], n + 1, 0)
    a[:, :3] += s[:, None] * (a1[:3] - a0[:3])
    b[:, :3] += s[:, None] * (b1[:3] - b0[:3])
    return bool((polygon_distance(a, b) <= threshold).any())


@st.composite
def pass_throughs(draw):
    """A box A driven straight through a box B within one interval (both may turn): apart at both samples."""
    lb, wb = draw(st.floats(1.0, 6.0)), draw(st.floats(0.5, 2.5))
    la, wa = draw(st.floats(1.0, 6.0)), draw(st.floats(0.5, 2.5))
    hb, ha = draw(st.floats(-np.pi, np.pi)), draw(st.floats(-np.pi, np.pi))
    direction = draw(st.floats(-np.pi, np.pi))
    u = np.array([np.cos(direction), np.sin(direction)])
    reach = (np.hypot(la, wa) + np.hypot(lb, wb)) / 2 + draw(st.floats(0.05, 5.0))  # clear at both ends
    offset = draw(st.floats(-0.3, 0.3)) * min(wa, wb)  # the path crosses B's centre region
    normal = np.array([-u[1], u[0]]) * offset
    b0 = np.array([10.0, 3.0, hb, lb, wb])
    turn_b = draw(st.floats(-0.2, 0.2))
    b1 = b0 + np.array([0.0, 0.0, turn_b, 0.0, 0.0])
    a0 = np.array([*(b0[:2] - reach * u + normal), ha, la, wa])
    a1 = np.array([*(b0[:2] + reach * u + normal), ha + draw(st.floats(-0.3, 0.3)), la, wa])
    return a0, a1, b0, b1


@settings(max_examples=at_least(200), deadline=None)
@given(pass_throughs())
def test_continuous_check_catches_every_pass_through_the_sampled_check_misses(case):
    a0, a1, b0, b1 = case
    assert not gfcl.trajectories_collide(np.stack([a0, a1]), np.stack([b0, b1])).any(), "apart at both samples"
    assert _fine_contact(a0, a1, b0, b1), "the boxes do meet between the samples"
    assert gfcl.continuous_conflicts(np.stack([a0, a1]), np.stack([b0, b1])).all()
    proved, witness = gfcl.interval_clearance(a0[None], a1[None], b0[None], b1[None])
    assert not proved[0] and witness[0]


def test_a_rotation_sweep_is_caught():
    """A long box turning a quarter turn in one interval sweeps a small box its two samples miss."""
    a = np.array([[0.0, 0.0, 0.0, 10.0, 0.5], [0.0, 0.0, np.pi / 2, 10.0, 0.5]])
    b = np.array([[3.2, 3.2, 0.0, 0.5, 0.5]] * 2)
    assert not gfcl.trajectories_collide(a, b).any()
    assert _fine_contact(a[0], a[1], b[0], b[1])
    assert gfcl.continuous_conflicts(a, b).all()


@st.composite
def interval_motions(draw):
    """Two boxes with random positions, sizes, displacements and turns over one interval."""
    f = st.floats(-1.0, 1.0)

    def box(x, y):
        return np.array([x, y, draw(st.floats(-np.pi, np.pi)), draw(st.floats(0.5, 6.0)), draw(st.floats(0.5, 2.5))])

    b0 = box(0.0, 0.0)
    a0 = box(draw(st.floats(-9.0, 9.0)), draw(st.floats(-5.0, 5.0)))
    a1, b1 = a0.copy(), b0.copy()
    a1[:3] += np.array([4 * draw(f), 4 * draw(f), draw(f)])
    b1[:3] += np.array([4 * draw(f), 4 * draw(f), draw(f)])
    return a0, a1, b0, b1, draw(st.sampled_from([0.0, 0.3, 1.0]))


@settings(max_examples=at_least(300), deadline=None)
@given(interval_motions())
def test_an_interval_proved_clear_has_no_contact_at_any_instant(case):
    """Soundness of the bound against brute force (400 instants): proved clear => never within the threshold."""
    a0, a1, b0, b1, threshold = case
    proved, _ = gfcl.interval_clearance(a0[None], a1[None], b0[None], b1[None], threshold)
    if proved[0]:
        assert not _fine_contact(a0, a1, b0, b1, threshold)


def test_the_continuous_check_is_not_vacuous():
    """Cars following at the same speed 0.5 m apart, or side by side in adjacent lanes, are proved clear."""
    step = np.array([2.0, 0.0, 0.0, 0.0, 0.0])  # 30 m/s x 1/15 s
    lead = np.array([10.0, 0.0, 0.0, 5.0, 2.0])
    follow = np.array([4.5, 0.0, 0.0, 5.0, 2.0])
    beside = np.array([10.0, 4.0, 0.0, 5.0, 2.0])
    for other in (follow, beside):
        assert not gfcl.continuous_conflicts(np.stack([lead, lead + step]), np.stack([other, other + step])).any()


# ------------------------------------------------------------------ the fcl shield


def proposals():
    return st.lists(st.integers(0, 4), min_size=6, max_size=6)


def _proposal(scene, codes):
    return {cid: codes[k] for k, cid in enumerate(scene.cav_ids)}


SHIELDS = {"continuous": make_shield("fcl"), "sampled": make_shield("fcl", continuous=False)}


@settings(max_examples=at_least(20), deadline=None)
@given(st.one_of(env_scenes(), scenes(min_cavs=1, max_cavs=5, max_hvs=5)), proposals(), st.sampled_from(list(SHIELDS)))
def test_certified_fcl_results_are_sound_and_pass_verify(scene, codes, which):
    result = assert_sound(SHIELDS[which], scene, _proposal(scene, codes))
    own = joint_rollout(scene, result.actions)
    np.testing.assert_array_equal(result.trajectories.states, own.states)
    assert verify(scene, result) == []
    assert verify(scene, json.loads(json.dumps(result.to_dict(), allow_nan=False))) == []
    if which == "continuous":
        assert result.extra["continuous_time"] == result.certified
        assert set(result.extra["continuous_time_certified"]) == {c for c, v in result.certificates.items()
                                                                   if v.certified}
        assert result.to_dict()["continuous_time_certified"] == list(result.extra["continuous_time_certified"])
    else:
        assert result.extra["continuous_time"] is False and result.to_dict()["continuous_time"] is False


@settings(max_examples=at_least(25), deadline=None)
@given(st.one_of(env_scenes(), scenes(min_cavs=1, max_cavs=3, max_hvs=2)), proposals())
def test_fcl_safe_proposal_comes_back_unchanged(scene, codes):
    """Safe by FCL at every sample and (for the continuous shield) proved clear between samples: kept."""
    actions = _proposal(scene, codes)
    own = joint_rollout(scene, actions)
    between = make_shield("fcl").check(scene, own.states[None], own.crashed[None])[0].interval_conflict
    for name, shield in SHIELDS.items():
        if name == "continuous" and between is not None and between.any():
            continue  # unsafe between samples: the continuous shield may change it
        result = assert_safe_input_unchanged(shield, scene, actions)
        if result is not None:
            assert result.intervened == []


@settings(max_examples=at_least(15), deadline=None)
@given(st.one_of(env_scenes(), scenes(min_cavs=1, max_cavs=3, max_hvs=2)), proposals())
def test_correcting_a_certified_fcl_correction_changes_nothing(scene, codes):
    assert_idempotent(make_shield("fcl"), scene, _proposal(scene, codes))


@settings(max_examples=at_least(15), deadline=None)
@given(st.one_of(env_scenes(), scenes(min_cavs=2, max_cavs=5, max_hvs=5)), proposals())
def test_fcl_lower_priority_corrections_never_change_higher_priority_actions(scene, codes):
    result = assert_priority_respected(make_shield("fcl"), scene, _proposal(scene, codes))
    if not result.extra["repaired"]:  # the repair pass may change CAVs still in conflict after the trace
        assert [result.actions[cid] for cid in scene.cav_ids] == result.extra["trace"][-1]


def _head_on_scene():
    """A CAV at 30 m/s and a stopped HV 9 m ahead on the same lane: IDLE / FASTER hit it within the horizon."""
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"] = [
        {"id": "cav0", "kind": "cav", "x": 300.0, "y": 0.0, "heading": 0.0, "speed": 30.0, "lane": ["a", "b", 0],
         "target_speed": 30.0},
        {"id": "hv0", "kind": "hv", "x": 309.0, "y": 0.0, "heading": 0.0, "speed": 0.0, "lane": ["a", "b", 0],
         "target_speed": 0.0, "crashed": True},
    ]
    d["actions"] = {"cav0": 3}
    return Scene.from_dict(d)


def test_fcl_shield_replaces_an_unsafe_action_and_says_why():
    result = make_shield("fcl").correct(_head_on_scene())
    cert = result.certificates["cav0"]
    assert result.intervened == ["cav0"] and not result.certified
    assert cert.fallback == "brake: SLOWER" and cert.first_conflict is not None and "hv0" in cert.reason
    assert result.extra["continuous_time"] is False and result.to_dict()["kernel"] == "fcl"
    assert verify(_head_on_scene(), result) == []


def test_the_replacement_has_the_largest_clearance():
    """The merge-lane CAV near the obstacle: among conflict-free candidates the one kept is the one whose
    smallest FCL distance over the horizon is largest."""
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"] = [{"id": "cav0", "kind": "cav", "x": 395.0, "y": 4.0, "heading": 0.0, "speed": 25.0,
                      "lane": ["b", "c", 1]}]
    d["actions"] = {"cav0": 1}
    scene = Scene.from_dict(d)
    shield = make_shield("fcl")
    result = shield.correct(scene)
    assert result.intervened == ["cav0"]
    clearances = {}
    for a in (0, 1, 2, 3, 4):
        t = joint_rollout(scene, {"cav0": a})
        check = shield.check(scene, t.states[None], t.crashed[None])[0]
        if not check.cav_conflicts()[0]:
            clearances[a] = check.min_distance(0)
    if clearances:
        assert result.actions["cav0"] == max(clearances, key=clearances.get)
        assert result.certified
    else:
        assert not result.certified


def test_fcl_config_errors_name_the_key():
    for config, key in (({"continuous": "yes"}, "continuous"), ({"horizon": 0}, "horizon"),
                        ({"safety_distance": -1}, "safety_distance"), ({"contiguous": True}, "contiguous")):
        with pytest.raises(ValueError, match=f"^{key}:"):
            make_shield("fcl", **config)


def test_fcl_shield_with_a_safety_distance_certifies_true_2d_clearance():
    """With a safety distance the certificate is about the true distance: every certified CAV's smallest
    polygon distance over the horizon is above it, and the result passes verify."""
    scene = Scene.from_dict(EXAMPLE)
    certified = 0
    for sd in (0.5, 2.0, 5.0):
        result = make_shield("fcl", safety_distance=sd).correct(scene)
        assert verify(scene, result) == []
        boxes = np.concatenate([result.trajectories.states[:, :, :3],
                                np.broadcast_to([5.0, 2.0], result.trajectories.states.shape[:2] + (2,))], -1)
        cert = result.certificates["cav0"]
        d = polygon_distance(boxes[0], boxes[1]).min()
        assert cert.min_margin <= d - sd + 1e-9  # the minimum is over every other box, hv0's among them
        if cert.certified:
            certified += 1
            assert d > sd
    assert certified >= 1


# ------------------------------------------------------------------ verify


def _doctored(result, scene):
    """The result with cav0's trajectory moved onto another vehicle's (from sample 1 on), certificate kept."""
    i, j = scene.index_of("cav0"), 1 - scene.index_of("cav0")
    states = result.trajectories.states.copy()
    states[i, 1:] = states[j, 1:]
    t = result.trajectories
    traj = Trajectories(t.ids, states, np.zeros_like(t.crashed), t.lane, t.target_lane, t.dt, t.model)
    certs = {cid: replace(c, certified=True, min_margin=1.0, first_conflict=None, reason=None)
             for cid, c in result.certificates.items()}
    return replace(result, trajectories=traj, certificates=certs)


@pytest.mark.parametrize("shield", ["fcl", "sem"])
def test_verify_finds_the_violation_in_a_doctored_result(shield):
    scene = Scene.from_dict(EXAMPLE)
    good = make_shield(shield).correct(scene)
    assert verify(scene, good) == []
    bad = _doctored(good, scene)
    for candidate in (bad, json.loads(json.dumps(bad.to_dict()))):
        found = verify(scene, candidate, rerun=False)  # the geometry alone catches it
        assert any(v.agent == "cav0" and v.sample == 1 and v.other == "hv0" for v in found), found
        assert all(isinstance(v, Violation) for v in found)
        assert any("re-run" in v.what for v in verify(scene, candidate))
    kernel = "SAT" if shield == "fcl" else "FCL"
    assert any(kernel in v.what for v in verify(scene, bad, rerun=False))


def test_verify_checks_sample_zero_the_road_obstacles_and_the_scene_flag():
    scene = Scene.from_dict(EXAMPLE)
    d = make_shield("fcl").correct(scene).to_dict()
    moved = copy.deepcopy(d)
    moved["trajectories"]["hv0"][0][0] += 1.0
    assert any(v.sample == 0 and v.agent == "hv0" and "scene" in v.what for v in verify(scene, moved, rerun=False))
    hidden = copy.deepcopy(d)
    hidden["obstacles"] = []  # the road's obstacles count, whatever the result lists
    hidden["trajectories"]["cav0"] = [[420.0, 4.0, 0.0, 0.0]] * len(d["trajectories"]["cav0"])
    hidden["trajectories"]["cav0"][0] = d["trajectories"]["cav0"][0]
    assert any(v.other == "obstacle0" for v in verify(scene, hidden, rerun=False))
    flag = copy.deepcopy(d)
    flag["agents"]["cav0"]["certified"] = False
    flag["certified"] = True
    assert any(v.agent is None and "conjunction" in v.what for v in verify(scene, flag, rerun=False))


def test_verify_names_the_field_of_an_unreadable_result():
    scene = Scene.from_dict(EXAMPLE)
    d = make_shield("fcl").correct(scene).to_dict()
    for change, field in ((lambda r: r.pop("trajectories"), "result.trajectories"),
                          (lambda r: r["trajectories"].pop("hv0"), "result.trajectories.hv0"),
                          (lambda r: r.update(schema="x"), "result.schema"),
                          (lambda r: r.update(dt=-1), "result.dt"),
                          (lambda r: r["agents"]["cav0"].update(certified="yes"), "result.agents.cav0.certified")):
        r = copy.deepcopy(d)
        change(r)
        with pytest.raises(ValueError, match=f"^{field}"):
            verify(scene, r)
    with pytest.raises(ValueError, match="^kernel:"):
        verify(scene, d, kernel="ouija")


def test_cli_verify_exit_codes(tmp_path):
    scene = Scene.from_dict(EXAMPLE)
    scene_file = tmp_path / "scene.json"
    scene.to_json(scene_file)
    good = make_shield("fcl").correct(scene)
    files = {"good": good.to_dict(), "bad": _doctored(good, scene).to_dict(), "broken": {"schema": "nope"}}
    for name, d in files.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(d))

    def run(name):
        return subprocess.run([sys.executable, "-m", "shieldpis.cli", "verify", str(scene_file),
                               str(tmp_path / f"{name}.json")], capture_output=True, text=True)

    ok, bad, broken = run("good"), run("bad"), run("broken")
    assert ok.returncode == 0 and json.loads(ok.stdout)["ok"] is True
    assert bad.returncode == 1 and json.loads(bad.stdout)["violations"]
    assert broken.returncode == 2 and broken.stderr.count("\n") == 1 and "result.schema" in broken.stderr
    assert "Traceback" not in broken.stderr


def test_closed_loop_no_certified_cav_crashes_with_the_fcl_shield():
    """In the reference env, wrapped with the fcl shield: a CAV certified at a decision never crashes in the
    step that follows (the HVs move exactly as the idm-mobil prediction)."""
    import gymnasium as gym

    import shieldpis
    from shieldpis.wrappers import ShieldWrapper

    env = ShieldWrapper(gym.make(shieldpis.ENV_ID, config={"mode": "hard"}), "fcl")
    rng = np.random.default_rng(1)
    steps = certified_crashes = 0
    for seed in range(2):
        _, info = env.reset(seed=seed)
        for _ in range(100):
            action = tuple(int(rng.choice(np.flatnonzero(m))) for m in info["action_mask"])
            _, _, terminated, truncated, info = env.step(action)
            steps += 1
            certified_crashes += sum(ok and crash for ok, crash in zip(info["shield"]["certified"],
                                                                        info["agents_crashed"]))
            if terminated or truncated:
                break
    assert steps > 100 and certified_crashes == 0


def _replacements_checked(shield, scene, proposal) -> int:
    """Re-state the replacement rule on every replacement of one decision's priority pass (see the test
    below; fallbacks and the repair pass aside); returns how many replacements were checked."""
    from shieldpis.intent import available_actions
    from shieldpis.shields.sem import CANDIDATE_ORDER

    result = shield.correct(scene, proposal)
    order = [scene.cav_ids.index(cid) for cid in result.extra["priority_order"]]
    before = np.array([result.proposed[cid] for cid in scene.cav_ids])
    available = available_actions(scene)
    replaced = 0
    for step, c in enumerate(order):
        after = np.array(result.extra["trace"][step])
        cid = scene.cav_ids[c]
        if after[c] != before[c] and result.certificates[cid].fallback is None and cid not in result.extra["repaired"]:
            states, crashed, _ = shield._rollouts(scene, before[None])
            conflict_before = shield._conflicts(scene, states, crashed)[0][0]
            keep = [h for h in order[:step] if not conflict_before[h]]
            cands = np.array([a for a in CANDIDATE_ORDER if available[c, a]])
            sets = np.repeat(before[None], len(cands), axis=0)
            sets[:, c] = cands
            states, crashed, _ = shield._rollouts(scene, sets)
            conflict, checks = shield._conflicts(scene, states, crashed)
            ok = ~conflict[:, c] & ~conflict[:, keep].any(axis=1)
            clearance = np.array([ch.min_distance(c) for ch in checks])
            best = np.flatnonzero(ok)[np.argmax(clearance[ok])]
            assert after[c] == cands[best], f"{cid}: took {after[c]}, the rule gives {cands[best]}"
            replaced += 1
        before = after
    return replaced


def test_every_replacement_has_the_largest_clearance_among_acceptable_candidates():
    """On seeded hard-mode decisions with random proposals, every replacement (fallbacks aside): given the
    actions before it, the chosen action leaves the CAV and every higher-priority conflict-free CAV
    conflict-free, and no such candidate has a larger smallest FCL distance over the horizon (ties: the
    first in [IDLE, LEFT, RIGHT, FASTER, SLOWER])."""
    from shieldpis.bench import _decision_scenes

    shield = make_shield("fcl")
    checked = sum(_replacements_checked(shield, scene, proposal) for _, scene, proposal, _ in _decision_scenes(30, 0))
    assert checked >= 3


def _pass_through_scene():
    """Two CAVs and two HVs with hand-made trajectories (4 samples): hv0 passes through cav0 between samples
    1 and 2 (both samples 3 m clear); hv1 passes cav1 side by side 0.6 m apart between samples 1 and 2
    (samples 3 m clear longitudinally)."""
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"] = [{"id": vid, "kind": kind, "x": 50.0 + 100 * k, "y": 0.0, "heading": 0.0, "speed": 20.0,
                      "lane": ["a", "b", 0]} for k, (vid, kind) in enumerate(
                          [("cav0", "cav"), ("cav1", "cav"), ("hv0", "hv"), ("hv1", "hv")])]
    d["actions"] = {}
    scene = Scene.from_dict(d)
    states = np.zeros((1, 4, 4, 4))
    k = np.arange(4)
    states[0, 0, :, 0] = 50.0 + 10 * k  # cav0
    states[0, 2, :, 0] = states[0, 0, :, 0] + np.array([24.0, 8.0, -8.0, -24.0])  # hv0 through cav0
    states[0, 1, :, 0] = 150.0 + 10 * k  # cav1
    states[0, 3, :, 0] = states[0, 1, :, 0] + np.array([24.0, 8.0, -8.0, -24.0])  # hv1 beside cav1
    states[0, 3, :, 1] = 2.6
    return scene, states, np.zeros((1, 4, 4), dtype=bool)


@pytest.mark.parametrize("safety_distance", [0.0, 1.0])
def test_the_continuous_check_finds_a_pass_through_in_a_later_interval(safety_distance):
    """FCLShield.check on given trajectories: the pass-through is a conflict of interval 1 only, of cav0
    only; with a safety distance of 1 m the side-by-side pass at 0.6 m is one of cav1 too. The certificates
    name the interval and the other vehicle."""
    scene, states, crashed = _pass_through_scene()
    shield = make_shield("fcl", safety_distance=safety_distance)
    check = shield.check(scene, states, crashed)[0]
    assert not check.sample_conflict.any()
    cav1_too = safety_distance > 0.6
    expected = np.zeros((2, 6, 3), dtype=bool)
    expected[0, 2, 1] = True
    expected[1, 3, 1] = cav1_too
    np.testing.assert_array_equal(check.interval_conflict[:, :4], expected[:, :4])
    assert not check.interval_conflict[:, 4:].any()  # the obstacles
    np.testing.assert_array_equal(check.cav_conflicts(), [True, cav1_too])
    certs = shield.certificates(scene, check, {})
    assert certs["cav0"].first_conflict == (1, "hv0") and "between samples 1 and 2" in certs["cav0"].reason
    assert certs["cav1"].certified is not cav1_too
    if cav1_too:
        assert certs["cav1"].first_conflict == (1, "hv1")
    off = make_shield("fcl", continuous=False, safety_distance=safety_distance).check(scene, states, crashed)[0]
    assert off.interval_conflict is None and not off.cav_conflicts().any()


def test_fcl_result_fields():
    result = make_shield("fcl").correct(Scene.from_dict(EXAMPLE))
    d = result.to_dict()
    assert d["continuous"] is True and result.trajectories.model == "idm-mobil"
    assert make_shield("fcl", continuous=False).correct(Scene.from_dict(EXAMPLE)).to_dict()["continuous"] is False
    assert make_shield("fcl").seed == 0 and result.timing_ms > 0
