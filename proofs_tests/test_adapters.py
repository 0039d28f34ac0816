"""Scenes rebuilt on highway-env (``shieldpis.envs.adapters``) continue exactly as the running env.

Three statements, on the real highway-env 1.12.1:

- a scene put on a highway-env road and read back is the same scene (Hypothesis scenes, env snapshots);
- a snapshot of a reference-env episode rolled out by :func:`rollout_highway_env` is, at every decision, the
  env stepped with the same actions (crashes and lane changes under way included);
- bad ``actions`` are refused with a ``ValueError`` naming them.
"""

from __future__ import annotations

import math
from functools import cache
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
from highway_env.vehicle.behavior import AggressiveVehicle, DefensiveVehicle, IDMVehicle
from highway_env.vehicle.controller import MDPVehicle
from hypothesis import given

import shieldpis  # noqa: F401  (registers shieldpis/Merge-v0)
from shieldpis import Scene
from shieldpis.envs.adapters import (
    ACTION_NAMES,
    DT,
    FRAMES_PER_DECISION,
    action_schedule,
    rollout_env_deepcopy,
    rollout_highway_env,
    scene_to_highway_env,
)
from shieldpis.testing import scenes

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
MERGE_LANE = ("b", "c", 1)
MODES = ("easy", "hard")
TRAFFIC = ("homogeneous", "heterogeneous", "released")
SEEDS = (0, 1, 2)
N_DECISIONS = 8
# The adapter replays highway-env's own float operations in the env's order, so the states match bit for
# bit in practice; 1e-9 (m, rad, m/s) is the bound stated for the match, far below any physical effect.
STATE_ATOL = 1e-9
ACTION_PROBABILITIES = (0.25, 0.35, 0.1, 0.15, 0.15)  # LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER
VEHICLE_FIELDS = ("is_cav", "x", "y", "heading", "speed", "length", "width", "lane", "target_lane", "target_speed",
                  "style", "crashed", "lane_change_timer", "delta", "impact_x", "impact_y")


# -------------------------------------------------------------------- helpers


def as_env(road, cavs) -> SimpleNamespace:
    """What Scene.from_highway_env reads of an env: its road and its controlled vehicles."""
    return SimpleNamespace(road=road, controlled_vehicles=cavs)


def cavs_first(scene: Scene) -> Scene:
    """The scene as Scene.from_highway_env names it: road order kept, CAVs renamed cav0.. and HVs hv0.., each
    in scene order."""
    order = np.arange(scene.n_vehicles)
    names = {scene.ids[i]: f"cav{n}" for n, i in enumerate(scene.cav_indices)}
    names.update({scene.ids[i]: f"hv{n}" for n, i in enumerate(scene.hv_indices)})
    return Scene(road=scene.road, ids=tuple(names[scene.ids[i]] for i in order),
                 actions={names[k]: a for k, a in scene.actions.items()},
                 cav_target_speeds=scene.cav_target_speeds, meta=scene.meta,
                 **{name: getattr(scene, name)[order] for name in VEHICLE_FIELDS})


def boundary_state(scene: Scene) -> np.ndarray:
    """(V, 4) x, y, heading, speed."""
    return np.stack([scene.x, scene.y, scene.heading, scene.speed], axis=-1)


def policy(env, rng: np.random.Generator) -> tuple[int, ...]:
    """Random meta-actions; a CAV on the merge lane steers left one time in two (a lane change under way)."""
    codes = rng.choice(5, size=len(env.unwrapped.controlled_vehicles), p=ACTION_PROBABILITIES)
    for i, cav in enumerate(env.unwrapped.controlled_vehicles):
        if cav.lane_index == MERGE_LANE and rng.random() < 0.5:
            codes[i] = LANE_LEFT
    return tuple(int(a) for a in codes)


@cache
def episode(mode: str, traffic: str, seed: int):
    """A reference-env episode: warm-up with :func:`policy`, a snapshot, then N_DECISIONS env steps.

    Returns (snapshot, actions (N, C), boundary scenes after each of the N steps, deepcopy roll-out taken
    at the snapshot)."""
    env = gym.make("shieldpis/Merge-v0", config={"mode": mode, "traffic": traffic})
    env.reset(seed=seed)
    rng = np.random.default_rng(1000 + seed)
    warmup = 15 + 8 * seed + (10 if mode == "easy" else 0)  # [decisions] far enough for ramp CAVs to merge
    for _ in range(warmup):
        env.step(policy(env, rng))
    snapshot = Scene.from_highway_env(env)
    actions = []
    for _ in range(N_DECISIONS):  # drawn ahead, from the snapshot's lanes
        actions.append(policy(env, rng))
    actions = np.array(actions, dtype=np.int64).reshape(N_DECISIONS, -1)
    copied = rollout_env_deepcopy(env, actions, n_decisions=N_DECISIONS)
    after = []
    for k in range(N_DECISIONS):
        env.step(tuple(int(a) for a in actions[k]))
        after.append(Scene.from_highway_env(env))
    env.close()
    return snapshot, actions, after, copied


EPISODES = [(m, t, s) for m in MODES for t in TRAFFIC for s in SEEDS]


# -------------------------------------------------------------------- (a) round trip


@given(scenes())
def test_a_scene_on_highway_env_reads_back_as_itself(scene):
    road, cavs = scene_to_highway_env(scene)
    assert len(road.vehicles) == scene.n_vehicles
    assert [v.position.tolist() for v in road.vehicles] == scene.positions.tolist()  # scene order
    assert [road.vehicles.index(c) for c in cavs] == scene.cav_indices.tolist()  # CAV order
    read = Scene.from_highway_env(as_env(road, cavs), actions=cavs_first(scene).actions)
    assert read == cavs_first(scene)


@given(scenes(min_hvs=1))
def test_vehicle_classes_follow_the_scene(scene):
    road, cavs = scene_to_highway_env(scene)
    classes = (IDMVehicle, AggressiveVehicle, DefensiveVehicle)
    for i, vehicle in enumerate(road.vehicles):
        expected = MDPVehicle if scene.is_cav[i] else classes[scene.style[i]]
        assert type(vehicle) is expected
        assert vehicle.route is None
        if scene.is_cav[i]:
            assert vehicle.target_speeds[vehicle.speed_index] == scene.target_speed[i]
        assert vehicle.diagonal == np.sqrt(vehicle.LENGTH**2 + vehicle.WIDTH**2)


def test_values_highway_env_constructors_would_replace_are_kept():
    """IDMVehicle does ``timer or default`` and ControlledVehicle ``target_speed or speed``; a lane index
    is kept even where it is not the closest lane."""
    scene = Scene.from_dict({
        "schema": "shieldpis.scene/1", "road": "paper-merge",
        "vehicles": [
            {"id": "h", "kind": "hv", "x": 340.0, "y": 0.5, "heading": 0.0, "speed": 20.0, "lane": ["b", "c", 1],
             "target_lane": ["b", "c", 0], "target_speed": 0.0, "lane_change_timer": 0.0, "delta": 3.5},
            {"id": "c", "kind": "cav", "x": 300.0, "y": 0.0, "heading": 0.0, "speed": 12.0, "lane": ["a", "b", 0],
             "target_speed": 30.0, "length": 4.5, "width": 1.8, "impact": [0.25, -0.5]},
        ],
    })
    road, (cav,) = scene_to_highway_env(scene)
    hv = road.vehicles[0]
    assert (hv.timer, hv.target_speed, hv.DELTA, hv.lane_index) == (0.0, 0.0, 3.5, ("b", "c", 1))
    assert hv.lane is road.network.get_lane(("b", "c", 1))
    assert hv.target_lane_index == ("b", "c", 0)
    assert "DELTA" in vars(hv) and "DELTA" not in vars(cav)
    assert (cav.target_speed, cav.speed_index, cav.LENGTH, cav.WIDTH) == (30.0, 4, 4.5, 1.8)
    assert cav.diagonal == math.sqrt(4.5**2 + 1.8**2)
    assert cav.impact.tolist() == [0.25, -0.5] and hv.impact is None


@pytest.mark.parametrize("mode, traffic, seed", EPISODES)
def test_an_env_snapshot_reads_back_as_itself(mode, traffic, seed):
    snapshot = episode(mode, traffic, seed)[0]
    assert Scene.from_highway_env(as_env(*scene_to_highway_env(snapshot))) == snapshot


@given(scenes().map(cavs_first))
def test_a_snapshot_of_a_rebuilt_road_continues_as_it(scene):
    """Build, simulate one decision by hand, snapshot, roll out one more decision: the same as two
    decisions in one go, on arbitrary scenes (crashed, pending impacts, lane changes, odd sizes)."""
    both = rollout_highway_env(scene, None, n_decisions=2)
    road, cavs = scene_to_highway_env(scene)
    for cav, code in zip(cavs, scene.action_array()):
        cav.act(ACTION_NAMES[int(code)])
    for _ in range(FRAMES_PER_DECISION):
        road.act()
        road.step(DT)
    middle = Scene.from_highway_env(as_env(road, cavs), actions=scene.actions)
    second = rollout_highway_env(middle, None, n_decisions=1)
    f = FRAMES_PER_DECISION
    assert np.array_equal(second.states, both.states[:, f:])
    assert np.array_equal(second.crashed, both.crashed[:, f:])
    assert np.array_equal(second.lane, both.lane[:, f:])
    assert np.array_equal(second.target_lane, both.target_lane[:, f:])
    assert np.array_equal(second.target_speed, both.target_speed[:, f:])


# -------------------------------------------------------------------- (b) roll-outs reproduce the env


@pytest.mark.parametrize("mode, traffic, seed", EPISODES)
def test_rollout_of_a_snapshot_is_the_env_stepped_with_the_same_actions(mode, traffic, seed):
    snapshot, actions, after, _ = episode(mode, traffic, seed)
    rollout = rollout_highway_env(snapshot, actions, n_decisions=N_DECISIONS)
    at = rollout.at_decisions
    assert np.array_equal(rollout.states[:, 0], boundary_state(snapshot))
    expected = np.stack([boundary_state(s) for s in after], axis=1)  # (V, N, 4)
    np.testing.assert_allclose(rollout.states[:, at][:, 1:], expected, rtol=0, atol=STATE_ATOL)
    assert np.array_equal(rollout.crashed[:, at][:, 1:], np.stack([s.crashed for s in after], axis=1))
    assert np.array_equal(rollout.lane[:, at][:, 1:], np.stack([s.lane for s in after], axis=1))
    assert np.array_equal(rollout.target_lane[:, at][:, 1:], np.stack([s.target_lane for s in after], axis=1))
    assert np.array_equal(rollout.target_speed[:, at][:, 1:], np.stack([s.target_speed for s in after], axis=1))


@pytest.mark.parametrize("mode, traffic, seed", EPISODES[::4])
def test_deepcopy_rollout_is_the_adapter_rollout(mode, traffic, seed):
    snapshot, actions, _, copied = episode(mode, traffic, seed)
    rollout = rollout_highway_env(snapshot, actions, n_decisions=N_DECISIONS)
    for name in ("states", "crashed", "lane", "target_lane", "target_speed"):
        assert np.array_equal(getattr(copied, name), getattr(rollout, name)), name
    assert copied.dt == rollout.dt == DT


def test_the_episodes_cover_crashes_and_lane_changes():
    """The reproduction test above is not vacuous: its episodes contain vehicles crashed at the snapshot,
    crashes during the roll-out, pending impacts, and lane changes under way (also on the merge lane)."""
    crashed_before = crash_during = impact = lane_change = merge_change = 0
    for case in EPISODES:
        snapshot, actions, after, copied = episode(*case)
        crashed_before += snapshot.crashed.any()
        crash_during += (copied.crashed[:, -1] & ~snapshot.crashed).any()
        impact += (~np.isnan(snapshot.impact_x)).any()
        changing = copied.lane != copied.target_lane
        lane_change += changing.any()
        merge = snapshot.road.lane_index(MERGE_LANE)
        merge_change += (changing & (copied.lane == merge)).any()
    assert min(crashed_before, crash_during, impact, lane_change, merge_change) >= 1, (
        crashed_before, crash_during, impact, lane_change, merge_change)


def test_rollout_shapes_and_first_sample():
    snapshot = episode("hard", "heterogeneous", 0)[0]
    rollout = rollout_highway_env(snapshot, [IDLE] * snapshot.n_cavs, n_decisions=2, frames_per_decision=4, dt=0.05)
    v, t = snapshot.n_vehicles, 2 * 4
    assert rollout.states.shape == (v, t + 1, 4) and rollout.n_frames == t
    assert {a.shape for a in (rollout.crashed, rollout.lane, rollout.target_lane, rollout.target_speed)} == {(v, t + 1)}
    assert rollout.crashed.dtype == bool and rollout.lane.dtype == np.int64 and rollout.dt == 0.05
    assert np.array_equal(rollout.states[:, 0], boundary_state(snapshot))
    assert np.array_equal(rollout.lane[:, 0], snapshot.lane)
    assert np.array_equal(rollout.target_speed[:, 0], snapshot.target_speed)


def test_deepcopy_rollout_leaves_the_env_alone():
    env = gym.make("shieldpis/Merge-v0", config={"mode": "hard"})
    env.reset(seed=5)
    before = Scene.from_highway_env(env)
    rollout_env_deepcopy(env, [FASTER] * len(env.unwrapped.controlled_vehicles), n_decisions=2)
    assert Scene.from_highway_env(env) == before


# -------------------------------------------------------------------- action forms and bad input


@given(scenes(min_cavs=1, max_hvs=2))
def test_action_forms_give_the_same_schedule(scene):
    codes = [(k * 7 + 3) % 5 for k in range(scene.n_cavs)]
    by_id = dict(zip(scene.cav_ids, codes))
    schedule = action_schedule(scene.cav_ids, scene.actions, by_id, 3)
    assert np.array_equal(schedule, np.tile(codes, (3, 1)))
    assert np.array_equal(action_schedule(scene.cav_ids, scene.actions, codes, 3), schedule)
    assert np.array_equal(action_schedule(scene.cav_ids, scene.actions, np.tile(codes, (3, 1)), 3), schedule)
    # a CAV missing from the mapping takes the scene's proposed action, IDLE where none
    proposed = action_schedule(scene.cav_ids, scene.actions, {}, 1)[0]
    assert proposed.tolist() == scene.action_array().tolist()


def test_missing_cavs_take_the_proposed_action_in_the_rollout():
    snapshot = episode("hard", "homogeneous", 1)[0]
    first, *rest = snapshot.cav_ids
    scene = snapshot.with_actions({vid: FASTER for vid in rest})
    by_mapping = rollout_highway_env(scene, {first: SLOWER}, n_decisions=2)
    by_sequence = rollout_highway_env(scene, [SLOWER] + [FASTER] * len(rest), n_decisions=2)
    assert np.array_equal(by_mapping.states, by_sequence.states)


def test_per_decision_actions_are_taken_in_turn():
    snapshot = episode("easy", "homogeneous", 0)[0]
    c = snapshot.n_cavs
    schedule = np.array([[FASTER] * c, [SLOWER] * c, [IDLE] * c])
    rollout = rollout_highway_env(snapshot, schedule, n_decisions=3)
    f = FRAMES_PER_DECISION
    first = rollout_highway_env(snapshot, [FASTER] * c, n_decisions=1)
    assert np.array_equal(rollout.states[:, : f + 1], first.states)
    assert not np.array_equal(rollout.states, rollout_highway_env(snapshot, [FASTER] * c, n_decisions=3).states)


@pytest.mark.parametrize("actions", [
    [IDLE],  # too short
    [IDLE] * 4,  # too long
    [IDLE, IDLE, 5],  # code outside 0-4
    [IDLE, -1, IDLE],
    [1.0, 1.0, 1.0],  # not integers
    [True, False, True],
    np.ones((2, 3), dtype=int),  # wrong number of decisions
    np.ones((3, 2), dtype=int),  # wrong number of CAVs
    np.ones((3, 3, 1), dtype=int),
    [[1, 1, 1], [1, 1]],  # ragged
    "111",
    {"cav9": IDLE},  # no such CAV
    {"hv0": IDLE},
    {"cav0": 7},
    {"cav0": 1.0},
    {"cav0": True},
])
def test_bad_actions_are_refused_naming_actions(actions):
    snapshot = bad_actions_scene()
    with pytest.raises(ValueError, match=r"^actions"):
        rollout_highway_env(snapshot, actions, n_decisions=3)


@cache
def bad_actions_scene() -> Scene:
    env = gym.make("shieldpis/Merge-v0", config={"mode": "easy", "n_cavs": 3, "n_hvs": 1})
    env.reset(seed=0)
    return Scene.from_highway_env(env)


@pytest.mark.parametrize("kwargs, name", [
    ({"n_decisions": 0}, "n_decisions"),
    ({"n_decisions": 2.0}, "n_decisions"),
    ({"frames_per_decision": 0}, "frames_per_decision"),
    ({"dt": 0.0}, "dt"),
    ({"dt": math.inf}, "dt"),
])
def test_bad_timing_is_refused_naming_it(kwargs, name):
    with pytest.raises(ValueError, match=rf"^{name}"):
        rollout_highway_env(bad_actions_scene(), None, **kwargs)

