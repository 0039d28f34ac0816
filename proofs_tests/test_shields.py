"""The shield API and the SEM: soundness checked by an independent kernel (python-fcl), and the SEM's rules."""

import copy
import itertools
import json

import gymnasium as gym
import highway_env  # noqa: F401
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import shieldpis
from proofs_tests.conftest import at_least, scale
from shieldpis import Scene, make_shield
from shieldpis.predict import joint_rollout
from shieldpis.shields.base import RESULT_SCHEMA, registered_shields
from shieldpis.shields.sem import SEMShield, merge_lanes
from shieldpis.testing import (
    assert_idempotent,
    assert_priority_respected,
    assert_safe_input_unchanged,
    assert_sound,
    env_scenes,
    scenes,
)
from shieldpis.wrappers import ShieldWrapper

from .handmade import _cav, _hv, _scene
from .test_scene import EXAMPLE


def proposals():
    return st.lists(st.integers(0, 4), min_size=6, max_size=6)


def _proposal(scene, codes):
    return {cid: codes[k] for k, cid in enumerate(scene.cav_ids)}


@settings(max_examples=at_least(60), deadline=None)
@given(st.one_of(env_scenes(), scenes(min_cavs=1, max_cavs=5, max_hvs=5)), proposals())
def test_certified_intents_never_overlap_by_fcl(scene, codes):
    result = assert_sound(make_shield("sem"), scene, _proposal(scene, codes))
    # the certificate is about the final actions' own joint roll-out
    own = joint_rollout(scene, result.actions)
    np.testing.assert_array_equal(result.trajectories.states, own.states)
    np.testing.assert_array_equal(result.trajectories.lane, own.lane)


@settings(max_examples=at_least(40), deadline=None)
@given(st.one_of(env_scenes(), scenes(min_cavs=1, max_cavs=3, max_hvs=2)), proposals())
def test_safe_proposal_comes_back_unchanged(scene, codes):
    result = assert_safe_input_unchanged(make_shield("sem"), scene, _proposal(scene, codes))
    assume(result is not None)
    assert result.intervened == [] and result.certified


@settings(max_examples=at_least(40), deadline=None)
@given(st.one_of(env_scenes(), scenes(min_cavs=1, max_cavs=3, max_hvs=2)), proposals())
def test_correcting_a_certified_correction_changes_nothing(scene, codes):
    assume(assert_idempotent(make_shield("sem"), scene, _proposal(scene, codes)).certified)


@settings(max_examples=at_least(40), deadline=None)
@given(scenes(min_cavs=1, max_cavs=4, max_hvs=4), proposals(), st.data())
def test_overlap_at_sample_zero_is_never_certified(scene, codes, data):
    d = scene.to_dict()
    cav = data.draw(st.sampled_from([v for v in d["vehicles"] if v["kind"] == "cav"]))
    twin = {**copy.deepcopy(cav), "id": "twin", "kind": "hv", "style": "normal", "target_speed": cav["speed"]}
    twin["x"] += data.draw(st.floats(-2.0, 2.0))
    twin.pop("impact", None)
    d["vehicles"].append(twin)
    scene = Scene.from_dict(d)
    result = make_shield("sem").correct(scene, _proposal(scene, codes))
    assert not result.certificates[cav["id"]].certified
    assert not result.certified


@settings(max_examples=at_least(40), deadline=None)
@given(st.one_of(env_scenes(), scenes(min_cavs=2, max_cavs=5, max_hvs=5)), proposals())
def test_lower_priority_corrections_never_change_higher_priority_actions(scene, codes):
    result = assert_priority_respected(make_shield("sem"), scene, _proposal(scene, codes))
    trace = np.array(result.extra["trace"])
    repaired = set(result.extra["repaired"])
    for c, cid in enumerate(scene.cav_ids):  # the pass's last row is final, but for CAVs the repair pass fixed
        assert result.actions[cid] == trace[-1][c] or cid in repaired
    for cid in repaired:  # a repair gives a certificate
        assert result.certificates[cid].certified


class _LyingShield:
    """Certifies everything without checking: the soundness helper must catch it."""

    name = "liar"

    def correct(self, scene, actions=None):
        from dataclasses import replace

        result = make_shield("none").correct(scene, actions)
        certs = {cid: replace(c, certified=True, min_margin=1.0, reason=None) for cid, c in result.certificates.items()}
        return replace(result, certificates=certs)


def test_the_soundness_check_bites_on_a_lying_shield():
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"][1].update(x=333.0, y=4.0, lane=["b", "c", 1])  # an HV 3 m ahead of cav0, same lane
    with pytest.raises(AssertionError, match="FCL finds it touching hv0|crashes"):
        assert_sound(_LyingShield(), Scene.from_dict(d))


_USER_SHIELDS = itertools.count()


def test_a_user_written_shield_can_be_registered_and_tested():
    """The documented path for a user's own shield: register it, build it by name, test it with the helpers."""
    from shieldpis import register_shield
    from shieldpis.shields.base import Timer, base_result

    name = f"always-slower-test-{next(_USER_SHIELDS)}"  # fresh each run: the registry refuses a second class

    @register_shield(name)
    class AlwaysSlower:
        def correct(self, scene, actions=None):
            with Timer() as timer:
                final = np.full(scene.n_cavs, 4)
                traj = joint_rollout(scene, final)
            return base_result(self.name, scene, np.ones(scene.n_cavs, dtype=int), final, traj, 0.0, "repeat",
                               "idm-mobil", 8, timer.ms)

    shield = make_shield(name)
    scene = Scene.from_dict(EXAMPLE)
    result = assert_sound(shield, scene)
    assert result.actions == {"cav0": 4} and result.intervened == ["cav0"]


def test_priority_follows_the_paper():
    """Near the end of the merge lane ranks first; a short headway raises the priority; a merge-lane CAV at
    its start with no close leader ranks above a main-line CAV with no close leader (paper eq. 2-5)."""
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"] = [
        {"id": "cav0", "kind": "cav", "x": 405.0, "y": 4.0, "heading": 0.0, "speed": 20.0, "lane": ["b", "c", 1]},
        {"id": "cav1", "kind": "cav", "x": 330.0, "y": 4.0, "heading": 0.0, "speed": 20.0, "lane": ["b", "c", 1]},
        {"id": "cav2", "kind": "cav", "x": 100.0, "y": 0.0, "heading": 0.0, "speed": 20.0, "lane": ["a", "b", 0]},
        {"id": "cav3", "kind": "cav", "x": 200.0, "y": 0.0, "heading": 0.0, "speed": 20.0, "lane": ["a", "b", 0]},
        {"id": "hv0", "kind": "hv", "x": 212.0, "y": 0.0, "heading": 0.0, "speed": 20.0, "lane": ["a", "b", 0]},
    ]
    d["actions"] = {}
    scene = Scene.from_dict(d)
    p = SEMShield(noise_std=0.0).priorities(scene)
    assert p[0] > p[3] > p[1] > p[2]
    no_leader = 0.5 * -np.log(60.0 / (1.2 * 20.0))  # headway 60 m: nobody within 60 m ahead (obstacles aside)
    assert p[0] == pytest.approx(0.5 + 85 / 100 + no_leader)
    assert p[1] == pytest.approx(0.5 + 10 / 100 + no_leader)
    assert p[3] == pytest.approx(0.5 * -np.log(12.0 / 24.0))
    assert p[2] == pytest.approx(no_leader)
    assert merge_lanes(scene.road).tolist() == [k == ("b", "c", 1) for k in scene.road.lane_keys]


def test_seeded_noise_is_reproducible():
    scene = Scene.from_dict(EXAMPLE)
    a = [SEMShield(seed=3).priorities(scene) for _ in range(2)]
    s = SEMShield(seed=3)
    assert np.array_equal(a[0], a[1]) and np.array_equal(s.priorities(scene), a[0])
    assert not np.array_equal(s.priorities(scene), a[0])


def test_unsafe_merge_is_replaced_and_reverified():
    """A CAV at the end of the merge lane proposing IDLE drives into the obstacle; the SEM replaces it."""
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"] = [{"id": "cav0", "kind": "cav", "x": 395.0, "y": 4.0, "heading": 0.0, "speed": 25.0,
                      "lane": ["b", "c", 1]}]
    d["actions"] = {"cav0": 1}
    scene = Scene.from_dict(d)
    result = make_shield("sem").correct(scene)
    assert result.intervened == ["cav0"] and result.actions["cav0"] in (0, 4)
    assert result.certified == result.certificates["cav0"].certified
    if not result.certified:
        assert result.certificates["cav0"].fallback.startswith("brake")


def test_no_action_is_safe_so_the_fallback_brakes_and_says_so():
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"] = [
        {"id": "cav0", "kind": "cav", "x": 300.0, "y": 0.0, "heading": 0.0, "speed": 30.0, "lane": ["a", "b", 0],
         "target_speed": 30.0},
        {"id": "hv0", "kind": "hv", "x": 309.0, "y": 0.0, "heading": 0.0, "speed": 0.0, "lane": ["a", "b", 0],
         "target_speed": 0.0, "crashed": True},
    ]
    d["actions"] = {"cav0": 3}
    scene = Scene.from_dict(d)
    brake = make_shield("sem").correct(scene)
    assert not brake.certified and brake.actions["cav0"] == 4
    assert brake.certificates["cav0"].fallback == "brake: SLOWER"
    assert brake.certificates["cav0"].first_conflict is not None
    paper = make_shield("sem", fallback="max-margin").correct(scene)
    assert paper.certificates["cav0"].fallback.startswith("max-margin")


def test_result_format():
    result = make_shield("sem").correct(Scene.from_dict(EXAMPLE))
    d = json.loads(json.dumps(result.to_dict(), allow_nan=False))
    assert d["schema"] == RESULT_SCHEMA and d["shield"] == "sem"
    assert set(d["trajectories"]) == {"cav0", "hv0"} and len(d["trajectories"]["cav0"]) == 25
    assert d["obstacles"] == [{"x": 420.0, "y": 4.0, "heading": 0.0, "length": 2.0, "width": 2.0}]
    assert set(d["agents"]["cav0"]) >= {"certified", "min_margin", "fallback"}
    assert d["dt"] == pytest.approx(1 / 15)


def test_none_shield_changes_and_certifies_nothing():
    scene = Scene.from_dict(EXAMPLE)
    for config in ({}, {"rollout": False}):
        result = make_shield("none", **config).correct(scene, {"cav0": 2})
        assert result.actions == {"cav0": 2} and result.intervened == [] and not result.certified
        json.dumps(result.to_dict(), allow_nan=False)


def test_registry_and_config_errors_name_the_key():
    assert {"none", "sem"} <= set(registered_shields())
    with pytest.raises(ValueError, match="shield: unknown shield"):
        make_shield("telepathy")
    for config, key in (({"horizon": 0}, "horizon"), ({"safety_distance": -1}, "safety_distance"),
                        ({"fallback": "pray"}, "fallback"), ({"prediction_model": "x"}, "prediction_model"),
                        ({"intent_model": "x"}, "intent_model"), ({"alpha": (1, 2)}, "alpha"),
                        ({"horizn": 8}, "horizn"), ({"seed": 1.5}, "seed")):
        with pytest.raises(ValueError, match=f"^{key}:"):
            make_shield("sem", **config)


def test_constant_velocity_prediction_is_declared_and_used():
    scene = Scene.from_dict(EXAMPLE)
    result = make_shield("sem", prediction_model="constant-velocity").correct(scene)
    assert result.prediction_model == "constant-velocity"
    hv = result.trajectories.states[1]
    np.testing.assert_allclose(hv[:, 3], 26.0)


# ------------------------------------------------------------------ the wrapper

ENVS = [
    ("shieldpis/Merge-v0", {"mode": "hard"}),
    ("merge-v0", {}),
    ("highway-v0", {"lanes_count": 3, "vehicles_count": 10}),
    ("highway-v0", {"lanes_count": 3, "vehicles_count": 10, "controlled_vehicles": 2,
                    "action": {"type": "MultiAgentAction", "action_config": {"type": "DiscreteMetaAction"}},
                    "observation": {"type": "MultiAgentObservation", "observation_config": {"type": "Kinematics"}}}),
]


@pytest.mark.parametrize("env_id, config", ENVS, ids=["ours-hard", "merge-v0", "highway-v0", "highway-v0-ma"])
def test_wrapper_corrects_and_reports(env_id, config):
    env = ShieldWrapper(gym.make(env_id, config=config), make_shield("sem"))
    _, _ = env.reset(seed=2)
    base = env.unwrapped
    assert env.shield.frames_per_decision == base.config["simulation_frequency"] // base.config["policy_frequency"]
    rng = np.random.default_rng(0)
    multi = isinstance(env.action_space, gym.spaces.Tuple)
    for _ in range(4):
        action = tuple(int(a) for a in rng.integers(0, 5, len(env.action_space))) if multi else int(rng.integers(5))
        expected = env.correct(action)
        _, _, terminated, truncated, info = env.step(action)
        report = info["shield"]
        assert report["proposed"] == (action if multi else (action,))
        assert report["executed"] == (expected if multi else (expected,))
        assert set(report) >= {"intervened", "certified", "min_margins", "time_ms", "fallbacks"}
        if terminated or truncated:
            break


def test_wrapper_refuses_bad_actions_and_envs():
    env = ShieldWrapper(gym.make(shieldpis.ENV_ID, config={"n_cavs": 2}), "sem")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action: expected 2"):
        env.step((1,))
    with pytest.raises(ValueError, match=r"action\[1\]"):
        env.step((1, 7))
    continuous = gym.make("highway-v0", config={"action": {"type": "ContinuousAction"}})
    with pytest.raises(ValueError, match="env: the shield needs DiscreteMetaAction"):
        ShieldWrapper(continuous, "sem")


def test_closed_loop_no_certified_cav_crashes():
    """Closed loop on the reference env, whose HVs move exactly as the idm-mobil prediction (our models are
    highway-env's, bit for bit): a CAV certified at a decision never crashes during the step that follows."""
    env = ShieldWrapper(gym.make(shieldpis.ENV_ID, config={"mode": "hard"}), "sem")
    rng = np.random.default_rng(0)
    steps = certified_crashes = 0
    for seed in range(scale(6, 30, 1)):
        _, info = env.reset(seed=seed)
        for _ in range(scale(100, 100, 20)):
            action = tuple(int(rng.choice(np.flatnonzero(m))) for m in info["action_mask"])
            _, _, terminated, truncated, info = env.step(action)
            steps += 1
            certified_crashes += sum(ok and crash for ok, crash in zip(info["shield"]["certified"],
                                                                        info["agents_crashed"]))
            if terminated or truncated:
                break
    assert steps > scale(300, 1500, 10) and certified_crashes == 0


@pytest.mark.parametrize("model", ["idm-mobil", "constant-velocity"])
@pytest.mark.parametrize("name", ["sem", "fcl"])
def test_a_cav_driving_into_the_merge_lane_end_is_never_certified(name, model):
    """A CAV on the merge lane 12 m before its end at 20 m/s, every available action: whatever the shield
    decides, a certificate is sound (python-fcl, the obstacle included), and only LANE_LEFT, which leaves
    the lane before its end, is ever certified. Under constant velocity nothing crashes in the prediction,
    so only the geometric check against the obstacle stands between the CAV and a false certificate."""
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"] = [{"id": "cav0", "kind": "cav", "x": 403.0, "y": 4.0, "heading": 0.0, "speed": 20.0,
                      "lane": ["b", "c", 1], "target_speed": 20.0}]
    d["actions"] = {}
    scene = Scene.from_dict(d)
    shield = make_shield(name, prediction_model=model)
    for code in range(5):
        result = assert_sound(shield, scene, {"cav0": code})
        assert not result.certified or result.actions == {"cav0": 0}  # only LANE_LEFT clears the obstacle
    assert shield.correct(scene, {"cav0": 0}).certified


@pytest.mark.parametrize("name", ["sem", "fcl"])
def test_a_contact_that_starts_at_the_last_sample_is_a_conflict(name):
    """A CAV at 25 m/s closing on an HV at a constant 15 m/s, 15.5 m bumper to bumper: the boxes are 0.17 m
    apart at sample 23 and overlap at sample 24, the last of the horizon. Under constant velocity (no crash
    rule), that last sample alone makes IDLE a conflict: the certificate of IDLE's roll-out says so, and the
    shield replaces IDLE by a certified action (it judges candidates over the whole horizon)."""
    from shieldpis.predict import Trajectories, rollout_action_sets
    from shieldpis.shields.base import certify_trajectories

    scene = _scene([_cav(100.0, 0.0, 25.0, ["a", "b", 0], target_speed=25.0),
                    _hv("hv0", 120.5, 0.0, 15.0, ["a", "b", 0])], {})
    states, crashed, targets = rollout_action_sets(scene, np.array([[1]]), "constant-velocity", 8, "repeat", 3,
                                                   1 / 15, None)
    gaps = states[0, 1, :, 0] - states[0, 0, :, 0] - 5.0
    assert gaps[23] > 0 > gaps[24] and not crashed.any()
    traj = Trajectories(scene.ids, states[0], crashed[0], crashed[0].astype(int), targets[0], 1 / 15, "cv")
    cert = certify_trajectories(scene, traj, 0.0)["cav0"]
    assert not cert.certified and cert.first_conflict == (24, "hv0")
    result = assert_sound(make_shield(name, prediction_model="constant-velocity"), scene, {"cav0": 1})
    assert result.certified and result.actions != {"cav0": 1}  # replaced (a slower set-point is safe)
