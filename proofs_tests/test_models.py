"""The IGM, the prediction models and the roll-out API: shapes, semantics and bad input."""

import copy
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from proofs_tests.conftest import at_least
from shieldpis import Scene
from shieldpis.envs.adapters import rollout_highway_env
from shieldpis.intent import intents
from shieldpis.predict import joint_rollout, make_prediction_model
from shieldpis.testing import scenes

from .test_scene import EXAMPLE

T = 8 * 3 + 1  # samples of the default horizon


def _only(scene: Scene, keep, obstacles=True) -> Scene:
    d = scene.to_dict()
    if not obstacles:
        d["road"] = {"lanes": [lane.to_dict() for lane in scene.road.lanes], "obstacles": []}
    d["vehicles"] = [veh for veh in d["vehicles"] if veh["id"] in keep]
    d["actions"] = {k: a for k, a in d["actions"].items() if k in keep}
    return Scene.from_dict(d)


@settings(max_examples=at_least(80), deadline=None)
@given(scenes(min_cavs=1, max_cavs=4, max_hvs=2), st.sampled_from(["repeat", "once"]))
def test_intent_is_the_cav_driving_alone(scene, model):
    """An intent is the CAV's own roll-out: equal to highway-env rolling that CAV alone on the road (without
    the road's obstacle: an intent ignores collisions)."""
    out = intents(scene, model=model)
    assert out.states.shape == (scene.n_cavs, 5, T, 4)
    for c, cid in enumerate(scene.cav_ids):
        alone = _only(scene, {cid}, obstacles=False)
        for k, code in enumerate(out.candidates[c]):
            schedule = np.full((8, 1), code if model == "repeat" else 1)
            schedule[0] = code
            ref = rollout_highway_env(alone, schedule)
            np.testing.assert_allclose(out.states[c, k], ref.states[0], rtol=0, atol=1e-9)


def test_intents_sample_zero_is_the_scene_and_models_differ():
    scene = Scene.from_dict({**EXAMPLE, "vehicles": [{**EXAMPLE["vehicles"][0], "speed": 10.0,
                                                       "target_speed": 10.0}]})
    repeat, once = intents(scene, model="repeat"), intents(scene, model="once")
    np.testing.assert_array_equal(repeat.states[:, :, 0], np.broadcast_to([330.0, 4.0, 0.0, 10.0], (1, 5, 4)))
    faster_repeat, faster_once = repeat.of("cav0", 3), once.of("cav0", 3)
    assert faster_repeat[-1, 3] > faster_once[-1, 3] + 2  # FASTER re-issued ratchets the set-point up
    assert repeat.target_speed[0, 3, -1] >= 25.0 and once.target_speed[0, 3, -1] == 15.0
    assert faster_once[-1, 1] == pytest.approx(4.0)  # no lane change
    left = repeat.of("cav0", 0)
    assert left[-1, 1] < 2.0  # LANE_LEFT from the merge lane heads for the main line (y = 0)


def test_intents_of_chosen_candidates():
    scene = Scene.from_dict(EXAMPLE)
    out = intents(scene, candidates={"cav0": [1, 4]})
    assert out.candidates.tolist() == [[1, 4]]
    with pytest.raises(KeyError):
        out.of("cav0", 3)
    with pytest.raises(ValueError, match="candidates.cav0"):
        intents(scene, candidates={"cav0": [7]})
    with pytest.raises(ValueError, match="candidates.hv0"):
        intents(scene, candidates={"hv0": [1]})
    for bad in (0, 2.5, True, "8"):  # not a positive integer (a float or a bool is refused, not truncated)
        with pytest.raises(ValueError, match="horizon"):
            intents(scene, horizon=bad)
    with pytest.raises(ValueError, match="intent_model"):
        intents(scene, model="sometimes")


@settings(max_examples=at_least(40), deadline=None)
@given(scenes(min_cavs=0, max_cavs=3, max_hvs=4))
def test_prediction_models(scene):
    cv = make_prediction_model("constant-velocity").predict(scene)
    im = make_prediction_model("idm-mobil").predict(scene)
    assert cv.states.shape == im.states.shape == (scene.n_vehicles, T, 4)
    np.testing.assert_array_equal(im.states, joint_rollout(scene).states)
    for i in scene.hv_indices:
        t = np.arange(T) * cv.dt
        np.testing.assert_allclose(cv.states[i, :, 0], scene.x[i] + scene.speed[i] * np.cos(scene.heading[i]) * t)
        assert np.all(cv.states[i, :, 3] == scene.speed[i])
    if scene.n_cavs:
        own = intents(scene, candidates={cid: [a] for cid, a in zip(scene.cav_ids, scene.action_array())})
        np.testing.assert_array_equal(cv.states[scene.cav_indices], own.states[:, 0])
    with pytest.raises(ValueError, match="prediction_model"):
        make_prediction_model("psychic")


def test_result_format_of_trajectories():
    out = joint_rollout(Scene.from_dict(EXAMPLE))
    d = out.to_dict()
    assert set(d) == {"cav0", "hv0"} and len(d["cav0"]) == T and len(d["cav0"][0]) == 4
    json.dumps(d)


# ------------------------------------------------------------------ bad and degenerate input


def test_nan_state_is_refused_by_the_scene():
    bad = copy.deepcopy(EXAMPLE)
    bad["vehicles"][1]["x"] = float("nan")
    with pytest.raises(ValueError, match=r"vehicles\[1\]\.x"):
        Scene.from_dict(bad)


def test_zero_speed_gives_a_defined_result():
    d = copy.deepcopy(EXAMPLE)
    for veh in d["vehicles"]:
        veh["speed"] = 0.0
    d["vehicles"][0]["target_speed"] = 10.0
    d["vehicles"][1]["target_speed"] = 0.0
    scene = Scene.from_dict(d)
    out = joint_rollout(scene, {"cav0": 0})
    assert np.all(np.isfinite(out.states))
    np.testing.assert_array_equal(out.states, rollout_highway_env(scene, {"cav0": 0}).states)


def test_vehicles_off_every_lane_give_a_defined_result():
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"][0].update(x=-300.0, y=60.0)
    d["vehicles"][1].update(x=900.0, y=-40.0, heading=2.0)
    scene = Scene.from_dict(d)
    out = joint_rollout(scene, {"cav0": 2})
    assert np.all(np.isfinite(out.states))
    np.testing.assert_allclose(out.states, rollout_highway_env(scene, {"cav0": 2}).states, rtol=0, atol=1e-9)


def test_empty_scene_and_hv_only_scene():
    empty = Scene.from_dict({**EXAMPLE, "vehicles": [], "actions": {}})
    out = joint_rollout(empty)
    assert out.states.shape == (0, T, 4) and out.ids == ()
    assert intents(empty).states.shape == (0, 5, T, 4)
    assert make_prediction_model("constant-velocity").predict(empty).states.shape == (0, T, 4)
    hv_only = Scene.from_dict({**EXAMPLE, "vehicles": [EXAMPLE["vehicles"][1]], "actions": {}})
    out = joint_rollout(hv_only)
    np.testing.assert_array_equal(out.states, rollout_highway_env(hv_only).states)
    assert intents(hv_only).states.shape == (0, 5, T, 4)


@pytest.mark.parametrize("actions, field", [
    ({"cav9": 1}, "actions.cav9"), ({"cav0": 5}, "actions.cav0"), ([1, 1], "actions"), ([True], r"actions\[0\]"),
    (np.zeros((3, 1), dtype=int), "actions"), (np.full((8, 1), 9), "actions"),
])
def test_bad_actions_are_refused(actions, field):
    with pytest.raises(ValueError, match=field):
        joint_rollout(Scene.from_dict(EXAMPLE), actions)


def test_bad_accelerations_and_horizon_are_refused():
    scene = Scene.from_dict(EXAMPLE)
    with pytest.raises(ValueError, match="accelerations.cav0"):
        joint_rollout(scene, accelerations={"cav0": [0.0] * 3})
    with pytest.raises(ValueError, match="accelerations.hv0"):
        joint_rollout(scene, accelerations={"hv0": [0.0] * 24})
    with pytest.raises(ValueError, match="horizon"):
        joint_rollout(scene, horizon=-1)


def test_acceleration_override_replaces_the_speed_controller():
    scene = Scene.from_dict(EXAMPLE)
    out = joint_rollout(scene, {"cav0": 3}, accelerations={"cav0": [-2.0] * 24})
    speeds = out.states[0, :, 3]
    np.testing.assert_allclose(np.diff(speeds), -2.0 / 15, atol=1e-12)
