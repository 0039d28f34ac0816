"""Tests of the paper-merge reference env (``shieldpis.envs.highway_merge``) and its PettingZoo view.

Everything runs on the real highway-env 1.12.1; nothing is mocked.
"""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from highway_env.envs.common.observation import MultiAgentObservation
from highway_env.road.lane import LineType, SineLane, StraightLane
from highway_env.vehicle.behavior import AggressiveVehicle, DefensiveVehicle, IDMVehicle
from highway_env.vehicle.controller import MDPVehicle
from highway_env.vehicle.objects import Obstacle
from pettingzoo.test import parallel_api_test

import shieldpis
from shieldpis.envs.highway_merge import HV_STYLES, PaperMergeEnv
from shieldpis.envs.pettingzoo import PaperMergeParallelEnv, parallel_env

C, S, N = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
MAIN, RAMP, MERGE = ("a", "b", 0), ("j", "k", 0), ("b", "c", 1)
MODES = [
    ("easy", "homogeneous"),
    ("easy", "heterogeneous"),
    ("hard", "homogeneous"),
    ("hard", "heterogeneous"),
    ("easy", "released"),
    ("hard", "released"),
]
# (CAV range, HV range) per mode; for "released" the HV range includes the two fixed extras
EXPECTED_COUNTS = {
    ("easy", "homogeneous"): ((1, 3), (1, 3)),
    ("easy", "heterogeneous"): ((1, 3), (1, 3)),
    ("hard", "homogeneous"): ((3, 6), (3, 6)),
    ("hard", "heterogeneous"): ((3, 6), (3, 6)),
    ("easy", "released"): ((1, 3), (2, 3)),
    ("hard", "released"): ((3, 6), (3, 6)),
}


def make_env(**config) -> PaperMergeEnv:
    return PaperMergeEnv(config=config)


def cav(env: PaperMergeEnv, x: float, y: float, speed: float) -> MDPVehicle:
    return env.action_type.vehicle_class(env.road, [x, y], heading=0.0, speed=speed)


def vehicle_state(v) -> tuple:
    return (
        type(v).__name__,
        tuple(v.position),
        v.heading,
        v.speed,
        v.crashed,
        v.lane_index,
        v.target_lane_index,
        float(v.target_speed),
        v.action["steering"],
        v.action["acceleration"],
    )


# --------------------------------------------------------------------------- road


def test_road_matches_the_released_geometry():
    env = make_env()
    net = env.road.network
    assert list(net.graph) == ["a", "b", "c", "j", "k"]  # nodes in add_lane order a-b, b-c, c-d, j-k, k-b
    expected = {
        ("a", "b", 0): ((0, 0), (320, 0), [C, C], False),
        ("b", "c", 0): ((320, 0), (420, 0), [C, S], False),
        ("c", "d", 0): ((420, 0), (520, 0), [C, C], False),
        ("j", "k", 0): ((0, 10.5), (220, 10.5), [C, C], True),
        ("b", "c", 1): ((320, 4), (420, 4), [N, C], True),
    }
    assert sorted(net.lanes_dict()) == sorted([*expected, ("k", "b", 0)])
    for index, (start, end, lines, forbidden) in expected.items():
        lane = net.get_lane(index)
        assert type(lane) is StraightLane
        np.testing.assert_array_equal(lane.start, start)
        np.testing.assert_array_equal(lane.end, end)
        assert lane.line_types == lines
        assert lane.forbidden is forbidden
        assert lane.width == 4.0
    sine = net.get_lane(("k", "b", 0))
    assert type(sine) is SineLane and sine.forbidden and sine.line_types == [C, C]
    assert (
        sine.amplitude == 3.25
        and sine.pulsation == pytest.approx(2 * np.pi / 200)
        and sine.phase == np.pi / 2
    )
    np.testing.assert_allclose(sine.position(0, 0), [220, 10.5], atol=1e-12)
    np.testing.assert_allclose(sine.position(100, 0), [320, 4.0], atol=1e-12)
    assert sine.length == 100.0
    (obstacle,) = env.road.objects
    assert type(obstacle) is Obstacle
    np.testing.assert_array_equal(obstacle.position, [420, 4])
    assert env.PERCEPTION_DISTANCE == 180.0


def test_lane_changes_are_possible_only_from_the_merge_lane_to_the_main_line():
    net = make_env().road.network
    assert net.get_lane(("b", "c", 0)).is_reachable_from(np.array([350.0, 4.0]))
    assert not net.get_lane(MERGE).is_reachable_from(np.array([350.0, 0.0]))
    assert net.side_lanes(MAIN) == [] and net.side_lanes(RAMP) == []
    assert net.next_lane(MERGE, position=np.array([400.0, 4.0])) == ("c", "d", 0)


# --------------------------------------------------------------------------- spawning


@pytest.mark.parametrize("mode,traffic", MODES)
def test_spawned_traffic_follows_the_spec_over_200_seeds(mode, traffic):
    env = make_env(mode=mode, traffic=traffic)
    (cav_lo, cav_hi), (hv_lo, hv_hi) = EXPECTED_COUNTS[mode, traffic]
    cav_counts, hv_counts, styles_seen = set(), set(), set()
    for seed in range(200):
        _, info = env.reset(seed=seed)
        vehicles = env.road.vehicles
        cavs = env.controlled_vehicles
        n_cavs, n_hvs = len(cavs), len(vehicles) - len(cavs)
        assert (info["n_cavs"], info["n_hvs"]) == (n_cavs, n_hvs)
        assert cav_lo <= n_cavs <= cav_hi and hv_lo <= n_hvs <= hv_hi
        cav_counts.add(n_cavs)
        hv_counts.add(n_hvs)
        # road order: CAVs first (main line, then ramp), then HVs; controlled vehicles are those CAVs
        assert all(a is b for a, b in zip(vehicles[:n_cavs], cavs, strict=True))
        assert all(type(v) is MDPVehicle for v in cavs)
        assert [v.lane_index for v in cavs] == [MAIN] * (n_cavs // 2) + [RAMP] * (n_cavs - n_cavs // 2)
        hvs = vehicles[n_cavs:]
        types = [type(v) for v in hvs]
        if traffic == "homogeneous":
            assert all(t is IDMVehicle for t in types)
        elif traffic == "heterogeneous":
            assert all(t in HV_STYLES.values() for t in types)
            styles_seen.update(types)
        else:
            assert types[:-2] == [IDMVehicle] * (n_hvs - 2)
            assert types[-2:] == [AggressiveVehicle, DefensiveVehicle]
            assert hvs[-2].lane_index == RAMP and hvs[-1].lane_index == MAIN
            assert abs(hvs[-2].position[0] - 100) <= 1.5 and abs(hvs[-1].position[0] - 120) <= 1.5
        slot_vehicles = hvs[:-2] if traffic == "released" else hvs
        main_hvs = [v for v in slot_vehicles if v.lane_index == MAIN]
        assert len(main_hvs) == len(slot_vehicles) // 2
        assert [v.lane_index for v in slot_vehicles] == sorted(  # main-line HVs spawn before ramp HVs
            [v.lane_index for v in slot_vehicles], key=lambda index: index != MAIN
        )
        # slots: each slot vehicle within 1.5 m of a distinct slot of its lane
        used = set()
        for v in cavs + slot_vehicles:
            slots = PaperMergeEnv.MAIN_SLOTS if v.lane_index == MAIN else PaperMergeEnv.RAMP_SLOTS
            slot = min(slots, key=lambda s, x=v.position[0]: abs(s - x))
            assert abs(v.position[0] - slot) <= 1.5
            assert (v.lane_index, slot) not in used
            used.add((v.lane_index, slot))
        for v in vehicles:
            assert v.lane_index in (MAIN, RAMP)
            assert v.position[1] == (0.0 if v.lane_index == MAIN else 10.5)
            assert v.heading == 0.0 and not v.crashed
            assert 25.0 <= v.speed <= 27.0
        assert all(v.target_speed == 25.0 for v in cavs)  # snapped to the 10..30 grid
        assert all(v.target_speed == v.speed for v in hvs)
        # spacing: slots are 40 m apart (+-1.5 m); the released timid HV can come to 7 m of slot 130
        min_same_lane = 7.0 if traffic == "released" else 37.0
        for i, a in enumerate(vehicles):
            for b in vehicles[i + 1 :]:
                gap = np.linalg.norm(a.position - b.position)
                assert gap >= (min_same_lane if a.lane_index == b.lane_index else 10.5)
    assert cav_counts == set(range(cav_lo, cav_hi + 1))
    assert hv_counts == set(range(hv_lo, hv_hi + 1))
    if traffic == "heterogeneous":
        assert styles_seen == {IDMVehicle, AggressiveVehicle, DefensiveVehicle}


def test_count_overrides_apply_for_one_episode_and_config_overrides_persist():
    env = make_env(mode="hard")
    env.reset(seed=0, options={"n_cavs": 1, "n_hvs": 0})
    assert len(env.controlled_vehicles) == 1 and len(env.road.vehicles) == 1
    env.reset(seed=0)
    assert len(env.controlled_vehicles) >= 3
    obs, info = env.reset(seed=0, options={"config": {"n_cavs": 6, "n_hvs": 6}})
    assert (info["n_cavs"], info["n_hvs"]) == (6, 6) and len(obs) == 6
    env.reset(seed=1)
    assert len(env.controlled_vehicles) == 6 and len(env.action_space) == 6
    released = make_env(traffic="released", n_hvs=0)
    released.reset(seed=3)
    assert [type(v) for v in released.road.vehicles[len(released.controlled_vehicles) :]] == [
        AggressiveVehicle,
        DefensiveVehicle,
    ]


@pytest.mark.parametrize(
    "config,key",
    [
        ({"mode": "medium"}, "mode"),
        ({"traffic": "mixed"}, "traffic"),
        ({"reward": "greedy"}, "reward"),
        ({"observation_backend": "torch"}, "observation_backend"),
        ({"n_cavs": 0}, "n_cavs"),
        ({"n_cavs": 7}, "n_cavs"),
        ({"n_cavs": 2.5}, "n_cavs"),
        ({"n_cavs": True}, "n_cavs"),
        ({"n_hvs": -1}, "n_hvs"),
        ({"duration": 0}, "duration"),
    ],
)
def test_invalid_config_raises_value_error_naming_the_key(config, key):
    with pytest.raises(ValueError, match=key):
        make_env(**config)


def test_invalid_reset_options_raise_value_error_naming_the_key():
    env = make_env()
    with pytest.raises(ValueError, match="n_cavs"):
        env.reset(options={"n_cavs": 9})
    with pytest.raises(ValueError, match="mode"):
        env.reset(options={"config": {"mode": "expert"}})


def test_upper_case_weight_names_are_accepted():
    env = make_env(COLLISION_REWARD=50, HEADWAY_TIME=2.0)
    assert env.config["collision_reward"] == 50 and env.config["headway_time"] == 2.0


# --------------------------------------------------------------------------- seeding


def run_episode(env: PaperMergeEnv, seed: int, decisions: int) -> list[list[tuple]]:
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    states = [[vehicle_state(v) for v in env.road.vehicles]]
    for _ in range(decisions):
        action = tuple(int(a) for a in rng.integers(0, 5, size=len(env.controlled_vehicles)))
        _, _, terminated, truncated, _ = env.step(action)
        states.append([vehicle_state(v) for v in env.road.vehicles])
        if terminated or truncated:
            break
    return states


@pytest.mark.parametrize("mode,traffic", [("hard", "heterogeneous"), ("easy", "released")])
def test_same_seed_gives_the_same_episode_bit_for_bit(mode, traffic):
    a, b = make_env(mode=mode, traffic=traffic), make_env(mode=mode, traffic=traffic)
    b.reset(seed=999)  # a different history must not matter
    assert run_episode(a, 7, 30) == run_episode(b, 7, 30)
    assert run_episode(a, 7, 0) != run_episode(a, 8, 0)


# --------------------------------------------------------------------------- gymnasium API


@pytest.mark.parametrize("mode,traffic", MODES)
def test_check_env_passes_with_fixed_counts(mode, traffic):
    # check_env samples its action *before* a seeded reset, so it needs an action space that is the same in
    # every episode: fix the counts. With random counts see the next test.
    env = make_env(mode=mode, traffic=traffic, n_cavs=3, n_hvs=2)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(env, skip_render_check=True)


def test_gymnasium_contract_with_random_counts():
    # Equivalent of check_env's checks when n_cavs varies per episode: the spaces are rebuilt at every reset
    # (Tuple of n_cavs (5, 5) boxes / Discrete(5)), so actions must be sampled after the reset.
    env = make_env(mode="hard", traffic="heterogeneous")
    assert isinstance(env.observation_space, gym.spaces.Tuple) and isinstance(
        env.action_space, gym.spaces.Tuple
    )
    counts = set()
    for seed in range(8):
        obs, info = env.reset(seed=seed)
        obs_again, _ = env.reset(seed=seed)
        n = len(env.controlled_vehicles)
        counts.add(n)
        assert isinstance(info, dict) and len(obs) == n and len(env.action_space) == n
        assert all(o.shape == (5, 5) and o.dtype == np.float32 for o in obs)
        assert obs in env.observation_space
        assert all(np.array_equal(x, y) for x, y in zip(obs, obs_again, strict=True))
        env.action_space.seed(seed)
        action = env.action_space.sample()
        first = env.step(action)
        env.reset(seed=seed)
        second = env.step(action)
        assert all(np.array_equal(x, y) for x, y in zip(first[0], second[0], strict=True))
        assert first[1] == second[1] and first[2:4] == second[2:4]
        assert first[0] in env.observation_space
        assert isinstance(first[1], float) and isinstance(first[2], bool) and isinstance(first[3], bool)
    assert len(counts) > 1
    with pytest.raises(ValueError, match="action"):
        env.step((1,) * (len(env.controlled_vehicles) + 1))


def test_gym_make_builds_the_registered_env():
    env = gym.make(shieldpis.ENV_ID, config={"mode": "hard"})
    assert isinstance(env.unwrapped, PaperMergeEnv)
    obs, _ = env.reset(seed=0)
    _, reward, terminated, truncated, info = env.step(tuple([1] * len(obs)))
    assert isinstance(reward, float) and "agents_rewards" in info
    env.close()


def test_info_has_the_per_agent_keys():
    env = make_env(mode="hard")
    _, info = env.reset(seed=1)
    n = len(env.controlled_vehicles)
    _, reward, _, _, info = env.step((1,) * n)
    for key in ("agents_rewards", "agents_terminated", "agents_crashed", "agents_speeds"):
        assert isinstance(info[key], tuple) and len(info[key]) == n
    assert info["average_speed"] == pytest.approx(np.mean(info["agents_speeds"]))
    assert reward == pytest.approx(np.mean(info["agents_rewards"]))
    assert info["action_mask"].shape == (n, 5) and info["action_mask"].dtype == np.int8
    assert {"speed", "crashed", "action", "rewards", "n_cavs", "n_hvs"} <= set(info)
    positions = [tuple(float(c) for c in v.position) for v in env.controlled_vehicles]
    assert info["agents_positions"] == tuple(positions)
    assert env.decisions == 1 and env.steps == 3 and env.time == pytest.approx(0.2)


# --------------------------------------------------------------------------- reward, termination, truncation


def hand_made_scene(env: PaperMergeEnv):
    """CAV a on the merge lane at x=400 (v=20), CAV b on the main line at x=100 (v=8); HVs: one on
    ("c","d",0) at x=425 (a's leader via next_lane), one on ("b","c",0) at x=405 (not a's lane), one 5 m
    ahead of b."""
    a, b = cav(env, 400.0, 4.0, 20.0), cav(env, 100.0, 0.0, 8.0)
    hvs = [IDMVehicle(env.road, [x, 0.0], speed=25.0) for x in (425.0, 405.0, 105.0)]
    env.set_vehicles([a, b], hvs)
    assert a.lane_index == MERGE and hvs[0].lane_index == ("c", "d", 0) and hvs[1].lane_index == ("b", "c", 0)
    return a, b


def test_reward_as_coded_by_hand():
    env = make_env(reward="code")
    a, b = hand_made_scene(env)
    assert env.headway_distance(a) == 25.0 and env.headway_distance(b) == 5.0
    # a: speed (20-10)/20 = 0.5; merge cost -exp(-(400-420)^2/1000); headway ln(25/24) > 0 -> 0
    expected_a = 0.5 + 4 * -math.exp(-0.4) + 4 * 0.0
    # b: speed (8-10)/20 < 0 -> 0; not on the merge lane; headway ln(5/(1.2*8)) < 0
    expected_b = 0.0 + 0.0 + 4 * math.log(5 / 9.6)
    assert env.agent_reward(a) == pytest.approx(expected_a, abs=1e-12)
    assert env.agent_reward(b) == pytest.approx(expected_b, abs=1e-12)
    assert env._reward(None) == pytest.approx((expected_a + expected_b) / 2, abs=1e-12)
    b.crashed = True
    env._reward_cache = None
    assert env.agent_reward(b) == pytest.approx(expected_b - 200, abs=1e-12)


def test_reward_of_the_paper_text_by_hand():
    env = make_env(reward="paper")
    a, b = hand_made_scene(env)
    expected_a = 0.5 - 4 * math.exp(-0.4) + 4 * math.log(25 / 24)  # positive headway part kept
    expected_b = -0.1 + 4 * math.log(5 / 9.6)  # speed term not clipped at 0
    assert env.agent_reward(a) == pytest.approx(expected_a, abs=1e-12)
    assert env.agent_reward(b) == pytest.approx(expected_b, abs=1e-12)


def test_headway_defaults_to_60_m_and_is_capped_there():
    env = make_env()
    alone = cav(env, 100.0, 0.0, 30.0)
    far = IDMVehicle(env.road, [200.0, 0.0], speed=25.0)
    env.set_vehicles([alone], [far])
    assert env.headway_distance(alone) == 60.0
    # 30 m/s: ln(60/36) > 0 -> no headway term; speed term 1
    assert env.agent_reward(alone) == pytest.approx(1.0)


def test_crash_into_the_obstacle_terminates():
    env = make_env(n_cavs=1, n_hvs=0)
    env.reset(seed=0)
    env.set_vehicles([cav(env, 413.0, 4.0, 25.0)])
    _, reward, terminated, truncated, info = env.step((1,))
    assert terminated and not truncated
    assert info["agents_crashed"] == (True,) and info["agents_terminated"] == (True,) and info["crashed"]
    assert reward <= -200 + 1


def test_crash_between_vehicles_terminates():
    env = make_env(n_cavs=2, n_hvs=0)
    env.reset(seed=0)
    env.set_vehicles(
        [cav(env, 100.0, 0.0, 30.0), cav(env, 200.0, 0.0, 25.0)], [IDMVehicle(env.road, [107.0, 0.0])]
    )
    _, _, terminated, _, info = env.step((1, 1))
    assert terminated and info["agents_crashed"] == (True, False)


def lone_cav_episode(env: PaperMergeEnv) -> list[bool]:
    env.reset(seed=0)
    env.set_vehicles([cav(env, 10.0, 0.0, 25.0)])
    flags = []
    while not flags or not flags[-1]:
        _, _, terminated, truncated, _ = env.step((1,))
        assert not terminated
        flags.append(truncated)
    return flags


def test_truncation_after_duration_decisions():
    assert lone_cav_episode(make_env(duration=5, n_cavs=1, n_hvs=0)) == [False] * 4 + [True]


def test_default_episode_is_100_decisions():
    env = make_env(n_cavs=1, n_hvs=0)
    assert env.config["duration"] == 100 and env.config["policy_frequency"] == 5
    assert env.config["simulation_frequency"] == 15
    assert len(lone_cav_episode(env)) == 100
    assert env.time == pytest.approx(20.0) and env.steps == 300


# --------------------------------------------------------------------------- action masks


def test_action_masks_are_per_agent():
    env = make_env(n_cavs=2, n_hvs=0)
    env.reset(seed=0)
    on_merge, on_main, fast = (
        cav(env, 350.0, 4.0, 25.0),
        cav(env, 350.0, 0.0, 25.0),
        cav(env, 100.0, 0.0, 30.0),
    )
    env.set_vehicles([on_merge, on_main, fast])
    masks = env.action_masks()
    np.testing.assert_array_equal(masks[0], [1, 1, 0, 1, 1])  # LEFT onto the main line
    np.testing.assert_array_equal(masks[1], [0, 1, 0, 1, 1])  # the merge lane is forbidden: no RIGHT
    np.testing.assert_array_equal(masks[2], [0, 1, 0, 0, 1])  # top speed: no FASTER
    _, _, _, _, info = env.step((0, 1, 1))
    assert on_merge.target_lane_index == ("b", "c", 0)
    np.testing.assert_array_equal(info["action_mask"], env.action_masks())
    masks[1, 1] = 0
    assert env.action_masks()[1, 1] == 1 and masks[0, 1] == 1  # a fresh array each call, rows not aliased


def test_action_mask_at_reset_matches_the_cavs_lanes():
    env = make_env(mode="hard")
    _, info = env.reset(seed=4)
    assert info["action_mask"].shape == (len(env.controlled_vehicles), 5)
    assert (info["action_mask"][:, [1, 3, 4]] == 1).all() and (info["action_mask"][:, [0, 2]] == 0).all()


# --------------------------------------------------------------------------- observation


def pandas_observation(env: PaperMergeEnv) -> tuple[np.ndarray, ...]:
    return MultiAgentObservation(env, env.config["observation"]["observation_config"]).observe()


@pytest.mark.parametrize("mode,traffic", MODES)
def test_numpy_observation_equals_highway_env_pandas_observation(mode, traffic):
    env = make_env(mode=mode, traffic=traffic)
    compared = 0
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        choices = [0, 1, 2, 3, 4] if seed % 2 else [0, 1, 1, 3, 4]  # odd seeds: uniform, crashes come sooner
        for _ in range(30):
            expected = pandas_observation(env)
            assert len(obs) == len(expected)
            for mine, ref in zip(obs, expected, strict=True):
                assert mine.dtype == ref.dtype == np.float32
                np.testing.assert_array_equal(mine, ref)
                compared += 1
            action = tuple(int(a) for a in rng.choice(choices, size=len(obs)))
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    assert compared > 100


def test_both_observation_backends_give_the_same_episode():
    fast, slow = make_env(mode="hard"), make_env(mode="hard", observation_backend="highway-env")
    obs_f, _ = fast.reset(seed=11)
    obs_s, _ = slow.reset(seed=11)
    rng = np.random.default_rng(0)
    for _ in range(15):
        assert all(np.array_equal(a, b) for a, b in zip(obs_f, obs_s, strict=True))
        action = tuple(int(a) for a in rng.integers(0, 5, size=len(obs_f)))
        obs_f, r_f, t_f, _, _ = fast.step(action)
        obs_s, r_s, t_s, _, _ = slow.step(action)
        assert r_f == r_s and t_f == t_s
        if t_f:
            break


def test_observation_values():
    env = make_env(n_cavs=1, n_hvs=0)
    env.reset(seed=0)
    ego = cav(env, 300.0, 0.0, 25.0)
    behind, ahead = (
        IDMVehicle(env.road, [270.0, 10.5], speed=20.0),
        IDMVehicle(env.road, [400.0, 0.0], speed=30.0),
    )
    beyond = IDMVehicle(env.road, [490.0, 0.0], speed=30.0)  # 190 m away: outside the 180 m perception
    at_limit = IDMVehicle(env.road, [480.0, 0.0], speed=30.0)  # exactly 180 m: outside too (strict <)
    env.set_vehicles([ego], [ahead, behind, beyond, at_limit])
    (obs,) = env.observation_type.observe()
    (reference,) = pandas_observation(env)
    np.testing.assert_array_equal(obs, reference)
    expected = np.array(
        [
            [1, 300 / 150, 0, 25 / 45, 0],  # ego: absolute
            [1, -30 / 150, 10.5 / 12, -5 / 45, 0],  # nearest first, behind included
            [1, 100 / 150, 0, 5 / 45, 0],
            [0, 0, 0, 0, 0],
            [0, 0, 0, 0, 0],
        ],
        dtype=np.float32,
    )
    np.testing.assert_allclose(obs, expected, atol=1e-6)


# --------------------------------------------------------------------------- PettingZoo


@pytest.mark.parametrize("config", [{"mode": "hard"}, {"mode": "easy", "traffic": "released"}])
def test_parallel_api_test_passes(config):
    with warnings.catch_warnings():
        # episodes with fewer CAVs than possible_agents end with some agents never spawned
        warnings.filterwarnings("ignore", message="No agents present but not all possible_agents")
        parallel_api_test(parallel_env(**config), num_cycles=40)


def test_parallel_env_agents_spaces_and_rewards():
    par = parallel_env(mode="hard")
    assert par.metadata["name"] == "shieldpis_merge_v0"
    assert par.possible_agents == [f"cav{i}" for i in range(6)]
    assert parallel_env(mode="easy").possible_agents == ["cav0", "cav1", "cav2"]
    assert parallel_env(n_cavs=4).possible_agents == ["cav0", "cav1", "cav2", "cav3"]
    assert par.observation_space("cav5") is par.observation_space("cav5")
    assert par.observation_space("cav0").shape == (5, 5) and par.action_space("cav0") == gym.spaces.Discrete(
        5
    )
    obs, infos = par.reset(seed=3)
    n = len(par.env.controlled_vehicles)
    assert par.agents == [f"cav{i}" for i in range(n)] and set(obs) == set(infos) == set(par.agents)
    assert all(infos[a]["action_mask"].shape == (5,) for a in par.agents)
    obs, rewards, terminations, truncations, infos = par.step({})  # all IDLE
    reference = make_env(mode="hard")
    reference.reset(seed=3)
    _, _, _, _, info = reference.step((1,) * n)
    assert tuple(rewards[a] for a in par.agents) == info["agents_rewards"]
    assert all(o.shape == (5, 5) and o.dtype == np.float32 for o in obs.values())
    assert set(terminations) == set(truncations) == set(par.agents)


def test_parallel_env_agents_end_together():
    par = parallel_env(duration=3, n_cavs=2, n_hvs=0)
    par.reset(seed=0)
    for step in range(3):
        _, _, terminations, truncations, _ = par.step({"cav0": 3})
        assert set(truncations.values()) == {step == 2} and not any(terminations.values())
    assert par.agents == []
    assert par.step({}) == ({}, {}, {}, {}, {})
    with pytest.raises(ValueError):
        parallel_env(mode="easy").reset(options={"n_cavs": 5})


def test_parallel_env_wraps_an_instance():
    env = make_env(mode="hard")
    par = PaperMergeParallelEnv(env)
    assert par.env is env and len(par.possible_agents) == 6
    with pytest.raises(ValueError):
        PaperMergeParallelEnv(env, mode="easy")
