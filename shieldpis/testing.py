"""Hypothesis strategies for scenes, public so that anyone can property-test code that reads scenes.

    from hypothesis import given
    from shieldpis.testing import scenes

    @given(scenes(max_cavs=4))
    def test_my_shield_keeps_ids(scene):
        result = my_shield.correct(scene, scene.actions)
        assert set(result.actions) == set(scene.cav_ids)

Strategies build *valid* scenes (every vehicle on a lane of the road, lane coordinates within the lane
plus a margin, headings near the lane's) through :meth:`Scene.from_dict`, so they also exercise the parser.
Requires ``hypothesis`` (the ``dev`` extra).
"""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from shieldpis.road import Road
from shieldpis.scene import CAV_TARGET_SPEEDS, SCHEMA, STYLES, Scene


def _finite(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def vehicle_dicts(draw, road: Road, vehicle_id: str, kind: str, speeds: tuple[float, float] = (0.0, 40.0)) -> dict:
    """One vehicle of ``kind`` ("cav" or "hv") on a random lane of ``road``, as a scene-file dict."""
    lane = draw(st.integers(0, road.n_lanes - 1))
    s = draw(_finite(-5.0, float(road.length[lane]) + 5.0))
    r = draw(_finite(-1.8, 1.8))
    x, y = (float(c) for c in road.position(lane, s, r))
    heading = float(road.heading_at(lane, s)) + draw(_finite(-0.3, 0.3))
    speed = draw(_finite(*speeds))
    side = road.side_lanes(lane)
    target_lane = draw(st.sampled_from([lane, *side]))
    d = {
        "id": vehicle_id,
        "kind": kind,
        "x": x,
        "y": y,
        "heading": heading,
        "speed": speed,
        "length": draw(st.sampled_from([5.0, 4.5, 6.0])),
        "width": draw(st.sampled_from([2.0, 1.8])),
        "lane": list(road.lane_keys[lane]),
        "target_lane": list(road.lane_keys[target_lane]),
        "crashed": draw(st.booleans()),
    }
    if draw(st.integers(0, 9)) == 0:  # now and then, a collision displacement still to be applied
        d["impact"] = [draw(_finite(-2.0, 2.0)), draw(_finite(-2.0, 2.0))]
    if kind == "cav":
        d["target_speed"] = draw(st.sampled_from(CAV_TARGET_SPEEDS))
    else:
        d["style"] = draw(st.sampled_from(STYLES))
        d["target_speed"] = draw(_finite(*speeds))
        d["lane_change_timer"] = draw(_finite(0.0, 1.0))
        d["delta"] = draw(st.sampled_from([4.0, 3.5, 4.5]))
    return d


@st.composite
def scene_dicts(draw, road: str | Road = "paper-merge", min_cavs: int = 0, max_cavs: int = 6, min_hvs: int = 0,
                max_hvs: int = 6, speeds: tuple[float, float] = (0.0, 40.0)) -> dict:
    """A valid ``shieldpis.scene/1`` dict with random vehicles and proposed actions."""
    road_obj = Road.preset(road) if isinstance(road, str) else road
    n_cavs = draw(st.integers(min_cavs, max_cavs))
    n_hvs = draw(st.integers(min_hvs, max_hvs))
    vehicles = [draw(vehicle_dicts(road_obj, f"cav{i}", "cav", speeds)) for i in range(n_cavs)]
    vehicles += [draw(vehicle_dicts(road_obj, f"hv{i}", "hv", speeds)) for i in range(n_hvs)]
    order = draw(st.permutations(range(len(vehicles))))
    actions = {f"cav{i}": draw(st.integers(0, 4)) for i in range(n_cavs) if draw(st.booleans())}
    return {
        "schema": SCHEMA,
        "road": road if isinstance(road, str) else road_obj.to_dict(),
        "vehicles": [vehicles[i] for i in order],
        "actions": actions,
    }


def scenes(**kwargs) -> st.SearchStrategy[Scene]:
    """Valid :class:`Scene` objects; keyword arguments as :func:`scene_dicts`."""
    return scene_dicts(**kwargs).map(Scene.from_dict)


def lane_change_free(scene: Scene) -> bool:
    """True when no vehicle of ``scene`` is mid lane change (``lane == target_lane``)."""
    return bool(np.all(scene.lane == scene.target_lane))


@st.composite
def env_scenes(draw, modes=("easy", "hard"), traffic=("homogeneous", "heterogeneous", "released"),
               max_decisions: int = 40, idle_bias: float = 0.7) -> Scene:
    """Scenes of the reference env (``shieldpis/Merge-v0``): a seeded reset, then a few decisions of a random
    policy (IDLE with probability ``idle_bias``), snapshotted; realistic traffic, mid lane changes included."""
    import gymnasium as gym

    import shieldpis

    mode, kind = draw(st.sampled_from(modes)), draw(st.sampled_from(traffic))
    seed, decisions = draw(st.integers(0, 2**20)), draw(st.integers(0, max_decisions))
    env = gym.make(shieldpis.ENV_ID, config={"mode": mode, "traffic": kind})
    _, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    scene = Scene.from_highway_env(env)
    for _ in range(decisions):
        action = tuple(1 if rng.random() < idle_bias else int(rng.choice(np.flatnonzero(m)))
                       for m in info["action_mask"])
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
        scene = Scene.from_highway_env(env)
    env.close()
    return scene
