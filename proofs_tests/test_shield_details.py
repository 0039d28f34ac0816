"""Details of the shields, the IGM and the geometry that the properties alone leave loose: the SEM's repair
pass on a scene that needs it, config boundaries, the result format, the continuous-time bound's exact value,
the broadphase's query filter. Each test pins one rule a mutation of the code would break."""

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from proofs_tests.conftest import at_least
from shieldpis import Scene, make_shield
from shieldpis.geometry import fcl as gfcl
from shieldpis.intent import available_actions, intents
from shieldpis.predict import joint_rollout
from shieldpis.shields.base import Certificate, certify_trajectories
from shieldpis.testing import dense_scenes, proposals, scenes

from .handmade import _cav, _hv, _scene
from .test_scene import EXAMPLE

DATA = Path(__file__).parent / "data"


def test_the_repair_pass_certifies_a_cav_judged_against_stale_proposals():
    """In this scene cav3 was decided against lower-priority proposals that were corrected after it: the
    priority pass leaves it in conflict, the repair pass finds it an action on the final roll-out that
    certifies it and keeps everyone else's certificate."""
    scene = Scene.from_json(DATA / "repair_scene.json")
    shield = make_shield("sem")
    result = shield.correct(scene, scene.actions)
    assert result.extra["repaired"] == ["cav3"]
    assert result.certificates["cav3"].certified and result.certificates["cav3"].fallback is None
    after_pass = np.array(result.extra["trace"][-1])
    final = np.array([result.actions[cid] for cid in scene.cav_ids])
    assert (after_pass != final).tolist() == [cid == "cav3" for cid in scene.cav_ids]
    # without the repair, cav3 is uncertified on the final roll-out of the priority pass
    before = certify_trajectories(scene, joint_rollout(scene, after_pass), 0.0)
    assert not before["cav3"].certified
    for cid, cert in before.items():  # the repair cost nobody a certificate
        assert not cert.certified or result.certificates[cid].certified
    # the same answer from the batched SEM and from the fcl shield's procedure
    from shieldpis.shields.batch import correct_batch

    batched = correct_batch(make_shield("sem"), [scene], [scene.actions])[0]
    assert batched.actions == result.actions and batched.extra["repaired"] == ["cav3"]


def test_a_repair_that_frees_a_cav_earlier_in_the_order_is_followed_by_another_pass():
    """Found by the ``thorough`` fallback-honesty property: cav0's fallback puts cav3 into conflict; in the
    first repair pass cav3 (second in priority) has no acceptable action yet, then cav2 is repaired, which
    frees FASTER for cav3. A second pass repairs cav3; the passes stop when one repairs nobody. The batched
    SEM and the fcl shield do the same."""
    from shieldpis.shields.batch import correct_batch

    scene = Scene.from_json(DATA / "second_repair_scene.json")
    result = make_shield("sem").correct(scene, scene.actions)
    assert result.extra["priority_order"] == ["cav1", "cav3", "cav2", "cav0"]
    assert result.extra["repaired"] == ["cav2", "cav3"]
    assert result.actions["cav3"] == 3 and result.certificates["cav3"].certified
    assert result.certificates["cav2"].certified
    # one pass alone would have left cav3 in conflict: its FASTER was not acceptable before cav2's repair
    one_pass = {**result.actions, "cav3": result.extra["trace"][-1][1]}
    assert not certify_trajectories(scene, joint_rollout(scene, one_pass), 0.0)["cav3"].certified
    batched = correct_batch(make_shield("sem"), [scene, scene], [scene.actions] * 2)
    for got in batched:
        assert got.actions == result.actions and got.extra["repaired"] == result.extra["repaired"]
        assert got.extra["rollouts"] == result.extra["rollouts"]
    assert make_shield("fcl").correct(scene, scene.actions).extra["repaired"] == ["cav2", "cav3"]


def _rear_ended():
    """A standing CAV with an HV 2 m behind it at 30 m/s: every action of the CAV is in conflict."""
    return _scene([_cav(100.0, 0.0, 0.0, ["a", "b", 0]), _hv("hv0", 92.0, 0.0, 30.0, ["a", "b", 0])],
                  {"cav0": 1})


def test_the_batched_repair_pass_goes_on_past_a_scene_it_cannot_repair():
    """Two scenes repairing at the same rank: the first (a CAV about to be rear-ended) has candidates and
    none acceptable, the second is the repair scene. The batched SEM still repairs the second."""
    from shieldpis.shields.batch import correct_batch

    stuck, repair = _rear_ended(), Scene.from_json(DATA / "repair_scene.json")
    alone = make_shield("sem").correct(stuck, stuck.actions)
    assert not alone.certificates["cav0"].certified and alone.extra["repaired"] == []
    n = int(available_actions(stuck)[0].sum())
    assert n >= 2 and alone.extra["rollouts"] == 1 + n + (n - 1)  # the repair pass tried the others
    for batch in ([stuck, repair], [stuck, stuck, repair], [repair, stuck]):
        got = correct_batch(make_shield("sem"), batch, [scene.actions for scene in batch])
        for scene, result in zip(batch, got):
            want = make_shield("sem").correct(scene, scene.actions)
            assert result.actions == want.actions and result.certificates == want.certificates
            assert result.extra["repaired"] == want.extra["repaired"]
            assert result.extra["rollouts"] == want.extra["rollouts"]
        assert got[batch.index(repair)].extra["repaired"] == ["cav3"]


def test_a_candidate_that_puts_a_decided_conflict_free_cav_into_conflict_is_refused():
    """In this scene cav1, last in priority, can clear its own conflict only by LANE_LEFT, and that would put
    cav2, decided before it and conflict-free, into conflict: the SEM refuses it and cav1 takes its
    fallback, and cav2 keeps its certificate. The batched SEM decides the same."""
    from shieldpis.shields.batch import correct_batch

    scene = Scene.from_json(DATA / "keep_rule_scene.json")
    result = make_shield("sem").correct(scene, scene.actions)
    assert result.extra["priority_order"] == ["cav2", "cav3", "cav0", "cav1"]
    ids = list(scene.cav_ids)
    before = dict(zip(ids, result.extra["trace"][2]))  # the actions when cav1's turn came
    left = certify_trajectories(scene, joint_rollout(scene, {**before, "cav1": 0}), 0.0)
    kept = certify_trajectories(scene, joint_rollout(scene, before), 0.0)
    assert left["cav1"].certified and not left["cav2"].certified  # the refused candidate
    assert kept["cav2"].certified and not kept["cav1"].certified
    assert result.actions["cav1"] != 0 and result.certificates["cav1"].fallback == "brake: IDLE"
    assert result.certificates["cav2"].certified
    batched = correct_batch(make_shield("sem"), [scene], [scene.actions])[0]
    assert batched.actions == result.actions and batched.certificates == result.certificates
    assert batched.extra["trace"] == result.extra["trace"]


def test_sem_config_boundaries():
    make_shield("sem", frames_per_decision=1)
    make_shield("sem", dt=1.0)
    make_shield("sem", frames_per_decision=100)
    for key, value in (("dt", 1.5), ("dt", 0.0), ("dt", "0.1"), ("dt", True), ("dt", float("nan")),
                       ("frames_per_decision", 0), ("frames_per_decision", 101), ("frames_per_decision", 2.0),
                       ("fallback", "pray"), ("noise_std", -1.0), ("headway_time", 0.0), ("seed", 1.5),
                       ("alpha", (1.0, 1.0)), ("alpha", (1.0, -1.0, 0.5))):
        with pytest.raises(ValueError, match=f"^{key}:"):
            make_shield("sem", **{key: value})


def test_none_shield_config_and_result():
    with pytest.raises(ValueError, match="^rollout: must be true or false"):
        make_shield("none", rollout="yes")
    result = make_shield("none").correct(Scene.from_dict(EXAMPLE))
    assert result.safety_distance == 0.0 and result.intervened == []
    assert not result.certified and result.certificates["cav0"].reason


def test_result_format_names_every_field():
    scene = Scene.from_dict(EXAMPLE)
    result = make_shield("sem").correct(scene, {"cav0": 4})
    d = result.to_dict()
    assert d["proposed"] == {"cav0": 4} and d["actions"] == result.actions
    assert d["intervened"] == result.intervened
    for key in ("schema", "shield", "certified", "dt", "horizon", "prediction_model", "intent_model",
                "safety_distance", "trajectories", "obstacles", "agents", "timing_ms"):
        assert key in d
    assert Certificate(False, math.inf).to_dict()["min_margin"] is None
    assert Certificate(True, 2.5).to_dict()["min_margin"] == 2.5
    json.dumps(d, allow_nan=False)  # valid JSON: no NaN or infinity anywhere


def test_intent_candidates_are_checked_and_padded():
    scene = Scene.from_dict(EXAMPLE)
    out = intents(scene, {"cav0": [1, 4]})
    assert out.candidates.tolist() == [[1, 4]]
    assert out.target_lane.shape == out.states.shape[:3] and (out.target_lane >= 0).all()
    np.testing.assert_array_equal(out.of("cav0", 4), joint_rollout(scene, {"cav0": 4}).states[0])
    for bad in (5, -1, True, 1.0):
        with pytest.raises(ValueError, match="^candidates.cav0:"):
            intents(scene, {"cav0": [bad]})


def test_intents_of_ragged_candidate_sets_equal_the_joint_rollouts():
    """Candidate sets of different sizes go through the padded path; each intent is still the CAV's own
    roll-out (here the only vehicle besides a far HV), the padding NaN."""
    d = copy.deepcopy(EXAMPLE)
    twin = {**copy.deepcopy(d["vehicles"][0]), "id": "cav1", "x": d["vehicles"][0]["x"] - 60.0}
    d["vehicles"].append(twin)
    d["vehicles"][1]["x"] += 200.0  # the HV far ahead: no interaction within the horizon
    scene = Scene.from_dict({**d, "actions": {}})
    out = intents(scene, {"cav0": [0, 3, 4], "cav1": [1]})
    assert out.candidates.tolist() == [[0, 3, 4], [1, -1, -1]]
    assert np.isnan(out.states[1, 1:]).all()
    assert (out.target_lane[1, 1:] == -1).all() and np.isnan(out.target_speed[1, 1:]).all()
    for c, cid in enumerate(scene.cav_ids):
        for k, code in enumerate(out.candidates[c]):
            if code >= 0:
                alone = {cid: int(code), **{o: 1 for o in scene.cav_ids if o != cid}}
                own = joint_rollout(scene, alone).states[scene.cav_indices[c]]
                np.testing.assert_array_equal(out.states[c, k], own)


def test_motion_bound_is_the_relative_motion_plus_the_rotations():
    """Two boxes translating together, without turning: the bound is 0 (they keep their distance); one box
    moving 2 m towards the other: 1 m (half the relative displacement); a turn adds 2 r sin(|dh| / 4)."""
    a0 = np.array([[0.0, 0.0, 0.0, 5.0, 2.0]])
    b0 = np.array([[10.0, 0.0, 0.0, 5.0, 2.0]])
    shift = np.array([[3.0, 1.0, 0.0, 0.0, 0.0]])
    assert gfcl.motion_bound(a0, a0 + shift, b0, b0 + shift)[0] == pytest.approx(0.0, abs=1e-12)
    assert gfcl.motion_bound(a0, a0 + [[2.0, 0, 0, 0, 0]], b0, b0)[0] == pytest.approx(1.0)
    turn = np.array([[0.0, 0.0, 0.4, 0.0, 0.0]])
    r = math.hypot(2.5, 1.0)
    assert gfcl.motion_bound(a0, a0 + turn, b0, b0)[0] == pytest.approx(2 * r * math.sin(0.1))


def test_broadphase_answers_only_the_queried_boxes():
    boxes = np.array([[0.0, 0.0, 0.0, 5.0, 2.0], [4.0, 0.0, 0.0, 5.0, 2.0], [50.0, 0.0, 0.0, 5.0, 2.0],
                      [53.0, 0.0, 0.0, 5.0, 2.0]])
    every = {(i, j) for i, j, _ in gfcl.near_pairs(boxes, within=1.0)}
    assert every == {(0, 1), (2, 3)}
    only = {(i, j) for i, j, _ in gfcl.near_pairs(boxes, within=1.0, queries=[2])}
    assert only == {(2, 3)}


def test_min_distance_reports_the_pair_that_attains_it():
    a = np.array([[0.0, 0.0, 0.0, 5.0, 2.0], [0.0, 0.0, 0.0, 5.0, 2.0]])
    b = np.array([[20.0, 0.0, 0.0, 5.0, 2.0], [8.0, 0.0, 0.0, 5.0, 2.0]])
    best, k = gfcl.min_distance(a, b)
    assert best == pytest.approx(3.0) and k == 1


@pytest.mark.parametrize("name", ["fcl", "sem"])
def test_a_crashed_cav_does_not_cost_another_cav_its_certificate(name):
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"][0]["crashed"] = True
    far = {**copy.deepcopy(EXAMPLE["vehicles"][0]), "id": "cav1", "x": 60.0, "y": 0.0, "lane": ["a", "b", 0],
           "target_lane": ["a", "b", 0], "crashed": False}
    d["vehicles"].append(far)
    scene = Scene.from_dict({**d, "actions": {}})
    result = make_shield(name).correct(scene)
    assert not result.certificates["cav0"].certified
    assert result.certificates["cav1"].certified


@pytest.mark.parametrize("name", ["fcl", "sem"])
def test_the_first_conflict_is_the_first_sample_in_conflict(name):
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"][1].update(x=d["vehicles"][0]["x"] + 2.0, y=d["vehicles"][0]["y"], lane=d["vehicles"][0]["lane"],
                            target_lane=d["vehicles"][0]["lane"])  # the HV overlapping cav0 now
    result = make_shield(name).correct(Scene.from_dict(d))
    cert = result.certificates["cav0"]
    assert not cert.certified and cert.first_conflict == (0, "hv0")


def test_qp_reports_its_passes_and_keeps_the_env_timing():
    scene = Scene.from_dict(EXAMPLE)
    result = make_shield("qp").correct(scene, {"cav0": 3})
    assert "passes" in result.extra and "rollouts" in result.extra
    shield = make_shield("qp", frames_per_decision=2, dt=0.1)
    out = shield.correct(scene, {"cav0": 1})
    assert out.trajectories.n_samples == 8 * 2 + 1 and out.trajectories.dt == 0.1


def test_fcl_distance_of_two_boxes():
    assert gfcl.distance(np.array([0.0, 0.0, 0.0, 5.0, 2.0]), np.array([8.0, 0.0, 0.0, 5.0, 2.0])) == pytest.approx(3.0)
    assert gfcl.distance(np.array([0.0, 0.0, 0.0, 5.0, 2.0]), np.array([0.0, 5.0, np.pi / 2, 5.0, 2.0])) == (
        pytest.approx(1.5))


def test_interval_clearance_halves_until_the_pass_is_proved_clear():
    """A box sweeping 8 m past another at 1.5 m: the whole interval's bound (4 m of motion) cannot prove it,
    halving can; the same sweep at 0.5 m overlap is a real conflict with a witness."""
    a0 = np.array([[-4.0, 0.0, 0.0, 5.0, 2.0]])
    a1 = np.array([[4.0, 0.0, 0.0, 5.0, 2.0]])
    b = np.array([[0.0, 3.5, 0.0, 5.0, 2.0]])  # 1.5 m beside the path
    proved, witness = gfcl.interval_clearance(a0, a1, b, b)
    assert proved.all() and not witness.any()
    close = np.array([[0.0, 1.5, 0.0, 5.0, 2.0]])  # overlapping the path by 0.5 m
    proved, witness = gfcl.interval_clearance(a0, a1, close, close)
    assert not proved.any() and witness.all()


def test_a_crashed_cav_does_not_change_another_cavs_safe_action():
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"][0]["crashed"] = True
    far = {**copy.deepcopy(EXAMPLE["vehicles"][0]), "id": "cav1", "x": 60.0, "y": 0.0, "lane": ["a", "b", 0],
           "target_lane": ["a", "b", 0], "crashed": False}
    d["vehicles"].append(far)
    scene = Scene.from_dict({**d, "actions": {"cav0": 1, "cav1": 1}})
    for name in ("fcl", "sem"):
        result = make_shield(name).correct(scene, scene.actions)
        assert result.actions["cav1"] == 1 and "cav1" not in result.intervened, name


def test_intents_on_a_rotated_road_follow_the_lane():
    """On straight lanes that are not along x the IGM's lane coordinates use both normal components: a lone
    CAV's intent equals its joint roll-out (the simulator's models), lane changes included."""
    from highway_env.road.lane import StraightLane

    from shieldpis.road import Road

    angle = 0.7
    u, n = np.array([np.cos(angle), np.sin(angle)]), np.array([-np.sin(angle), np.cos(angle)])
    lanes = [StraightLane(k * 4.0 * n, k * 4.0 * n + 400.0 * u, width=4.0) for k in range(2)]
    from highway_env.road.road import Road as HERoad
    from highway_env.road.road import RoadNetwork

    net = RoadNetwork()
    for lane in lanes:
        net.add_lane("a", "b", lane)
    road = Road.from_highway_env(HERoad(network=net))
    x, y = (float(c) for c in road.position(0, 100.0, 0.3))
    d = {"schema": "shieldpis.scene/1", "road": road.to_dict(), "actions": {},
         "vehicles": [{"id": "cav0", "kind": "cav", "x": x, "y": y, "heading": angle + 0.02, "speed": 22.0,
                       "lane": ["a", "b", 0]}]}
    scene = Scene.from_dict(d)
    out = intents(scene)
    for k, code in enumerate(out.candidates[0]):
        np.testing.assert_allclose(out.states[0, k], joint_rollout(scene, {"cav0": int(code)}).states[0],
                                   rtol=0, atol=1e-9)


@settings(max_examples=at_least(25), deadline=None)
@given(st.lists(st.one_of(dense_scenes(max_cavs=3, max_hvs=4), scenes(min_cavs=1, max_cavs=3, max_hvs=3)),
                min_size=1, max_size=4), st.data())
def test_the_batched_sem_equals_the_sem_on_dense_and_random_scenes(batch, data):
    """The batched SEM (one call for many scenes, pruning far pairs by a proved bound) gives every scene the
    per-scene SEM's actions and certificates, also on near-touching queues and mid lane changes."""
    from shieldpis.shields.batch import correct_batch

    proposals_ = [data.draw(proposals(scene)) for scene in batch]
    batched_shield = make_shield("sem")
    batched = correct_batch(batched_shield, batch, proposals_)
    shield = make_shield("sem")
    for scene, proposal, got in zip(batch, proposals_, batched):
        want = shield.correct(scene, proposal)
        assert got.actions == want.actions
        assert got.certificates == want.certificates
        np.testing.assert_array_equal(got.trajectories.states, want.trajectories.states)
        for key in ("priority_order", "rollouts", "trace", "repaired"):  # the same procedure, step by step
            assert got.extra[key] == want.extra[key], key
        np.testing.assert_array_equal(got.trajectories.lane, want.trajectories.lane)
        assert got.trajectories.lane.dtype == np.int64
    assert batched_shield.last_repaired == shield.last_repaired


@pytest.mark.parametrize("config", [{}, {"safety_distance": 1.5}, {"safety_distance": 0.4, "fallback": "max-margin"},
                                    {"dt": 0.1, "frames_per_decision": 2}, {"intent_model": "once", "horizon": 5}])
@settings(max_examples=at_least(25), deadline=None)
@given(st.lists(st.one_of(dense_scenes(max_cavs=3, max_hvs=4), scenes(min_cavs=1, max_cavs=3, max_hvs=4)),
                min_size=1, max_size=3), st.data())
def test_the_envs_batched_sem_path_equals_the_sem_on_near_touching_queues(config, batch, data):
    """``correct_state`` (the fast env's path: no Scene objects, pairs pruned by a proved distance bound)
    decides and certifies near-touching merge-end queues and random scenes as the per-scene SEM does, step
    by step (priority order, trace, repairs, fallbacks, roll-out count), also with a safety distance, where
    the pruning bound's sqrt(2) matters."""
    from shieldpis.models import Simulator
    from shieldpis.models.state import TrafficState
    from shieldpis.shields.batch import correct_state

    ordered = []
    for scene in batch:  # correct_state expects the CAVs first, in id order
        d = scene.to_dict()
        d["vehicles"] = sorted(d["vehicles"], key=lambda v: (v["kind"] != "cav", v["id"]))
        ordered.append(Scene.from_dict(d))
    n_cavs = np.array([sc.n_cavs for sc in ordered])
    codes = np.full((len(ordered), int(n_cavs.max())), 1, dtype=np.int64)
    for k, sc in enumerate(ordered):
        codes[k, : sc.n_cavs] = [data.draw(st.integers(0, 4)) for _ in range(sc.n_cavs)]
    road = ordered[0].road
    out = correct_state(make_shield("sem", **config), road, TrafficState.from_scenes(ordered), n_cavs, codes,
                        Simulator(road, ordered[0].cav_target_speeds))
    shield = make_shield("sem", **config)
    for k, sc in enumerate(ordered):
        n = sc.n_cavs
        want = shield.correct(sc, {f"cav{i}": int(codes[k, i]) for i in range(n)})
        assert [want.actions[f"cav{i}"] for i in range(n)] == out.actions[k, :n].tolist()
        assert [want.certificates[f"cav{i}"].certified for i in range(n)] == out.certified[k, :n].tolist()
        assert not out.certified[k, n:].any()  # padded slots are never certified
        assert [f"cav{i}" for i in out.order[k]] == want.extra["priority_order"]
        assert [t[:n].tolist() for t in out.trace[k]] == want.extra["trace"]
        assert [f"cav{i}" for i in out.repaired[k]] == want.extra["repaired"]
        assert int(out.rollouts[k]) == want.extra["rollouts"]
        assert {f"cav{i}": text for i, text in out.fallbacks[k].items()} == {
            cid: c.fallback for cid, c in want.certificates.items() if c.fallback is not None}
        np.testing.assert_array_equal(out.states[k, : sc.n_vehicles], want.trajectories.states)


@st.composite
def _box_rollouts(draw):
    """K roll-outs of V boxes crowded in a 30 m square near the merge-lane end (so that every pruning bound
    is met from both sides: overlapping, touching, diagonal neighbours, far pairs), random headings."""
    k, v, t1 = draw(st.integers(1, 3)), draw(st.integers(2, 6)), draw(st.integers(1, 4))
    f = st.floats
    xy = np.array(draw(st.lists(f(395.0, 425.0), min_size=k * v * t1 * 2, max_size=k * v * t1 * 2)))
    heading = np.array(draw(st.lists(st.one_of(st.sampled_from([0.0, np.pi / 4, np.pi / 2]), f(-np.pi, np.pi)),
                                     min_size=k * v * t1, max_size=k * v * t1)))
    states = np.zeros((k, v, t1, 4))
    states[..., 0], states[..., 1] = xy[: k * v * t1].reshape(k, v, t1), xy[k * v * t1:].reshape(k, v, t1) - 410.0
    states[..., 2] = heading.reshape(k, v, t1)
    c = draw(st.integers(1, v))
    n_cavs = np.array([draw(st.integers(0, c)) for _ in range(k)])
    length = np.array(draw(st.lists(f(2.0, 12.0), min_size=k * v, max_size=k * v))).reshape(k, v)
    width = np.array(draw(st.lists(f(1.0, 3.0), min_size=k * v, max_size=k * v))).reshape(k, v)
    active = np.array(draw(st.lists(st.booleans(), min_size=k * v, max_size=k * v))).reshape(k, v)
    base = draw(st.sampled_from([0.0, 0.5, 2.0, 7.0]))
    n_cavs[0] = max(n_cavs[0], 1)
    for e in range(k):  # some vehicles diagonal neighbours of vehicle 0, both gaps near the threshold
        active[e, 0] = True
        for j in range(1, v):
            if j == 1 or draw(st.booleans()):  # vehicle 1 always
                gx, gy = (base * draw(f(0.5, 1.1)) - draw(f(0.0, 0.1)) for _ in range(2))
                sx, sy = draw(st.sampled_from([-1.0, 1.0])), draw(st.sampled_from([-1.0, 1.0]))
                states[e, j, :, 0] = states[e, 0, :, 0] + sx * ((length[e, 0] + length[e, j]) / 2 + gx)
                states[e, j, :, 1] = states[e, 0, :, 1] + sy * ((width[e, 0] + width[e, j]) / 2 + gy)
                states[e, j, :, 2] = states[e, 0, :, 2] = 0.0
    threshold = base + 1e-9
    return states, n_cavs, c, length, width, active, threshold


@settings(max_examples=at_least(60), deadline=None)
@given(_box_rollouts())
def test_far_pair_pruning_keeps_every_separation_within_the_threshold(case):
    """``_separation`` with a threshold (the env path) against the full array: every separation within the
    threshold is computed, equal to the full one, and every pair left +inf is beyond it (padded slots,
    inactive vehicles and a CAV against itself are +inf in both)."""
    from types import SimpleNamespace

    from shieldpis.road import paper_merge
    from shieldpis.shields.batch import _separation

    states, n_cavs, c, length, width, active, threshold = case
    k = states.shape[0]
    road = paper_merge()
    state = SimpleNamespace(length=length, width=width, active=active)
    valid = np.arange(c)[None, :] < n_cavs[:, None]
    cav_cols = np.broadcast_to(np.arange(c), (k, c))
    rows = np.arange(k)
    full = _separation(road, state, rows, cav_cols, valid, states)
    pruned = _separation(road, state, rows, cav_cols, valid, states, threshold)
    assert pruned.shape == full.shape
    within = full <= threshold
    np.testing.assert_array_equal(pruned[within], full[within])
    assert np.all(pruned[~within] > threshold)
    computed = np.isfinite(pruned)
    np.testing.assert_array_equal(pruned[computed], full[computed])  # what it computes is exact


@settings(max_examples=at_least(150), deadline=None)
@given(_box_rollouts(), st.floats(0.0, 1.0), st.integers(-3, 3))
def test_the_sems_two_tests_without_the_separation_array_are_those_of_the_full_array(case, pick, ulps):
    """The env path's per-slot tests (``_near_flags`` of the pruned separations, and the compiled
    ``near_flags`` that the env uses) equal the tests on the full separation array: some separation within
    ``d + TOUCH_TOL`` (conflict), some with ``sep - d <= TOUCH_TOL`` (no certificate). The safety distance is
    put within a few ulps of ``s - TOUCH_TOL`` for one of the separations s, so that both tests sit on their
    boundaries (where the two round differently)."""
    from types import SimpleNamespace

    from shieldpis.models import _ckernel
    from shieldpis.road import paper_merge
    from shieldpis.shields.batch import PRUNE_MARGIN, TOUCH_TOL, _near_flags, _near_separations, _separation

    states, n_cavs, c, length, width, active, threshold = case
    k = states.shape[0]
    road = paper_merge()
    state = SimpleNamespace(length=length, width=width, active=active)
    valid = np.arange(c)[None, :] < n_cavs[:, None]
    cav_cols = np.ascontiguousarray(np.broadcast_to(np.arange(c), (k, c)))
    rows = np.arange(k)
    full = _separation(road, state, rows, cav_cols, valid, states)
    finite = np.sort(full[np.isfinite(full) & (full < threshold + 1.0)])  # overlaps too: the tests take any d
    d = max(threshold - 1e-9, 0.0)
    if finite.size:
        d = finite[int(pick * (finite.size - 1))] - TOUCH_TOL
        d = float(np.nextafter(d, np.inf if ulps > 0 else -np.inf) if ulps else d)
        for _ in range(abs(ulps) - 1):
            d = float(np.nextafter(d, np.inf if ulps > 0 else -np.inf))
    shield = SimpleNamespace(safety_distance=d)
    want = ((full <= d + TOUCH_TOL).any(axis=(2, 3)), ((full - d) <= TOUCH_TOL).any(axis=(2, 3)))
    near = _near_separations(road, state, rows, cav_cols, valid, states, d + TOUCH_TOL)
    for got in (_near_flags(shield, (k, c), near),) + ((_ckernel.near_flags(
            states, length, width, active, cav_cols, valid, road.obstacle_boxes, d + TOUCH_TOL + PRUNE_MARGIN,
            d + TOUCH_TOL, d, TOUCH_TOL),) if _ckernel.available() else ()):
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])


@pytest.mark.parametrize("threshold", [0.5, 2.0, 7.0])
@pytest.mark.parametrize("moving", [False, True])
def test_far_pair_pruning_keeps_diagonal_neighbours_within_the_threshold(threshold, moving):
    """Two 5 x 2 m boxes diagonal neighbours with both gaps 0.9 of the threshold: the SAT separation (the
    larger projected gap) is within the threshold while the centres are farther apart than the half
    diagonals plus the threshold, which is why the pruning bound carries sqrt(2). Moving: the pair is far
    apart at the first samples, so the per-sample test and the x / y range test both decide."""
    from types import SimpleNamespace

    from shieldpis.road import paper_merge
    from shieldpis.shields.batch import _separation

    t1 = 3 if moving else 1
    g = 0.9 * threshold
    states = np.zeros((1, 3, t1, 4))
    states[0, 0, :, :2] = (100.0, 0.0)
    states[0, 1, :, 0] = 100.0 + 5.0 + g + (np.array([60.0, 30.0, 0.0]) if moving else 0.0)
    states[0, 1, :, 1] = -(2.0 + g)
    states[0, 2, :, :2] = (100.0 - 5.0 - g, 2.0 + g)  # the other diagonal
    state = SimpleNamespace(length=np.full((1, 3), 5.0), width=np.full((1, 3), 2.0), active=np.ones((1, 3), bool))
    args = (paper_merge(), state, np.arange(1), np.zeros((1, 1), np.int64), np.ones((1, 1), bool), states)
    full, pruned = _separation(*args), _separation(*args, threshold + 1e-9)
    np.testing.assert_allclose(full[0, 0, 1:3, -1], g, rtol=0, atol=1e-9)
    assert np.hypot(5.0 + g, 2.0 + g) > np.hypot(5.0, 2.0) + threshold  # beyond the bound without sqrt(2)
    np.testing.assert_array_equal(pruned[0, 0, 1:3, -1], full[0, 0, 1:3, -1])
    assert np.all(np.isinf(pruned[0, 0, 0])) and np.all(np.isinf(pruned[0, 0, 3:]))  # itself; obstacles far


def test_motion_bound_of_a_box_translating_at_any_heading_is_half_its_displacement():
    """No rotation, whatever the heading: rho is half the relative displacement (the rotation terms are the
    heading *changes*)."""
    for heading in (0.0, 1.0, -2.5):
        a0 = np.array([[0.0, 0.0, heading, 5.0, 2.0]])
        a1 = np.array([[3.0, 4.0, heading, 5.0, 2.0]])
        b = np.array([[50.0, 0.0, -heading, 5.0, 2.0]])
        np.testing.assert_allclose(gfcl.motion_bound(a0, a1, b, b), [2.5], rtol=0, atol=1e-12)
    turned = np.array([[3.0, 4.0, 1.0 + np.pi / 2, 5.0, 2.0]])  # a quarter turn: 2 R sin(pi / 8) more
    np.testing.assert_allclose(gfcl.motion_bound(a0[:1] * [1, 1, 0, 1, 1] + [0, 0, 1.0, 0, 0], turned, b, b),
                               [2.5 + np.hypot(5.0, 2.0) * np.sin(np.pi / 8)], rtol=0, atol=1e-12)


def test_trajectory_collisions_of_no_boxes_are_an_empty_bool_array():
    out = gfcl.trajectories_collide(np.zeros((0, 5)), np.zeros((0, 5)))
    assert out.shape == (0,) and out.dtype == bool


def test_intents_report_the_sample_interval():
    scene = Scene.from_dict(EXAMPLE)
    out = intents(scene)
    assert out.dt == pytest.approx(1 / 15) and out.model == "repeat"


def test_a_name_registered_to_another_shield_is_refused_by_name():
    from shieldpis.shields.base import register_shield, registered_shields

    assert "sem" in registered_shields()  # the built-ins loaded: the name is taken
    with pytest.raises(ValueError, match="shield 'sem' is already registered"):
        register_shield("sem")(type("Other", (), {"correct": lambda self, scene, actions=None: None}))


def test_shield_defaults_are_the_documented_ones():
    for name in ("sem", "fcl", "qp"):
        shield = make_shield(name)
        assert shield.safety_distance == 0.0 and shield.horizon == 8 and shield.intent_model == "repeat", name
    assert make_shield("fcl").continuous is True


def test_fcl_on_a_scene_without_cavs():
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"] = [v for v in d["vehicles"] if v["kind"] != "cav"]
    d["actions"] = {}
    result = make_shield("fcl").correct(Scene.from_dict(d))
    assert result.certified and result.certificates == {} and result.actions == {}
    assert result.extra["continuous_time"] is True and result.to_dict()["continuous_time_certified"] == []


def test_set_points_step_the_speed_index():
    """FASTER / SLOWER step the index of the current speed on the grid (20, 25, 30), the others keep the
    set-point; at the ends of the grid (10, ..., 30 m/s) they stay."""
    from shieldpis.shields.sem import set_points

    for speed, up, down in ((25.0, 30.0, 20.0), (10.0, 15.0, 10.0), (30.0, 30.0, 25.0)):
        scene = _scene([_cav(100.0, 0.0, speed, ["a", "b", 0], target_speed=25.0)], {})
        got = set_points(scene, 0, np.array([3, 4, 1, 0, 2]))
        np.testing.assert_array_equal(got, [up, down, 25.0, 25.0, 25.0])


def test_the_lane_change_margin_is_the_distance_to_the_nearest_neighbour_either_side():
    """The paper's d_sm for a lane change: the smallest |s| distance to the leaders and followers of both
    lanes over the horizon, a follower behind counting by its distance (never negative)."""
    from shieldpis.shields.sem import MARGIN_CAP, safety_margins

    scene = _two_lane_scene()
    cands = np.array([0, 1])  # LANE_LEFT, IDLE
    trajs = [joint_rollout(scene, {"cav0": int(a)}) for a in cands]
    states = np.stack([t.states for t in trajs])
    targets = np.stack([t.target_lane for t in trajs])
    got = safety_margins(scene, 0, cands, states, targets)
    s = states[:, :, :, 0]  # a straight lane along x
    neighbours = [np.abs(s[0, j] - s[0, 0]).min() for j in (1, 2, 3)]  # followers on both lanes, the leader
    assert got[0] == pytest.approx(min(neighbours)) and 0 < got[0] < 14
    obstacle = scene.road.obstacle_boxes[0, 0]  # IDLE: the leader on its own lane is the merge-lane end
    assert got[1] == pytest.approx((obstacle - s[1, 0]).min()) and got[1] < MARGIN_CAP


def test_sat_overlap_is_strict_penetration():
    from shieldpis.geometry.sat import overlap

    a = np.array([0.0, 0.0, 0.0, 5.0, 2.0])
    assert not overlap(a, np.array([5.5, 0.0, 0.0, 5.0, 2.0]))  # 0.5 m apart
    assert not overlap(a, np.array([5.0, 0.0, 0.0, 5.0, 2.0]))  # touching
    assert overlap(a, np.array([4.9, 0.0, 0.0, 5.0, 2.0]))


def test_a_crashed_cav_overlapping_another_is_reported_by_the_overlap():
    """Crashed and overlapping at the same sample: the reason names the box conflict (the more specific
    fact), not the simulator's crash rule."""
    scene = _scene([_cav(100.0, 0.0, 10.0, ["a", "b", 0], crashed=True),
                    _hv("hv0", 103.0, 0.0, 10.0, ["a", "b", 0])], {})
    cert = certify_trajectories(scene, joint_rollout(scene, {"cav0": 1}), 0.0)["cav0"]
    assert not cert.certified and cert.first_conflict == (0, "hv0") and cert.reason == "box within 0.0 m of hv0"


def test_timings_are_the_elapsed_milliseconds():
    import time

    from shieldpis.shields.base import Timer

    with Timer() as t:
        time.sleep(0.02)
    assert 15.0 <= t.ms < 1000.0
    scene = Scene.from_dict(EXAMPLE)
    for name in ("none", "sem", "fcl", "qp"):
        assert make_shield(name).correct(scene).timing_ms > 0, name


def test_the_none_shield_reports_the_margins_it_does_not_certify():
    scene = Scene.from_dict(EXAMPLE)
    rolled = make_shield("none").correct(scene)
    assert all(np.isfinite(c.min_margin) and not c.certified for c in rolled.certificates.values())
    cheap = make_shield("none", rollout=False).correct(scene)
    assert all(np.isnan(c.min_margin) for c in cheap.certificates.values())
    np.testing.assert_array_equal(cheap.trajectories.lane, scene.lane[:, None])
    np.testing.assert_array_equal(cheap.trajectories.target_lane, scene.target_lane[:, None])
    assert cheap.trajectories.states.shape == (scene.n_vehicles, 1, 4)


def test_intents_arguments():
    """The CAV ids in order, a one-decision horizon, and the sample interval the roll-out uses."""
    scene = Scene.from_dict(EXAMPLE)
    one = intents(scene, horizon=1)
    assert one.cav_ids == scene.cav_ids and one.states.shape[2] == 1 * 3 + 1
    slow = intents(scene, dt=0.1)
    code = int(slow.candidates[0, 0])
    np.testing.assert_allclose(slow.states[0, 0], joint_rollout(
        scene, {scene.cav_ids[0]: code}, dt=0.1).states[scene.cav_indices[0]], rtol=0, atol=1e-9)
    assert slow.dt == 0.1
    with pytest.raises(ValueError, match="horizon"):
        intents(scene, horizon=0)


def _two_lane_scene():
    """On the merge lane with a follower; a leader and a follower on the main lane."""
    return _scene([_cav(340.0, 4.0, 25.0, ["b", "c", 1], target_speed=25.0),
                   _hv("hv0", 328.0, 4.0, 25.0, ["b", "c", 1]), _hv("hv1", 375.0, 0.0, 25.0, ["b", "c", 0]),
                   _hv("hv2", 331.0, 0.0, 24.0, ["b", "c", 0])], {})


def _batched_margins(scene, cands, states, targets, ego_index: int = 0):
    """``batch._margins`` of the scene's vehicle ``ego_index`` (a CAV) for candidate roll-outs ``states``,
    ``targets``; in numpy and, where the kernel is built, in C, which must give the same values."""
    from shieldpis.models import Simulator, _ckernel
    from shieldpis.models.neighbours import Objects
    from shieldpis.models.state import TrafficState, obstacle_lanes
    from shieldpis.shields.batch import _margins

    state = TrafficState.from_scene(scene)
    objects = Objects.gather(scene.road, state, obstacle_lanes(scene.road))
    rows = np.zeros(len(cands), dtype=np.int64)
    ego = np.full(len(cands), ego_index, dtype=np.int64)
    got = _margins(scene.road, objects, state, rows, ego, cands, states, targets)
    if _ckernel.available():
        tables = Simulator(scene.road, scene.cav_target_speeds, kernel="c")._tables
        np.testing.assert_array_equal(_margins(scene.road, objects, state, rows, ego, cands, states, targets,
                                               tables), got)
    return got


@settings(max_examples=at_least(60), deadline=None)
@given(scenes())
def test_the_batched_margins_in_c_are_numpys(scene):
    """``batch._margins`` in C (``_ckernel.margins``) against numpy's, for every CAV and every available
    candidate on the scene's joint roll-outs (lane changes, neighbours missing, obstacles as leaders), and
    against ``sem.safety_margins``."""
    from shieldpis.shields.sem import safety_margins

    mask = available_actions(scene)
    for c, i in enumerate(scene.cav_indices):
        cands = np.flatnonzero(mask[c])
        trajs = [joint_rollout(scene, {scene.ids[i]: int(a)}) for a in cands]
        states, targets = np.stack([t.states for t in trajs]), np.stack([t.target_lane for t in trajs])
        np.testing.assert_array_equal(_batched_margins(scene, cands, states, targets, int(i)),
                                      safety_margins(scene, c, cands, states, targets))


@settings(max_examples=at_least(40), deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["easy", "hard"]))
def test_the_margins_in_c_equal_numpys_with_ties_absent_vehicles_and_any_targets(seed, mode):
    """``_ckernel.margins`` (the neighbour search in C) against numpy's ``batch._margins`` bit for bit on fast-env
    batches mid-episode, made harder: vehicles on the same spot (ties in s, on the initial state and in the
    roll-outs), present vehicles made absent where they stand, any candidate and any final target lane (lane
    changes to another lane or to the same one, other actions with a new target)."""
    from shieldpis.envs.fast_merge import FastMergeEnv
    from shieldpis.models import _ckernel
    from shieldpis.models.neighbours import Objects
    from shieldpis.models.state import obstacle_lanes
    from shieldpis.shields.batch import _margins

    rng = np.random.default_rng(seed)
    env = FastMergeEnv(6, config={"mode": mode})
    env.reset(seed=seed)
    for _ in range(int(rng.integers(0, 25))):
        env.step(rng.integers(0, 5, (6, env.max_cavs)))
    tables = env.sim.exact_tables
    if tables is None:
        pytest.skip("the kernel does not round as numpy here")
    state = env.state.copy()
    e, v = state.shape
    for k in range(e):  # ties: a vehicle put on another's spot; absences: present vehicles switched off
        i, j = rng.integers(0, v, 2)
        state.x[k, j], state.y[k, j] = state.x[k, i], state.y[k, i]
        state.active[k, rng.integers(0, v)] = False
    n = 96
    rows, ego = rng.integers(0, e, n), rng.integers(0, v, n)
    cands = rng.integers(0, 5, n)
    schedule = np.full((n, 8, v), -1)
    schedule[:, :, : env.max_cavs] = rng.integers(0, 5, (n, 8, env.max_cavs))
    _, (states, _, _, targets, _) = env.sim.run(state, 24, 3, schedule, record=True, rows=rows)
    states, targets = states.copy(), targets.copy()
    redirect = rng.random(n) < 0.5
    targets[np.flatnonzero(redirect), ego[redirect], -1] = rng.integers(0, env.road.n_lanes, int(redirect.sum()))
    for q in range(n):  # ties in the roll-outs: another vehicle on the ego's spot at some samples
        j, t = rng.integers(0, v), rng.integers(0, states.shape[2], 3)
        states[q, j, t, :2] = states[q, ego[q], t, :2]
    objects = Objects.gather(env.road, state, obstacle_lanes(env.road))
    want = _margins(env.road, objects, state, rows, ego, cands, states, targets)
    got = _margins(env.road, None, state, rows, ego, cands, states, targets, tables)
    assert got.tobytes() == want.tobytes()
    # the roll-outs read from other rows of a larger array (srows), in C and in numpy
    perm = rng.permutation(n)
    spread, spread_targets = np.empty_like(states), np.empty_like(targets)
    spread[perm], spread_targets[perm] = states, targets
    for kernel_tables in (tables, None):
        again = _margins(env.road, objects, state, rows, ego, cands, spread, spread_targets, kernel_tables, perm)
        assert again.tobytes() == want.tobytes()
    assert np.isfinite(want).any() and (want < 100).any()  # some neighbours found and counted
    with pytest.raises(ValueError, match="target_lane"):
        _ckernel.margins(tables, state, rows[:1], ego[:1], cands[:1], np.array([env.road.n_lanes]), states[:1], 100.0)


def test_the_batched_margins_and_priorities_are_the_sems():
    """``batch._margins`` and ``batch._priorities`` against ``sem.safety_margins`` and
    ``SEMShield.priorities`` on a lane change with followers on both lanes (their distance counts, never a
    signed gap), value for value."""
    from shieldpis.models.state import TrafficState
    from shieldpis.shields.batch import _priorities
    from shieldpis.shields.sem import safety_margins

    scene = _two_lane_scene()
    cands = np.array([0, 1, 3, 4])
    trajs = [joint_rollout(scene, {"cav0": int(a)}) for a in cands]
    states, targets = np.stack([t.states for t in trajs]), np.stack([t.target_lane for t in trajs])
    want = safety_margins(scene, 0, cands, states, targets)
    state = TrafficState.from_scene(scene)
    got = _batched_margins(scene, cands, states, targets)
    np.testing.assert_array_equal(got, want)
    assert got[0] == pytest.approx(9.0)  # LANE_LEFT: hv2, the follower on the main lane, 9 m behind at sample 0
    valid = np.ones((1, 1), dtype=bool)
    sem_a, sem_b = make_shield("sem", seed=5), make_shield("sem", seed=5)
    np.testing.assert_array_equal(_priorities(sem_a, scene.road, state, np.zeros((1, 1), np.int64), valid)[0],
                                  sem_b.priorities(scene))


def test_the_batched_margins_find_the_second_obstacle_of_a_road_as_a_leader():
    """On a road with two obstacles, the second one ahead of the CAV on its lane: ``batch._margins`` takes
    that obstacle's position (not the first's) as the leader's, as ``sem.safety_margins`` does."""
    from shieldpis.shields.sem import safety_margins

    base = _two_lane_scene().to_dict()
    base["road"] = {"lanes": [lane.to_dict() for lane in _two_lane_scene().road.lanes],
                    "obstacles": [{"x": 60.0, "y": 0.0}, {"x": 356.0, "y": 4.0}]}
    scene = Scene.from_dict(base)
    cands = np.array([1, 3, 4])
    trajs = [joint_rollout(scene, {"cav0": int(a)}) for a in cands]
    states, targets = np.stack([t.states for t in trajs]), np.stack([t.target_lane for t in trajs])
    want = safety_margins(scene, 0, cands, states, targets)
    np.testing.assert_array_equal(_batched_margins(scene, cands, states, targets), want)
    assert want[0] < 16.0  # the obstacle 16 m ahead (centres) is the leader


def test_correct_state_without_a_simulator_and_with_the_qp_profiles():
    """``correct_state`` builds its own simulator when given none; the qp shield's profiles come back as
    float overrides, NaN where a CAV has none."""
    from shieldpis.models.state import TrafficState
    from shieldpis.shields.batch import correct_state

    scene = _scene([_cav(200.0, 0.0, 25.0, ["a", "b", 0], target_speed=25.0),
                    _cav(100.0, 0.0, 20.0, ["a", "b", 0], id="cav1", target_speed=20.0),
                    _hv("hv0", 222.0, 0.0, 12.0, ["a", "b", 0])], {})
    state = TrafficState.from_scenes([scene])
    codes = np.array([[3, 1]])
    out = correct_state(make_shield("sem"), scene.road, state, np.array([2]), codes)
    want = make_shield("sem").correct(scene, {"cav0": 3, "cav1": 1})
    assert out.actions[0].tolist() == [want.actions["cav0"], want.actions["cav1"]]
    qp_out = correct_state(make_shield("qp"), scene.road, state, np.array([2]), codes)
    qp_want = make_shield("qp").correct(scene, {"cav0": 3, "cav1": 1})
    assert qp_out.accelerations.dtype == float and qp_out.accelerations.shape == (1, 2, 24)
    np.testing.assert_array_equal(qp_out.accelerations[0, 0], qp_want.accelerations["cav0"])
    assert np.isnan(qp_out.accelerations[0, 1]).all() and "cav1" not in qp_want.accelerations
    assert qp_out.intervened.tolist() == [[True, False]]


def test_correct_batch_takes_the_batched_path_and_reports_each_scenes_share_of_the_time():
    from shieldpis.shields.batch import correct_batch

    scene = Scene.from_dict(EXAMPLE)
    shield = make_shield("sem")
    results = correct_batch(shield, [scene, scene], [None, None])
    assert getattr(shield, "_batch_simulator", None) is not None  # one batched simulation, not two corrections
    assert all(r.timing_ms > 0 for r in results) and results[0].timing_ms == results[1].timing_ms
    assert results[0].actions == make_shield("sem").correct(scene).actions


def test_a_certified_cav_keeps_its_fallback_label():
    """A CAV that fell back (no conflict-free action when it was decided) and still ends conflict-free is
    certified with the fallback named (certify_trajectories and the fcl shield's certificates alike)."""
    scene = Scene.from_dict(EXAMPLE)
    traj = joint_rollout(scene, scene.actions)
    cid = scene.cav_ids[0]
    plain = certify_trajectories(scene, traj, 0.0)
    assert plain[cid].certified and plain[cid].fallback is None
    labelled = certify_trajectories(scene, traj, 0.0, {cid: "brake: SLOWER"})
    assert labelled[cid] == Certificate(True, plain[cid].min_margin, None, "brake: SLOWER")
    shield = make_shield("fcl")
    check = shield.check(scene, traj.states[None], traj.crashed[None])[0]
    cert = shield.certificates(scene, check, {cid: "brake: SLOWER"})[cid]
    assert cert.certified and cert.first_conflict is None and cert.fallback == "brake: SLOWER"


def test_result_bookkeeping_of_each_shield():
    scene = Scene.from_dict(EXAMPLE)
    for name in ("sem", "fcl"):
        result = make_shield(name).correct(scene)
        assert result.trajectories.model == "idm-mobil", name
        np.testing.assert_array_equal(result.trajectories.target_lane,
                                      joint_rollout(scene, result.actions).target_lane)
    assert make_shield("fcl").correct(scene).extra["geometry_ms"] > 0
    none = make_shield("none").correct(scene)
    assert none.trajectories.model == "idm-mobil"
    assert make_shield("none", rollout=False).correct(scene).trajectories.model == "none"
    assert {c.reason for c in none.certificates.values()} == {"the none shield certifies nothing"}
    assert make_shield("sem").seed == 0 and make_shield("qp").seed == 0


def test_intents_of_ragged_candidates_report_their_model_and_interval():
    scene = Scene.from_dict(EXAMPLE)
    cid = scene.cav_ids[0]
    out = intents(scene, {cid: [1, 3]}, model="once", dt=0.1)
    assert out.model == "once" and out.dt == 0.1 and out.cav_ids == scene.cav_ids


def test_interval_clearance_witnesses_an_instant_within_the_threshold():
    """Side by side 0.6 m apart between two samples 3 m clear: not proved farther than 1 m, and witnessed
    (an interpolated instant is within 1 m, found by the exact distance, the boxes never overlap); proved
    farther than 0.2 m (after halving the interval)."""
    a0, a1 = np.array([[0.0, 0.0, 0.0, 5.0, 2.0]]), np.array([[0.0, 0.0, 0.0, 5.0, 2.0]])
    b0, b1 = np.array([[8.0, 2.6, 0.0, 5.0, 2.0]]), np.array([[-8.0, 2.6, 0.0, 5.0, 2.0]])
    proved, witness = gfcl.interval_clearance(a0, a1, b0, b1, 1.0)
    assert proved.tolist() == [False] and witness.tolist() == [True]
    proved, witness = gfcl.interval_clearance(a0, a1, b0, b1, 0.2)
    assert proved.tolist() == [True] and witness.tolist() == [False]


def test_distance_bounds_on_rotated_boxes():
    """SAT separation as sat.separation computes it, and the lower bound below python-fcl's distance."""
    from shieldpis.geometry.sat import separation

    rng = np.random.default_rng(4)
    a = np.column_stack([rng.uniform(-5, 5, 200), rng.uniform(-5, 5, 200), rng.uniform(-np.pi, np.pi, 200),
                         rng.uniform(2, 8, 200), rng.uniform(1, 3, 200)])
    b = np.column_stack([rng.uniform(-5, 5, 200), rng.uniform(-5, 5, 200), rng.uniform(-np.pi, np.pi, 200),
                         rng.uniform(2, 8, 200), rng.uniform(1, 3, 200)])
    sep, lower = gfcl.distance_bounds(a, b)
    np.testing.assert_allclose(sep, separation(a, b), rtol=0, atol=1e-9)
    exact = gfcl.distances(a, b)
    clear = sep > 0
    assert clear.sum() > 50
    assert np.all(lower[clear] <= exact[clear] + 1e-9) and np.all(lower[clear] >= sep[clear] - 1e-12)


def test_an_interval_left_unproved_after_every_halving_is_a_conflict():
    """Side by side 0.6 m apart, asked for 0.59 m: no instant is within 0.59 m (no witness), and six halvings
    cannot prove the interval either, so it is reported not proved (conservative), never proved."""
    a = np.array([[0.0, 0.0, 0.0, 5.0, 2.0]])
    b0, b1 = np.array([[8.0, 2.6, 0.0, 5.0, 2.0]]), np.array([[-8.0, 2.6, 0.0, 5.0, 2.0]])
    proved, witness = gfcl.interval_clearance(a, a, b0, b1, 0.59)
    assert proved.tolist() == [False] and witness.tolist() == [False]
    proved, witness = gfcl.interval_clearance(a, a, b0, b1, 0.59, max_splits=12)  # enough halvings: proved
    assert proved.tolist() == [True] and witness.tolist() == [False]
    states = np.concatenate([np.stack([a[0], a[0]])[None], np.stack([b0[0], b1[0]])[None]])  # (2, 2, 5)
    assert gfcl.continuous_conflicts(states[0], states[1], 0.59).tolist() == [True]


def test_the_batched_set_points_are_the_sems():
    """``batch._set_points`` against ``sem.set_points`` for every candidate, at the ends of the grid and with
    a set-point far from the speed (where FASTER is the lowest set-point)."""
    from shieldpis.models.state import TrafficState
    from shieldpis.shields.batch import _set_points
    from shieldpis.shields.sem import set_points

    for speed, target in ((10.0, 30.0), (25.0, 25.0), (30.0, 10.0), (17.0, 20.0)):
        scene = _scene([_cav(100.0, 0.0, speed, ["a", "b", 0], target_speed=target)], {})
        cands = np.array([0, 1, 2, 3, 4])
        got = _set_points(TrafficState.from_scene(scene), 0, 0, cands, np.asarray(scene.cav_target_speeds))
        np.testing.assert_array_equal(got, set_points(scene, 0, cands))


def test_action_tuples_follow_the_given_order():
    result = make_shield("none").correct(Scene.from_dict(EXAMPLE))
    ids = list(result.actions)
    assert result.action_tuple(ids[::-1]) == tuple(result.actions[c] for c in ids[::-1])


def test_certificate_dicts_name_the_first_conflict():
    assert Certificate(False, -0.5, (3, "hv0"), "brake: SLOWER", "why").to_dict() == {
        "certified": False, "min_margin": -0.5, "first_conflict": {"sample": 3, "other": "hv0"},
        "fallback": "brake: SLOWER", "reason": "why"}
    assert Certificate(True, float("inf")).to_dict() == {"certified": True, "min_margin": None,
                                                         "first_conflict": None, "fallback": None}


@pytest.mark.parametrize("name, key, value", [
    (name, key, value) for name in ("sem", "fcl", "qp")
    for key, value in (("horizon", True), ("horizon", 0), ("horizon", 101), ("noise_std", True),
                       ("headway_time", True), ("safety_distance", True))
    if not (name == "qp" and key in ("noise_std", "headway_time"))])  # the SEM's keys, not the qp shield's
def test_booleans_and_out_of_range_numbers_are_refused_by_name(name, key, value):
    with pytest.raises(ValueError, match=f"^{key}: "):
        make_shield(name, **{key: value})


def test_fcl_defaults_and_result_names():
    shield = make_shield("fcl")
    sem = make_shield("sem")
    assert (shield.headway_time, shield.noise_std, shield.alpha) == (sem.headway_time, sem.noise_std, sem.alpha)
    result = shield.correct(Scene.from_dict(EXAMPLE))
    assert result.shield == "fcl" and result.certified
    assert result.to_dict()["continuous_time"] is True and result.to_dict()["shield"] == "fcl"
    assert result.to_dict()["continuous_time_certified"] == sorted(result.certificates)  # every CAV, in the file


def test_the_fcl_shield_reports_its_repairs():
    scene = Scene.from_json(DATA / "repair_scene.json")
    result = make_shield("fcl").correct(scene, scene.actions)
    shield = make_shield("fcl")
    shield.correct(scene, scene.actions)
    assert result.extra["repaired"] == shield.last_repaired


def test_an_action_that_is_not_a_candidate_is_named():
    scene = Scene.from_dict(EXAMPLE)
    cid = scene.cav_ids[0]
    out = intents(scene, {cid: [1]})
    with pytest.raises(KeyError, match=f"action 3 is not a candidate of {cid}"):
        out.of(cid, 3)


def test_correct_state_without_the_next_state_leaves_it_none():
    from shieldpis.models.state import TrafficState
    from shieldpis.shields.batch import correct_state

    scene = Scene.from_dict(EXAMPLE)
    out = correct_state(make_shield("sem"), scene.road, TrafficState.from_scenes([scene]),
                        np.array([scene.n_cavs]), np.ones((1, scene.n_cavs), dtype=np.int64), keep_next=False)
    assert out.next_state is None


def test_nan_config_values_are_refused_by_name():
    for key in ("noise_std", "headway_time", "safety_distance"):
        with pytest.raises(ValueError, match=f"^{key}: "):
            make_shield("sem", **{key: float("nan")})


def _road_at(angle: float):
    from highway_env.road.lane import StraightLane
    from highway_env.road.road import Road as HERoad
    from highway_env.road.road import RoadNetwork

    from shieldpis.road import Road

    u, n = np.array([np.cos(angle), np.sin(angle)]), np.array([-np.sin(angle), np.cos(angle)])
    net = RoadNetwork()
    for k in range(2):
        net.add_lane("a", "b", StraightLane(k * 4.0 * n, k * 4.0 * n + 400.0 * u, width=4.0))
    return Road.from_highway_env(HERoad(network=net))


def test_one_shield_on_scenes_of_two_roads_predicts_each_on_its_own():
    """A shield keeps its simulator while scenes come on the same road; a scene on another road (the same
    two lanes turned by 0.3 rad) gets a simulator of that road."""
    scenes_ = []
    for angle in (0.0, 0.3):
        road = _road_at(angle)
        x, y = (float(c) for c in road.position(0, 50.0, 0.5))
        scenes_.append(Scene.from_dict({"schema": "shieldpis.scene/1", "road": road.to_dict(), "actions": {},
                                        "vehicles": [{"id": "cav0", "kind": "cav", "x": x, "y": y,
                                                      "heading": angle, "speed": 20.0, "lane": ["a", "b", 0]}]}))
    for name in ("sem", "fcl", "qp"):
        shield = make_shield(name)
        shield.correct(scenes_[0], {"cav0": 2})
        got = shield.correct(scenes_[1], {"cav0": 2})
        want = make_shield(name).correct(scenes_[1], {"cav0": 2})
        np.testing.assert_array_equal(got.trajectories.states, want.trajectories.states)
        assert got.certificates == want.certificates
    assert make_shield("fcl").correct(scenes_[0]).extra["rollouts"] >= 1
    from shieldpis.shields.batch import correct_batch  # the batched SEM keeps its own simulator cache

    batched = make_shield("sem")
    correct_batch(batched, [scenes_[0]], [{"cav0": 2}])
    got = correct_batch(batched, [scenes_[1]], [{"cav0": 2}])[0]
    want = make_shield("sem").correct(scenes_[1], {"cav0": 2})
    np.testing.assert_array_equal(got.trajectories.states, want.trajectories.states)


def test_one_shield_on_scenes_of_two_cav_speed_grids_predicts_each_on_its_own():
    """A CAV at the top target speed of the default grid proposes FASTER: with a grid that goes on to 40 m/s
    it speeds up. A shield that saw the default grid first predicts the second scene as a fresh one does,
    one scene at a time and batched."""
    from shieldpis.shields.batch import correct_batch

    def at(grid):
        d = _scene([_cav(330.0, 4.0, 30.0, ["b", "c", 1], target_speed=30.0)], {"cav0": 3}).to_dict()
        return Scene.from_dict({**d, "cav_target_speeds": list(grid)})

    default, wider = at((10.0, 15.0, 20.0, 25.0, 30.0)), at((10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0))
    want = make_shield("sem").correct(wider, {"cav0": 3})
    assert want.trajectories.states[0, -1, 3] > make_shield("sem").correct(default, {"cav0": 3}).trajectories.states[
        0, -1, 3] + 1.0  # the grids predict differently
    for name in ("sem", "fcl", "qp"):  # each shield keeps its own simulator cache
        shield = make_shield(name)
        shield.correct(default, {"cav0": 3})
        got = shield.correct(wider, {"cav0": 3})
        np.testing.assert_array_equal(got.trajectories.states, want.trajectories.states, err_msg=name)
    batched_shield = make_shield("sem")
    correct_batch(batched_shield, [default, default], [{"cav0": 3}] * 2)
    got = correct_batch(batched_shield, [wider, wider], [{"cav0": 3}] * 2)[0]
    np.testing.assert_array_equal(got.trajectories.states, want.trajectories.states)
    assert got.certificates == want.certificates


def test_a_standing_cav_has_no_headway_priority_in_either_path():
    from shieldpis.models.state import TrafficState
    from shieldpis.shields.batch import _priorities

    scene = _scene([_cav(100.0, 0.0, 0.0, ["a", "b", 0], target_speed=10.0)], {})
    sem = make_shield("sem", noise_std=0.0)
    batched = _priorities(make_shield("sem", noise_std=0.0), scene.road, TrafficState.from_scene(scene),
                          np.zeros((1, 1), np.int64), np.ones((1, 1), bool))[0]
    np.testing.assert_array_equal(batched, sem.priorities(scene))
    assert sem.priorities(scene)[0] == 0.0  # not on a merge lane, standing: p_h = 0


def test_lane_changes_are_available_towards_every_lane_of_a_user_road_lane_zero_included():
    """On the paper road no lane change ever targets lane index 0, so a two-lane user road checks that the
    road's first lane is a valid target (and that there is no lane beyond either edge)."""
    base = {"schema": "shieldpis.scene/1",
            "road": {"lanes": [{"from": "x", "to": "y", "id": 0, "start": [0, 0], "end": [300, 0]},
                               {"from": "x", "to": "y", "id": 1, "start": [0, 4], "end": [300, 4]}]},
            "actions": {"cav0": 1}}
    masks = []
    for lane, y in ((0, 0.0), (1, 4.0)):
        d = dict(base, vehicles=[{"id": "cav0", "kind": "cav", "x": 100.0, "y": y, "heading": 0.0,
                                  "speed": 25.0, "lane": ["x", "y", lane]}])
        masks.append(available_actions(Scene.from_dict(d))[0].tolist())
    # codes: LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER
    assert masks[0][:3] == [False, True, True] and masks[1][:3] == [True, True, False], masks
    # the batched SEM's own availability (batch._available) on both scenes at once
    from shieldpis.models.state import TrafficState
    from shieldpis.shields.batch import _available

    both = [Scene.from_dict(dict(base, vehicles=[{"id": "cav0", "kind": "cav", "x": 100.0, "y": y, "heading": 0.0,
                                                  "speed": 25.0, "lane": ["x", "y", lane]}]))
            for lane, y in ((0, 0.0), (1, 4.0))]
    batched = _available(both[0].road, TrafficState.from_scenes(both), np.zeros((2, 1), np.int64),
                         np.asarray(both[0].cav_target_speeds))
    assert batched[:, 0].tolist() == [available_actions(s)[0].tolist() for s in both]


@pytest.mark.parametrize("name", ["none", "sem", "fcl", "qp"])
def test_the_shortest_horizon_is_accepted_and_recorded(name):
    """A horizon of one decision (the bottom of the documented 1-100) works for every shield, and the result
    and its file record it."""
    scene = Scene.from_dict(EXAMPLE)
    result = make_shield(name, horizon=1).correct(scene)
    assert result.horizon == 1 and result.to_dict()["horizon"] == 1
    assert result.trajectories.states.shape[1] == 1 * 3 + 1
    assert make_shield(name, horizon=8).correct(scene).horizon == 8


@pytest.mark.parametrize("layout", ["diagonal", "above"])
def test_far_pair_pruning_is_exact_where_its_bound_is_nearly_tight(layout):
    """The far-pair bound ``|c| / sqrt(2) - R_a - R_b`` is loose by about the boxes' size, so on vehicles of
    metres nothing is near it. On boxes of 1e-7 m it is within 5e-8 m of the SAT separation: a pair exactly
    at the threshold is still computed, so the slack PRUNE_MARGIN adds (not subtracts) and the x / y range
    test's floor at 0 m (overlapping ranges: no gap) both decide. Diagonal: the centres 1 m apart on both
    axes; above: straight across, the x ranges overlap."""
    from types import SimpleNamespace

    from shieldpis.road import paper_merge
    from shieldpis.shields.batch import _separation

    size = 1e-7
    states = np.zeros((1, 2, 1, 4))
    states[0, 0, 0, :2] = (100.0, 0.0)
    states[0, 1, 0, :2] = (101.0, 1.0) if layout == "diagonal" else (100.0, 0.5)
    state = SimpleNamespace(length=np.full((1, 2), size), width=np.full((1, 2), size),
                            active=np.ones((1, 2), bool))
    args = (paper_merge(), state, np.arange(1), np.zeros((1, 1), np.int64), np.ones((1, 1), bool), states)
    full = _separation(*args)
    gap = full[0, 0, 1, 0]
    np.testing.assert_allclose(gap, (1.0 if layout == "diagonal" else 0.5) - size, rtol=0, atol=1e-12)
    pruned = _separation(*args, gap)  # the pair exactly at the threshold
    assert pruned[0, 0, 1, 0] == gap
    assert np.isinf(_separation(*args, gap - 1e-3)[0, 0, 1, 0]) == (layout == "diagonal")  # beyond: pruned


def test_an_fcl_certificate_names_the_earliest_failure_when_one_sample_fails_after_an_unproved_interval():
    """A CAV whose only conflicting sample is the last, with an interval before it that the continuous check
    could not prove clear: the witness is that interval, the earlier of the two (intervals are checked only
    before the first conflicting sample, so this is the only order in which both occur)."""
    scene = _scene([_cav(100.0, 0.0, 20.0, ["a", "b", 0]), _hv("hv0", 150.0, 0.0, 20.0, ["a", "b", 0])],
                   {"cav0": 1})
    shield = make_shield("fcl", continuous=True)
    traj = joint_rollout(scene, scene.actions, shield.horizon)
    check = shield.check(scene, traj.states[None], traj.crashed[None])[0]
    assert not check.sample_conflict.any() and not check.interval_conflict.any()  # 30 m apart: clear
    last = check.sample_conflict.shape[-1] - 1
    check.sample_conflict[0, 1, last] = True  # hv0 (row 1) at the last sample only
    check.interval_conflict[0, 1, 2] = True  # and between samples 2 and 3
    cert = shield.certificates(scene, check, {})["cav0"]
    assert not cert.certified and cert.first_conflict == (2, "hv0")
    assert cert.reason.startswith("between samples 2 and 3 not proved farther")
    check.interval_conflict[0, 1, 2] = False  # the sample alone
    cert = shield.certificates(scene, check, {})["cav0"]
    assert cert.first_conflict == (last, "hv0") and "(FCL)" in cert.reason


def test_the_batched_sem_draws_the_tie_noise_of_one_cav_scenes_as_the_sem_does():
    """A batch of one-CAV scenes has one priority order per scene whatever the noise, but the noise is still
    drawn (one per CAV), so the shield's generator is where E single calls leave it and the decisions after
    the batch are the same."""
    from shieldpis.shields.batch import correct_batch

    singles = [_scene([_cav(100.0 + 40 * k, 0.0, 20.0, ["a", "b", 0])], {"cav0": 3}) for k in range(3)]
    batched, one_by_one = make_shield("sem", seed=3), make_shield("sem", seed=3)
    correct_batch(batched, singles, [s.actions for s in singles])
    for s in singles:
        one_by_one.correct(s, s.actions)
    assert batched.rng.bit_generator.state == one_by_one.rng.bit_generator.state
    assert batched.rng.bit_generator.state != make_shield("sem", seed=3).rng.bit_generator.state


def test_correct_state_with_a_simulator_of_another_step_keeps_that_simulators_speed_grid():
    """The env hands its simulator to ``correct_state``; when its frame length is not the shield's, the shield
    builds its own, on the same CAV speed grid (here one up to 40 m/s, where FASTER at 30 m/s speeds up)."""
    from shieldpis.models import Simulator
    from shieldpis.models.state import TrafficState
    from shieldpis.shields.batch import correct_state

    grid = (10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
    d = _scene([_cav(330.0, 4.0, 30.0, ["b", "c", 1], target_speed=30.0)], {"cav0": 3}).to_dict()
    scene = Scene.from_dict({**d, "cav_target_speeds": list(grid)})
    want = make_shield("sem").correct(scene, {"cav0": 3})
    out = correct_state(make_shield("sem"), scene.road, TrafficState.from_scenes([scene]), np.array([1]),
                        np.array([[3]]), Simulator(scene.road, grid, dt=0.1))
    np.testing.assert_array_equal(out.states[0, :1], want.trajectories.states)
    assert out.actions.tolist() == [[want.actions["cav0"]]]


def test_intents_padded_to_ragged_candidate_lists_report_their_interval_and_model():
    """Candidate lists of different lengths (padded with -1) and a scene without CAVs take the general path
    of ``intents``; it reports the sample interval and intent model as the full-grid path does."""
    two = _scene([_cav(100.0, 0.0, 20.0, ["a", "b", 0]), _cav(140.0, 0.0, 20.0, ["a", "b", 0], id="cav1")], {})
    out = intents(two, {"cav0": [1], "cav1": [1, 3]}, model="once", dt=0.1)
    assert out.candidates.tolist() == [[1, -1], [1, 3]] and out.candidates.dtype.kind == "i"
    assert out.dt == 0.1 and out.model == "once"
    np.testing.assert_array_equal(out.of("cav1", 3), intents(two, {"cav0": [3], "cav1": [3]}, model="once",
                                                                dt=0.1).of("cav1", 3))
    empty = intents(_scene([_hv("hv0", 100.0, 0.0, 20.0, ["a", "b", 0])], {}), dt=0.1)
    assert empty.dt == 0.1 and empty.cav_ids == () and empty.states.shape[0] == 0


def test_a_lone_cav_on_a_road_without_obstacles_is_certified_with_no_margin_to_anything():
    """Nothing else on the road and no obstacle: the certifying shields certify the CAV with an infinite
    margin (written as null in the result file), one scene at a time and batched; the none shield certifies
    nothing."""
    from shieldpis.shields.batch import correct_batch

    scene = Scene.from_dict({
        "schema": "shieldpis.scene/1",
        "road": {"lanes": [{"from": "x", "to": "y", "id": 0, "start": [0, 0], "end": [300, 0]},
                           {"from": "x", "to": "y", "id": 1, "start": [0, 4], "end": [300, 4]}]},
        "vehicles": [{"id": "cav0", "kind": "cav", "x": 100.0, "y": 0.0, "heading": 0.0, "speed": 25.0,
                      "lane": ["x", "y", 0]}],
        "actions": {"cav0": 3}})
    for name in ("sem", "fcl", "qp"):
        for result in (make_shield(name).correct(scene), correct_batch(make_shield(name), [scene], [scene.actions])[0]):
            cert = result.certificates["cav0"]
            assert result.certified and cert.min_margin == float("inf") and cert.first_conflict is None, name
            assert result.to_dict()["agents"]["cav0"]["min_margin"] is None
    none = make_shield("none").correct(scene)
    assert not none.certified and none.certificates["cav0"].min_margin == float("inf")


def test_the_continuous_fcl_check_runs_on_a_roll_out_of_a_single_frame():
    """One decision of one 1-s frame: a CAV at 30 m/s jumps from 13 m behind a slow HV to 6 m past it, so
    both samples are clear but the interval passes through it. The sampled shields certify that; the
    continuous fcl shield must check the one interval (a roll-out of two samples) and refuse."""
    scene = _scene([_cav(100.0, 0.0, 30.0, ["a", "b", 0], target_speed=30.0),
                    _hv("hv0", 118.0, 0.0, 1.0, ["a", "b", 0])], {"cav0": 1})
    timing = {"horizon": 1, "frames_per_decision": 1, "dt": 1.0}
    sampled = make_shield("fcl", continuous=False, **timing).correct(scene)
    assert sampled.trajectories.states[:, :, 0].tolist() == [[100.0, 130.0], [118.0, 119.0]]
    assert sampled.certified and make_shield("sem", **timing).correct(scene).certified
    continuous = make_shield("fcl", continuous=True, **timing).correct(scene)
    cert = continuous.certificates["cav0"]
    assert not continuous.certified and cert.first_conflict == (0, "hv0")
    assert cert.reason.startswith("between samples 0 and 1")
    assert continuous.extra["continuous_time_certified"] == [] and not continuous.to_dict()["continuous_time"]


def test_fcl_distance_queries_on_overlap_one_pair_and_the_default_broadphase_reach():
    """``distance`` of overlapping boxes is minus the penetration (SAT's); ``min_distance`` of a single pair
    is that pair's distance; ``near_pairs`` without ``within`` reports touching or overlapping pairs only."""
    from shieldpis.geometry.sat import separation

    a, b = np.array([0.0, 0.0, 0.0, 5.0, 2.0]), np.array([2.0, 0.5, 0.0, 5.0, 2.0])
    assert gfcl.distance(a, b) == pytest.approx(-1.5) == pytest.approx(float(separation(a[None], b[None])[0]))
    far = np.array([[10.0, 6.0, 0.4, 5.0, 2.0]])
    best, arg = gfcl.min_distance(a[None], far)
    assert arg == 0 and best == pytest.approx(gfcl.distance(a, far[0])) and best > 0
    boxes = np.array([[0.0, 0.0, 0.0, 5.0, 2.0], [5.0, 0.0, 0.0, 5.0, 2.0], [5.5, 3.0, 0.0, 5.0, 2.0]])
    assert [(i, j) for i, j, _ in gfcl.near_pairs(boxes)] == [(0, 1)]  # touching; (1, 2) is 1 m apart
    assert [(i, j) for i, j, _ in gfcl.near_pairs(boxes, within=1.0)] == [(0, 1), (1, 2)]


def test_interval_clearance_queries_the_exact_distance_of_rotated_boxes():
    """Two boxes at headings 0.3 and -0.3 rad, standing still: the distance bound (2.59 m) is below the
    threshold and the exact distance (2.73 m) above it. Only the exact FCL distance proves the interval, and
    nothing inside it is within the threshold (no witness). For these headings sin(a + b) is 0 while
    sin(a - b) is not: the boxes are not parallel."""
    a = np.array([[0.0, 0.0, 0.3, 5.0, 2.0]])
    b = np.array([[7.0, 3.5, -0.3, 5.0, 2.0]])
    _, lower = gfcl.distance_bounds(a, b)
    exact = gfcl.distances(a, b)
    threshold = float(lower[0] + exact[0]) / 2
    assert lower[0] < threshold - 0.05 and exact[0] > threshold + 0.05
    proved, witness = gfcl.interval_clearance(a, a, b, b, threshold)
    assert proved.tolist() == [True] and witness.tolist() == [False]
    proved, witness = gfcl.interval_clearance(a, a, b, b, float(exact[0]) + 0.01)
    assert proved.tolist() == [False] and witness.tolist() == [True]


def test_batched_results_share_the_batchs_time_among_its_scenes():
    """Each batched result's ``timing_ms`` is its share of the batch's wall time, so they sum to at most it."""
    import time

    from shieldpis.shields.batch import correct_batch

    scenes_ = [Scene.from_dict(EXAMPLE)] * 8
    start = time.perf_counter()
    results = correct_batch(make_shield("sem"), scenes_, [s.actions for s in scenes_])
    wall_ms = 1000 * (time.perf_counter() - start)
    assert sum(r.timing_ms for r in results) <= wall_ms
    assert len({r.timing_ms for r in results}) == 1 and results[0].timing_ms > 0


def test_a_lane_changes_margin_counts_the_follower_on_the_lane_it_leaves():
    """A CAV on the merge lane changes left with an HV 7 m behind it on the merge lane, closing at 5 m/s and
    nothing on the target lane: the paper's lane-change margin is the smallest gap to that follower over the
    roll-out (the obstacle ahead on the merge lane is farther), in the SEM and in the batched SEM
    (``batch._margins``); keeping the lane is not bound by the follower."""
    from shieldpis.shields.sem import safety_margins

    scene = _scene([_cav(350.0, 4.0, 20.0, ["b", "c", 1], target_speed=20.0),
                    _hv("hv0", 343.0, 4.0, 25.0, ["b", "c", 1])], {"cav0": 0})
    cands = np.array([0, 1])
    trajs = [joint_rollout(scene, {"cav0": int(a)}) for a in cands]
    traj = trajs[0]
    assert traj.target_lane[0, -1] != traj.lane[0, 0]  # a lane change
    states, targets = np.stack([t.states for t in trajs]), np.stack([t.target_lane for t in trajs])
    margins = safety_margins(scene, 0, cands, states, targets)
    follower_gap = np.abs(traj.states[1, :, 0] - traj.states[0, :, 0]).min()
    assert 3.0 < follower_gap < 5.0
    np.testing.assert_allclose(margins[:1], [follower_gap], rtol=0, atol=1e-9)
    assert margins[0] < 5.0 < margins[1]
    np.testing.assert_array_equal(_batched_margins(scene, cands, states, targets), margins)


def test_continuous_conflicts_uses_the_exact_kernel_it_is_given():
    """The verifier hands ``continuous_conflicts`` / ``interval_clearance`` its own exact distance: with a
    kernel that only returns the distance bound, the rotated pair whose exact distance alone proves the
    interval stays unproved; with FCL's (the default) it is proved."""
    a = np.array([[[0.0, 0.0, 0.3, 5.0, 2.0]] * 2])  # (1, T + 1 = 2, 5): standing still
    b = np.array([[[7.0, 3.5, -0.3, 5.0, 2.0]] * 2])
    _, lower = gfcl.distance_bounds(a[0, :1], b[0, :1])
    threshold = float(lower[0] + gfcl.distances(a[0, :1], b[0, :1])[0]) / 2
    calls = []

    def bound_only(x, y):
        calls.append(len(x))
        return gfcl.distance_bounds(x, y)[1]

    assert gfcl.continuous_conflicts(a, b, threshold).tolist() == [[False]]
    assert gfcl.continuous_conflicts(a, b, threshold, exact=bound_only).tolist() == [[True]] and calls


def test_ragged_intents_apply_a_pending_impact_as_the_full_grid_does():
    """A CAV with a pending collision impact (moved by (dx, dy) and crashed at the first step): the padded
    path of ``intents`` applies both components, as the full-grid path does."""
    two = _scene([_cav(100.0, 0.0, 20.0, ["a", "b", 0], impact=[0.4, -0.3]),
                  _cav(140.0, 0.0, 20.0, ["a", "b", 0], id="cav1")], {})
    ragged = intents(two, {"cav0": [1, 3], "cav1": [1]})
    full = intents(two)
    for code in (1, 3):
        np.testing.assert_array_equal(ragged.of("cav0", code), full.of("cav0", code))
    assert ragged.of("cav0", 1)[1, 1] < -0.2  # the y component moved it off the lane centre


@pytest.mark.parametrize("name", ["none", "sem", "fcl", "qp"])
def test_result_lanes_are_the_prediction_models_integer_lane_indices(name):
    """``result.trajectories.lane`` is the joint roll-out's lane index of every vehicle at every sample,
    integers (indices into ``road.lanes``). On a user road whose two lanes cross at right angles, an HV 1 m
    off its lane's centre passes the crossing nearer the other lane's centre line: highway-env's closest
    lane weighs the heading, so it stays on its own lane."""
    crossing = Scene.from_dict({
        "schema": "shieldpis.scene/1",
        "road": {"lanes": [{"from": "x", "to": "y", "id": 0, "start": [0, 0], "end": [300, 0]},
                           {"from": "p", "to": "q", "id": 0, "start": [150, -100], "end": [150, 100]}]},
        "vehicles": [{"id": "cav0", "kind": "cav", "x": 20.0, "y": 0.0, "heading": 0.0, "speed": 10.0,
                      "lane": ["x", "y", 0]},
                     {"id": "hv0", "kind": "hv", "x": 147.7, "y": 1.0, "heading": 0.0, "speed": 10.0,
                      "lane": ["x", "y", 0], "target_speed": 10.0}],
        "actions": {"cav0": 1}})
    own = joint_rollout(crossing, crossing.actions)
    assert (own.lane[1] == 0).all()
    assert (crossing.road.closest_lane(own.states[1, 1:, :2]) == 1).any()  # without the heading: the other lane
    for scene in (Scene.from_dict(EXAMPLE), Scene.from_json(DATA / "repair_scene.json"), crossing):
        result = make_shield(name).correct(scene, scene.actions)
        own = joint_rollout(scene, result.actions, result.horizon, accelerations=result.accelerations)
        assert result.trajectories.lane.dtype.kind == "i"
        np.testing.assert_array_equal(result.trajectories.lane, own.lane)


def test_the_fcl_shields_geometry_time_is_a_part_of_its_decision_time():
    scene = Scene.from_json(DATA / "repair_scene.json")
    for continuous in (False, True):
        result = make_shield("fcl", continuous=continuous).correct(scene, scene.actions)
        assert 0.0 < result.extra["geometry_ms"] <= result.timing_ms


def test_fcl_collide_counts_touching_and_overlapping_boxes():
    a = np.array([0.0, 0.0, 0.0, 5.0, 2.0])
    assert gfcl.collide(a, np.array([2.0, 0.5, 0.3, 5.0, 2.0]))  # overlapping
    assert gfcl.collide(a, np.array([5.0, 0.0, 0.0, 5.0, 2.0]))  # touching end to end
    assert not gfcl.collide(a, np.array([5.5, 0.0, 0.0, 5.0, 2.0]))


@pytest.mark.parametrize("continuous", [False, True])
def test_an_fcl_witness_is_the_first_sample_within_the_safety_distance_beside_a_cav_in_conflict_from_the_start(
        continuous):
    """cav0 overlaps hv0 at sample 0; cav1 closes on hv1 to within the 4.5 m safety distance from sample 2 on
    without touching it. FCL settles the band pairs of each CAV up to that CAV's own first certain conflict:
    cav1's witness is sample 2, the first sample whose independently computed gap is within the distance."""
    scene = _scene([_cav(100.0, 0.0, 10.0, ["a", "b", 0]), _hv("hv0", 103.0, 0.0, 10.0, ["a", "b", 0]),
                    _cav(200.0, 0.0, 20.0, ["a", "b", 0], id="cav1"), _hv("hv1", 210.0, 0.0, 15.0, ["a", "b", 0])],
                   {"cav0": 1, "cav1": 4})
    result = make_shield("fcl", safety_distance=4.5, continuous=continuous).correct(scene)
    states = result.trajectories.states
    gap = states[3, :, 0] - states[2, :, 0] - 5.0  # cav1 behind hv1, same lane and heading: the SAT gap
    assert gap.min() > 0.5 and np.flatnonzero(gap <= 4.5)[0] == 2
    assert result.certificates["cav0"].first_conflict == (0, "hv0")
    assert result.certificates["cav1"].first_conflict == (2, "hv1")


def test_an_action_schedule_of_an_unknown_intent_model_is_refused_by_name():
    from shieldpis.intent import action_schedule

    with pytest.raises(ValueError, match=r"^intent_model: must be one of \['repeat', 'once'\], got 'always'"):
        action_schedule(np.array([1, 3]), 8, "always")


def test_a_lane_change_margin_counts_the_leader_on_the_lane_the_intent_ends_on():
    """A user road of two two-lane edges: cav0 changes left 15 m before the first edge ends, so its target
    lane moves on from a-b-0 to b-c-0 during the roll-out; the HV ahead on b-c-0 bounds the margin (on a-b-0
    nothing does), in the SEM and in the batched SEM. (The paper road cannot show this: its only such case,
    crossing x = 420 from the merge lane, is bound by the merge-end obstacle.)"""
    from shieldpis.shields.sem import safety_margins

    lanes = [{"from": f, "to": t, "id": k, "start": [x0, 4.0 * k], "end": [x1, 4.0 * k]}
             for f, t, x0, x1 in (("a", "b", 0, 100), ("b", "c", 100, 400)) for k in (0, 1)]
    scene = Scene.from_dict({
        "schema": "shieldpis.scene/1", "road": {"lanes": lanes}, "actions": {"cav0": 0},
        "vehicles": [{"id": "cav0", "kind": "cav", "x": 85.0, "y": 4.0, "heading": 0.0, "speed": 20.0,
                      "lane": ["a", "b", 1]},
                     {"id": "hv0", "kind": "hv", "x": 125.0, "y": 0.0, "heading": 0.0, "speed": 12.0,
                      "lane": ["b", "c", 0], "target_speed": 12.0}]})
    traj = joint_rollout(scene, {"cav0": 0})
    keys = [scene.road.lanes[int(k)].key for k in traj.target_lane[0, [1, -1]]]
    assert keys == [("a", "b", 0), ("b", "c", 0)]
    leader_gap = np.abs(traj.states[1, :, 0] - traj.states[0, :, 0]).min()
    states, targets = traj.states[None], traj.target_lane[None]
    np.testing.assert_allclose(safety_margins(scene, 0, np.array([0]), states, targets), [leader_gap], rtol=0,
                               atol=1e-9)
    np.testing.assert_allclose(_batched_margins(scene, np.array([0]), states, targets), [leader_gap], rtol=0,
                               atol=1e-9)
    assert leader_gap < 30.0


@pytest.mark.parametrize("name", ["none", "sem", "fcl", "qp"])
def test_a_result_names_its_shield_and_records_the_roads_obstacles(name):
    """Every shield's result (and its file) names the shield and lists the road's obstacles with their
    length and width: on a user road whose obstacle is 4 m long and 1.5 m wide (the paper road's is square)."""
    scene = Scene.from_dict({
        "schema": "shieldpis.scene/1",
        "road": {"lanes": [{"from": "x", "to": "y", "id": 0, "start": [0, 0], "end": [300, 0]}],
                 "obstacles": [{"x": 250.0, "y": 0.0, "heading": 0.1, "length": 4.0, "width": 1.5}]},
        "vehicles": [{"id": "cav0", "kind": "cav", "x": 100.0, "y": 0.0, "heading": 0.0, "speed": 20.0,
                      "lane": ["x", "y", 0]}],
        "actions": {"cav0": 1}})
    result = make_shield(name).correct(scene)
    d = result.to_dict()
    assert result.shield == name and d["shield"] == name
    assert d["obstacles"] == [{"x": 250.0, "y": 0.0, "heading": 0.1, "length": 4.0, "width": 1.5}]


def test_the_continuous_check_of_each_cav_runs_up_to_its_own_first_conflict():
    """Two decisions of one 1-s frame. cav0 overlaps hv0 from sample 0; cav1 at 30 m/s passes through hv1
    between samples 0 and 1 and runs into hv2 at sample 2. cav1's intervals before its own first conflicting
    sample (2) are checked whatever cav0's first conflict is, so its witness is the interval through hv1."""
    scene = _scene([_cav(300.0, 0.0, 10.0, ["a", "b", 0]), _hv("hv0", 303.0, 0.0, 10.0, ["a", "b", 0]),
                    _cav(100.0, 0.0, 30.0, ["a", "b", 0], id="cav1", target_speed=30.0),
                    _hv("hv1", 118.0, 0.0, 1.0, ["a", "b", 0]),
                    _hv("hv2", 156.0, 0.0, 0.0, ["a", "b", 0], length=16.0)],  # 148-164 m: every action hits it
                   {"cav0": 1, "cav1": 1})
    result = make_shield("fcl", continuous=True, horizon=2, frames_per_decision=1, dt=1.0).correct(scene)
    assert result.trajectories.crashed[2].tolist() == [False, False, True]  # cav1 hits hv2 at sample 2
    assert result.actions["cav1"] == 4  # SLOWER, the shield's choice: it hits hv2 all the same
    assert result.certificates["cav0"].first_conflict == (0, "hv0")
    cert = result.certificates["cav1"]
    assert cert.first_conflict == (0, "hv1") and cert.reason.startswith("between samples 0 and 1")


def _env_decisions(config, loop, steps, e=64, seed=3, keep_next=True):
    """The batched SEM's decisions of ``steps`` fast-env steps (hard mode, seeded random actions), the decision
    loop in C (``loop="auto"``) or in Python, each step decided from the same state and noise."""
    from shieldpis.envs.fast_merge import FastMergeEnv
    from shieldpis.models import control
    from shieldpis.shields import batch

    shield = make_shield("sem", seed=seed, **config)
    env = FastMergeEnv(e, config={"mode": "hard"}, shield=shield)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        codes = rng.integers(0, 5, size=(e, env.max_cavs))
        valid = np.arange(env.max_cavs)[None, :] < env.n_cavs[:, None]
        noise = shield.rng.bit_generator.state
        out.append(batch._sem_batch(shield, env.road, env.state, np.broadcast_to(np.arange(env.max_cavs), codes.shape),
                                    valid, np.where(valid, codes, control.IDLE), env.sim, keep_next, False,
                                    loop=loop))
        shield.rng.bit_generator.state = noise
        env.step(codes)  # the env's own step: its shield draws that noise again
    return out


def _assert_same_decisions(got, want):
    for a, b in zip(got, want, strict=True):
        for name in ("actions", "certified", "rollouts", "states", "crashed", "targets"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert (a.next_state is None) == (b.next_state is None)
        for name in a.next_state.__dataclass_fields__ if a.next_state is not None else ():
            np.testing.assert_array_equal(getattr(a.next_state, name), getattr(b.next_state, name), err_msg=name)
        for k in range(len(a.actions)):
            assert list(a.fallbacks[k].items()) == list(b.fallbacks[k].items())
            assert a.repaired[k] == b.repaired[k] and a.order[k] == b.order[k]
            assert [t.tolist() for t in a.trace[k]] == [t.tolist() for t in b.trace[k]]


@pytest.mark.parametrize("config", [{}, {"safety_distance": 2.0, "fallback": "max-margin"},
                                    {"intent_model": "once", "horizon": 4}, {"keep_next": False}])
def test_the_compiled_decision_loop_equals_the_python_loop_on_the_fast_env(config):
    """The env's path runs the SEM's ranks and repair passes in C (``_ckernel.sem_loop``), scene by scene; on
    hard-mode env steps it decides, certifies, records and reports (fallbacks, repairs, traces, roll-out
    counts, the next state) exactly as the batched Python loop, fallbacks and repairs among them."""
    from shieldpis.models import _ckernel

    if not _ckernel.available():
        pytest.skip("the compiled kernel is not built")
    config = dict(config)
    keep_next = config.pop("keep_next", True)  # False: no next state (the env's path with caller accelerations)
    got, want = (_env_decisions(config, loop, 80, keep_next=keep_next) for loop in ("auto", "python"))
    _assert_same_decisions(got, want)
    assert sum(len(d.fallbacks[k]) for d in want for k in range(len(d.actions))) > 0
    assert sum(len(d.repaired[k]) for d in want for k in range(len(d.actions))) > 0


def test_a_compiled_loop_that_gives_up_midway_leaves_the_python_loop_fresh_roll_outs(monkeypatch):
    """Where the compiled loop returns None after it has begun (a full repair log, a NaN set-point index), the
    Python loop decides from roll-outs run again, not from the ones the compiled loop had updated."""
    from shieldpis.models import _ckernel

    if not _ckernel.available():
        pytest.skip("the compiled kernel is not built")
    real = _ckernel.sem_loop

    def gives_up(*args, **kwargs):
        real(*args, **kwargs)  # updates the roll-outs and actions in place
        current, (states, _, _), (within, short) = args[7], args[8], args[9]
        current[:] = 4
        states[:] = np.nan
        within[:], short[:] = True, True
        return None

    want = _env_decisions({"safety_distance": 2.0}, "python", 4)
    monkeypatch.setattr(_ckernel, "sem_loop", gives_up)
    _assert_same_decisions(_env_decisions({"safety_distance": 2.0}, "auto", 4), want)


def test_the_decision_loop_is_named():
    from shieldpis.shields import batch

    with pytest.raises(ValueError, match="loop"):
        batch._sem_batch(make_shield("sem"), None, None, None, None, None, None, True, False, loop="c")
