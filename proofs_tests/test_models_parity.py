"""Our vectorised models against highway-env 1.12.1's own vehicles, sample by sample.

The reference is :func:`shieldpis.envs.adapters.rollout_highway_env`: the same scene rebuilt as highway-env
vehicles, ``vehicle.act(action)`` at each decision and ``road.act(); road.step(1/15)`` at each sample (its
own tests show that it continues a running env exactly). Our side is :func:`shieldpis.predict.joint_rollout`.
"""

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import shieldpis
from proofs_tests.conftest import at_least
from shieldpis import Scene
from shieldpis.envs.adapters import rollout_highway_env
from shieldpis.predict import joint_rollout
from shieldpis.testing import scenes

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


@st.composite
def scenes_with_actions(draw):
    scene = draw(scenes(min_cavs=1, max_cavs=6, max_hvs=6))
    codes = draw(st.lists(st.integers(0, 4), min_size=HORIZON * scene.n_cavs, max_size=HORIZON * scene.n_cavs))
    return scene, np.array(codes, dtype=np.int64).reshape(HORIZON, scene.n_cavs)


@settings(max_examples=at_least(500), deadline=None)
@given(scenes_with_actions())
def test_joint_rollout_equals_highway_env_on_random_scenes(case):
    scene, actions = case
    assert_same_rollout(joint_rollout(scene, actions, HORIZON), rollout_highway_env(scene, actions, HORIZON))


@settings(max_examples=at_least(60), deadline=None)
@given(scenes(min_cavs=1, max_cavs=4, max_hvs=6), st.sampled_from(["repeat", "once"]), st.integers(0, 4))
def test_intent_models_match_highway_env(scene, model, code):
    expected = np.full((HORIZON, scene.n_cavs), code)
    if model == "once":
        expected[1:] = 1
    ours = joint_rollout(scene, {cid: code for cid in scene.cav_ids}, HORIZON, intent_model=model)
    assert_same_rollout(ours, rollout_highway_env(scene, expected, HORIZON))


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
    assert_same_rollout(ours, rollout_highway_env(scene, actions, HORIZON))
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
