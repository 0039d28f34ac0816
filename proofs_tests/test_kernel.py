"""The compiled frame (``shieldpis/models/_kernel.c``) against the numpy models it transcribes.

Both kernels run the same scenes, decisions and acceleration overrides and must agree bit for bit: the
formulas and their order of operations are the same, the kernel calls numpy's own arctan / arcsin / tan /
power loops and rounds its dot products as numpy's ``np.dot`` (``_ckernel.EXACT_MATH``). Where those cannot
be used, the C library's functions round within about an ulp of numpy's, and the continuous outcomes are
compared to 1e-9 instead (exactly touching boxes can then resolve differently, so the bit-for-bit
properties skip, with the reason ``shieldpis doctor`` prints).
"""

import os
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from proofs_tests.conftest import at_least
from shieldpis.models import Simulator, TrafficState, _ckernel
from shieldpis.testing import any_scenes, dense_scenes, env_scenes, tied_scenes

pytestmark = pytest.mark.skipif(not _ckernel.available(), reason="the compiled kernel is not built")

TOL = 0.0 if _ckernel.EXACT_MATH else 1e-9  # [m, rad, m/s]
# the bit-for-bit properties need the kernel to round as numpy (`shieldpis doctor` says why it does not)
needs_exact_math = pytest.mark.skipif(not _ckernel.EXACT_MATH,
                                      reason=f"exact math does not hold: {_ckernel.EXACT_MATH_REASON}")
HORIZON, FRAMES = 8, 3


def both(scene_or_state, road, grid, n_frames, schedule=None, accelerations=None):
    out = []
    for kernel in ("numpy", "c"):
        sim = Simulator(road, grid, kernel=kernel)
        state = scene_or_state if isinstance(scene_or_state, TrafficState) else TrafficState.from_scenes(scene_or_state)
        out.append(sim.run(state, n_frames, FRAMES, schedule, accelerations, record=True))
    return out


def assert_agree(a, b):
    (state_a, (xs_a, crashed_a, lane_a, target_a, ts_a)), (state_b, (xs_b, crashed_b, lane_b, target_b, ts_b)) = a, b
    np.testing.assert_array_equal(crashed_a, crashed_b)
    np.testing.assert_array_equal(lane_a, lane_b)
    np.testing.assert_array_equal(target_a, target_b)
    np.testing.assert_allclose(xs_a, xs_b, rtol=0, atol=TOL)
    np.testing.assert_allclose(ts_a, ts_b, rtol=0, atol=TOL)
    for name in ("timer", "target_speed"):
        np.testing.assert_allclose(getattr(state_a, name), getattr(state_b, name), rtol=0, atol=TOL)
    for name in ("impact_x", "impact_y"):
        ia, ib = getattr(state_a, name), getattr(state_b, name)
        np.testing.assert_array_equal(np.isnan(ia), np.isnan(ib))
        np.testing.assert_allclose(np.nan_to_num(ia), np.nan_to_num(ib), rtol=0, atol=TOL)


@st.composite
def batches(draw, scene_strategy):
    """1-3 scenes of one road with a random decision schedule and, sometimes, random CAV overrides."""
    scenes = draw(st.lists(scene_strategy, min_size=1, max_size=3))
    road = scenes[0].road
    scenes = [sc for sc in scenes if sc.road == road]
    state = TrafficState.from_scenes(scenes)
    e, v = state.shape
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    schedule = np.where(state.is_cav & state.active, 0, -1)[:, None, :] + np.zeros((1, HORIZON, 1), dtype=np.int64)
    schedule = np.where(schedule >= 0, rng.integers(0, 5, schedule.shape), -1)
    accelerations = None
    if draw(st.booleans()):
        accelerations = rng.uniform(-6, 4, (e, HORIZON * FRAMES, v))
        accelerations[rng.random(accelerations.shape) < 0.5] = np.nan
    return scenes, road, scenes[0].cav_target_speeds, schedule, accelerations


@settings(max_examples=at_least(200), deadline=None)
@given(batches(any_scenes()))
def test_kernel_equals_numpy_on_any_scenes(case):
    scenes, road, grid, schedule, accelerations = case
    assert_agree(*both(scenes, road, grid, HORIZON * FRAMES, schedule, accelerations))


@needs_exact_math
@settings(max_examples=at_least(100), deadline=None)
@given(batches(dense_scenes()))
def test_kernel_equals_numpy_on_near_touching_queues(case):
    """Dense traffic at the merge end, boxes touching or within rounding of touching: the collision rule's
    projections and impacts must round as numpy's."""
    scenes, road, grid, schedule, accelerations = case
    assert_agree(*both(scenes, road, grid, HORIZON * FRAMES, schedule, accelerations))


@needs_exact_math
@settings(max_examples=at_least(100), deadline=None)
@given(batches(tied_scenes()))
def test_kernel_equals_numpy_on_tied_scenes(case):
    """Coincident boxes, gaps of exactly 0, equal x on two lanes, lane boundaries, midway points: the ties
    resolve the same way on both kernels (np.dot's rounding, the neighbour and closest-lane tie rules)."""
    scenes, road, grid, schedule, accelerations = case
    assert_agree(*both(scenes, road, grid, HORIZON * FRAMES, schedule, accelerations))


@settings(max_examples=at_least(40), deadline=None)
@given(env_scenes(), st.integers(0, 2**32 - 1))
def test_kernel_equals_numpy_mid_episode(scene, seed):
    """Snapshots of running episodes (crashes, pending impacts, MOBIL timers, lane changes under way), over
    100 frames."""
    rng = np.random.default_rng(seed)
    n = 99
    schedule = np.full((1, n // FRAMES + 1, scene.n_vehicles), -1, dtype=np.int64)
    schedule[0][:, scene.cav_indices] = rng.integers(0, 5, (n // FRAMES + 1, scene.n_cavs))
    assert_agree(*both([scene], scene.road, scene.cav_target_speeds, n, schedule))


def _bits(a):
    a = np.asarray(a)
    return a.view(np.uint64) if a.dtype == np.float64 else a


# a resting inactive vehicle, and the one-field changes that do or do not keep it resting
_RESTING = {"x": 40.0, "y": 4.0, "heading": 0.3, "speed": 0.0, "target_speed": 0.0, "length": 5.0,
            "impact_x": np.nan, "impact_y": np.nan}
_CHANGES = [{}, {"speed": -0.0}, {"speed": 1.5}, {"target_speed": 2.0}, {"target_speed": -0.0}, {"x": -0.0},
            {"x": 0.0}, {"y": -0.0}, {"heading": -0.0}, {"heading": 0.0}, {"length": 0.0}, {"length": np.inf},
            {"impact_x": 0.5}, {"impact_y": -0.5}, {"x": 1e300}, {"speed": -0.0, "x": -0.0, "heading": -0.0},
            {"active": True}, {"active": True, "is_cav": True, "style": -1}]


@needs_exact_math
@settings(max_examples=at_least(30), deadline=None)
@given(env_scenes(modes=("hard",)), st.lists(st.tuples(st.sampled_from(range(len(_CHANGES))), st.booleans()),
                                             max_size=3), st.integers(0, 2**32 - 1))
def test_inactive_vehicles_after_the_last_active_one_equal_numpy_bit_for_bit(scene, middle, seed):
    """The kernel's frames skip a scene's trailing run of resting inactive vehicles (padding). One batch: the
    scene, then inactive vehicles each resting or one field away from it (``middle``), then a last vehicle that
    is each of them in turn (or an active vehicle at rest), crashed or not, or a moving HV: numpy's values bit
    for bit (signed zeros too)."""
    base = TrafficState.from_scenes([scene])
    lasts = [(change, crashed) for change in range(len(_CHANGES)) for crashed in (False, True)] + [None]
    rows = []
    for last in lasts:
        fields = {name: np.repeat(getattr(base, name)[:, -1:], len(middle) + 1, axis=1) for name in
                  base.__dataclass_fields__}
        for j, extra in enumerate(middle + [last]):
            if extra is None:  # an active HV last: nothing before it is trailing
                continue
            change, crashed = extra
            for name, value in {**_RESTING, "crashed": crashed, "active": False, "is_cav": False, "style": 0,
                                **_CHANGES[change]}.items():
                fields[name][0, j] = value
        if last is None:
            hv = int(np.flatnonzero(~base.is_cav[0])[0]) if (~base.is_cav[0]).any() else 0
            for name in base.__dataclass_fields__:
                fields[name][0, -1] = getattr(base, name)[0, hv]
            fields["is_cav"][0, -1], fields["style"][0, -1], fields["x"][0, -1] = False, 0, -50.0
        rows.append({name: np.concatenate([getattr(base, name), fields[name]], axis=1) for name in fields})
    state = TrafficState(**{name: np.concatenate([row[name] for row in rows]) for name in rows[0]})
    e, v = state.shape
    schedule = np.full((e, HORIZON, v), -1, dtype=np.int64)
    schedule[:, :, scene.cav_indices] = np.random.default_rng(seed).integers(0, 5, (e, HORIZON, scene.n_cavs))
    a, b = both(state, scene.road, scene.cav_target_speeds, HORIZON * FRAMES, schedule)
    for name in state.__dataclass_fields__:
        np.testing.assert_array_equal(_bits(getattr(a[0], name)), _bits(getattr(b[0], name)), err_msg=name)
    for ra, rb in zip(a[1], b[1]):
        np.testing.assert_array_equal(_bits(ra), _bits(rb))


def with_kernel(kernel, fn, *args, **kwargs):
    saved = os.environ.get("SHIELDPIS_KERNEL")
    os.environ["SHIELDPIS_KERNEL"] = kernel
    try:
        return fn(*args, **kwargs)
    finally:
        if saved is None:
            del os.environ["SHIELDPIS_KERNEL"]
        else:
            os.environ["SHIELDPIS_KERNEL"] = saved


@settings(max_examples=at_least(100), deadline=None)
@given(st.one_of(any_scenes(), env_scenes()), st.integers(0, 2**32 - 1), st.booleans())
def test_intents_on_the_kernel_equal_numpy(scene, seed, overrides):
    """The IGM's roll-out of lone CAVs (crashed ones, pending impacts, acceleration overrides included)."""
    from shieldpis.intent import rollout_cavs

    idx = np.repeat(scene.cav_indices, 5)
    b = idx.size
    rng = np.random.default_rng(seed)
    schedule = rng.integers(0, 5, (b, HORIZON))
    acc = None
    if overrides:
        acc = rng.uniform(-6, 4, (b, HORIZON * FRAMES))
        acc[rng.random(acc.shape) < 0.5] = np.nan
    args = (scene.road, scene.x[idx], scene.y[idx], scene.heading[idx], scene.speed[idx], scene.length[idx],
            scene.target_lane[idx], scene.target_speed[idx], scene.crashed[idx], np.asarray(scene.cav_target_speeds),
            schedule, FRAMES, 1 / 15, acc, scene.impact_x[idx], scene.impact_y[idx])
    ours, ref = with_kernel("c", rollout_cavs, *args), with_kernel("numpy", rollout_cavs, *args)
    for a, b_ in zip(ours, ref):
        np.testing.assert_allclose(a, b_, rtol=0, atol=TOL)


def test_single_frames_equal_one_run():
    """``frame`` called frame by frame (the fast simulator's way) and one ``run`` give the same states."""
    from shieldpis.bench import _decision_scenes

    scene = _decision_scenes(1, 3)[0][1]
    sim = Simulator(scene.road, scene.cav_target_speeds, kernel="c")
    state = TrafficState.from_scene(scene)
    schedule = np.full((1, HORIZON, scene.n_vehicles), -1)
    schedule[0][:, scene.cav_indices] = np.random.default_rng(0).integers(0, 5, (HORIZON, scene.n_cavs))
    end, (xs, *_) = sim.run(state, HORIZON * FRAMES, FRAMES, schedule, record=True)
    st_ = state
    for k in range(HORIZON * FRAMES):
        st_ = sim.frame(st_, schedule[:, k // FRAMES] if k % FRAMES == 0 else None)
        np.testing.assert_array_equal(np.stack([st_.x, st_.y, st_.heading, st_.speed], -1)[0], xs[0, :, k + 1])
    for name in ("x", "y", "heading", "speed", "lane", "target_lane", "crashed", "timer"):
        np.testing.assert_array_equal(getattr(st_, name), getattr(end, name))


@pytest.mark.parametrize("kernel", ["c", "numpy"])
@pytest.mark.parametrize("keep_at", [1, FRAMES, HORIZON * FRAMES])
def test_the_state_kept_mid_run_is_the_state_of_a_run_that_stops_there(kernel, keep_at):
    """``run(..., keep_at=k)`` (the SEM's roll-out that is also the env step) keeps exactly the state a run of
    k frames ends in, for every field, and still runs and records all the frames."""
    from shieldpis.bench import _decision_scenes

    scenes = [pair[1] for pair in _decision_scenes(3, 7)]
    sim = Simulator(scenes[0].road, scenes[0].cav_target_speeds, kernel=kernel)
    state = TrafficState.from_scenes(scenes)
    schedule = np.full((len(scenes), HORIZON, state.shape[1]), -1)
    schedule[:, :, :2] = np.random.default_rng(keep_at).integers(0, 5, (len(scenes), HORIZON, 2))
    end, recorded, kept = sim.run(state, HORIZON * FRAMES, FRAMES, schedule, record=True, keep_at=keep_at)
    stop, _ = sim.run(state, keep_at, FRAMES, schedule)
    whole, recorded_whole = sim.run(state, HORIZON * FRAMES, FRAMES, schedule, record=True)
    for name in state.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(kept, name), getattr(stop, name))
        np.testing.assert_array_equal(getattr(end, name), getattr(whole, name))
    for a, b in zip(recorded, recorded_whole):
        np.testing.assert_array_equal(a, b)
    assert np.array_equal(kept.x, end.x) == (keep_at == HORIZON * FRAMES)
    with pytest.raises(ValueError, match="keep_at"):
        sim.run(state, 3, keep_at=4)


@pytest.mark.parametrize("kernel", ["c", "numpy"])
@pytest.mark.parametrize("items", [("states",), ("crashed", "target_lane"), ("lane", "target_speed"), ()])
def test_a_run_records_what_it_is_asked_for_and_the_same_values(kernel, items):
    """``run(record=names)`` returns those items exactly as ``record=True`` does, None for the others, and the
    same end state; an unknown name is refused."""
    from shieldpis.bench import _decision_scenes
    from shieldpis.models.simulate import RECORDED

    scenes = [pair[1] for pair in _decision_scenes(3, 11)]
    sim = Simulator(scenes[0].road, scenes[0].cav_target_speeds, kernel=kernel)
    state = TrafficState.from_scenes(scenes)
    schedule = np.full((len(scenes), HORIZON, state.shape[1]), -1)
    schedule[:, :, :2] = np.random.default_rng(len(items)).integers(0, 5, (len(scenes), HORIZON, 2))
    end_all, every = sim.run(state, HORIZON * FRAMES, FRAMES, schedule, record=True)
    end, some = sim.run(state, HORIZON * FRAMES, FRAMES, schedule, record=items)
    if not items:
        assert some is None
    else:
        for name, all_values, values in zip(RECORDED, every, some):
            if name in items:
                assert values.dtype == all_values.dtype
                np.testing.assert_array_equal(values, all_values)
            else:
                assert values is None
    for name in state.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(end, name), getattr(end_all, name))
    with pytest.raises(ValueError, match="record: unknown"):
        sim.run(state, 3, record=("states", "speed"))


@pytest.mark.parametrize("kernel", ["c", "numpy"])
def test_a_run_of_some_rows_is_the_run_of_those_scenes(kernel):
    """``run(state, ..., rows=r)`` (repeats and any order) gives what a run of the state of those scenes gives:
    every field of the end state and of the kept state, and the record; bad rows are refused."""
    from shieldpis.bench import _decision_scenes

    scenes = [pair[1] for pair in _decision_scenes(4, 13)]
    sim = Simulator(scenes[0].road, scenes[0].cav_target_speeds, kernel=kernel)
    state = TrafficState.from_scenes(scenes)
    rows = np.array([3, 0, 3, 2])
    gathered = TrafficState(**{name: getattr(state, name)[rows] for name in state.__dataclass_fields__})
    schedule = np.full((len(rows), HORIZON, state.shape[1]), -1)
    schedule[:, :, :2] = np.random.default_rng(2).integers(0, 5, (len(rows), HORIZON, 2))
    want = sim.run(gathered, HORIZON * FRAMES, FRAMES, schedule, record=True, keep_at=FRAMES)
    got = sim.run(state, HORIZON * FRAMES, FRAMES, schedule, record=True, keep_at=FRAMES, rows=rows)
    for a, b in ((want[0], got[0]), (want[2], got[2])):
        for name in state.__dataclass_fields__:
            assert getattr(b, name).shape == getattr(a, name).shape
            np.testing.assert_array_equal(getattr(b, name), getattr(a, name))
    for a, b in zip(want[1], got[1]):
        np.testing.assert_array_equal(b, a)
    for bad in (np.array([4]), np.array([-1]), np.array([[0]]), np.array([0.5])):
        with pytest.raises(ValueError, match="rows"):
            sim.run(state, 3, rows=bad)


@pytest.mark.parametrize("mode", ["easy", "hard"])
def test_the_sems_tests_fused_into_a_run_are_those_on_its_record(mode):
    """``_ckernel.run(..., near=...)`` (each scene's two SEM tests right after its frames) gives the flags that
    ``near_flags`` gives on the run's recorded states, a slot's recorded crash counted in both (within only on
    valid slots), and the run itself is the same as without them."""
    from shieldpis.envs.fast_merge import FastMergeEnv
    from shieldpis.shields.batch import _RECORD

    rng = np.random.default_rng(3)
    env = FastMergeEnv(8, config={"mode": mode})
    env.reset(seed=3)
    for _ in range(12):
        env.step(rng.integers(0, 5, (8, env.max_cavs)))
    state, tables, c = env.state.copy(), env.sim._tables, env.max_cavs
    state.crashed[5, :2] = True  # crashed already, whatever the separations: both tests hold for their slots
    rows = np.array([5, 1, 1, 7, 0, 2])
    e, v = len(rows), state.shape[1]
    schedule = np.full((e, HORIZON, v), -1)
    schedule[:, :, :c] = rng.integers(0, 5, (e, HORIZON, c))
    cols = np.array([rng.permutation(c) for _ in range(e)])  # each row its own slot-to-column map
    valid = np.arange(c)[None, :] < env.n_cavs[rows][:, None]
    for d in (0.5, 3.0, 12.0):  # from hardly any pair within reach to many
        near = (cols, valid, d + 1e-6 + 1e-6, d + 1e-6, d, 1e-6)
        fused = _ckernel.run(tables, state, HORIZON * FRAMES, FRAMES, schedule, None, _RECORD, FRAMES, rows, near)
        plain = _ckernel.run(tables, state, HORIZON * FRAMES, FRAMES, schedule, None, _RECORD, FRAMES, rows)
        states = fused[1][0]
        want = _ckernel.near_flags(states, state.length[rows], state.width[rows], state.active[rows], cols, valid,
                                   env.road.obstacle_boxes, *near[2:])
        crashed = fused[1][1][np.arange(e)[:, None], cols].any(axis=-1)  # a slot's crash counts in both tests
        assert crashed[0].sum() >= 2
        want = ((want[0] | crashed) & valid, want[1] | crashed)
        np.testing.assert_array_equal(fused[3][0], want[0])
        np.testing.assert_array_equal(fused[3][1], want[1])
        for a, b in zip(fused[1], plain[1]):
            assert (a is None and b is None) or np.array_equal(a, b)
        for got, ref in ((fused[0], plain[0]), (fused[2], plain[2])):
            for name in ref:
                np.testing.assert_array_equal(got[name], ref[name])
    assert want[0].any() and not want[0].all()  # the largest distance finds some pairs, not all
    with pytest.raises(ValueError, match="near"):
        _ckernel.run(tables, state, 3, FRAMES, None, None, ("crashed",), None, rows, near)


def test_runs_read_the_state_as_it_is_now_whatever_its_layout():
    """The kernel copies its input from the state's own arrays (kept per state object): a state whose fields are
    strided views gives the run of its contiguous copy, and a state changed in place between two runs is read
    as it is at the second one."""
    from shieldpis.bench import _decision_scenes

    scenes = [pair[1] for pair in _decision_scenes(3, 17)]
    sim = Simulator(scenes[0].road, scenes[0].cav_target_speeds, kernel="c")
    state = TrafficState.from_scenes(scenes)
    wide = {name: np.repeat(getattr(state, name), 2, axis=0)[::2] for name in state.__dataclass_fields__}
    strided = TrafficState(**wide)
    assert not strided.x.flags.c_contiguous
    for name in state.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(sim.run(strided, 9)[0], name), getattr(sim.run(state, 9)[0], name))
    mutable = state.copy()
    first = sim.run(mutable, 9)[0]
    mutable.x[:] += 7.0
    second = sim.run(mutable, 9)[0]
    fresh = sim.run(mutable.copy(), 9)[0]
    np.testing.assert_array_equal(second.x, fresh.x)
    assert not np.array_equal(second.x, first.x)
    key = id(mutable)
    assert key in _ckernel._SOURCES
    del mutable
    assert key not in _ckernel._SOURCES  # the kept source (its arrays) goes with the state


@settings(max_examples=at_least(30), deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["easy", "hard"]))
def test_available_actions_on_the_kernel_equal_numpy(seed, mode):
    """``_ckernel.available_actions`` against numpy's ``batch._available`` and ``fast_merge.action_masks`` (the
    env's, padded slots IDLE only) on fast-env batches mid-episode, with CAVs moved to the edges of the side
    lanes' reach (|r| = 2 width, s = 0, s = length + 5 m, a hair either side) and set-points at the ends of
    the grid, between grid speeds, beyond it and NaN."""
    from shieldpis.envs.fast_merge import FastMergeEnv, action_masks
    from shieldpis.shields.batch import _available

    rng = np.random.default_rng(seed)
    env = FastMergeEnv(6, config={"mode": mode})
    env.reset(seed=seed)
    for _ in range(int(rng.integers(0, 20))):
        env.step(rng.integers(0, 5, (6, env.max_cavs)))
    tables, road, grid, c = env.sim._tables, env.road, env.grid, env.max_cavs
    state = env.state.copy()
    e = state.shape[0]
    with_sides = np.flatnonzero((road.side_left >= 0) | (road.side_right >= 0))
    for k in range(e):
        for i in range(c):
            if rng.random() < 0.6:  # onto a lane with a side lane (forbidden ones included)
                state.lane[k, i] = rng.choice(with_sides)
            side = road.side_left[state.lane[k, i]] if rng.random() < 0.5 else road.side_right[state.lane[k, i]]
            if side >= 0 and rng.random() < 0.8:  # onto an edge of the side lane's reach
                s = rng.choice([0.0, road.length[side] + 5.0, rng.uniform(0, road.length[side])])
                r = rng.choice([2 * road.width[side], -2 * road.width[side], rng.uniform(-1, 1)])
                x, y = road.position(np.array([side]), np.array([s]), np.array([r]))[0]
                nudge = rng.choice([0.0, 1e-9, -1e-9])
                state.x[k, i], state.y[k, i] = x + nudge, y + nudge
            state.target_speed[k, i] = rng.choice([grid[0], grid[-1], grid[0] - 1, grid[-1] + 1,
                                                   rng.uniform(grid[0], grid[-1]), np.nan, state.target_speed[k, i]])
    cols = np.broadcast_to(np.arange(c), (e, c))
    with np.errstate(invalid="ignore"):
        want = _available(road, state, cols, grid)
        want_env = action_masks(road, state, c, env.agents_mask, grid)
    np.testing.assert_array_equal(_ckernel.available_actions(tables, state, cols), want)
    np.testing.assert_array_equal(action_masks(road, state, c, env.agents_mask, grid, tables), want_env)
    assert want[..., 1].all() and (want_env[~env.agents_mask] == [0, 1, 0, 0, 0]).all()


def test_kernel_leaves_its_input_intact():
    from shieldpis.bench import _decision_scenes

    scene = _decision_scenes(1, 5)[0][1]
    state = TrafficState.from_scenes([scene, scene])
    before = state.copy()
    Simulator(scene.road, scene.cav_target_speeds, kernel="c").run(state, 12)
    for name in before.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(state, name), getattr(before, name))


def test_kernel_choice_and_errors(monkeypatch):
    from shieldpis import Road

    road = Road.preset("paper-merge")
    assert Simulator(road, kernel="numpy").kernel == "numpy"
    assert Simulator(road, kernel="c").kernel == "c"
    monkeypatch.setenv("SHIELDPIS_KERNEL", "numpy")
    assert Simulator(road).kernel == "numpy"
    monkeypatch.setenv("SHIELDPIS_KERNEL", "fortran")
    with pytest.raises(ValueError, match="SHIELDPIS_KERNEL"):
        Simulator(road)
    with pytest.raises(ValueError, match="^kernel"):
        Simulator(road, kernel="fortran")
    monkeypatch.delenv("SHIELDPIS_KERNEL")
    assert Simulator(road).kernel == "c"
    # a build that is missing: auto falls back to numpy, an explicit request says why it cannot
    monkeypatch.setattr(_ckernel, "_LIB", None)
    monkeypatch.setattr(_ckernel, "_LOAD_ERROR", "no module named shieldpis.models._kernel")
    assert Simulator(road).kernel == "numpy"
    with pytest.raises(ValueError, match="not available.*no module"):
        Simulator(road, kernel="c")


def test_simulator_pickles_with_its_kernel():
    from shieldpis import Road

    sim = pickle.loads(pickle.dumps(Simulator(Road.preset("paper-merge"), kernel="c")))
    assert sim.kernel == "c" and sim._tables.struct.n_lanes == sim.road.n_lanes


def test_bad_lane_index_is_refused():
    from shieldpis.bench import _decision_scenes

    scene = _decision_scenes(1, 7)[0][1]
    state = TrafficState.from_scene(scene)
    bad = TrafficState(**{**state.__dict__, "lane": np.full(state.shape, 99)})
    with pytest.raises(ValueError, match="state.lane"):
        Simulator(scene.road, scene.cav_target_speeds, kernel="c").run(bad, 1)


@needs_exact_math
def test_numpy_loops_and_dot_are_in_use_on_this_build():
    """The loops are read off numpy's ufunc objects and np.dot's rounding is matched, both checked at load;
    where they hold, the reason says so (and where not, this and the bit-for-bit tests skip with it)."""
    assert _ckernel.EXACT_MATH
    assert _ckernel.DOT_FUSED in (True, False)
    assert "np.dot rounds" in _ckernel.EXACT_MATH_REASON


def test_default_kernel_is_what_the_environment_says():
    assert _ckernel.resolve(None) == ("numpy" if os.environ.get("SHIELDPIS_KERNEL") == "numpy" else "c")


def test_no_vehicles_and_no_obstacles():
    """Zero-sized buffers (an empty batch row on a road without obstacles) are not an allocation failure."""
    from shieldpis import Road
    from shieldpis.road import Lane

    road = Road.from_lanes([Lane(("a", "b", 0), (0.0, 0.0), (100.0, 0.0))])
    dtypes = {"lane": np.int64, "target_lane": np.int64, "style": np.int64, "crashed": bool, "is_cav": bool,
              "active": bool}
    state = TrafficState(**{name: np.zeros((2, 0), dtype=dtypes.get(name, float))
                            for name in TrafficState.__dataclass_fields__})
    _, recorded = Simulator(road, kernel="c").run(state, 3, record=True)
    assert recorded[0].shape == (2, 0, 4, 4)


@pytest.mark.parametrize("speeds", [(39.5, 39.5), (40.5, 40.0)])  # (40.5, 40.0): one over, one at the limit
@pytest.mark.parametrize("crashed", [False, True])
def test_intents_above_the_speed_limit_on_the_kernel_equal_numpy(crashed, speeds):
    """Overrides that push a CAV past highway-env's MAX_SPEED (40 m/s): the speed limit of both paths
    (which the numpy path may skip only without overrides, crashes and impacts) gives the same states."""
    from shieldpis import Scene
    from shieldpis.intent import rollout_cavs
    from shieldpis.models import kinematics

    from .test_scene import EXAMPLE

    d = {**EXAMPLE, "vehicles": [{"id": "cav0", "kind": "cav", "x": 100.0, "y": 0.0, "heading": 0.0,
                                  "speed": 30.0, "lane": ["a", "b", 0], "crashed": crashed}], "actions": {}}
    scene = Scene.from_dict(d)
    idx = np.repeat(scene.cav_indices, 2)
    schedule = np.array([[3] * HORIZON, [1] * HORIZON])  # FASTER, IDLE
    acc = np.full((2, HORIZON * FRAMES), 6.0)
    args = (scene.road, scene.x[idx], scene.y[idx], scene.heading[idx], np.array(speeds), scene.length[idx],
            scene.target_lane[idx], scene.target_speed[idx], scene.crashed[idx], np.asarray(scene.cav_target_speeds),
            schedule, FRAMES, 1 / 15, acc)
    ours, ref = with_kernel("c", rollout_cavs, *args), with_kernel("numpy", rollout_cavs, *args)
    for a, b_ in zip(ours, ref):
        np.testing.assert_allclose(a, b_, rtol=0, atol=TOL)
    no_impacts = np.full(2, np.nan)  # given as NaN or left out: the same roll-out, on both paths
    for kernel, want in (("c", ours), ("numpy", ref)):
        for a, b_ in zip(with_kernel(kernel, rollout_cavs, *args, impact_x=no_impacts, impact_y=no_impacts), want):
            np.testing.assert_array_equal(a, b_)
    if not crashed:  # past the limit, highway-env caps the acceleration at MAX_SPEED - v: back towards 40
        v = ref[0][:, :, 3]
        assert v.max() > kinematics.MAX_SPEED and np.all(v[:, -1] < v.max(axis=1))


@pytest.mark.parametrize("where", ["turned road", "lane ends", "changing past a lane end"])
def test_intents_on_a_turned_road_and_across_lane_ends_on_the_kernel_equal_numpy(where):
    """Two cases the random scenes seldom reach: lanes not along x (the lateral coordinate is a dot product
    with the lane normal) with lane changes, and CAVs driving past the end of their lane during the
    roll-out (the target lane moves on to the next lane mid-horizon)."""
    from shieldpis import Scene
    from shieldpis.intent import rollout_cavs

    from .test_shield_details import _road_at

    if where == "turned road":
        road = _road_at(0.3)
        vehicles = []
        for k, lane in enumerate((0, 1)):
            x, y = (float(c) for c in road.position(lane, 60.0 + 40 * k, 0.3))
            vehicles.append({"id": f"cav{k}", "kind": "cav", "x": x, "y": y, "heading": 0.3, "speed": 22.0,
                             "lane": ["a", "b", lane]})
        scene = Scene.from_dict({"schema": "shieldpis.scene/1", "road": road.to_dict(), "actions": {},
                                 "vehicles": vehicles})
    elif where == "changing past a lane end":  # a-b-0 ends at x = 100, a-b-1 at 150: LANE_LEFT at x = 103
        lanes = [{"from": f, "to": t, "id": k, "start": [x0, 4.0 * k], "end": [x1, 4.0 * k]}  # lands past its end
                 for f, t, k, x0, x1 in (("a", "b", 0, 0, 100), ("a", "b", 1, 0, 150), ("b", "c", 0, 100, 400),
                                         ("b", "c", 1, 150, 400))]
        scene = Scene.from_dict({"schema": "shieldpis.scene/1", "road": {"lanes": lanes}, "actions": {},
                                 "vehicles": [{"id": "cav0", "kind": "cav", "x": 103.0, "y": 4.0, "heading": 0.0,
                                               "speed": 20.0, "lane": ["a", "b", 1]}]})
    else:
        from .test_scene import EXAMPLE

        scene = Scene.from_dict({**EXAMPLE, "actions": {}, "vehicles": [
            {"id": "cav0", "kind": "cav", "x": 300.0, "y": 0.0, "heading": 0.0, "speed": 30.0, "lane": ["a", "b", 0]},
            {"id": "cav1", "kind": "cav", "x": 395.0, "y": 0.0, "heading": 0.0, "speed": 30.0, "lane": ["b", "c", 0]},
            {"id": "cav2", "kind": "cav", "x": 200.0, "y": 10.5, "heading": 0.0, "speed": 30.0,
             "lane": ["j", "k", 0]}]})
    codes = np.arange(5)
    idx = np.repeat(scene.cav_indices, 5)
    schedule = np.repeat(np.tile(codes, scene.n_cavs)[:, None], HORIZON, axis=1)
    args = (scene.road, scene.x[idx], scene.y[idx], scene.heading[idx], scene.speed[idx], scene.length[idx],
            scene.target_lane[idx], scene.target_speed[idx], scene.crashed[idx], np.asarray(scene.cav_target_speeds),
            schedule, FRAMES, 1 / 15)
    ours, ref = with_kernel("c", rollout_cavs, *args), with_kernel("numpy", rollout_cavs, *args)
    for a, b_ in zip(ours, ref):
        np.testing.assert_allclose(a, b_, rtol=0, atol=TOL)
    states, targets = ref[0], ref[1]
    if where == "turned road":  # LANE_RIGHT of cav0 (row 2) and LANE_LEFT of cav1 (row 5) move them across
        r = -np.sin(0.3) * states[..., 0] + np.cos(0.3) * states[..., 1]
        assert r[2, -1] - r[2, 0] > 1.0 and r[5, -1] - r[5, 0] < -1.0
    elif where == "lane ends":  # every CAV's target lane moved on during the roll-out
        assert all((targets[5 * c + 1] != targets[5 * c + 1, 0]).any() for c in range(scene.n_cavs))
    else:  # LANE_LEFT (row 0) ends on b-c-0
        assert scene.road.lanes[int(targets[0, -1])].key == ("b", "c", 0)


@pytest.mark.parametrize("mode", ["easy", "hard"])
def test_headway_distances_on_the_kernel_equal_numpy(mode):
    """The kernel's headway distances (the env's reward term and the SEM's priorities) are numpy's, along
    random episodes that pass the merge and its lane ends; and so are the priorities computed with them."""
    from shieldpis import make_shield
    from shieldpis.envs.fast_merge import FastMergeEnv, headway_distances
    from shieldpis.shields.batch import _priorities

    env = FastMergeEnv(16, config={"mode": mode})
    env.reset(seed=5)
    rng = np.random.default_rng(5)
    c = env.max_cavs
    cols = np.broadcast_to(np.arange(c), (env.num_envs, c))
    valid = env.agents_mask
    shared = 0
    for _ in range(60):
        st_ = env.state
        want = headway_distances(env.road, st_, c, 60.0)
        np.testing.assert_array_equal(headway_distances(env.road, st_, c, 60.0, env.sim.exact_tables), want)
        one, two = make_shield("sem", seed=3), make_shield("sem", seed=3)
        np.testing.assert_array_equal(_priorities(one, env.road, st_, cols, valid, env.sim),
                                      _priorities(two, env.road, st_, cols, valid))
        shared += int((want < 60.0).sum())
        env.step(rng.integers(0, 5, size=(env.num_envs, c)))
    assert shared > 0


@pytest.mark.parametrize("mode", ["easy", "hard"])
def test_observations_on_the_kernel_equal_numpy(mode):
    """The kernel's observations are numpy's bit for bit along random episodes, with padded slots, ties in
    the distance along the lane, fewer than 4 vehicles in range, and a vehicle exactly at the perception
    distance (where numpy decides)."""
    from shieldpis.envs.fast_merge import FastMergeEnv, observe

    env = FastMergeEnv(12, config={"mode": mode})
    env.reset(seed=11)
    rng = np.random.default_rng(11)
    c = env.max_cavs
    perception = env._ref.PERCEPTION_DISTANCE
    for step in range(60):
        st_ = env.state.copy()
        mask = env.agents_mask.copy()
        if step % 3 == 1:  # a tie: vehicle 1 as far behind vehicle 0 as vehicle 2 is ahead of it
            st_.x[:, 1], st_.x[:, 2] = st_.x[:, 0] - 7.0, st_.x[:, 0] + 7.0
            st_.y[:, 1] = st_.y[:, 2] = st_.y[:, 0]
            mask[::4, -1] = False
        if step % 3 == 2:  # most vehicles far away
            st_.x[:, 3:] += 500.0
        want = observe(env.road, st_, c, mask, perception)
        got = observe(env.road, st_, c, mask, perception, tables=env.sim.exact_tables)
        assert got.dtype == want.dtype == np.float32
        np.testing.assert_array_equal(got, want)
        env.step(rng.integers(0, 5, size=(env.num_envs, c)))
    st_ = env.state.copy()
    st_.x[:, 1], st_.y[:, 1] = st_.x[:, 0] + perception, st_.y[:, 0]  # exactly at the boundary: numpy's test
    assert _ckernel.observe(env.sim._tables, st_, c, env.agents_mask, perception,
                            ((-150.0, 150.0), (-12.0, 12.0), (-45.0, 45.0), (-45.0, 45.0))) is None
    np.testing.assert_array_equal(observe(env.road, st_, c, env.agents_mask, perception, tables=env.sim.exact_tables),
                                  observe(env.road, st_, c, env.agents_mask, perception))
