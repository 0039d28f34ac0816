"""Our vectorised lane geometry against highway-env's own lane objects, on random points."""

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-env's envs)
import numpy as np
import pytest

from shieldpis.road import MERGE_LANE, Road

TOL = 1e-9  # [m], [rad]: the formulas are the same, only the order of float operations may differ


def _highway_env_roads():
    merge = gym.make("merge-v0").unwrapped
    highway = gym.make("highway-v0", config={"lanes_count": 4}).unwrapped
    merge.reset(seed=0)
    highway.reset(seed=0)
    return {
        "paper-merge": Road.preset("paper-merge").to_highway_env(),
        "merge-v0": merge.road,
        "highway-v0": highway.road,
        "rotated": _rotated_road(),  # lanes not along x: the general formulas, not the axis-aligned shortcut
    }


def _rotated_road():
    from highway_env.road.lane import SineLane, StraightLane
    from highway_env.road.road import Road as HERoad
    from highway_env.road.road import RoadNetwork

    net = RoadNetwork()
    net.add_lane("p", "q", StraightLane([0, 0], [80, 60]))
    net.add_lane("p", "q", StraightLane([-2.4, 3.2], [77.6, 63.2]))
    net.add_lane("q", "r", SineLane([80, 60], [100, 160], 2.0, 0.05, 0.3))
    net.add_lane("r", "s", StraightLane([100, 160], [40, 200], forbidden=True))
    return HERoad(network=net)


HE_ROADS = _highway_env_roads()


def _sample_points(he_road, rng, n=400):
    """Points near every lane (random lane coordinates, mapped by highway-env) and uniformly in the box."""
    pts = []
    lanes = he_road.network.lanes_list()
    for lane in lanes:
        s = rng.uniform(-20, lane.length + 20, size=n // len(lanes) + 1)
        r = rng.uniform(-6, 6, size=s.size)
        pts += [lane.position(si, ri) for si, ri in zip(s, r)]
    xs = np.array([p[0] for p in pts])
    lo = np.array([xs.min() - 30, -20.0])
    hi = np.array([xs.max() + 30, 30.0])
    pts += list(rng.uniform(lo, hi, size=(n, 2)))
    return np.array(pts)


@pytest.fixture(params=sorted(HE_ROADS))
def roads(request):
    he = HE_ROADS[request.param]
    return request.param, he, Road.from_highway_env(he)


def test_lanes_in_highway_env_graph_order(roads):
    _, he, ours = roads
    keys = [(f, t, i) for f, tos in he.network.graph.items() for t, ls in tos.items() for i in range(len(ls))]
    assert list(ours.lane_keys) == keys


def test_local_coordinates_match_highway_env(roads):
    _, he, ours = roads
    pts = _sample_points(he, np.random.default_rng(1))
    s_all, r_all = ours.local_coordinates_all(pts)
    for j, key in enumerate(ours.lane_keys):
        lane = he.network.get_lane(key)
        expected = np.array([lane.local_coordinates(p) for p in pts])
        np.testing.assert_allclose(s_all[:, j], expected[:, 0], rtol=0, atol=TOL)
        np.testing.assert_allclose(r_all[:, j], expected[:, 1], rtol=0, atol=TOL)


def test_position_and_heading_match_highway_env(roads):
    _, he, ours = roads
    rng = np.random.default_rng(2)
    for j, key in enumerate(ours.lane_keys):
        lane = he.network.get_lane(key)
        s = rng.uniform(-10, lane.length + 10, 300)
        r = rng.uniform(-5, 5, 300)
        expected = np.array([lane.position(si, ri) for si, ri in zip(s, r)])
        np.testing.assert_allclose(ours.position(j, s, r), expected, rtol=0, atol=TOL)
        np.testing.assert_allclose(ours.heading_at(j, s), [lane.heading_at(si) for si in s], rtol=0, atol=TOL)
        # and back: local_coordinates inverts position on this lane
        s_back, r_back = ours.local_coordinates(j, expected)
        np.testing.assert_allclose(s_back, s, rtol=0, atol=1e-6 if lane.__class__.__name__ == "SineLane" else TOL)


def test_closest_lane_matches_highway_env(roads):
    _, he, ours = roads
    rng = np.random.default_rng(3)
    pts = _sample_points(he, rng)
    headings = rng.uniform(-0.6, 0.6, len(pts))
    ours_plain = ours.closest_lane(pts)
    ours_heading = ours.closest_lane(pts, headings)
    for p, h, a, b in zip(pts, headings, ours_plain, ours_heading):
        assert ours.lane_keys[a] == he.network.get_closest_lane_index(p)
        assert ours.lane_keys[b] == he.network.get_closest_lane_index(p, h)


def test_lane_predicates_match_highway_env(roads):
    _, he, ours = roads
    pts = _sample_points(he, np.random.default_rng(4), n=200)
    for j, key in enumerate(ours.lane_keys):
        lane = he.network.get_lane(key)
        on = ours.on_lane(j, pts, margin=1.0)
        reach = ours.is_reachable_from(j, pts)
        after = ours.after_end(j, pts)
        for p, a, b, c in zip(pts, on, reach, after):
            assert a == lane.on_lane(p, margin=1.0)
            assert b == lane.is_reachable_from(p)
            assert c == lane.after_end(p)


def test_road_graph_matches_highway_env(roads):
    _, he, ours = roads
    rng = np.random.default_rng(5)
    for j, key in enumerate(ours.lane_keys):
        assert [ours.lane_keys[k] for k in ours.side_lanes(j)] == he.network.side_lanes(key)
        lane = he.network.get_lane(key)
        for s in rng.uniform(0, lane.length, 5):
            p = lane.position(s, rng.uniform(-2, 2))
            assert ours.lane_keys[ours.next_lane(j, p)] == he.network.next_lane(key, position=p)


def test_vectorised_graph_tables_match_highway_env(roads):
    _, he, ours = roads
    rng = np.random.default_rng(6)
    lanes, points = [], []
    for j, key in enumerate(ours.lane_keys):
        lane = he.network.get_lane(key)
        for s in rng.uniform(lane.length - 10, lane.length + 5, 20):
            lanes.append(j)
            points.append(lane.position(s, rng.uniform(-3, 3)))
    many = ours.next_lane_many(np.array(lanes), np.array(points))
    for j, p, got in zip(lanes, points, many):
        assert ours.lane_keys[got] == he.network.next_lane(ours.lane_keys[j], position=p)
    for j, (f, t, i) in enumerate(ours.lane_keys):
        n = len(he.network.graph[f][t])
        assert ours.lane_keys[ours.command_left[j]] == (f, t, int(np.clip(i - 1, 0, n - 1)))
        assert ours.lane_keys[ours.command_right[j]] == (f, t, int(np.clip(i + 1, 0, n - 1)))
        sides = [ours.lane_keys[k] for k in (ours.side_left[j], ours.side_right[j]) if k >= 0]
        assert sides == he.network.side_lanes((f, t, i))
        assert ours.speed_limit[j] == he.network.get_lane((f, t, i)).speed_limit


def test_round_trip_through_highway_env_and_dict(roads):
    name, he, ours = roads
    again = Road.from_highway_env(ours.to_highway_env())
    assert again == ours
    assert Road.from_dict(ours.to_dict()) == ours
    assert (ours.name == "paper-merge") == (name == "paper-merge")


def test_paper_merge_geometry():
    road = Road.preset("paper-merge")
    merge = road.lane_index(MERGE_LANE)
    ramp = road.lane_index(("k", "b", 0))
    np.testing.assert_allclose(road.position(ramp, [0.0, 100.0], 0.0), [[220, 10.5], [320, 4.0]], atol=TOL)
    np.testing.assert_allclose(road.position(merge, [0.0, 100.0], 0.0), [[320, 4.0], [420, 4.0]], atol=TOL)
    assert road.length[merge] == 100.0
    assert [o.to_dict() for o in road.obstacles] == [{"x": 420.0, "y": 4.0, "heading": 0.0, "length": 2.0,
                                                      "width": 2.0}]
    assert [road.lanes[i].key for i in np.flatnonzero(road.forbidden)] == [("b", "c", 1), ("j", "k", 0),
                                                                          ("k", "b", 0)]
    # only ramp -> main line changes are possible: the main lane is reachable from the merge lane, not back
    assert road.is_reachable_from(road.lane_index(("b", "c", 0)), [350.0, 4.0])
    assert not road.is_reachable_from(merge, [350.0, 0.0])


def test_unknown_preset_is_refused():
    with pytest.raises(ValueError, match="road: unknown road preset"):
        Road.preset("nowhere")
