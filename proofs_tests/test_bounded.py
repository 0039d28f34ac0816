"""The bounded prediction model: the occupancy contains every HV behaviour within the bounds, and a bounded
certificate survives HVs driven adversarially within them (re-simulated with the independent numpy kernel,
and in highway-env itself)."""

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import shieldpis  # noqa: F401  (registers the env)
from proofs_tests.conftest import at_least
from shieldpis import make_shield
from shieldpis.adversary import KINDS, behaviour, closed_loop_highway_env, resimulate, speed_clipped
from shieldpis.geometry.sat import boxes_from_states, separation
from shieldpis.occupancy import HVBounds, distance_envelope, lane_model_applies, occupancy, speed_envelope
from shieldpis.testing import dense_scenes, env_scenes, proposals

DT = 1 / 15
N = 25  # samples: 8 decisions x 3 frames + 1

BOUNDS = st.sampled_from([HVBounds(), HVBounds(lane_changes=False), HVBounds((-3.0, 2.0), (5.0, 30.0)),
                          HVBounds((-2.0, 1.0), (10.0, 35.0), False), HVBounds((-8.0, 4.0), (0.0, 40.0))])


def _points(box: np.ndarray) -> np.ndarray:
    """A grid of points of an oriented box (corners and edges included) ``(15, 2)``."""
    x, y, h, length, width = box
    c, s = np.cos(h), np.sin(h)
    u, v = np.meshgrid(np.linspace(-length / 2, length / 2, 5), np.linspace(-width / 2, width / 2, 3))
    u, v = u.ravel(), v.ravel()
    return np.stack([x + u * c - v * s, y + u * s + v * c], axis=-1)


def _inside_union(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    dx = points[:, None, 0] - boxes[None, :, 0]
    dy = points[:, None, 1] - boxes[None, :, 1]
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    u, v = dx * c + dy * s, -dx * s + dy * c
    return ((np.abs(u) <= boxes[:, 3] / 2 + 1e-9) & (np.abs(v) <= boxes[:, 4] / 2 + 1e-9)).any(axis=1)


# ------------------------------------------------------------------ envelopes


@settings(max_examples=at_least(200))
@given(st.floats(0, 45), st.sampled_from([(-6.0, 6.0), (-3.0, 2.0), (-9.0, -1.0), (0.5, 3.0)]),
       st.sampled_from([(0.0, 40.0), (5.0, 30.0), (12.0, 20.0)]), st.integers(0, 2**31))
def test_the_envelopes_bound_every_speed_profile_within_the_bounds(v0, acc, speed, seed):
    bounds = HVBounds(acc, speed)
    rng = np.random.default_rng(seed)
    t = np.arange(N) * DT
    low, high = speed_envelope(np.array([v0]), t, bounds)
    s_lo, s_hi = distance_envelope(np.array([v0]), N, DT, bounds, np.array([1.0]))
    v, s = v0, 0.0
    for k in range(N - 1):  # highway-env's frame: the position moves by the speed at the frame's start
        assert low[0, k] - 1e-9 <= v <= high[0, k] + 1e-9
        assert s_lo[0, k] - 1e-9 <= s <= s_hi[0, k] + 1e-9
        a = float(speed_clipped(np.array(rng.uniform(*acc)), np.array(v), bounds, DT))
        s += v * DT
        v += a * DT
        assert min(speed[0], v0) - 1e-9 <= v <= max(speed[1], v0) + 1e-9  # speeds clipped to the bounds


# ------------------------------------------------------------------ the occupancy contains every drawn HV


@settings(max_examples=at_least(40))
@given(env_scenes(), BOUNDS, st.sampled_from(KINDS), st.integers(0, 2**31))
def test_the_occupancy_contains_every_hv_box_under_any_behaviour_within_the_bounds(scene, bounds, kind, seed):
    """At every sample and between samples (the midpoint of each frame), each HV's box lies inside its
    occupancy of that interval, the HVs driven by a behaviour within the bounds, re-simulated with the
    numpy kernel (highway-env's steering and lane changes; no lane change starts without ``lane_changes``)."""
    rng = np.random.default_rng(seed)
    occ = occupancy(scene, bounds, N, DT)
    hv_acc = behaviour(kind, scene, bounds, N - 1, DT, rng)
    actions = {cid: int(rng.integers(0, 5)) for cid in scene.cav_ids}
    states, crashed, hit = resimulate(scene, actions, hv_acc, bounds=bounds)
    for j in scene.hv_indices:
        if hit[j, 1:].any() or (crashed[j].any() and not scene.crashed[j]):
            continue  # pushed by a collision: no bound on its own driving covers that
        for k in range(N - 1):
            mine = occ.boxes[(occ.hv == j) & (occ.interval == k)]
            for st_ in (states[j, k], (states[j, k] + states[j, k + 1]) / 2, states[j, k + 1]):
                box = np.array([st_[0], st_[1], st_[2], scene.length[j], scene.width[j]])
                assert _inside_union(_points(box), mine).all(), (j, k, kind, bounds)


def test_astray_hvs_get_the_reach_box():
    """An HV far off its lane or turned away is covered in any direction."""
    from shieldpis.scene import Scene

    d = {"schema": "shieldpis.scene/1", "road": "paper-merge", "vehicles": [
        {"id": "cav0", "kind": "cav", "x": 100.0, "y": 0.0, "heading": 0.0, "speed": 25.0, "lane": ["a", "b", 0]},
        {"id": "hv0", "kind": "hv", "x": 130.0, "y": 0.0, "heading": 0.6, "speed": 20.0, "lane": ["a", "b", 0]}]}
    scene = Scene.from_dict(d)
    assert not lane_model_applies(scene, HVBounds())[0]
    occ = occupancy(scene, HVBounds(), N, DT)
    last = occ.boxes[occ.interval == N - 2][0]
    _, s_hi = distance_envelope(np.array([20.0]), N, DT, HVBounds(), np.array([1.0]))
    assert last[3] == pytest.approx(2 * (s_hi[0, -1] + np.hypot(5, 2) / 2))


# ------------------------------------------------------------------ certificates under the bounded model


def _certified_cavs_stay_clear(shield, scene, actions, bounds, kind, seed, result=None):
    result = shield.correct(scene, actions) if result is None else result
    assert result.extra["hv_bounds"]["hv_acceleration"] == list(bounds.acceleration)
    rng = np.random.default_rng(seed)
    hv_acc = behaviour(kind, scene, bounds, N - 1, DT, rng)
    states, crashed, hit = resimulate(scene, dict(result.actions), hv_acc, bounds=bounds,
                                      accelerations=result.accelerations or None)
    hvs, cavs = scene.hv_indices, scene.cav_indices
    # outside the claim: HVs colliding with each other (an HV hit at a frame where no CAV is), and an
    # uncertified CAV hit or crashed (it leaves its intent)
    cav_hit = hit[cavs].any(axis=0) | (crashed[cavs] & ~crashed[cavs][:, :1]).any(axis=0)  # (T + 1,)
    hv_hit = hit[hvs].any(axis=0)
    assume(not (hv_hit[1:] & ~cav_hit[1:]).any())
    uncertified = [i for i, cid in zip(cavs, scene.cav_ids) if not result.certificates[cid].certified]
    assume(not any(hit[i, 1:].any() or crashed[i, 1:].any() for i in uncertified))
    boxes = boxes_from_states(states, scene.length[:, None], scene.width[:, None])
    for i, cid in zip(scene.cav_indices, scene.cav_ids):
        if not result.certificates[cid].certified:
            continue
        assert not crashed[i, 1:].any() and not hit[i, 1:].any(), (cid, kind, "crashed")
        others = np.delete(np.arange(scene.n_vehicles), i)
        sep = separation(boxes[i][None], boxes[others])  # (V - 1, T + 1)
        assert (sep > shield.safety_distance).all(), (cid, kind, float(sep.min()))


@settings(max_examples=at_least(40))
@given(env_scenes(), st.data(), BOUNDS, st.sampled_from(KINDS), st.sampled_from(["sem", "fcl", "qp"]),
       st.integers(0, 2**31))
def test_no_certified_cav_meets_an_hv_driven_within_the_bounds(scene, data, bounds, kind, name, seed):
    shield = make_shield(name, prediction_model="bounded", hv_acceleration=bounds.acceleration,
                         hv_speed=bounds.speed, hv_lane_changes=bounds.lane_changes, seed=seed % 1000)
    shield.hv_bounds = bounds  # the same tolerances as the behaviours drawn
    actions = data.draw(proposals(scene))
    _certified_cavs_stay_clear(shield, scene, actions, bounds, kind, seed)


def test_the_bounded_certificate_is_never_looser_than_the_exact_one():
    """On reference-env scenes, a CAV certified under ``bounded`` for the same final actions is certified
    under ``idm-mobil`` as well (the HVs' own behaviour is one of the bounded behaviours), and its margin is
    no larger."""
    rng = np.random.default_rng(0)
    env = gym.make("shieldpis/Merge-v0", config={"mode": "hard"})
    checked = 0
    for seed in range(6):
        _, info = env.reset(seed=seed)
        for _ in range(15):
            scene = shieldpis.Scene.from_highway_env(env)
            actions = {cid: int(rng.integers(0, 5)) for cid in scene.cav_ids}
            bounded = make_shield("sem", prediction_model="bounded").correct(scene, actions)
            exact = make_shield("sem").correct(scene, dict(bounded.actions))
            for cid in scene.cav_ids:
                if bounded.certificates[cid].certified and exact.actions == bounded.actions:
                    checked += 1
                    assert exact.certificates[cid].certified
                    assert bounded.certificates[cid].min_margin <= exact.certificates[cid].min_margin + 1e-9
            _, _, terminated, truncated, info = env.step(tuple(int(bounded.actions[c]) for c in scene.cav_ids))
            if terminated or truncated:
                break
    assert checked > 50


# ------------------------------------------------------------------ closed loop in highway-env


@pytest.mark.parametrize("name", ["sem", "fcl", "qp"])
def test_closed_loop_in_highway_env_no_certified_cav_crashes(name):
    counts = closed_loop_highway_env(name, episodes=2, seed=11)
    assert counts["decisions"] > 200 and counts["certified"] > 0.5 * counts["decisions"], counts
    assert counts["certified_crashes"] == 0, counts


# ------------------------------------------------------------------ configuration


def test_bound_keys_are_checked_and_refused_under_other_models():
    with pytest.raises(ValueError, match="hv_acceleration: only with prediction_model='bounded'"):
        make_shield("sem", hv_acceleration=(-3, 3))
    with pytest.raises(ValueError, match="hv_speed: the low bound must be >= 0"):
        make_shield("sem", prediction_model="bounded", hv_speed=(-1, 30))
    with pytest.raises(ValueError, match="hv_acceleration: low must not exceed high"):
        make_shield("fcl", prediction_model="bounded", hv_acceleration=(3, -3))
    with pytest.raises(ValueError, match="hv_lane_changes"):
        make_shield("sem", prediction_model="bounded", hv_lane_changes="yes")
    with pytest.raises(ValueError, match="hv_acceleration: must be two finite numbers"):
        make_shield("sem", prediction_model="bounded", hv_acceleration=5)


def test_the_exact_fallback_takes_an_action_the_hvs_own_model_certifies_and_stays_uncertified():
    """Under ``bounded`` (default fallback ``exact``), a CAV no action certifies against the whole occupancy
    takes, where there is one, an action the exact model (the HVs' own IDM / MOBIL) finds conflict-free
    given the actions decided before it, and says so; its certificate stays the bounded model's: none."""
    from shieldpis.predict import joint_rollout
    from shieldpis.shields.base import pairwise_separation

    rng = np.random.default_rng(3)
    env = gym.make("shieldpis/Merge-v0", config={"mode": "hard"})
    seen = 0
    for seed in range(8):
        _, info = env.reset(seed=seed)
        for _ in range(30):
            scene = shieldpis.Scene.from_highway_env(env)
            actions = {cid: int(rng.integers(0, 5)) for cid in scene.cav_ids}
            shield = make_shield("sem", prediction_model="bounded", seed=seed)
            result = shield.correct(scene, actions)
            for c, cid in enumerate(scene.cav_ids):
                cert = result.certificates[cid]
                if cert.fallback and cert.fallback.startswith("exact"):
                    seen += 1
                    assert not cert.certified
                    # the actions just after this CAV was decided (the trace, in priority order): under the
                    # exact model it is conflict-free with them
                    step = result.extra["priority_order"].index(cid)
                    decided = np.array(result.extra["trace"][step])
                    assert decided[c] == result.actions[cid]
                    traj = joint_rollout(scene, decided)
                    sep, _ = pairwise_separation(scene, traj)
                    assert (sep[c] > shield.safety_distance).all() and not traj.crashed[scene.cav_indices[c]].any()
            _, _, terminated, truncated, info = env.step(tuple(int(result.actions[c]) for c in scene.cav_ids))
            if terminated or truncated:
                break
    assert seen > 0
    with pytest.raises(ValueError, match="fallback: 'exact' is the bounded model's"):
        make_shield("sem", fallback="exact")
    assert make_shield("sem", prediction_model="bounded", fallback="brake").fallback == "brake"


@settings(max_examples=at_least(40))
@given(env_scenes(), st.data(), BOUNDS, st.sampled_from(KINDS), st.integers(0, 2**31))
def test_no_certified_qp_profile_meets_an_hv_driven_within_the_bounds(scene, data, bounds, kind, seed):
    """The QP's own outcomes (its profiles, not the SEM fallback's actions) under HVs driven within the
    bounds: every CAV a QP outcome certifies stays clear, its acceleration overrides applied."""
    shield = make_shield("qp", prediction_model="bounded", hv_acceleration=bounds.acceleration,
                         hv_speed=bounds.speed, hv_lane_changes=bounds.lane_changes, seed=seed % 1000)
    shield.hv_bounds = bounds
    actions = data.draw(proposals(scene))
    result = shield.correct(scene, actions)
    assume(result.extra.get("fallback") != "sem")  # the SEM's outcomes have their own property above
    assert result.prediction_model == "bounded" and result.extra["hv_bounds"] == bounds.to_dict()
    _certified_cavs_stay_clear(shield, scene, actions, bounds, kind, seed, result)


# ------------------------------------------------------------------ the batched bounded SEM (the fast env's path)


def _assert_batched_equals_per_scene(out, k, want, n):
    """Scene k of a ``correct_state`` decision is the per-scene bounded SEM's result ``want``, step by step."""
    assert [want.actions[f"cav{i}"] for i in range(n)] == out.actions[k, :n].tolist()
    assert [want.certificates[f"cav{i}"].certified for i in range(n)] == out.certified[k, :n].tolist()
    assert not out.certified[k, n:].any()  # padded slots are never certified
    assert [f"cav{i}" for i in out.order[k]] == want.extra["priority_order"]
    assert [f"cav{i}" for i in out.repaired[k]] == want.extra["repaired"]
    assert int(out.rollouts[k]) == want.extra["rollouts"]
    assert {f"cav{i}": text for i, text in out.fallbacks[k].items()} == {
        cid: cert.fallback for cid, cert in want.certificates.items() if cert.fallback}


def test_the_fast_envs_bounded_sem_decides_and_certifies_as_the_per_scene_shield():
    """``correct_state`` under ``bounded`` (every scene's occupancy, roll-outs and clearances in one batch,
    far pairs pruned by a proved bound) gives each fast-env scene the per-scene bounded SEM's actions,
    certificates, priority order, roll-out count, repairs and fallbacks, the ``exact`` fallback included."""
    from shieldpis.envs.fast_merge import FastMergeEnv
    from shieldpis.shields.batch import correct_state

    fast = FastMergeEnv(10, config={"mode": "hard", "traffic": "heterogeneous"})
    fast.reset(seed=21)
    batched, one = (make_shield("sem", prediction_model="bounded", seed=2) for _ in range(2))
    rng = np.random.default_rng(21)
    changed = uncertified = exact = 0
    for _ in range(15):
        a = rng.integers(0, 5, size=(fast.num_envs, fast.max_cavs))
        scenes = [fast.scene(k) for k in range(fast.num_envs)]
        out = correct_state(batched, fast.road, fast.state, fast.n_cavs, a, fast.sim)
        assert out.next_state is None  # the roll-outs leave the HVs out: the env steps itself
        for k, scene in enumerate(scenes):
            n = scene.n_cavs
            want = one.correct(scene, {f"cav{i}": int(a[k, i]) for i in range(n)})
            _assert_batched_equals_per_scene(out, k, want, n)
            exact += sum(text.startswith("exact") for text in out.fallbacks[k].values())
        changed += int(out.intervened.sum())
        uncertified += int((~out.certified & out.valid).sum())
        fast.step(a)  # unshielded, so that scenes get into trouble
    assert changed > 0 and uncertified > 0 and exact > 0


@pytest.mark.parametrize("config", [{}, {"safety_distance": 1.5}, {"fallback": "brake"},
                                    {"fallback": "max-margin", "hv_lane_changes": False},
                                    {"hv_acceleration": (-3.0, 2.0), "hv_speed": (5.0, 30.0)},
                                    {"intent_model": "once", "horizon": 5}])
@settings(max_examples=at_least(20), deadline=None)
@given(st.lists(st.one_of(dense_scenes(max_cavs=3, max_hvs=4), env_scenes()), min_size=1, max_size=3), st.data())
def test_the_batched_bounded_sem_equals_the_per_scene_one_on_dense_and_random_scenes(config, batch, data):
    """The same on near-touching merge-end queues and reference-env scenes, mixed sizes, every fallback."""
    from shieldpis.models import Simulator
    from shieldpis.models.state import TrafficState
    from shieldpis.scene import Scene
    from shieldpis.shields.batch import correct_state

    ordered = []
    for scene in batch:  # correct_state expects the CAVs first, in id order
        d = scene.to_dict()
        d["vehicles"] = sorted(d["vehicles"], key=lambda v: (v["kind"] != "cav", v["id"]))
        ordered.append(Scene.from_dict(d))
    assume(all(sc.road == ordered[0].road for sc in ordered))
    n_cavs = np.array([sc.n_cavs for sc in ordered])
    assume(n_cavs.max() > 0)
    codes = np.full((len(ordered), int(n_cavs.max())), 1, dtype=np.int64)
    for k, sc in enumerate(ordered):
        codes[k, : sc.n_cavs] = [data.draw(st.integers(0, 4)) for _ in range(sc.n_cavs)]
    road = ordered[0].road
    out = correct_state(make_shield("sem", prediction_model="bounded", **config), road,
                        TrafficState.from_scenes(ordered), n_cavs, codes, Simulator(road, ordered[0].cav_target_speeds))
    shield = make_shield("sem", prediction_model="bounded", **config)
    for k, sc in enumerate(ordered):
        n = sc.n_cavs
        ids = [f"cav{i}" for i in range(n)]
        assert list(sc.cav_ids) == ids
        want = shield.correct(sc, {cid: int(codes[k, i]) for i, cid in enumerate(ids)})
        _assert_batched_equals_per_scene(out, k, want, n)


def test_the_fast_env_trains_behind_the_bounded_sem():
    """``FastMergeEnv(shield="sem", prediction_model="bounded")`` steps through the batched path and reports
    the shield's decisions; its bench runs it beside the idm-mobil SEM."""
    from shieldpis.bench_sim import bench_sim, format_sim
    from shieldpis.envs.fast_merge import FastMergeEnv

    env = FastMergeEnv(4, config={"mode": "hard"}, shield="sem", prediction_model="bounded")
    env.reset(seed=3)
    rng = np.random.default_rng(3)
    certified = 0
    for _ in range(10):
        _, _, _, _, info = env.step(rng.integers(0, 5, size=(4, env.max_cavs)))
        assert info["shield"]["name"] == "sem"
        certified += int(info["shield"]["certified"].sum())
    assert certified > 0
    figures = bench_sim(sizes=(1, 2), seconds=0.02, rounds=1, predictions=("bounded",))
    assert set(figures["fast"]["2"]) == {"none", "sem", "sem (bounded)"}
    row = figures["fast"]["2"]
    assert figures["ratios"]["2"]["sem (bounded)/sem"] == row["sem (bounded)"] / row["sem"]
    assert "SEM (BOUNDED)/SEM" in format_sim(figures)[1]


@settings(max_examples=at_least(40))
@given(env_scenes(), BOUNDS)
def test_the_vectorised_occupancy_is_the_per_hv_construction_box_for_box(scene, bounds):
    """``occupancy`` (array operations per lane of the road's piece trees) gives the boxes, owners and
    intervals of the per-HV, per-interval construction of the module docstring, bit for bit."""
    from shieldpis.occupancy import occupancy_reference

    fast, ref = occupancy(scene, bounds, N, DT), occupancy_reference(scene, bounds, N, DT)
    np.testing.assert_array_equal(fast.hv, ref.hv)
    np.testing.assert_array_equal(fast.interval, ref.interval)
    np.testing.assert_array_equal(fast.boxes, ref.boxes)


@pytest.mark.parametrize("name", ["fcl", "qp"])
def test_the_fast_env_asks_a_bounded_fcl_or_qp_shield_scene_by_scene(name):
    """The batched FCL and QP paths judge the full traffic's roll-outs (``idm-mobil``): under ``bounded`` the
    fast env asks ``correct`` of each scene, so its actions, certificates and profiles are the bounded
    shield's."""
    from shieldpis.envs.fast_merge import FastMergeEnv
    from shieldpis.shields.batch import correct_state

    fast = FastMergeEnv(6, config={"mode": "hard", "traffic": "heterogeneous"})
    fast.reset(seed=5)
    shield = make_shield(name, prediction_model="bounded", seed=1)
    rng = np.random.default_rng(5)
    uncertified = 0
    for _ in range(8):
        a = rng.integers(0, 5, size=(fast.num_envs, fast.max_cavs))
        out = correct_state(shield, fast.road, fast.state, fast.n_cavs, a, fast.sim)
        for k in range(fast.num_envs):
            scene = fast.scene(k)
            n = scene.n_cavs
            want = shield.correct(scene, {f"cav{i}": int(a[k, i]) for i in range(n)})
            assert [want.actions[f"cav{i}"] for i in range(n)] == out.actions[k, :n].tolist()
            assert [want.certificates[f"cav{i}"].certified for i in range(n)] == out.certified[k, :n].tolist()
            uncertified += sum(not c.certified for c in want.certificates.values())
        fast.step(a)
    assert uncertified > 0
