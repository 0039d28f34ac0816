"""MOBIL lane changes of highway-env's ``IDMVehicle.change_lane_policy`` / ``mobil``, vectorised.

Each HV that is not mid lane change and whose timer exceeds LANE_CHANGE_DELAY (1 s) resets its timer and
considers its side lanes (id - 1, then id + 1; the last accepted wins) that are ``is_reachable_from`` its
position, if it moves (|v| >= 1 m/s). With its model's accelerations a(ego, front) (``idm.acceleration``),
n / o the new / old lanes, p / f the preceding / following vehicles:

    unsafe  = a(f_n, ego) < -LANE_CHANGE_MAX_BRAKING_IMPOSED                          (2 m/s2)
    gain    = a(ego, p_n) - a(ego, p_o)
              + POLITENESS [a(f_n, ego) - a(f_n, p_n) + a(f_o, p_o) - a(f_o, ego)]    (politeness 0)
    change  = not unsafe and gain >= LANE_CHANGE_MIN_ACC_GAIN                          (0.2; linear HVs 1.0)

An HV mid lane change (``lane != target_lane`` on the same road) aborts it, returning to its lane, when some
other vehicle v not on the target lane is heading there too (``v.target_lane == target_lane``) and lies
ahead within the desired gap: 0 < s_v - s_ego < s*(ego, v). Vehicles act in road order, so an earlier vehicle
is seen with the target it has just chosen, a later one with its previous target.
"""

from __future__ import annotations

import numpy as np

from shieldpis.models.idm import acceleration, desired_gap
from shieldpis.models.neighbours import Objects
from shieldpis.models.state import LANE_CHANGE_DELAY, LANE_CHANGE_MAX_BRAKING_IMPOSED, POLITENESS, Behaviour
from shieldpis.road import Road

MIN_LANE_CHANGE_SPEED = 1.0  # [m/s] highway-env: "only change lane when the vehicle is moving"


def _on_lane(table: np.ndarray, lane: np.ndarray) -> np.ndarray:
    """table (E, V, L) gathered at lane (E, V) -> (E, V)."""
    return np.take_along_axis(table, lane[..., None], axis=2)[..., 0]


def mobil_targets(road: Road, objects: Objects, front, rear, beh: Behaviour, delta, lane, target_lane,
                  speed, eligible: np.ndarray) -> np.ndarray:
    """New target lanes (E, V) of the ``eligible`` HVs (timer due, not mid lane change, not crashed)."""
    e, v = lane.shape
    ego = np.broadcast_to(np.arange(v), (e, v))
    pts = np.stack([objects.x[:, :v], objects.y[:, :v]], axis=-1)
    p_old, f_old = _on_lane(front, lane), _on_lane(rear, lane)
    params = (beh.linear, delta, beh.time_wanted, beh.theta)
    self_a = acceleration(road, objects, ego, p_old, *params)
    old_following_a = acceleration(road, objects, f_old, ego, *params)
    old_following_pred_a = acceleration(road, objects, f_old, p_old, *params)
    out = target_lane
    for side in (road.side_left, road.side_right):
        candidate = side[lane]
        exists = candidate >= 0
        consider = eligible & exists
        if not consider.any():
            continue
        cand = np.where(exists, candidate, lane)
        consider &= road.is_reachable_from(cand, pts) & (np.abs(speed) >= MIN_LANE_CHANGE_SPEED)
        if not consider.any():
            continue
        p_new, f_new = _on_lane(front, cand), _on_lane(rear, cand)
        new_following_a = acceleration(road, objects, f_new, p_new, *params)
        new_following_pred_a = acceleration(road, objects, f_new, ego, *params)
        self_pred_a = acceleration(road, objects, ego, p_new, *params)
        unsafe = new_following_pred_a < -LANE_CHANGE_MAX_BRAKING_IMPOSED
        jerk = self_pred_a - self_a + POLITENESS * (
            new_following_pred_a - new_following_a + old_following_pred_a - old_following_a
        )
        change = consider & ~unsafe & ~(jerk < beh.min_acc_gain)
        out = np.where(change, cand, out)
    return out


def abort_lane_changes(road: Road, objects: Objects, beh: Behaviour, lane, target_before, target_after,
                       is_mid_change: np.ndarray) -> np.ndarray:
    """highway-env's abort rule, in road order. ``target_before`` are the targets before this frame's act
    phase, ``target_after`` after each vehicle's own follow_road / MOBIL step; returns the final targets."""
    final = target_after.copy()
    e, v = lane.shape
    same_road = road.road_group[lane] == road.road_group[target_after]
    check = is_mid_change & same_road
    if not check.any():
        return final
    s_all = objects.s[:, :v, :]  # (E, V, L)
    rows = np.arange(e)
    for i in np.flatnonzero(check.any(axis=0)):
        # targets as vehicle i sees them: already acted (j < i) with their final target, others not yet
        seen = np.where(np.arange(v)[None, :] < i, final, target_before)
        tgt_i = final[:, i]
        lane_i = lane[:, i]
        heading_there = (seen == tgt_i[:, None]) & (lane != tgt_i[:, None]) & objects.present[:, :v]
        heading_there[:, i] = False
        s_i = s_all[rows, i, lane_i]
        d = s_all[rows[:, None], np.arange(v)[None, :], lane_i[:, None]] - s_i[:, None]
        gap = desired_gap(objects.speed[:, i, None], objects.heading[:, i, None], objects.speed[:, :v],
                          objects.heading[:, :v], beh.time_wanted[:, i, None])
        abort = check[:, i] & (heading_there & (0 < d) & (d < gap)).any(axis=1)
        final[:, i] = np.where(abort, lane_i, final[:, i])
    return final


def timers_due(timer: np.ndarray) -> np.ndarray:
    """highway-env ``utils.do_every(LANE_CHANGE_DELAY, timer)``: LANE_CHANGE_DELAY < timer."""
    return LANE_CHANGE_DELAY < timer
