"""Our vectorised models against highway-env 1.12.1's own vehicles, sample by sample.

The reference is :func:`shieldpis.envs.adapters.rollout_highway_env`: the same scene rebuilt as highway-env
vehicles, ``vehicle.act(action)`` at each decision and ``road.act(); road.step(1/15)`` at each sample (its
own tests show that it continues a running env exactly). Our side is :func:`shieldpis.predict.joint_rollout`.
The two agree bit for bit, ties included: scenes drawn with ties on purpose
(:func:`shieldpis.testing.tied_scene_dicts`) and named tie scenes (:data:`TIE_SCENES`). Everything here
skips, with the reason, where exact math does not hold on this machine (``shieldpis doctor``).
"""

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import shieldpis
from proofs_tests.conftest import at_least
from shieldpis import Scene
from shieldpis.doctor import exact_math
from shieldpis.envs.adapters import rollout_highway_env
from shieldpis.predict import joint_rollout
from shieldpis.testing import scenes, tied_scenes

EXACT, WHY_NOT_EXACT = exact_math()
# the compiled kernel equals highway-env only where it rounds as numpy; `shieldpis doctor` says why it does not
pytestmark = pytest.mark.skipif(not EXACT, reason=f"exact math does not hold: {WHY_NOT_EXACT}")

POS_TOL = 1e-6  # [m]  the bound; in practice the two agree to the last bit
ANGLE_TOL = 1e-6  # [rad]
HORIZON = 8
MODES = [("easy", "homogeneous"), ("easy", "heterogeneous"), ("hard", "homogeneous"), ("hard", "heterogeneous"),
         ("easy", "released"), ("hard", "released")]


def assert_same_rollout(ours, ref):
    np.testing.assert_allclose(ours.states[..., :2], ref.states[..., :2], rtol=0, atol=POS_TOL)
    np.testing.assert_allclose(ours.states[..., 2], ref.states[..., 2], rtol=0, atol=ANGLE_TOL)
    np.testing.assert_allclose(ours.states[..., 3], ref.states[..., 3], rtol=0, atol=POS_TOL)
    np.testing.assert_array_equal(ours.crashed, ref.crashed)
    np.testing.assert_array_equal(ours.lane, ref.lane)
    np.testing.assert_array_equal(ours.target_lane, ref.target_lane)


def assert_bit_identical(ours, ref):
    """The same bits at every sample (signed zeros included), and the same crash flags and lanes."""
    assert_same_rollout(ours, ref)
    differ = np.argwhere(ours.states.view(np.int64) != ref.states.view(np.int64))
    assert differ.size == 0, (f"{len(differ)} values differ in their bits, first [vehicle, sample, item] "
                              f"{differ[0].tolist()}: {ours.states[tuple(differ[0])]!r} (ours) vs "
                              f"{ref.states[tuple(differ[0])]!r}")


@st.composite
def scenes_with_actions(draw):
    scene = draw(st.one_of(scenes(min_cavs=1, max_cavs=6, max_hvs=6), tied_scenes()))
    codes = draw(st.lists(st.integers(0, 4), min_size=HORIZON * scene.n_cavs, max_size=HORIZON * scene.n_cavs))
    return scene, np.array(codes, dtype=np.int64).reshape(HORIZON, scene.n_cavs)


@settings(max_examples=at_least(500), deadline=None)
@given(scenes_with_actions())
def test_joint_rollout_equals_highway_env_on_random_scenes(case):
    scene, actions = case
    assert_bit_identical(joint_rollout(scene, actions, HORIZON), rollout_highway_env(scene, actions, HORIZON))


@settings(max_examples=at_least(200), deadline=None)
@given(tied_scenes(), st.data())
def test_joint_rollout_is_bit_identical_to_highway_env_on_tied_scenes(scene, data):
    codes = data.draw(st.lists(st.integers(0, 4), min_size=HORIZON * scene.n_cavs, max_size=HORIZON * scene.n_cavs))
    actions = np.array(codes, dtype=np.int64).reshape(HORIZON, scene.n_cavs)
    assert_bit_identical(joint_rollout(scene, actions, HORIZON), rollout_highway_env(scene, actions, HORIZON))


@settings(max_examples=at_least(60), deadline=None)
@given(st.one_of(scenes(min_cavs=1, max_cavs=4, max_hvs=6), tied_scenes()), st.sampled_from(["repeat", "once"]),
       st.integers(0, 4))
def test_intent_models_match_highway_env(scene, model, code):
    expected = np.full((HORIZON, scene.n_cavs), code)
    if model == "once":
        expected[1:] = 1
    ours = joint_rollout(scene, {cid: code for cid in scene.cav_ids}, HORIZON, intent_model=model)
    assert_bit_identical(ours, rollout_highway_env(scene, expected, HORIZON))


def _snapshot(mode, traffic, seed, warm, idle_bias=0.0):
    """The env after ``warm`` decisions of a random policy (IDLE with probability ``idle_bias``)."""
    env = gym.make(shieldpis.ENV_ID, config={"mode": mode, "traffic": traffic})
    _, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(warm):
        action = tuple(1 if rng.random() < idle_bias else int(rng.choice(np.flatnonzero(m)))
                       for m in info["action_mask"])
        _, _, terminated, _, info = env.step(action)
        if terminated:
            break
    return env, Scene.from_highway_env(env), rng


@pytest.mark.parametrize("mode, traffic", MODES)
@pytest.mark.parametrize("seed", range(6))
def test_snapshots_continue_as_the_running_env(mode, traffic, seed):
    """Mid-episode snapshots (lane changes under way, crashed vehicles, MOBIL timers) continue exactly as the
    env itself does: compared with env.step at every decision boundary."""
    env, scene, rng = _snapshot(mode, traffic, seed, warm=3 + 5 * seed, idle_bias=0.7)
    actions = rng.integers(0, 5, size=(HORIZON, scene.n_cavs))
    ours = joint_rollout(scene, actions, HORIZON)
    assert_bit_identical(ours, rollout_highway_env(scene, actions, HORIZON))
    for k in range(HORIZON):
        env.step(tuple(int(a) for a in actions[k]))
        now = Scene.from_highway_env(env)
        sample = 3 * (k + 1)
        np.testing.assert_allclose(ours.states[:, sample, 0], now.x, rtol=0, atol=POS_TOL)
        np.testing.assert_allclose(ours.states[:, sample, 1], now.y, rtol=0, atol=POS_TOL)
        np.testing.assert_allclose(ours.states[:, sample, 2], now.heading, rtol=0, atol=ANGLE_TOL)
        np.testing.assert_allclose(ours.states[:, sample, 3], now.speed, rtol=0, atol=POS_TOL)
        np.testing.assert_array_equal(ours.crashed[:, sample], now.crashed)


def test_random_scenes_cover_the_interesting_events():
    """The parity cases above are only as good as what happens in them: HV lane changes (MOBIL), lane-change
    aborts or completions, crashes, impacts, CAV lane changes and braking all occur in seeded samples."""
    rng = np.random.default_rng(0)
    seen = {"crash": 0, "hv_lane_change": 0, "cav_lane_change": 0, "hard_braking": 0}
    for seed in range(40):
        mode, traffic = MODES[seed % len(MODES)]
        _, scene, _ = _snapshot(mode, traffic, seed, warm=15 + seed % 15, idle_bias=0.8)
        actions = rng.integers(0, 5, size=(HORIZON, scene.n_cavs))
        out = joint_rollout(scene, actions, HORIZON)
        group = scene.road.road_group
        change = (group[out.target_lane[:, 1:]] == group[out.target_lane[:, :-1]]) & (
            out.target_lane[:, 1:] != out.target_lane[:, :-1])
        seen["crash"] += int((out.crashed[:, -1] & ~out.crashed[:, 0]).sum())
        seen["hv_lane_change"] += int(change[~scene.is_cav].sum())
        seen["cav_lane_change"] += int(change[scene.is_cav].sum())
        seen["hard_braking"] += int((np.diff(out.states[..., 3], axis=1) / out.dt < -4.0).any(axis=1).sum())
    print(seen)
    assert all(count > 0 for count in seen.values()), seen


# -------------------------------------------------------------------- named tie scenes, bit for bit


def _v(vid: str, x: float, y: float, lane, speed: float = 20.0, heading: float = 0.0, **extra) -> dict:
    kind = "cav" if vid.startswith("cav") else "hv"
    d = {"id": vid, "kind": kind, "x": x, "y": y, "heading": heading, "speed": speed, "lane": list(lane), **extra}
    if kind == "hv":
        d.setdefault("style", "normal")
    return d


AB, BC0, BC1, CD, JK, KB = ("a", "b", 0), ("b", "c", 0), ("b", "c", 1), ("c", "d", 0), ("j", "k", 0), ("k", "b", 0)
ZERO_HV = {"speed": 0.0, "target_speed": 0.0, "lane_change_timer": 0.0}
TIE_SCENES = {
    # the falsifying example: nine boxes on one spot, a tenth half a metre beside them
    "ten-vehicle stack": [
        _v("cav0", 0.0, 0.0, AB, 0.0), _v("cav1", 0.0, 0.0, AB, 0.0), _v("cav3", 0.0, 0.0, AB, 0.0, impact=[0.0, 0.0]),
        _v("cav4", 0.0, 0.0, AB, 0.0), _v("cav5", 0.0, 0.0, AB, 0.0), _v("hv0", 0.0, 0.0, AB, **ZERO_HV),
        _v("hv1", 0.0, 0.0, AB, **ZERO_HV), _v("hv2", 0.0, 0.0, AB, impact=[0.0, 0.0], **ZERO_HV),
        _v("cav2", 0.0, 0.5, AB, 1.0), _v("hv3", 0.0, 0.0, AB, impact=[0.0, 0.0], **ZERO_HV)],
    # a leader chosen among objects of equal s: the last in road order ahead, the first behind
    "equal x on one lane, a CAV behind": [
        _v("hv0", 100.0, 0.0, AB, 20.0), _v("hv1", 100.0, 0.0, AB, 25.0, style="aggressive"),
        _v("hv2", 100.0, 0.0, AB, 15.0, style="timid"), _v("cav0", 80.0, 0.0, AB, 25.0)],
    "equal x on one lane, the CAV among them": [
        _v("hv0", 150.0, 0.0, AB, 22.0), _v("cav0", 150.0, 0.0, AB, 22.0), _v("hv1", 150.0, 0.0, AB, 22.0),
        _v("hv2", 140.0, 0.0, AB, 22.0, style="timid")],
    # s of the ego equal to s of an object on the target lane: that object is the leader there (s <= s_v)
    "equal x on the merge lane and beside it": [
        _v("cav0", 350.0, 4.0, BC1, 20.0), _v("hv0", 350.0, 0.0, BC0, 20.0), _v("hv1", 340.0, 0.0, BC0, 20.0),
        _v("cav1", 360.0, 4.0, BC1, 20.0)],
    "equal x on the ramp and the main line": [
        _v("cav0", 100.0, 10.5, JK, 25.0), _v("hv0", 100.0, 0.0, AB, 25.0, lane_change_timer=0.0),
        _v("hv1", 100.0, 10.5, JK, 20.0, lane_change_timer=0.0)],
    # several pairs in contact in one frame: impacts of later pairs overwrite earlier ones
    "three mutually overlapping boxes": [
        _v("hv0", 200.0, 0.0, AB, 10.0), _v("cav0", 201.0, 0.3, AB, 12.0), _v("hv1", 202.0, -0.2, AB, 8.0)],
    "four overlapping rotated boxes of every kind": [
        _v("cav0", 260.0, 0.2, AB, 24.0, 0.2), _v("hv0", 260.5, 0.0, AB, 22.0, -0.1, style="aggressive"),
        _v("hv1", 259.0, 0.5, AB, 20.0, 0.05, style="timid"), _v("hv2", 261.0, -0.4, AB, 26.0, -0.15)],
    # lane boundaries: the ramp's end and the sine's start (x = 220), the sine's end, the merge lane's start
    # and a main-line segment's end (x = 320), the merge lane's end on the obstacle (x = 420)
    "x = 220 on the ramp's end": [
        _v("cav0", 220.0, 10.5, JK, 20.0), _v("hv0", 210.0, 10.5, JK, 22.0, lane_change_timer=0.0),
        _v("hv1", 220.0, 0.0, AB, 20.0)],
    "x = 220 on the sine's start": [
        _v("hv0", 220.0, 10.5, KB, 20.0, lane_change_timer=0.0), _v("cav0", 215.0, 10.5, JK, 25.0),
        _v("cav1", 220.0, 10.5, JK, 20.0)],
    "x = 320 where four lanes meet": [
        _v("cav0", 320.0, 4.0, KB, 20.0), _v("hv0", 320.0, 0.0, AB, 20.0), _v("hv1", 320.0, 4.0, BC1, 18.0),
        _v("cav1", 320.0, 0.0, BC0, 22.0)],
    "x = 420 on the obstacle": [
        _v("cav0", 420.0, 4.0, BC1, 5.0), _v("hv0", 420.0, 0.0, BC0, 20.0), _v("hv1", 420.0, 0.0, CD, 20.0),
        _v("cav1", 415.0, 4.0, BC1, 10.0)],
    # bumper to bumper: gaps of exactly 0 between boxes 5 m long
    "bumper-to-bumper queue on the main line": [
        *[_v(f"hv{k}", 300.0 - 5.0 * k, 0.0, AB, 20.0, lane_change_timer=0.0) for k in range(5)],
        _v("cav0", 275.0, 0.0, AB, 25.0), _v("cav1", 270.0, 0.0, AB, 25.0)],
    "bumper-to-bumper queue at the merge end": [
        _v("cav0", 416.5, 4.0, BC1, 3.0), _v("hv0", 411.5, 4.0, BC1, 5.0), _v("cav1", 406.5, 4.0, BC1, 8.0),
        _v("hv1", 416.5, 0.0, BC0, 20.0), _v("hv2", 411.5, 0.0, BC0, 20.0)],
    # closest-lane ties: exactly midway between two lane centres (the first lane in road order wins)
    "midway between the main line and the merge lane": [
        _v("cav0", 350.0, 2.0, BC0, 20.0), _v("hv0", 360.0, 2.0, BC1, 20.0), _v("hv1", 340.0, 0.0, BC0, 20.0)],
    "midway between the main line and the ramp": [
        _v("hv0", 100.0, 5.25, AB, 20.0), _v("cav0", 110.0, 5.25, JK, 20.0), _v("hv1", 90.0, 5.25, JK, 20.0)],
    # highway-env squares scalars with the C library's pow: LinearVehicle's feature not_zero(speed) ** 2 is an
    # ulp above speed * speed at this speed (a snapshot of the reference env, released mix, seed 58)
    "a linear HV at a speed whose square pow rounds up": [
        _v("hv0", 323.7512156492479, 3.9562976720827314, BC1, 25.705298014924548, -0.0013841630890011457,
           style="aggressive", target_speed=26.053144299320362, lane_change_timer=0.5333333333333333),
        _v("cav0", 294.56663139705523, 0.0, AB, 18.38173667697033)],
    # lane changes into each other from coincident starts
    "coincident CAVs changing lanes": [
        _v("cav0", 350.0, 4.0, BC1, 20.0), _v("cav1", 350.0, 4.0, BC1, 20.0), _v("cav2", 350.0, 0.0, BC0, 20.0),
        _v("hv0", 350.0, 0.0, BC0, 20.0)],
}


def tie_scene(name: str) -> Scene:
    return Scene.from_dict({"schema": "shieldpis.scene/1", "road": "paper-merge", "vehicles": TIE_SCENES[name]})


@pytest.mark.parametrize("code", range(5))
@pytest.mark.parametrize("name", TIE_SCENES)
def test_tie_scenes_are_bit_identical_to_highway_env(name, code):
    scene = tie_scene(name)
    actions = np.full((HORIZON, scene.n_cavs), code)
    assert_bit_identical(joint_rollout(scene, actions, HORIZON), rollout_highway_env(scene, actions, HORIZON))


def test_tie_scenes_with_mixed_actions_are_bit_identical_to_highway_env():
    """Every tie scene under a seeded per-decision schedule of all codes, on both kernels."""
    import os

    rng = np.random.default_rng(21)
    for name in TIE_SCENES:
        scene = tie_scene(name)
        actions = rng.integers(0, 5, size=(HORIZON, scene.n_cavs))
        ref = rollout_highway_env(scene, actions, HORIZON)
        for kernel in ("numpy", "auto"):
            before = os.environ.get("SHIELDPIS_KERNEL")
            os.environ["SHIELDPIS_KERNEL"] = kernel
            try:
                ours = joint_rollout(scene, actions, HORIZON)
            finally:
                if before is None:
                    del os.environ["SHIELDPIS_KERNEL"]
                else:
                    os.environ["SHIELDPIS_KERNEL"] = before
            assert_bit_identical(ours, ref)


def test_the_ten_vehicle_stack_crashes_and_separates_as_highway_env():
    """The issue's example: every CAV LANE_LEFT for 8 decisions; the stacked boxes all crash, and the box
    beside them is pushed along the axis highway-env takes (a tie of two opposite normals, settled by the
    last bit of np.dot's projections)."""
    scene = tie_scene("ten-vehicle stack")
    actions = np.zeros((HORIZON, scene.n_cavs), dtype=np.int64)
    ours, ref = joint_rollout(scene, actions, HORIZON), rollout_highway_env(scene, actions, HORIZON)
    assert ref.crashed[:, -1].all()
    assert_bit_identical(ours, ref)


def test_box_diagonals_and_squared_speeds_are_the_c_librarys_pow():
    """highway-env raises Python floats (``LENGTH**2 + WIDTH**2``, ``not_zero(speed) ** 2``): the C library's
    pow, which is not always x * x. The models take those powers as it does."""
    import math

    from shieldpis.models.collision import _pair_constants
    from shieldpis.models.neighbours import Objects
    from shieldpis.models.state import TrafficState, obstacle_lanes
    from shieldpis.rounding import pow_scalar

    lengths = np.round(np.random.default_rng(5).uniform(1.5, 6.0, 4000), 3)
    assert np.any(lengths * lengths != pow_scalar(lengths, 2.0))  # the case exists on this machine
    assert np.array_equal(pow_scalar(lengths, 2.0), [float(x) ** 2 for x in lengths.tolist()])
    assert math.pow(25.705298014924548, 2) != 25.705298014924548 * 25.705298014924548
    vehicles = [_v("cav0", 100.0, 0.0, AB, length=4.536, width=1.8), _v("hv0", 105.0, 0.0, AB, length=4.536)]
    scene = Scene.from_dict({"schema": "shieldpis.scene/1", "road": "paper-merge", "vehicles": vehicles})
    state = TrafficState.from_scene(scene)
    objects = Objects.gather(scene.road, state, obstacle_lanes(scene.road), lanes=False)
    half, _ = _pair_constants(objects, np.array([0]), np.array([1]))
    diagonal = [float(np.sqrt(length**2 + width**2)) for length, width in ((4.536, 1.8), (4.536, 2.0))]
    assert half[0, 0] == (diagonal[0] + diagonal[1]) / 2
