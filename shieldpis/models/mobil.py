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
from shieldpis.models.neighbours import Objects, neighbours_of
from shieldpis.models.state import LANE_CHANGE_DELAY, LANE_CHANGE_MAX_BRAKING_IMPOSED, POLITENESS, Behaviour
from shieldpis.road import VEHICLE_LENGTH, Road

MIN_LANE_CHANGE_SPEED = 1.0  # [m/s] highway-env: "only change lane when the vehicle is moving"


def mobil_targets(road: Road, objects: Objects, beh: Behaviour, delta, lane, target_lane, speed,
                  eligible: np.ndarray) -> np.ndarray:
    """New target lanes (E, V) of the ``eligible`` HVs (timer due, not mid lane change, not crashed).

    Only the eligible vehicles are evaluated, as flat queries (few are due at any frame)."""
    rows, ego = np.nonzero(eligible)  # (K,)
    own = lane[rows, ego]
    x, y, v = objects.x[rows, ego], objects.y[rows, ego], speed[rows, ego]
    sides, considered = [], []
    for candidate in (road.side_left[own], road.side_right[own]):
        safe = np.where(candidate >= 0, candidate, own)
        s, r = road.lane_coordinates(safe, x, y)  # is_reachable_from
        reachable = ((np.abs(r) <= 2 * road.width[safe]) & (0 <= s) & (s < road.length[safe] + VEHICLE_LENGTH)
                     & ~road.forbidden[safe])
        sides.append(safe)
        considered.append((candidate >= 0) & reachable & (np.abs(v) >= MIN_LANE_CHANGE_SPEED))
    if not (considered[0].any() or considered[1].any()):  # nobody has a lane to consider: MOBIL is silent
        return target_lane
    front, rear = neighbours_of(objects, rows, ego, np.stack([own, *sides], axis=-1))
    params = (beh.linear[rows, ego], delta[rows, ego], beh.time_wanted[rows, ego], beh.theta[rows, ego])
    p_old, f_old = front[:, 0], rear[:, 0]
    self_a = acceleration(road, objects, ego, p_old, *params, rows=rows)
    old_following_a = acceleration(road, objects, f_old, ego, *params, rows=rows)
    old_following_pred_a = acceleration(road, objects, f_old, p_old, *params, rows=rows)
    chosen = target_lane[rows, ego]
    for q, (safe, consider) in enumerate(zip(sides, considered), start=1):
        if not consider.any():
            continue
        p_new, f_new = front[:, q], rear[:, q]
        new_following_a = acceleration(road, objects, f_new, p_new, *params, rows=rows)
        new_following_pred_a = acceleration(road, objects, f_new, ego, *params, rows=rows)
        self_pred_a = acceleration(road, objects, ego, p_new, *params, rows=rows)
        unsafe = new_following_pred_a < -LANE_CHANGE_MAX_BRAKING_IMPOSED
        jerk = self_pred_a - self_a + POLITENESS * (
            new_following_pred_a - new_following_a + old_following_pred_a - old_following_a
        )
        chosen = np.where(consider & ~unsafe & ~(jerk < beh.min_acc_gain[rows, ego]), safe, chosen)
    out = target_lane.copy()
    out[rows, ego] = chosen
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
