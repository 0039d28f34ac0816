"""Property-test any shield: Hypothesis strategies for scenes and proposals, and the soundness assertions.

    from hypothesis import given, settings, strategies as st
    from shieldpis.testing import any_scenes, proposals, assert_sound, assert_safe_input_unchanged

    @settings(deadline=None)
    @given(scene=any_scenes(), data=st.data())
    def test_my_shield_is_sound(scene, data):
        actions = data.draw(proposals(scene))
        assert_sound(my_shield, scene, actions)               # certified => no overlap, by python-fcl
        assert_safe_input_unchanged(my_shield, scene, actions)

Strategies: :func:`scenes` (vehicles anywhere on valid lanes of a road, any speed 0-40 m/s, mid lane
changes, crashes, pending impacts), :func:`dense_scenes` (queues near the merge end with gaps of exactly 0
and within rounding of 0), :func:`env_scenes` (reference-env snapshots), :func:`any_scenes` (all three),
:func:`tied_scenes` (vehicles tied on purpose: coincident boxes, gaps of exactly 0, equal x on two
lanes, exactly on lane boundaries or midway between lanes), :func:`proposals` (one action per CAV),
:func:`invalid_scene_dicts` (a scene dict broken in one place, with the field its error must name).
They build scenes through :meth:`Scene.from_dict`, so they also exercise the parser.

Assertions (each raises ``AssertionError`` with the reason): :func:`assert_sound`,
:func:`assert_idempotent`, :func:`assert_safe_input_unchanged`, :func:`assert_priority_respected`; and
:func:`closed_loop`, which drives a scene with our models (exactly the ``idm-mobil`` prediction) under a
shield and counts certified CAVs that crash. docs/testing.md has the walk-through. Requires ``hypothesis``
(the ``dev`` extra).
"""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from shieldpis.road import PRESETS, Road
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


def proposals(scene: Scene) -> st.SearchStrategy[dict[str, int]]:
    """Proposed actions for ``scene``: one action code 0-4 per CAV (any code, available or not)."""
    return st.fixed_dictionaries({cid: st.integers(0, 4) for cid in scene.cav_ids})


_GAPS = st.one_of(  # [m] bumper-to-bumper gaps: touching, within rounding of touching, tight, ordinary
    st.sampled_from([0.0, 1e-12, 1e-9, 1e-6, 1e-3, 0.01]),
    _finite(0.0, 2.0),
    _finite(2.0, 30.0),
)


@st.composite
def dense_scene_dicts(draw, road: str = "paper-merge", max_cavs: int = 4, max_hvs: int = 6,
                      speeds: tuple[float, float] = (0.0, 40.0), window: float = 90.0) -> dict:
    """Dense traffic near the end of the merge lane: vehicles queued on the merge lane and on the main lane
    beside it within ``window`` m of the merge end, bumper to bumper with gaps that are often exactly zero or
    within rounding of zero (near-touching boxes), at any speed."""
    from shieldpis.shields.sem import merge_lanes

    road_obj = Road.preset(road)
    merge = int(np.flatnonzero(merge_lanes(road_obj))[0])
    beside = [merge, *road_obj.side_lanes(merge)]
    n_cavs = draw(st.integers(1, max_cavs))
    n_hvs = draw(st.integers(0, max_hvs))
    kinds = ["cav"] * n_cavs + ["hv"] * n_hvs
    kinds = [kinds[i] for i in draw(st.permutations(range(len(kinds))))]
    end = float(road_obj.length[merge])
    cursor = {lane: end - draw(_finite(0.0, window / 3)) for lane in beside}  # front of the next vehicle [m]
    vehicles, counts = [], {"cav": 0, "hv": 0}
    for kind in kinds:
        lane = draw(st.sampled_from(beside))
        d = draw(vehicle_dicts(road_obj, f"{kind}{counts[kind]}", kind, speeds))
        counts[kind] += 1
        s = cursor[lane] - d["length"] / 2
        cursor[lane] = s - d["length"] / 2 - draw(_GAPS)
        x, y = (float(c) for c in road_obj.position(lane, s, 0.0))
        key = list(road_obj.lane_keys[lane])
        d.update(x=x, y=y, heading=float(road_obj.heading_at(lane, s)), lane=key, target_lane=key, crashed=False)
        d.pop("impact", None)
        vehicles.append(d)
    actions = {f"cav{i}": draw(st.integers(0, 4)) for i in range(n_cavs)}
    return {"schema": SCHEMA, "road": road, "vehicles": vehicles, "actions": actions}


def dense_scenes(**kwargs) -> st.SearchStrategy[Scene]:
    """Valid :class:`Scene` objects from :func:`dense_scene_dicts`."""
    return dense_scene_dicts(**kwargs).map(Scene.from_dict)


def _boundaries(road: Road) -> list[float]:
    """The x where a lane begins or ends (0, 220, 320, 420, 520 on the paper road: 420 is the obstacle's)."""
    return sorted({float(x) for x in np.concatenate([road._sx, road._sx + road.length])})


def _lanes_at(road: Road, x: float) -> list[int]:
    """Lanes whose span of x holds ``x`` (ends included)."""
    return [lane for lane in range(road.n_lanes) if road._sx[lane] <= x <= road._sx[lane] + road.length[lane]]


def _put(vehicle: dict, road: Road, lane: int, s: float, r: float = 0.0) -> None:
    """Vehicle dict on ``lane`` at lane coordinates ``(s, r)``, heading along the lane, not changing lane."""
    x, y = (float(c) for c in road.position(lane, s, r))
    key = list(road.lane_keys[lane])
    vehicle.update(x=x, y=y, heading=float(road.heading_at(lane, s)), lane=key, target_lane=key)


TIES = ("coincident", "bumper", "beside", "boundary", "midway", "same speed", "keep")


@st.composite
def tied_scene_dicts(draw, road: str = "paper-merge", max_cavs: int = 4, max_hvs: int = 5) -> dict:
    """Scene dicts (:func:`scene_dicts`) whose vehicles tie on purpose, each with an earlier one (on a road
    whose lanes run along x, as the presets): on the same spot (box, heading, lane, sometimes speed and MOBIL
    timer: equal s, coincident boxes, several impacts in one frame), bumper to bumper behind or ahead of it (a
    gap of exactly 0), at the same x on another lane, exactly at a lane's start or end (x = 0, 220, 320, 420,
    520 on the paper road), exactly midway between two lane centres (closest-lane ties), or at its speed.
    There are at least two vehicles, and the second always ties with the first in position (one of the
    first four ways)."""
    road_obj = Road.preset(road)
    d = draw(scene_dicts(road=road, min_cavs=1, max_cavs=max_cavs, min_hvs=1, max_hvs=max(1, max_hvs)))
    vehicles = d["vehicles"]
    for k in range(1, len(vehicles)):
        me, other = vehicles[k], vehicles[draw(st.integers(0, k - 1))]
        tie = draw(st.sampled_from(TIES if k > 1 else TIES[:4]))
        lane = road_obj.lane_index(other["lane"])
        if tie == "coincident":
            for name in ("x", "y", "heading", "lane", "target_lane"):
                me[name] = other[name]
            if draw(st.booleans()):
                me["speed"] = other["speed"]
            if me["kind"] == other["kind"] == "hv" and draw(st.booleans()):
                me["lane_change_timer"] = other["lane_change_timer"]
        elif tie == "bumper":
            gap = (other["length"] + me["length"]) / 2
            me.update(x=other["x"] + draw(st.sampled_from([-gap, gap])), y=other["y"], heading=other["heading"],
                      lane=other["lane"], target_lane=other["target_lane"])
        elif tie == "beside":
            lanes = _lanes_at(road_obj, other["x"])
            beside = draw(st.sampled_from(lanes or [lane]))
            _put(me, road_obj, beside, other["x"] - float(road_obj._sx[beside]))
        elif tie == "boundary":
            lanes = _lanes_at(road_obj, draw(st.sampled_from(_boundaries(road_obj))))
            at = draw(st.sampled_from(lanes))
            _put(me, road_obj, at, draw(st.sampled_from([0.0, float(road_obj.length[at])])),
                 draw(st.sampled_from([0.0, 0.0, 1.0, -1.0])))
        elif tie == "midway":
            lanes = [a for a in _lanes_at(road_obj, other["x"]) if not road_obj._sine[a]]
            if len(lanes) >= 2:
                a, b = draw(st.lists(st.sampled_from(lanes), min_size=2, max_size=2, unique=True))
                _put(me, road_obj, a, other["x"] - float(road_obj._sx[a]))
                me["y"] = (float(road_obj._sy[a]) + float(road_obj._sy[b])) / 2
        elif tie == "same speed":
            me["speed"] = other["speed"]
        if me["kind"] == "cav" and me["target_lane"] != me["lane"] and draw(st.booleans()):
            me["target_lane"] = me["lane"]
    return d


def tied_scenes(**kwargs) -> st.SearchStrategy[Scene]:
    """Valid :class:`Scene` objects from :func:`tied_scene_dicts`."""
    return tied_scene_dicts(**kwargs).map(Scene.from_dict)


def any_scenes(max_cavs: int = 5, max_hvs: int = 6) -> st.SearchStrategy[Scene]:
    """Every kind of scene the suite uses: anywhere on the road, dense near the merge end, and reference-env
    snapshots (requires highway-env)."""
    return st.one_of(scenes(min_cavs=1, max_cavs=max_cavs, max_hvs=max_hvs),
                     dense_scenes(max_cavs=min(max_cavs, 4), max_hvs=max_hvs), env_scenes())


_JUNK = st.one_of(st.none(), st.booleans(), st.text(max_size=6), st.lists(st.integers(), max_size=3),
                  st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
                  st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e300, -1e300, 10**400]))
_NUMERIC = ("x", "y", "heading", "speed", "length", "width", "target_speed")


@st.composite
def invalid_scene_dicts(draw) -> tuple[dict, str]:
    """A scene dict made invalid in one place, and the field path the error must name: a required field
    missing, a number replaced by junk (NaN, infinities, huge values, strings, bools, None, containers), a
    wrong schema, an unknown lane or road, an action out of range, a CAV speed grid that is not one. Feed
    ``d`` to ``Scene.from_dict`` (or write it to a file for the CLI) and expect a ``SceneError`` whose
    ``field`` is the returned path or an element of it (``vehicles[0].lane[0]`` for a lane of wrong items)."""
    d = draw(scene_dicts(min_cavs=1, max_cavs=2, max_hvs=2))
    i = draw(st.integers(0, len(d["vehicles"]) - 1))
    veh, f = d["vehicles"][i], f"vehicles[{i}]"
    case = draw(st.sampled_from(["missing", "junk number", "schema", "lane", "road", "action", "vehicles", "speeds",
                                 "top"]))
    if case == "missing":
        key = draw(st.sampled_from(["id", "kind", "x", "y", "heading", "speed", "lane"]))
        del veh[key]
        return d, f"{f}.{key}"
    if case == "junk number":
        key = draw(st.sampled_from(_NUMERIC))
        veh[key] = draw(_JUNK)  # none of them is a finite number within the field's range
        return d, f"{f}.{key}"
    if case == "schema":
        d["schema"] = draw(st.one_of(st.text(max_size=12).filter(lambda t: t != SCHEMA), _JUNK))
        return d, "schema"
    if case == "lane":
        key = draw(st.sampled_from(["lane", "target_lane"]))
        veh[key] = draw(st.one_of(st.just(["b", "c", 9]), st.just(["z", "q", 0]), st.just(["b", "c"]), _JUNK))
        return d, f"{f}.{key}"
    if case == "road":
        d["road"] = draw(st.one_of(st.text(max_size=10).filter(lambda t: t not in PRESETS),
                                   st.none(), st.integers()))
        return d, "road"
    if case == "action":
        cav = next(v["id"] for v in d["vehicles"] if v["kind"] == "cav")
        d["actions"] = {cav: draw(st.one_of(st.integers(5, 10**6), st.integers(-10**6, -1), st.floats(),
                                            st.text(max_size=3), st.booleans()))}
        return d, f"actions.{cav}"
    if case == "speeds":  # the CAVs' target-speed grid: too short, not increasing, or junk
        speed = st.floats(0.0, 40.0)
        d["cav_target_speeds"] = draw(st.one_of(
            st.lists(speed, max_size=1), st.lists(speed, min_size=2, max_size=4).filter(
                lambda g: any(b <= a for a, b in zip(g, g[1:]))),
            st.lists(_JUNK, min_size=1, max_size=2), _JUNK.filter(lambda j: not isinstance(j, (list, tuple)))))
        return d, "cav_target_speeds"
    if case == "vehicles":
        d["vehicles"] = draw(st.one_of(st.none(), st.integers(), st.text(max_size=3),
                                       st.dictionaries(st.text(max_size=3), st.integers(), max_size=2)))
        return d, "vehicles"
    del d[draw(st.sampled_from(["schema", "road", "vehicles"]))]
    missing = [k for k in ("schema", "road", "vehicles") if k not in d][0]
    return d, missing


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


# ------------------------------------------------------------------------------------------ assertions
#
# Each helper raises AssertionError with the reason; use them in your own property tests:
#
#     @given(env_scenes(), st.lists(st.integers(0, 4), min_size=6, max_size=6))
#     def test_my_shield_is_sound(scene, codes):
#         actions = {cid: codes[k] for k, cid in enumerate(scene.cav_ids)}
#         assert_sound(my_shield, scene, actions)

SAFE_BAND = 1e-6  # [m] how far every box is grown before a proposal counts as clearly safe


def assert_sound(shield, scene: Scene, actions=None, result=None):
    """``shield.correct(scene, actions)`` (or ``result``, when given) keeps the soundness property.

    First the trajectories, by :func:`shieldpis.verify.motion_violations` (the very checks ``verify`` runs,
    so the two cannot disagree): they hold every vehicle of the scene, finite, sample 0 the scene's state,
    as many samples as the shield's own ``horizon`` x ``frames_per_decision`` (where it has them); they are
    a motion the vehicle model can make (overrides within the result's declared acceleration bounds, speeds
    within highway-env's, speed, heading and position changes that the controllers and clipped steering
    can produce); and they *are* the declared prediction of the result's final actions and overrides,
    re-derived from the scene with the numpy kernel (not the compiled one shields run), bit for bit (1e-9
    where the compiled kernel runs the C library's transcendentals: :func:`shieldpis.verify.rederive_tolerance`),
    crash flags included. A
    shield that fakes, freezes, shortens or shifts its trajectories fails here, and so does a result that
    certifies a CAV relative to a prediction model that cannot be re-run.

    Then the certificates, by python-fcl (a kernel independent of the SAT one shields certify with): for
    every certified CAV, at every sample, its box (inflated by nothing: the safety distance only adds
    margin) touches no other vehicle or obstacle, it is never crashed, and its margin is positive;
    ``certified`` is the conjunction of the CAVs'. Returns the result."""
    from shieldpis.verify import motion_violations

    result = result if result is not None else shield.correct(scene, actions)
    traj = result.trajectories
    states = traj.states
    assert states.shape[0] == scene.n_vehicles, "trajectories must hold every vehicle of the scene"
    assert tuple(traj.ids) == tuple(scene.ids), "trajectories must hold the scene's vehicles in its order"
    frames = getattr(shield, "frames_per_decision", None)
    if isinstance(getattr(shield, "horizon", None), int) and isinstance(frames, int) and states.shape[1] > 1:
        expected = shield.horizon * frames + 1
        assert result.horizon == shield.horizon and states.shape[1] == expected, (
            f"trajectories of {states.shape[1]} samples over {result.horizon} decisions; the shield's horizon "
            f"of {shield.horizon} decisions of {frames} frames has {expected}")
    bad = motion_violations(scene, result)
    assert not bad, "; ".join(_describe(v) for v in bad[:3]) + (f" (and {len(bad) - 3} more)" if len(bad) > 3 else "")
    for i, cid in zip(scene.cav_indices, scene.cav_ids):
        cert = result.certificates[cid]
        if not cert.certified:
            continue
        assert not traj.crashed[i].any(), f"{cid} is certified but crashes in its own trajectories"
        assert cert.min_margin > 0, f"{cid} is certified with a non-positive margin"
        touch = _fcl_first_contact(scene, states, i)
        assert touch is None, f"{cid} is certified but FCL finds it touching {touch[0]} at sample {touch[1]}"
    assert result.certified == all(c.certified for c in result.certificates.values())
    return result


def _describe(v) -> str:
    where = " ".join(s for s in (v.agent or "", f"at sample {v.sample}" if v.sample is not None else "") if s)
    return f"{where}: {v.what}" if where else v.what


def assert_idempotent(shield, scene: Scene, actions=None):
    """Correcting a certified correction changes nothing: proposed again, with its acceleration profiles
    (``accelerations=``, for a shield whose result has them), a certified result comes back with the same
    actions and the same profiles."""
    first = shield.correct(scene, actions)
    if first.certified:
        if first.accelerations:
            again = shield.correct(scene, first.actions, accelerations=first.accelerations)
        else:
            again = shield.correct(scene, first.actions)
        assert again.actions == first.actions, f"correcting {first.actions} again gave {again.actions}"
        assert (again.accelerations or None) == (first.accelerations or None), (
            f"correcting the certified profiles of {sorted(first.accelerations or {})} again gave profiles of "
            f"{sorted(again.accelerations or {})}, or other values")
    return first


def assert_safe_input_unchanged(shield, scene: Scene, actions):
    """When the proposal's own joint roll-out is clearly conflict-free by python-fcl (every box grown by
    ``SAFE_BAND`` = 1e-6 m on each side still touches nothing, so every gap exceeds 2e-6 m, far above the
    1e-9 m band certificates keep for rounding; for a shield with ``continuous`` on, also every interval
    between samples proved clear), the shield must keep it. Returns None when it is not."""
    from shieldpis.predict import joint_rollout

    traj = joint_rollout(scene, actions)
    for i in scene.cav_indices:  # safe: no FCL contact even with every box grown by SAFE_BAND on each side
        if traj.crashed[i].any() or _fcl_first_contact(scene, traj.states, i, grow=SAFE_BAND) is not None:
            return None
    if getattr(shield, "continuous", False) and not _intervals_clear(scene, traj.states):
        return None  # a shield that certifies between samples may rightly change what is clear only at samples
    result = shield.correct(scene, actions)
    expected = {cid: int(a) for cid, a in zip(scene.cav_ids, _codes(scene, actions))}
    assert result.actions == expected, f"a safe proposal {expected} was changed to {result.actions}"
    return result


def assert_priority_respected(shield, scene: Scene, actions=None):
    """For shields that report a priority order and a decision trace (``result.extra["priority_order"]`` and
    ``["trace"]``, as the SEM does): once a CAV is decided, no later (lower-priority) step changes it."""
    result = shield.correct(scene, actions)
    order = [scene.cav_ids.index(cid) for cid in result.extra["priority_order"]]
    trace = np.asarray(result.extra["trace"])
    for step, c in enumerate(order):
        assert np.all(trace[step:, c] == trace[step, c]), f"{scene.cav_ids[c]} changed after it was decided"
    return result


def _fcl_first_contact(scene: Scene, states: np.ndarray, i: int, grow: float = 0.0):
    """(other id, sample) of the first contact python-fcl finds between vehicle ``i``'s boxes along
    ``states (V, T + 1, 4)`` and any other vehicle's or obstacle's (every box grown by ``grow`` m on each
    side), or None."""
    from shieldpis.geometry import fcl as gfcl
    from shieldpis.geometry.sat import boxes_from_states

    boxes = boxes_from_states(states, scene.length[:, None] + 2 * grow, scene.width[:, None] + 2 * grow)
    others = [(scene.ids[j], boxes[j]) for j in range(scene.n_vehicles) if j != i]
    obstacles = scene.road.obstacle_boxes + np.array([0, 0, 0, 2 * grow, 2 * grow])
    others += [(f"obstacle{k}", np.repeat(o[None], states.shape[1], axis=0)) for k, o in enumerate(obstacles)]
    for name, other in others:
        hit = gfcl.trajectories_collide(boxes[i], other)
        if hit.any():
            return name, int(np.argmax(hit))
    return None


def _intervals_clear(scene: Scene, states: np.ndarray) -> bool:
    """Every interval between samples of every CAV against every other box proved clear by python-fcl
    (:func:`shieldpis.geometry.fcl.continuous_conflicts`, threshold ``2 * SAFE_BAND``)."""
    from shieldpis.geometry import fcl as gfcl
    from shieldpis.geometry.sat import boxes_from_states

    boxes = boxes_from_states(states, scene.length[:, None], scene.width[:, None])
    obstacles = [np.repeat(o[None], states.shape[1], axis=0) for o in scene.road.obstacle_boxes]
    for i in scene.cav_indices:
        others = [boxes[j] for j in range(scene.n_vehicles) if j != i] + obstacles
        if others and gfcl.continuous_conflicts(boxes[i][None], np.stack(others), 2 * SAFE_BAND).any():
            return False
    return True


def _codes(scene: Scene, actions):
    from shieldpis.predict import cav_actions

    return cav_actions(scene, actions)


# ------------------------------------------------------------------------------------------ closed loop


def scene_from_state(scene: Scene, state, row: int = 0) -> Scene:
    """The scene of ``scene``'s vehicles at row ``row`` of a :class:`~shieldpis.models.state.TrafficState`
    (same ids, road and proposed actions)."""
    from shieldpis.scene import _replace

    n = scene.n_vehicles
    values = {name: np.asarray(getattr(state, name)[row, :n]) for name in
              ("x", "y", "heading", "speed", "lane", "target_lane", "target_speed", "crashed", "impact_x",
               "impact_y", "delta")}
    values["lane_change_timer"] = np.where(scene.is_cav, np.nan, np.asarray(state.timer[row, :n]))
    values["delta"] = np.where(scene.is_cav, np.nan, values["delta"])
    return _replace(scene, **values)


def closed_loop(shield, scene: Scene, decisions: int, rng: np.random.Generator, frames_per_decision: int = 3,
                dt: float = 1 / 15) -> dict:
    """Drive ``scene`` for ``decisions`` decisions with our models (exactly the ``idm-mobil`` prediction: the
    HVs move as the shield predicts them), a random policy over each CAV's available actions, and
    ``shield`` correcting it; the final actions (and any acceleration overrides) are executed.

    Returns counts: ``steps``, ``certified`` (CAV-steps certified), ``certified_crashes`` (a CAV certified at a
    decision that is crashed after the step), ``mismatches`` (steps where a result of an ``idm-mobil``
    shield predicted the step differently from what happened), ``crashes`` (CAV-steps ending crashed)."""
    from shieldpis.intent import available_actions
    from shieldpis.models import Simulator
    from shieldpis.models.state import TrafficState

    sim = Simulator(scene.road, scene.cav_target_speeds, dt)
    out = {"steps": 0, "certified": 0, "certified_crashes": 0, "mismatches": 0, "crashes": 0}
    cav = scene.cav_indices
    for _ in range(decisions):
        mask = available_actions(scene)
        proposal = {cid: int(rng.choice(np.flatnonzero(mask[c]))) for c, cid in enumerate(scene.cav_ids)}
        result = shield.correct(scene, proposal)
        codes = np.full((1, scene.n_vehicles), -1, dtype=np.int64)
        codes[0, cav] = [result.actions[cid] for cid in scene.cav_ids]
        state = TrafficState.from_scene(scene)
        for k in range(frames_per_decision):
            override = None
            if result.accelerations:
                override = np.full((1, scene.n_vehicles), np.nan)
                for c, cid in zip(cav, scene.cav_ids):
                    if cid in result.accelerations:
                        override[0, c] = result.accelerations[cid][k]
            state = sim.frame(state, codes if k == 0 else None, override)
        scene = scene_from_state(scene, state)
        out["steps"] += 1
        crashed = scene.crashed[cav]
        certified = np.array([result.certificates[cid].certified for cid in scene.cav_ids], dtype=bool)
        out["certified"] += int(certified.sum())
        out["certified_crashes"] += int((certified & crashed).sum())
        out["crashes"] += int(crashed.sum())
        if result.prediction_model == "idm-mobil" and result.trajectories.n_samples > frames_per_decision:
            predicted = result.trajectories.states[:, frames_per_decision]
            actual = np.stack([scene.x, scene.y, scene.heading, scene.speed], axis=-1)
            out["mismatches"] += int(not np.array_equal(predicted, actual))
    return out
