"""Scenes: exact JSON round trip, reading running highway-env envs, and refusing bad input by field."""

import copy
import json
import math

import gymnasium as gym
import highway_env  # noqa: F401
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shieldpis import Scene, SceneError
from shieldpis.road import Road
from shieldpis.testing import scene_dicts, scenes

EXAMPLE = {
    "schema": "shieldpis.scene/1",
    "road": "paper-merge",
    "vehicles": [
        {"id": "cav0", "kind": "cav", "x": 330.0, "y": 4.0, "heading": 0.0, "speed": 25.0,
         "length": 5.0, "width": 2.0, "lane": ["b", "c", 1], "target_speed": 25.0},
        {"id": "hv0", "kind": "hv", "style": "normal", "x": 320.0, "y": 0.0, "heading": 0.0,
         "speed": 26.0, "length": 5.0, "width": 2.0, "lane": ["b", "c", 0], "target_speed": 26.0},
    ],
    "actions": {"cav0": 0},
}


@given(scenes())
def test_json_round_trip_is_exact(scene):
    again = Scene.from_json(scene.to_json())
    assert again == scene
    assert again.to_dict() == scene.to_dict()


INLINE_ROAD = Road.from_dict({
    "lanes": [{"from": "x", "to": "y", "id": 0, "start": [0, 0], "end": [100, 20]},
              {"from": "x", "to": "y", "id": 1, "type": "sine", "start": [0, 4], "end": [100, 24],
               "amplitude": 2.0, "pulsation": 0.05, "phase": 0.3}],
    "obstacles": [{"x": 100, "y": 20}],
})


@given(scene_dicts(road=INLINE_ROAD))
def test_json_round_trip_is_exact_on_inline_roads(data):
    scene = Scene.from_dict(data)
    assert scene.road.name is None
    assert Scene.from_json(scene.to_json()) == scene


def test_file_round_trip(tmp_path):
    scene = Scene.from_dict(EXAMPLE)
    path = tmp_path / "scene.json"
    scene.to_json(path)
    assert Scene.from_json(path) == scene
    assert Scene.from_json(str(path)) == scene


def test_defaults_follow_highway_env():
    d = copy.deepcopy(EXAMPLE)
    for veh in d["vehicles"]:
        for key in ("length", "width", "target_speed"):
            veh.pop(key)
    d["vehicles"][0]["speed"] = 26.9
    scene = Scene.from_dict(d)
    assert scene.length.tolist() == [5.0, 5.0] and scene.width.tolist() == [2.0, 2.0]
    # a CAV's set-point snaps to the nearest target speed (MDPVehicle); an HV keeps its speed (IDMVehicle)
    assert scene.target_speed.tolist() == [25.0, 26.0]
    assert scene.lane.tolist() == scene.target_lane.tolist()
    assert not scene.crashed.any()
    assert scene.lane_change_timer[1] == pytest.approx((320.0 + 0.0) * math.pi % 1.0)
    assert math.isnan(scene.lane_change_timer[0])
    assert scene.action_array().tolist() == [0]
    assert Scene.from_dict({**d, "actions": {}}).action_array().tolist() == [1]  # IDLE when none proposed


def _mutated(path, value=None, delete=False):
    d = copy.deepcopy(EXAMPLE)
    *parents, last = path
    node = d
    for key in parents:
        node = node[key]
    if delete:
        del node[last]
    else:
        node[last] = value
    return d


BAD = {
    "missing field": (("vehicles", 0, "x"), None, True, "vehicles[0].x"),
    "missing schema": (("schema",), None, True, "schema"),
    "wrong schema": (("schema",), "shieldpis.scene/0", False, "schema"),
    "NaN": (("vehicles", 1, "speed"), float("nan"), False, "vehicles[1].speed"),
    "infinity": (("vehicles", 0, "y"), float("inf"), False, "vehicles[0].y"),
    "huge value": (("vehicles", 0, "x"), 1e300, False, "vehicles[0].x"),
    "negative length": (("vehicles", 1, "length"), -5.0, False, "vehicles[1].length"),
    "zero width": (("vehicles", 0, "width"), 0.0, False, "vehicles[0].width"),
    "string number": (("vehicles", 0, "heading"), "0.0", False, "vehicles[0].heading"),
    "bool number": (("vehicles", 0, "speed"), True, False, "vehicles[0].speed"),
    "unknown lane": (("vehicles", 0, "lane"), ["b", "c", 7], False, "vehicles[0].lane"),
    "malformed lane": (("vehicles", 0, "lane"), ["b", "c"], False, "vehicles[0].lane"),
    "unknown style": (("vehicles", 1, "style"), "reckless", False, "vehicles[1].style"),
    "style on a CAV": (("vehicles", 0, "style"), "normal", False, "vehicles[0].style"),
    "unknown kind": (("vehicles", 1, "kind"), "truck", False, "vehicles[1].kind"),
    "duplicate id": (("vehicles", 1, "id"), "cav0", False, "vehicles[1].id"),
    "action above 4": (("actions", "cav0"), 5, False, "actions.cav0"),
    "negative action": (("actions", "cav0"), -1, False, "actions.cav0"),
    "float action": (("actions", "cav0"), 1.0, False, "actions.cav0"),
    "action for an HV": (("actions", "hv0"), 1, False, "actions.hv0"),
    "action for nobody": (("actions", "cav9"), 1, False, "actions.cav9"),
    "CAV target speed off the grid": (("vehicles", 0, "target_speed"), 27.0, False, "vehicles[0].target_speed"),
    "unknown field": (("vehicles", 0, "spead"), 25.0, False, "vehicles[0].spead"),
    "unknown road": (("road",), "ring-road", False, "road"),
    "vehicles not a list": (("vehicles",), {"cav0": {}}, False, "vehicles"),
    "negative timer": (("vehicles", 1, "lane_change_timer"), -0.5, False, "vehicles[1].lane_change_timer"),
    "one-speed grid": (("cav_target_speeds",), [25.0], False, "cav_target_speeds"),
    "empty speed grid": (("cav_target_speeds",), [], False, "cav_target_speeds"),
    "decreasing speed grid": (("cav_target_speeds",), [30.0, 25.0], False, "cav_target_speeds"),
    "speed grid element": (("cav_target_speeds",), [20.0, "25"], False, "cav_target_speeds[1]"),
}


def test_a_cav_without_a_target_speed_snaps_to_a_grid_of_two_speeds():
    d = _mutated(("cav_target_speeds",), [20.0, 30.0])
    del d["vehicles"][0]["target_speed"]  # speed 25: between the two, the first on ties
    assert Scene.from_dict(d).target_speed[0] == 20.0


def test_the_simulator_refuses_a_speed_grid_it_cannot_index():
    from shieldpis.models import Simulator
    from shieldpis.road import paper_merge

    for grid in ([25.0], [], [30.0, 20.0], [20.0, float("nan")]):
        with pytest.raises(ValueError, match="^cav_target_speeds: must be a strictly increasing list"):
            Simulator(paper_merge(), grid)


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_refused_naming_the_field(case):
    path, value, delete, field = BAD[case]
    with pytest.raises(ValueError) as err:
        Scene.from_dict(_mutated(path, value, delete))
    assert isinstance(err.value, SceneError)
    assert err.value.field == field
    assert str(err.value).startswith(f"{field}: ")
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("text, field", [
    ("{not json", "scene"),
    ('{"schema": "shieldpis.scene/1", "road": "paper-merge", "vehicles": [{"id": "a", "kind": "cav", '
     '"x": NaN, "y": 0, "heading": 0, "speed": 1, "lane": ["a", "b", 0]}]}', "vehicles[0].x"),
    ('{"schema": "shieldpis.scene/1", "road": "paper-merge", "vehicles": [{"id": "a", "kind": "cav", '
     '"x": 1, "y": -Infinity, "heading": 0, "speed": 1, "lane": ["a", "b", 0]}]}', "vehicles[0].y"),
    ("[1, 2]", "scene"),
])
def test_bad_json_text_is_refused(tmp_path, text, field):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(SceneError) as err:
        Scene.from_json(path)
    assert err.value.field == field


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(SceneError, match="cannot read"):
        Scene.from_json(tmp_path / "nope.json")


def test_programmatic_construction_is_checked():
    scene = Scene.from_dict(EXAMPLE)
    with pytest.raises(SceneError, match=r"vehicles\[1\]\.length"):
        Scene(**{**{n: getattr(scene, n) for n in scene.__dataclass_fields__},
                 "length": np.array([5.0, -1.0])})


@pytest.mark.parametrize("env_id, config", [
    ("merge-v0", {}),
    ("highway-v0", {"lanes_count": 3, "vehicles_count": 15}),
    ("highway-v0", {"controlled_vehicles": 2, "action": {"type": "MultiAgentAction",
                                                         "action_config": {"type": "DiscreteMetaAction"}},
                    "observation": {"type": "MultiAgentObservation",
                                    "observation_config": {"type": "Kinematics"}}}),
])
def test_from_highway_env_reads_running_envs(env_id, config):
    env = gym.make(env_id, config=config)
    env.reset(seed=7)
    base = env.unwrapped
    rng = np.random.default_rng(0)
    for _ in range(5):
        action = env.action_space.sample() if not isinstance(env.action_space, gym.spaces.Tuple) else tuple(
            int(a) for a in rng.integers(0, 5, len(env.action_space)))
        env.step(action)
    scene = Scene.from_highway_env(env)
    controlled = base.controlled_vehicles
    assert scene.n_cavs == len(controlled)
    assert scene.n_vehicles == len(base.road.vehicles)
    assert scene.cav_target_speeds == tuple(float(s) for s in controlled[0].target_speeds)
    by_id = dict(zip(scene.ids, range(scene.n_vehicles)))
    others = [v for v in base.road.vehicles if v not in controlled]
    for name, veh in [*((f"cav{i}", v) for i, v in enumerate(controlled)),
                      *((f"hv{j}", v) for j, v in enumerate(others))]:
        i = by_id[name]
        assert (scene.x[i], scene.y[i]) == tuple(veh.position)
        assert (scene.heading[i], scene.speed[i], scene.target_speed[i]) == (veh.heading, veh.speed,
                                                                              veh.target_speed)
        assert scene.road.lane_keys[scene.lane[i]] == veh.lane_index
        assert scene.road.lane_keys[scene.target_lane[i]] == veh.target_lane_index
        if name.startswith("hv"):
            assert scene.lane_change_timer[i] == veh.timer and scene.delta[i] == veh.DELTA
    assert Scene.from_json(scene.to_json()) == scene
    assert [o.to_dict()["x"] for o in scene.road.obstacles] == [o.position[0] for o in base.road.objects]


def test_example_scene_matches_design_doc():
    scene = Scene.from_json(json.dumps(EXAMPLE))
    assert scene.ids == ("cav0", "hv0") and scene.cav_ids == ("cav0",)
    assert scene.style_names == (None, "normal")
    assert scene.road.lane_keys[scene.lane[0]] == ("b", "c", 1)


@pytest.mark.parametrize("mode, traffic", [("easy", "homogeneous"), ("hard", "heterogeneous"),
                                           ("hard", "released")])
def test_from_highway_env_reads_the_reference_env(mode, traffic):
    import shieldpis

    env = gym.make(shieldpis.ENV_ID, config={"mode": mode, "traffic": traffic})
    _, info = env.reset(seed=11)
    scene = Scene.from_highway_env(env)
    base = env.unwrapped
    assert scene.road.name == "paper-merge" and scene.road == Road.preset("paper-merge")
    assert scene.n_cavs == info["n_cavs"] == len(base.controlled_vehicles)
    assert list(scene.style_names[scene.n_cavs:]) == base.hv_styles
    assert scene.cav_target_speeds == (10.0, 15.0, 20.0, 25.0, 30.0)
    assert Scene.from_json(scene.to_json()) == scene


JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=20,
)


@st.composite
def corrupted_scene_dicts(draw):
    """A valid scene dict with one field somewhere replaced by arbitrary JSON, or deleted."""
    d = draw(scene_dicts(max_cavs=2, max_hvs=2))
    paths = [("schema",), ("road",), ("vehicles",), ("actions",)]
    for i, veh in enumerate(d["vehicles"]):
        paths += [("vehicles", i, key) for key in veh]
    path = draw(st.sampled_from(paths))
    node = d
    for key in path[:-1]:
        node = node[key]
    if draw(st.booleans()):
        node.pop(path[-1], None) if isinstance(node, dict) else None
    else:
        node[path[-1]] = draw(JSON)
    return d


@given(corrupted_scene_dicts())
def test_corrupted_scenes_give_a_scene_or_a_scene_error(data):
    try:
        Scene.from_dict(data)
    except SceneError as err:
        assert str(err).split(":")[0] and "\n" not in str(err)


def test_a_key_with_a_newline_gives_a_one_line_error_that_shows_the_key():
    """Found by the ``thorough`` run: an unknown road key "\\n" made a two-line SceneError. Unprintable
    characters in field paths and problems are now written as escapes."""
    base = {"schema": "shieldpis.scene/1", "road": "paper-merge", "vehicles": [], "actions": {}}
    for data, field in ((dict(base, road={"\n": None}), "road.\\n"),
                        (dict(base, actions={"a\u2028b": 0}), "actions.a\\u2028b")):
        with pytest.raises(SceneError) as err:
            Scene.from_dict(data)
        assert err.value.field == field and str(err.value).isprintable(), str(err.value)


@given(JSON)
def test_arbitrary_json_gives_a_scene_or_a_scene_error(data):
    try:
        Scene.from_dict(data)
    except SceneError:
        pass


def test_import_shieldpis_is_light():
    import subprocess
    import sys

    heavy = "('torch', 'highway_env', 'fcl', 'pandas')"
    code = f"import sys, shieldpis; print(sorted(m for m in {heavy} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
