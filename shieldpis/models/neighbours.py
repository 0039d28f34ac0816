"""Leader / follower search of highway-env's ``Road.neighbour_vehicles`` (legacy same-lane rule), vectorised.

For a vehicle i and a lane l, with s_n the longitudinal coordinate of road object n on l:

    candidates  = {n != i : n is on l, i.e. |r_n| <= width/2 + 1 m and -5 m <= s_n < length + 5 m}
    front(i, l) = argmin {s_n : s_n >= s_i}     (the last such object in road order on ties)
    rear(i, l)  = argmax {s_n : s_n <  s_i}     (the first on ties)

Road objects are the vehicles then the road's obstacles (which count as leaders: a ramp vehicle brakes for
the end of the merge lane). A vehicle on the next lane segment is invisible until it is within 5 m past the
end of l, exactly as in highway-env 1.12.1 with ``neighbour_vehicles_connected_lanes=False``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shieldpis.road import VEHICLE_LENGTH, Road

ON_LANE_MARGIN = 1.0  # [m] margin of highway-env's neighbour search around the lane width
NONE = -1


@dataclass(frozen=True)
class Objects:
    """Vehicles and obstacles of a batch as one axis ``N = V + O``, arrays ``(E, N)``."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    width: np.ndarray
    lane: np.ndarray
    target_speed: np.ndarray
    is_vehicle: np.ndarray
    present: np.ndarray
    s: np.ndarray  # (E, N, L) longitudinal coordinate of every object on every lane
    r: np.ndarray  # (E, N, L) lateral coordinate
    on: np.ndarray  # (E, N, L) object counts as on the lane for the neighbour search

    @classmethod
    def gather(cls, road: Road, state, obstacle_lane: np.ndarray, lanes: bool = True, coords=None,
               on=None) -> Objects:
        """All objects of ``state``; ``lanes=False`` skips the lane coordinates (``s``, ``r``, ``on`` None);
        ``coords`` are (s, r) already computed for these positions, ``on`` the on-lane flags already computed
        for them and this presence."""
        e = state.shape[0]
        block = _obstacle_block(road, obstacle_lane, e)

        def cat(name, vehicle_values):
            if not block:
                return vehicle_values
            if name in _STATIC:  # sizes and presence do not change within a roll-out: join them once
                key = (name, id(vehicle_values))
                hit = _JOINED.get(key)
                if hit is not None and hit[0] is vehicle_values:
                    return hit[1]
                joined = np.concatenate([vehicle_values, block[name]], axis=1)
                if len(_JOINED) > 512:
                    _JOINED.clear()
                _JOINED[key] = (vehicle_values, joined)
                return joined
            return np.concatenate([vehicle_values, block[name]], axis=1)

        x, y = cat("x", state.x), cat("y", state.y)
        present = cat("present", state.active)
        s = r = None
        if lanes:
            s, r = coords or road.lane_coordinates(road._all_lanes, x[..., None], y[..., None])  # (E, N, L)
            if on is None:
                on = (np.abs(r) <= road.width / 2 + ON_LANE_MARGIN) & (-VEHICLE_LENGTH <= s) & (
                    s < road.length + VEHICLE_LENGTH)
                on &= present[..., None]
        else:
            on = None
        return cls(
            x=x, y=y, heading=cat("heading", state.heading), speed=cat("speed", state.speed),
            length=cat("length", state.length), width=cat("width", state.width), lane=cat("lane", state.lane),
            target_speed=cat("target_speed", state.target_speed),
            is_vehicle=_is_vehicle(block, state.shape), present=present, s=s, r=r, on=on,
        )


_BLOCKS: dict = {}
_IS_VEHICLE: dict = {}


def _is_vehicle(block: dict, shape) -> np.ndarray:
    """(E, N) True for the vehicles, False for the obstacles, cached per shape."""
    o = block["x"].shape[1] if block else 0
    key = (shape, o)
    hit = _IS_VEHICLE.get(key)
    if hit is None:
        hit = np.concatenate([np.ones(shape, dtype=bool), np.zeros((shape[0], o), dtype=bool)], axis=1)
        hit.setflags(write=False)
        if len(_IS_VEHICLE) > 256:
            _IS_VEHICLE.clear()
        _IS_VEHICLE[key] = hit
    return hit
_STATIC = ("length", "width", "present")
_JOINED: dict = {}


def _obstacle_block(road: Road, obstacle_lane: np.ndarray, e: int) -> dict:
    """The obstacles' columns of :class:`Objects`, (E, O) each, cached per road and batch size."""
    key = (id(road), e)
    hit = _BLOCKS.get(key)
    if hit is not None and hit[0] is road:
        return hit[1]
    boxes = road.obstacle_boxes
    o = len(boxes)
    block = {}
    if o:
        rep = lambda values: np.ascontiguousarray(np.broadcast_to(values, (e, o)))  # noqa: E731
        block = {"x": rep(boxes[:, 0]), "y": rep(boxes[:, 1]), "heading": rep(boxes[:, 2]),
                 "speed": rep(np.zeros(o)), "length": rep(boxes[:, 3]), "width": rep(boxes[:, 4]),
                 "lane": rep(obstacle_lane), "target_speed": rep(np.full(o, np.nan)),
                 "is_vehicle": rep(np.zeros(o, dtype=bool)), "present": rep(np.ones(o, dtype=bool))}
    if len(_BLOCKS) > 256:
        _BLOCKS.clear()
    _BLOCKS[key] = (road, block)
    return block


def neighbours_of(objects: Objects, rows: np.ndarray, ego: np.ndarray, lanes: np.ndarray, rear: bool = True):
    """front, rear ``(K, Q)``: object indices (into N) of the leader and follower of vehicle ``ego[k]`` of
    scene ``rows[k]`` on the lanes ``lanes[k, q]``, NONE where there is none (``rear=False``: rear is None)."""
    n = objects.s.shape[1]
    at = (rows[:, None], lanes)  # the (scene, lane) of each query; the object axis comes whole
    s_obj = objects.s.transpose(0, 2, 1)[at]  # (K, Q, N)
    on = objects.on.transpose(0, 2, 1)[at]
    s_ego = objects.s[rows[:, None], ego[:, None], lanes][..., None]  # (K, Q, 1)
    candidate = on & (np.arange(n)[None, None, :] != ego[:, None, None])
    front_s = np.where(candidate & (s_ego <= s_obj), s_obj, np.inf)
    # the last smallest s ahead: argmin of the reversed row; a finite minimum means some object is ahead
    nearest = front_s.min(axis=-1)
    front = np.where(nearest < np.inf, n - 1 - np.argmin(front_s[..., ::-1], axis=-1), NONE)
    if not rear:
        return front, None
    rear_s = np.where(candidate & (s_obj < s_ego), s_obj, -np.inf)
    return front, np.where(rear_s.max(axis=-1) > -np.inf, np.argmax(rear_s, axis=-1), NONE)  # first on ties
