"""ShieldWrapper as a drop-in for policies trained elsewhere: the actions they emit, SB3 VecEnvs, horizons in
seconds, ``info["shield"]`` key by key, every registered discrete-meta-action env of highway-env (modelled or
refused by name), the brake override, and a tiny Stable-Baselines3 training run."""

from __future__ import annotations

import warnings

import gymnasium as gym
import highway_env  # noqa: F401  (registers the stock envs)
import numpy as np
import pytest
from gymnasium.envs.registration import registry
from highway_env.vehicle import behavior, controller, kinematics

import shieldpis
from shieldpis import make_shield
from shieldpis.envs import adapters
from shieldpis.scene import Scene
from shieldpis.wrappers import BRAKE_ACCELERATION, INFO_KEYS, ShieldWrapper

warnings.filterwarnings("ignore", message=".*is out of date.*")

_CLASSES = (behavior.IDMVehicle, behavior.LinearVehicle, behavior.AggressiveVehicle, behavior.DefensiveVehicle,
            controller.ControlledVehicle, controller.MDPVehicle, kinematics.Vehicle)
_CONSTANTS = {cls: {k: v for k, v in vars(cls).items() if k.isupper()} for cls in _CLASSES}


@pytest.fixture(autouse=True)
def pristine_vehicle_constants():
    """highway-env's vehicle constants as at import, before and after every test (making some envs changes them)."""

    def restore():
        for cls, values in _CONSTANTS.items():
            for k, v in values.items():
                setattr(cls, k, v)

    restore()
    yield
    restore()


def _fast(**kwargs):
    return ShieldWrapper(gym.make("highway-fast-v0"), "sem", **kwargs)


# ------------------------------------------------------------------ actions


@pytest.mark.parametrize("action", [1, np.int64(1), np.int32(1), np.array(1), np.array([1]), [1], (1,),
                                    np.array(1, dtype=np.uint8)],
                         ids=["int", "int64", "int32", "0-d", "(1,)", "list", "tuple", "0-d uint8"])
def test_single_agent_env_takes_what_policies_emit(action):
    env = _fast()
    env.reset(seed=0)
    _, _, _, _, info = env.step(action)
    assert info["shield"]["proposed"] == (1,)


@pytest.mark.parametrize("action", [(1, 3), [1, 3], np.array([1, 3]), np.array([1, 3], dtype=np.int8),
                                    (np.int64(1), np.int64(3))],
                         ids=["tuple", "list", "array", "int8 array", "tuple of numpy ints"])
def test_multi_agent_env_takes_one_code_per_controlled_vehicle(action):
    env = ShieldWrapper(gym.make(shieldpis.ENV_ID, config={"n_cavs": 2}), "sem")
    env.reset(seed=0)
    _, _, _, _, info = env.step(action)
    assert info["shield"]["proposed"] == (1, 3)


@pytest.mark.parametrize("action", [1.0, np.array(1.0), True, np.bool_(True), "1", None, np.array([[1]]),
                                    np.array([1, 2]), {"cav0": 1}, [1.5], 7, np.array(-1), [[1], [2, 3]]])
def test_anything_else_is_refused_in_one_line_naming_action(action):
    env = _fast()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"^action") as err:
        env.step(action)
    assert "\n" not in str(err.value)


def test_sb3_make_vec_env_shields_every_env():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env("highway-fast-v0", n_envs=2, seed=0, wrapper_class=ShieldWrapper,
                        wrapper_kwargs={"shield": "sem"})
    venv.reset()
    assert all(set(info["shield"]) == set(INFO_KEYS) for info in venv.reset_infos)
    _, _, _, infos = venv.step(np.array([3, 1]))
    assert [info["shield"]["proposed"] for info in infos] == [(3,), (1,)]
    venv.close()


# ------------------------------------------------------------------ horizons


def test_the_horizon_is_given_in_seconds_and_covers_them():
    fast = _fast()  # 1 decision per second
    assert (fast.horizon, fast.shield.horizon, fast.horizon_s) == (2, 2, 2.0)  # the default 1.6 s, covered
    assert _fast(horizon_s=3.0).shield.horizon == 3
    assert _fast(horizon_s=0.2).shield.horizon == 1
    ours = ShieldWrapper(gym.make(shieldpis.ENV_ID), "sem")  # 5 decisions per second: the paper's 8
    assert ours.shield.horizon == 8 and ours.horizon_s == pytest.approx(1.6)
    merge = ShieldWrapper(gym.make("merge-v0"), "qp", horizon_s=2.5)
    assert merge.shield.horizon == 3 and merge.shield._sem.horizon == 3  # the QP's SEM fallback too


def test_a_decision_count_horizon_stays_available():
    assert _fast(horizon=5).shield.horizon == 5
    assert ShieldWrapper(gym.make("highway-fast-v0"), make_shield("sem", horizon=4)).shield.horizon == 4
    assert ShieldWrapper(gym.make("highway-fast-v0"), make_shield("sem", horizon=4), horizon_s=1.6).shield.horizon == 2
    with pytest.raises(ValueError, match="^horizon_s"):
        _fast(horizon=5, horizon_s=1.0)
    with pytest.raises(ValueError, match="^horizon_s"):
        _fast(horizon_s=-1.0)
    with pytest.raises(ValueError, match="^horizon:"):
        _fast(horizon=2.5)


# ------------------------------------------------------------------ info["shield"]


PER_CAV_KEYS = ("proposed", "executed", "changed", "overridden", "intervened", "certified", "fell_back", "fallbacks",
                "brake_override", "reasons", "min_margins", "accelerations")


def _check_report(report, n):
    assert tuple(report) == INFO_KEYS
    for key in PER_CAV_KEYS:
        assert isinstance(report[key], tuple) and len(report[key]) == n, key
    assert report["changed"] == tuple(e != p for e, p in zip(report["executed"], report["proposed"]))
    assert report["overridden"] == tuple(a is not None for a in report["accelerations"])
    assert report["intervened"] == tuple(c or o for c, o in zip(report["changed"], report["overridden"]))
    assert report["fell_back"] == tuple(f is not None for f in report["fallbacks"])
    assert report["all_certified"] == all(report["certified"])
    for ok, reason in zip(report["certified"], report["reasons"]):
        assert ok == (reason is None)
    for braked, over in zip(report["brake_override"], report["overridden"]):
        assert over or not braked


@pytest.mark.parametrize("name", ["none", "sem", "fcl", "qp"])
def test_info_has_the_same_keys_from_reset_and_step_with_one_meaning_each(name):
    env = ShieldWrapper(gym.make(shieldpis.ENV_ID, config={"mode": "hard"}), name)
    _, info = env.reset(seed=1)
    report = info["shield"]
    n = len(env.unwrapped.controlled_vehicles)
    assert tuple(report) == INFO_KEYS and report["name"] == name and report["horizon"] == 8
    assert report["proposed"] == report["executed"] == report["certified"] == (None,) * n  # nothing proposed yet
    assert not any(report["changed"] + report["overridden"] + report["intervened"] + report["fell_back"])
    rng = np.random.default_rng(0)
    for _ in range(6):
        action = tuple(int(rng.choice(np.flatnonzero(m))) for m in info["action_mask"])
        _, _, terminated, truncated, info = env.step(action)
        _check_report(info["shield"], n)
        assert info["shield"]["proposed"] == action
        if name == "none":
            assert not any(info["shield"]["certified"]) and not any(info["shield"]["intervened"])
        if name == "sem":  # the SEM falls back only when no action certifies: fell back means uncertified
            assert not any(f and c for f, c in zip(info["shield"]["fell_back"], info["shield"]["certified"]))
        if terminated or truncated:
            break


# ------------------------------------------------------------------ the stock envs

DISCRETE_META_ENVS = sorted(
    eid for eid, spec in registry.items() if str(spec.entry_point).startswith("highway_env")
    and eid not in ("intersection-v1", "lane-keeping-v0") and not eid.startswith(("parking", "racetrack")))
# what the wrapper does with each (docs/dropin.md): None = supported, else the key its refusal starts with
EXPECTED = {
    "exit-v0": "enable_lane_change", "exit-v1": "neighbour_vehicles_connected_lanes",
    "highway-fast-v0": None, "highway-v0": None,
    "intersection-multi-agent-v0": "action.lateral", "intersection-multi-agent-v1": "action.lateral",
    "intersection-multi-agent-v2": "action.lateral", "intersection-v0": "action.lateral",
    "intersection-v2": "action.lateral",
    "merge-generic-v0": None, "merge-generic-v1": "neighbour_vehicles_connected_lanes",
    "merge-v0": None, "merge-v1": "neighbour_vehicles_connected_lanes",
    "roundabout-generic-v0": "route", "roundabout-generic-v1": "neighbour_vehicles_connected_lanes",
    "roundabout-v0": "route", "roundabout-v1": "neighbour_vehicles_connected_lanes",
    "two-way-v0": "enable_lane_change",
    "u-turn-v0": "route", "u-turn-v1": "neighbour_vehicles_connected_lanes",
}


def test_every_registered_discrete_meta_action_env_is_in_the_table():
    envs = [eid for eid in DISCRETE_META_ENVS
            if "DiscreteMetaAction" in repr(gym.make(eid).unwrapped.config["action"])]
    assert sorted(envs) == sorted(EXPECTED)


@pytest.mark.parametrize("env_id", sorted(EXPECTED))
def test_stock_env_is_modelled_exactly_or_refused_by_name(env_id, pristine_vehicle_constants):
    """A supported env's first predicted decision is what the env then does, to the last bit (IDLE from the
    start, so no shield decision is needed for the comparison); a refused one names the key."""
    refusal = EXPECTED[env_id]
    env = gym.make(env_id)
    if refusal is not None:
        with pytest.raises(ValueError, match=rf"^{refusal}:") as err:
            ShieldWrapper(env, "sem").reset(seed=0)
        assert "\n" not in str(err.value)
        return
    env = ShieldWrapper(env, "sem")
    env.reset(seed=0)
    n = len(env.unwrapped.controlled_vehicles)
    for _ in range(2 if env_id == "highway-v0" else 4):
        before = Scene.from_highway_env(env)
        _, _, terminated, truncated, info = env.step(1)
        after = Scene.from_highway_env(env)
        if info["shield"]["executed"] == (1,) * n and after.n_vehicles == before.n_vehicles:
            predicted = env.last_result.trajectories.states[:, env.frames_per_decision]
            np.testing.assert_array_equal(predicted, np.stack([after.x, after.y, after.heading, after.speed], -1))
        if terminated or truncated:
            break


def test_vehicle_constants_another_env_changed_are_refused(pristine_vehicle_constants):
    gym.make("intersection-v0")  # its reset sets IDMVehicle.COMFORT_ACC_MAX = 6 (and two more), process-wide
    with pytest.raises(ValueError, match=r"^IDMVehicle\.(COMFORT_ACC_MAX|COMFORT_ACC_MIN|DISTANCE_WANTED):"):
        _fast().reset(seed=0)


@pytest.mark.parametrize("config, key", [
    ({"other_vehicles_type": "highway_env.vehicle.behavior.LinearVehicle"}, "other_vehicles_type"),
    ({"neighbour_vehicles_connected_lanes": True}, "neighbour_vehicles_connected_lanes"),
    ({"manual_control": True}, "manual_control"),
    ({"action": {"type": "DiscreteMetaAction", "longitudinal": False}}, "action.longitudinal"),
    ({"some_new_key": 1}, "some_new_key"),
])
def test_config_keys_the_prediction_does_not_model_are_refused_by_name(config, key):
    with pytest.raises(ValueError, match=rf"^{key}:"):
        ShieldWrapper(gym.make("highway-fast-v0", config=config), "sem")


def test_more_controlled_vehicles_than_the_action_drives_are_refused():
    with pytest.raises(ValueError, match="^controlled_vehicles:"):
        ShieldWrapper(gym.make("highway-fast-v0", config={"controlled_vehicles": 2}), "sem").reset(seed=0)


def test_config_keys_that_are_modelled_reach_the_prediction():
    env = ShieldWrapper(gym.make("highway-fast-v0", config={"lanes_count": 5, "simulation_frequency": 10,
                                                            "policy_frequency": 2, "some_new_key": 0,
                                                            "action": {"type": "DiscreteMetaAction",
                                                                       "target_speeds": [0, 10, 20]}}),
                        "sem", allow_keys=["some_new_key"])
    env.reset(seed=0)
    scene = Scene.from_highway_env(env)
    assert scene.cav_target_speeds == (0.0, 10.0, 20.0) and scene.road.n_lanes == 5
    assert (env.shield.frames_per_decision, env.shield.dt, env.shield.horizon) == (5, 0.1, 4)
    env.step(np.array(1))


def test_hv_pairs_the_env_does_not_check_are_kept_out_of_reach(monkeypatch):
    """highway-fast-v0 skips the collision rule between HVs: a prediction where two HVs come within its reach
    is not the env's own, and certifies nobody."""
    env = _fast()
    env.reset(seed=0)
    scene = Scene.from_highway_env(env)
    unchecked = adapters.unchecked_hvs(env)
    assert unchecked.sum() == scene.n_vehicles - 1 and not unchecked[scene.cav_indices].any()
    states = np.stack([scene.x, scene.y, scene.heading, scene.speed], -1)[:, None].repeat(3, axis=1)
    assert not adapters.hv_pairs_in_reach(scene, states, unchecked, env.dt)
    h = np.flatnonzero(unchecked)[:2]
    states[h, 2, 3] = (20.0, 20.0)
    states[h[1], 2, :3] = states[h[0], 2, :3] + [5.5, 0.0, 0.0]  # 0.5 m bumper to bumper at sample 2, same speed
    assert not adapters.hv_pairs_in_reach(scene, states, unchecked, env.dt)  # the rule's look-ahead: 0 m
    states[h[0], 2, 3] = 23.0  # closing at 3 m/s: 0.6 m in one frame of 0.2 s
    assert adapters.hv_pairs_in_reach(scene, states, unchecked, env.dt)
    monkeypatch.setattr(adapters, "hv_pairs_in_reach", lambda *args: True)
    _, _, _, _, info = env.step(1)
    assert info["shield"]["certified"] == (False,) and "skips between HVs" in info["shield"]["reasons"][0]


# ------------------------------------------------------------------ the brake override


def _trapped(env):
    """The CAV at the lowest target speed (20 m/s) 40 m behind a standing HV on its lane, HVs beside it at
    20 m/s: no action of its grid is conflict-free over 2 s, and none of them brakes."""
    base = env.unwrapped
    cav = base.vehicle
    cav.speed, cav.target_speed, cav.speed_index = 20.0, 20.0, 0
    s, _ = cav.lane.local_coordinates(cav.position)
    a, b, lane_id = cav.lane_index
    n_lanes = len(base.road.network.graph[a][b])
    spots = [(lane_id, 40.0, 0.0)] + [(k, ds, 20.0) for k in (lane_id - 1, lane_id + 1) if 0 <= k < n_lanes
                                      for ds in (0.0, 8.0)]
    others = [v for v in base.road.vehicles if v is not cav]
    for v, (k, ds, speed) in zip(others, spots):
        v.lane_index = v.target_lane_index = (a, b, k)
        v.lane = base.road.network.get_lane((a, b, k))
        v.position, v.heading = v.lane.position(s + ds, 0.0), v.lane.heading_at(s + ds)
        v.speed = v.target_speed = speed
    for k, v in enumerate(others[len(spots):]):
        v.position = cav.position + [1000.0 + 30.0 * k, 0.0]  # out of the way


def test_the_wrapper_brakes_where_the_action_grid_cannot():
    env = _fast()
    env.reset(seed=0)
    _trapped(env)
    _, _, _, _, info = env.step(1)
    report = info["shield"]
    assert report["fell_back"] == (True,) and report["certified"] == (False,)
    assert report["brake_override"] == (True,) and report["overridden"] == (True,) and report["intervened"][0]
    assert "brake override" in report["fallbacks"][0]
    assert max(report["accelerations"][0]) <= BRAKE_ACCELERATION + 1e-9
    assert env.unwrapped.vehicle.speed < 16.0  # the speed controller alone holds 20 m/s
    plain = _fast(brake_override=False)
    plain.reset(seed=0)
    _trapped(plain)
    _, _, _, _, info = plain.step(1)
    assert info["shield"]["brake_override"] == (False,) and info["shield"]["accelerations"] == (None,)
    assert plain.unwrapped.vehicle.speed == pytest.approx(20.0, abs=0.5)


def test_the_reference_env_keeps_its_shield_without_the_brake_override():
    assert not ShieldWrapper(gym.make(shieldpis.ENV_ID), "sem").brake_override
    assert ShieldWrapper(gym.make(shieldpis.ENV_ID), "sem", brake_override=True).brake_override


# ------------------------------------------------------------------ Stable-Baselines3


def test_a_tiny_sb3_training_run_drives_the_shielded_env():
    """A DQN trained a few hundred steps on the shielded stock env, then its 0-d actions stepped as they come."""
    pytest.importorskip("stable_baselines3")
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(1)
    venv = make_vec_env("highway-fast-v0", n_envs=1, seed=0, wrapper_class=ShieldWrapper,
                        wrapper_kwargs={"shield": "sem"})
    model = DQN("MlpPolicy", venv, learning_starts=50, buffer_size=500, batch_size=16, seed=0,
                policy_kwargs={"net_arch": [32]})
    model.learn(total_timesteps=120)
    env = _fast()
    obs, _ = env.reset(seed=3)
    for _ in range(3):
        action, _ = model.predict(obs, deterministic=True)
        assert isinstance(action, np.ndarray) and action.shape == ()
        obs, _, terminated, truncated, info = env.step(action)
        assert info["shield"]["proposed"] == (int(action),)
        if terminated or truncated:
            break
