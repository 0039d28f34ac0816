"""The SEM's conflicts and certificates from the box pairs that can come near (shieldpis.geometry.near) equal
those of every CAV against every box, bit for bit: decisions, certificates, trajectories and records."""

from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from proofs_tests.conftest import at_least
from shieldpis import Scene, make_shield
from shieldpis.geometry.near import near_certificates, near_separation
from shieldpis.geometry.sat import TOUCH_TOL
from shieldpis.predict import Trajectories, rollout_action_sets
from shieldpis.shields.base import certify_trajectories, pairwise_separation
from shieldpis.shields.fcl import FCLShield
from shieldpis.shields.sem import SEMShield
from shieldpis.testing import dense_scenes, scenes


class WholeRoadSEM(SEMShield):
    """The reference: every CAV's box against every box, at every roll-out."""

    near_geometry = False


def _near_always():
    """The sweep on every scene (it takes over only above NEAR_MIN_PAIRS pairs, where it is cheaper)."""
    return mock.patch("shieldpis.shields.sem.worth_it", lambda scene: True)


def _same_result(a, b) -> None:
    assert a.actions == b.actions
    assert a.certificates == b.certificates
    assert np.array_equal(a.trajectories.states, b.trajectories.states)
    assert np.array_equal(a.trajectories.crashed, b.trajectories.crashed)
    assert np.array_equal(a.trajectories.target_lane, b.trajectories.target_lane)
    for key in ("priority_order", "rollouts", "trace", "repaired"):
        assert a.extra[key] == b.extra[key], key


def _proposal(scene, codes):
    return {cid: codes[k % len(codes)] for k, cid in enumerate(scene.cav_ids)}


@settings(max_examples=at_least(60), deadline=None)
@given(scene=st.one_of(scenes(max_cavs=6, max_hvs=6), dense_scenes()), codes=st.lists(st.integers(0, 4), min_size=6,
                                                                                        max_size=6),
       safety=st.sampled_from([0.0, 0.5, 3.0]), seed=st.integers(0, 3))
def test_near_geometry_decides_as_the_whole_road(scene, codes, safety, seed):
    proposal = _proposal(scene, codes)
    with _near_always():
        near = SEMShield(safety_distance=safety, seed=seed).correct(scene, proposal)
    whole = WholeRoadSEM(safety_distance=safety, seed=seed).correct(scene, proposal)
    _same_result(near, whole)


@settings(max_examples=at_least(60), deadline=None)
@given(scene=st.one_of(scenes(max_cavs=6, max_hvs=6), dense_scenes()), codes=st.lists(st.integers(0, 4), min_size=6,
                                                                                        max_size=6),
       safety=st.sampled_from([0.0, 1.0, 20.0]))
def test_near_pairs_hold_every_conflict_and_the_certificate(scene, codes, safety):
    cav = scene.cav_indices
    sets = np.array([[codes[k % 6] for k in range(scene.n_cavs)]], dtype=np.int64)
    states, crashed, targets = rollout_action_sets(scene, sets)
    traj = Trajectories(scene.ids, states[0], crashed[0], crashed[0], targets[0], 1 / 15, "")
    full, _ = pairwise_separation(scene, traj)
    threshold = safety + TOUCH_TOL
    near = near_separation(scene, states[0], threshold)
    assert np.array_equal(near.conflicts(threshold), (full <= threshold).any(axis=(1, 2)))
    # the kept separations are the full array's, bit for bit; every pair left out is farther than the reach
    assert np.array_equal(near.sep, full[near.cav, near.other])
    left_out = np.ones(full.shape[:2], dtype=bool)
    left_out[near.cav, near.other] = False
    left_out[np.arange(len(cav)), cav] = False
    assert (full[left_out] > threshold).all()
    dense = certify_trajectories(scene, traj, safety, separation=pairwise_separation(scene, traj))
    assert near_certificates(scene, crashed[0], safety, near) == dense == certify_trajectories(scene, traj, safety)


def _scale_scene(n, seed):
    from shieldpis.bench import scale_scene

    return scale_scene(n, seed)


@pytest.mark.parametrize("n, seed", [(4, 0), (8, 1), (16, 2), (16, 3)])
def test_near_geometry_on_the_long_road(n, seed):
    """The scale benchmark's road (4 lanes, 6 km, vehicles 30 m apart): the same decisions as the whole road,
    with interventions and repairs happening (random proposals in dense traffic)."""
    scene = _scale_scene(n, seed)
    with _near_always():
        near = SEMShield(seed=seed).correct(scene, scene.actions)
    whole = WholeRoadSEM(seed=seed).correct(scene, scene.actions)
    _same_result(near, whole)
    assert near.intervened


def test_near_geometry_pairs_grow_linearly():
    """On the long road the kept pairs are a few per CAV, not every box."""
    scene = _scale_scene(16, 0)
    states, _, _ = rollout_action_sets(scene, scene.action_array()[None])
    near = near_separation(scene, states[0], TOUCH_TOL)
    assert len(near.cav) <= 6 * scene.n_cavs < scene.n_cavs * (scene.n_vehicles - 1)


def test_near_geometry_certifies_a_lone_cav():
    """No other box at all: the full array's only row is the CAV's own (+inf); the same certificate."""
    scene = Scene.from_dict({"schema": "shieldpis.scene/1", "road": "paper-merge", "vehicles": [
        {"id": "cav0", "kind": "cav", "x": 100.0, "y": 0.0, "heading": 0.0, "speed": 25.0, "lane": ["a", "b", 0],
         "target_speed": 25.0}]})
    with _near_always():
        near = SEMShield().correct(scene, {"cav0": 3})
    whole = WholeRoadSEM().correct(scene, {"cav0": 3})
    _same_result(near, whole)


def test_fcl_and_qp_keep_their_geometry():
    """The FCL shield judges on its own exact distances (its _conflicts); the QP's fallback is the SEM's."""
    assert FCLShield._conflicts is not SEMShield._conflicts
    qp = make_shield("qp")
    assert type(qp._sem) is SEMShield and qp._sem.near_geometry


def test_the_sweep_takes_over_only_where_it_is_cheaper():
    """The paper road runs the full array, as before; the long road at N = 30 and above the sweep."""
    from shieldpis.geometry.near import worth_it

    assert not worth_it(Scene.from_dict({"schema": "shieldpis.scene/1", "road": "paper-merge", "vehicles": [
        {"id": f"cav{k}", "kind": "cav", "x": 20.0 * k, "y": 0.0, "heading": 0.0, "speed": 25.0,
         "lane": ["a", "b", 0], "target_speed": 25.0} for k in range(6)] + [
        {"id": f"hv{k}", "kind": "hv", "x": 10.0 + 20.0 * k, "y": 0.0, "heading": 0.0, "speed": 25.0,
         "lane": ["a", "b", 0]} for k in range(6)]}))
    assert worth_it(_scale_scene(30, 0))


def test_the_sweep_decides_as_the_whole_road_where_it_takes_over():
    """N = 30 on the long road, where the shield itself picks the sweep."""
    scene = _scale_scene(30, 4)
    near = SEMShield(seed=4).correct(scene, scene.actions)
    whole = WholeRoadSEM(seed=4).correct(scene, scene.actions)
    _same_result(near, whole)
    assert near.intervened
