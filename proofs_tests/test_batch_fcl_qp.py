"""The batched FCL and QP shields of the fast env (``correct_state``) decide as their per-scene selves."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from proofs_tests.conftest import at_least
from shieldpis import Scene, make_shield
from shieldpis.envs.fast_merge import FastMergeEnv
from shieldpis.models import Simulator
from shieldpis.models.state import TrafficState
from shieldpis.shields import batch_fcl, batch_qp
from shieldpis.shields.batch import correct_state
from shieldpis.testing import dense_scenes, scenes

from .test_scene import EXAMPLE


def _per_scene(shield, fast: FastMergeEnv, codes: np.ndarray):
    """What ``shield.correct`` decides for every scene of the env: actions, certified flags, profiles."""
    out = []
    for k in range(fast.num_envs):
        scene = fast.scene(k)
        n = scene.n_cavs
        result = shield.correct(scene, {f"cav{i}": int(codes[k, i]) for i in range(n)})
        out.append(([result.actions[f"cav{i}"] for i in range(n)],
                    [result.certificates[f"cav{i}"].certified for i in range(n)],
                    {i: list(result.accelerations[f"cav{i}"]) for i in range(n)
                     if result.accelerations and f"cav{i}" in result.accelerations}))
    return out


def _assert_same(out, want, n_cavs):
    for k, (actions, certified, profiles) in enumerate(want):
        n = int(n_cavs[k])
        assert out.actions[k, :n].tolist() == actions, k
        assert out.certified[k, :n].tolist() == certified, k
        assert not out.certified[k, n:].any()  # padded slots are never certified
        for i in range(n):
            if i in profiles:
                assert out.accelerations[k, i, : len(profiles[i])].tolist() == profiles[i], (k, i)
            else:
                assert out.accelerations is None or np.isnan(out.accelerations[k, i]).all(), (k, i)


@pytest.mark.parametrize("config", [{"seed": 2}, {"seed": 3, "safety_distance": 0.5},
                                    {"seed": 1, "continuous": False, "fallback": "max-margin"},
                                    {"seed": 4, "intent_model": "once", "safety_distance": 1.0}])
def test_the_envs_batched_fcl_decides_and_certifies_as_the_per_scene_fcl(config, monkeypatch):
    """Hard-mode scenes stepped without a shield (so that they get into trouble): every step, correct_state's
    actions and certificates are those of ``FCLShield.correct`` on each scene (a shield of the same seed, so
    the priority noise is the same), without asking ``correct``; and the kept state is the env's next state."""
    from shieldpis.shields.fcl import FCLShield

    fast = FastMergeEnv(12, config={"mode": "hard", "traffic": "heterogeneous"})
    fast.reset(seed=21)
    batched, one = make_shield("fcl", **config), make_shield("fcl", **config)
    changed = uncertified = 0
    for a in np.random.default_rng(config["seed"]).integers(0, 5, size=(20, fast.num_envs, fast.max_cavs)):
        want = _per_scene(one, fast, a)
        with monkeypatch.context() as m:
            m.setattr(FCLShield, "correct", lambda *args, **kwargs: pytest.fail("asked scene by scene"))
            out = correct_state(batched, fast.road, fast.state, fast.n_cavs, a, fast.sim)
        _assert_same(out, want, fast.n_cavs)
        changed += int(out.intervened.sum())
        uncertified += int((~out.certified & out.valid).sum())
        fast.step(a)
    assert changed > 0 and uncertified > 0
    assert np.array_equal(batched.rng.normal(size=4), one.rng.normal(size=4))  # the same draws, in order


def test_the_envs_batched_fcl_keeps_the_next_state_of_the_executed_actions():
    """The state after the first decision of the final roll-outs is the env step of the executed actions."""
    fast = FastMergeEnv(64, config={"mode": "hard"})
    fast.reset(seed=0)
    plain = FastMergeEnv(64, config={"mode": "hard"})
    plain.reset(seed=0)
    shield = make_shield("fcl")
    ended = changed = 0
    for a in np.random.default_rng(0).integers(0, 5, size=(40, fast.num_envs, fast.max_cavs)):
        out = correct_state(shield, fast.road, fast.state, fast.n_cavs, a, fast.sim)
        changed += int(out.intervened.sum())
        fast.step(out.actions)
        _, _, terminated, truncated, _ = plain.step(out.actions)
        going = ~(terminated | truncated)
        ended += int((~going).sum())
        for name in ("x", "y", "heading", "speed", "lane", "target_lane", "target_speed", "timer", "crashed"):
            assert np.array_equal(getattr(out.next_state, name)[going], getattr(plain.state, name)[going],
                                  equal_nan=True), name
    assert ended > 0 and changed > 0


@pytest.mark.parametrize("scenes, steps, reset, config", [(48, 40, 3, {"seed": 2}),
                                                         (16, 15, 21, {"seed": 5, "safety_distance": 0.5})])
def test_the_envs_batched_qp_decides_certifies_and_profiles_as_the_per_scene_qp(scenes, steps, reset, config):
    """Every step, correct_state's actions, certificates and acceleration profiles (to the bit) are those of
    ``QPShield.correct`` on each scene in order, into the later phases of the episodes (queues at the merge,
    several CAVs solved in one pass); ``correct`` is asked for the fallback scenes only; the SEM generator ends
    where the per-scene one does."""
    fast = FastMergeEnv(scenes, config={"mode": "hard", "traffic": "heterogeneous"})
    fast.reset(seed=reset)
    batched, one = make_shield("qp", **config), make_shield("qp", **config)
    asked = []
    real = batched.correct
    batched.correct = lambda scene, actions=None: asked.append(1) or real(scene, actions)
    profiles = 0
    for a in np.random.default_rng(reset).integers(0, 5, size=(steps, fast.num_envs, fast.max_cavs)):
        want = _per_scene(one, fast, a)
        out = correct_state(batched, fast.road, fast.state, fast.n_cavs, a, fast.sim)
        _assert_same(out, want, fast.n_cavs)
        profiles += sum(len(p) for _, _, p in want)
        fast.step(a)
    assert profiles > 0
    assert len(asked) < steps * fast.num_envs  # the lockstep decides the scenes whose QP outcome is certified
    assert np.array_equal(batched._sem.rng.normal(size=4), one._sem.rng.normal(size=4))


def _ordered(batch):
    """The scenes with their CAVs first, in id order (what correct_state expects)."""
    out = []
    for scene in batch:
        d = scene.to_dict()
        d["vehicles"] = sorted(d["vehicles"], key=lambda v: (v["kind"] != "cav", v["id"]))
        out.append(Scene.from_dict(d))
    return out


@pytest.mark.parametrize("name, config", [("fcl", {}), ("fcl", {"safety_distance": 0.4, "fallback": "max-margin"}),
                                          ("fcl", {"dt": 0.1, "frames_per_decision": 2, "continuous": False}),
                                          ("qp", {}), ("qp", {"safety_distance": 0.5}),
                                          ("qp", {"intent_model": "once", "horizon": 5}),
                                          ("qp", {"dt": 0.1, "frames_per_decision": 2, "max_passes": 3})])
@settings(max_examples=at_least(20), deadline=None)
@given(st.lists(st.one_of(dense_scenes(max_cavs=3, max_hvs=4), scenes(min_cavs=1, max_cavs=3, max_hvs=4)),
                min_size=1, max_size=3), st.data())
def test_the_envs_batched_fcl_and_qp_equal_their_per_scene_selves_on_near_touching_queues(name, config, batch,
                                                                                           data):
    """On near-touching merge-end queues and random scenes, correct_state's actions, certificates and profiles
    are those of ``correct`` on each scene, also with a safety distance (the pruning bound's margin)."""
    ordered = _ordered(batch)
    n_cavs = np.array([sc.n_cavs for sc in ordered])
    codes = np.full((len(ordered), int(n_cavs.max())), 1, dtype=np.int64)
    for k, sc in enumerate(ordered):
        codes[k, : sc.n_cavs] = [data.draw(st.integers(0, 4)) for _ in range(sc.n_cavs)]
    road = ordered[0].road
    shield = make_shield(name, **config)
    assert (batch_fcl if name == "fcl" else batch_qp).batchable(shield)
    out = correct_state(shield, road, TrafficState.from_scenes(ordered), n_cavs, codes,
                        Simulator(road, ordered[0].cav_target_speeds))
    one = make_shield(name, **config)
    want = []
    for k, sc in enumerate(ordered):
        n = sc.n_cavs
        result = one.correct(sc, {f"cav{i}": int(codes[k, i]) for i in range(n)})
        want.append(([result.actions[f"cav{i}"] for i in range(n)],
                     [result.certificates[f"cav{i}"].certified for i in range(n)],
                     {i: list(result.accelerations[f"cav{i}"]) for i in range(n)
                      if result.accelerations and f"cav{i}" in result.accelerations}))
    _assert_same(out, want, n_cavs)


def test_the_fcl_margins_search_gives_the_per_scene_margins():
    """The lockstep margin search ends, for every CAV of every scene, with the value of the per-scene shield's
    own search (``FCLShield.check(...)[0].min_distance``) on the same roll-out, to the bit."""
    from shieldpis.shields.batch import _Batch

    fast = FastMergeEnv(8, config={"mode": "hard"})
    fast.reset(seed=3)
    for _ in range(10):
        fast.step(np.ones((fast.num_envs, fast.max_cavs), dtype=np.int64))
    shield = make_shield("fcl")
    valid = np.arange(fast.max_cavs)[None, :] < fast.n_cavs[:, None]
    cols = np.broadcast_to(np.arange(fast.max_cavs), valid.shape)
    codes = np.ones(valid.shape, dtype=np.int64)
    b = _Batch(shield, fast.road, fast.state, cols, valid, codes, fast.sim, False, True)
    states, crashed = b.rollouts(np.arange(fast.num_envs), codes)[:2]
    rq, sq = np.nonzero(valid)
    got = batch_fcl.margins(fast.road, fast.state, rq, sq, states[rq])
    finite = 0
    for q, (k, i) in enumerate(zip(rq, sq)):
        scene = fast.scene(k)
        active = np.flatnonzero(fast.state.active[k])
        check = shield.check(scene, states[k][active][None], crashed[k][active][None])[0]
        want = check.min_distance(int(i))
        assert got[q] == want, (k, i)
        finite += np.isfinite(want)
    assert finite > 0


@st.composite
def box_motions(draw):
    """A scene of 2-5 vehicles (the first 1-3 CAVs) near the merge-lane end and trajectories of 2-6 samples
    with steps up to 12 m and turns up to 1 rad a sample: passes through each other and the obstacle between
    samples, near passes, overlaps at samples; and crash flags."""
    v = draw(st.integers(2, 5))
    c = draw(st.integers(1, min(3, v)))
    t1 = draw(st.integers(2, 6))
    floats = lambda lo, hi: st.floats(lo, hi, allow_nan=False, allow_infinity=False)  # noqa: E731
    d = {key: value for key, value in EXAMPLE.items() if key != "vehicles"}
    d["vehicles"] = [{"id": f"cav{j}" if j < c else f"hv{j - c}", "kind": "cav" if j < c else "hv",
                      "x": 300.0 + 10 * j, "y": 0.0, "heading": 0.0, "speed": 20.0, "lane": ["b", "c", 0],
                      "length": draw(floats(1.0, 6.0)), "width": draw(floats(1.0, 2.5))} for j in range(v)]
    d["actions"] = {}
    scene = Scene.from_dict(d)
    states = np.zeros((1, v, t1, 4))
    for j in range(v):
        x, y, h = draw(floats(395.0, 430.0)), draw(st.sampled_from([0.0, 2.0, 4.0, 6.0])), draw(floats(-0.3, 0.3))
        for k in range(t1):
            states[0, j, k, :3] = x, y, h
            x, y, h = x + draw(floats(-12.0, 12.0)), y + draw(floats(-1.5, 1.5)), h + draw(floats(-1.0, 1.0))
    crashed = np.zeros((1, v, t1), dtype=bool)
    if draw(st.booleans()):
        crashed[0, draw(st.integers(0, v - 1)), draw(st.integers(0, t1 - 1)):] = True
    return scene, states, crashed


@pytest.mark.parametrize("config", [{}, {"safety_distance": 0.6}, {"continuous": False},
                                    {"continuous": False, "safety_distance": 0.6}])
@settings(max_examples=at_least(150), deadline=None)
@given(box_motions())
def test_the_batched_fcl_conflicts_are_the_per_scene_checks(config, case):
    """``batch_fcl.conflicts`` (far pairs settled by the centre-range bound, FCL on the band, the near
    intervals' clearance in one call) flags exactly the CAVs ``FCLShield.check`` flags, on trajectories whose
    boxes pass through each other between samples."""
    scene, states, crashed = case
    shield = make_shield("fcl", **config)
    want = shield.check(scene, states, crashed)[0].cav_conflicts()
    c = scene.n_cavs
    got = batch_fcl.conflicts(shield, scene.road, TrafficState.from_scenes([scene]), np.array([0]),
                              np.arange(c)[None], np.ones((1, c), dtype=bool), states, crashed)
    assert got[0].tolist() == want.tolist()


def test_the_batched_fcl_conflicts_include_a_pass_through_between_samples():
    """Not vacuous: the hand-made pass-through (apart at every sample) is a conflict of the batched check."""
    from .test_fcl import _pass_through_scene

    scene, states, crashed = _pass_through_scene()
    for d, want in ((0.0, [True, False]), (1.0, [True, True])):
        shield = make_shield("fcl", safety_distance=d)
        got = batch_fcl.conflicts(shield, scene.road, TrafficState.from_scenes([scene]), np.array([0]),
                                  np.arange(2)[None], np.ones((1, 2), dtype=bool), states, crashed)
        assert got[0].tolist() == want


def test_the_envs_batched_qp_asks_correct_only_for_the_scenes_its_fallbacks_decide():
    """A batch of a scene the QP brakes with a profile, one where no profile stops before the merge-lane end
    (the SEM fallback decides), a conflict-free one, the first again and a queue of two CAVs both braked (the
    the second in priority solved on the first's new trajectory): correct_state gives each the per-scene
    answer, asks ``correct`` for the fallback scene only (from the generator's state at that scene), and leaves
    the generator where four per-scene decisions leave it."""
    from .handmade import _cav, _hv, _scene

    closing = _scene([_cav(200.0, 0.0, 25.0, ["a", "b", 0], target_speed=25.0),
                      _cav(150.0, 0.0, 25.0, ["a", "b", 0], id="cav1", target_speed=25.0),
                      _hv("hv0", 222.0, 0.0, 12.0, ["a", "b", 0])], {"cav0": 3, "cav1": 1})
    too_fast = _scene([_cav(395.0, 4.0, 25.0, ["b", "c", 1])], {"cav0": 1})
    free = _scene([_cav(100.0, 0.0, 20.0, ["a", "b", 0], target_speed=20.0)], {"cav0": 1})
    queue = _scene([_cav(200.0, 0.0, 25.0, ["a", "b", 0], target_speed=25.0),  # cav0's QP reads cav1's profile
                    _cav(192.0, 0.0, 25.0, ["a", "b", 0], id="cav1", target_speed=25.0),
                    _hv("hv0", 222.0, 0.0, 12.0, ["a", "b", 0])], {"cav0": 3, "cav1": 3})
    batch = [closing, too_fast, free, closing, queue]
    n_cavs = np.array([sc.n_cavs for sc in batch])
    codes = np.array([[3, 1], [1, 1], [1, 1], [3, 1], [3, 3]])
    shield, one = make_shield("qp", seed=4), make_shield("qp", seed=4)
    asked = []
    real = shield.correct
    shield.correct = lambda scene, actions=None: asked.append(scene.x[0]) or real(scene, actions)
    road = batch[0].road
    out = correct_state(shield, road, TrafficState.from_scenes(batch), n_cavs, codes,
                        Simulator(road, batch[0].cav_target_speeds))
    want = []
    for k, sc in enumerate(batch):
        result = one.correct(sc, {f"cav{i}": int(codes[k, i]) for i in range(sc.n_cavs)})
        want.append(([result.actions[f"cav{i}"] for i in range(sc.n_cavs)],
                     [result.certificates[f"cav{i}"].certified for i in range(sc.n_cavs)],
                     {i: list(result.accelerations[f"cav{i}"]) for i in range(sc.n_cavs)
                      if result.accelerations and f"cav{i}" in result.accelerations}))
        if k == 1:
            assert result.extra["fallback"] == "sem"
    _assert_same(out, want, n_cavs)
    assert want[0][2] and want[3][2] and len(want[4][2]) == 2  # profiles, from the lockstep
    assert asked == [395.0]
    assert np.array_equal(shield._sem.rng.normal(size=4), one._sem.rng.normal(size=4))


@pytest.mark.parametrize("name", ["fcl", "qp"])
def test_a_shield_with_a_time_budget_is_asked_scene_by_scene(name):
    """A per-decision time budget is kept by ``correct``: such a shield has no batched path, and correct_state
    asks it scene by scene."""
    shield = make_shield(name, time_budget_ms=50.0)
    assert not (batch_fcl if name == "fcl" else batch_qp).batchable(shield)
    assert (batch_fcl if name == "fcl" else batch_qp).batchable(make_shield(name))
    fast = FastMergeEnv(3, config={"mode": "hard"})
    fast.reset(seed=1)
    asked = []
    real = shield.correct
    shield.correct = lambda scene, actions=None: asked.append(1) or real(scene, actions)
    correct_state(shield, fast.road, fast.state, fast.n_cavs, np.ones((3, fast.max_cavs), dtype=np.int64), fast.sim)
    assert len(asked) == 3
