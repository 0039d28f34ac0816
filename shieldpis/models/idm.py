"""Longitudinal models of highway-env's HVs (``vehicle/behavior.py``), vectorised.

IDM (``IDMVehicle.acceleration``), for an ego vehicle with speed v, target speed v_0 (clipped to its lane's
speed limit) and a front object at lane distance d (along the ego's lane):

    a   = a_max [1 - (max(v, 0) / |v_0|)^delta - (s*(v, dv) / d)^2]        (the gap term only with a front)
    s*  = d_0 + v T + v dv / (2 sqrt(a_max b))                            dv = (v_ego - v_front) . ego direction

with a_max = COMFORT_ACC_MAX 3 m/s2, b = -COMFORT_ACC_MIN 5 m/s2, d_0 = DISTANCE_WANTED 10 m (centre to
centre), T = TIME_WANTED 1.5 s, delta = DELTA 4 (per vehicle); ``not_zero`` guards v_0 and d. An ego that is
not a vehicle (an obstacle) gets 0.

Linear model (``LinearVehicle``: AggressiveVehicle, DefensiveVehicle):

    a = theta . [v_0 - v,  min(v_front - v, 0),  min(d - d_safe, 0)],   d_safe = d_0 + max(v, 0) T

(T = 2.5 s; the last two features only with a front). As in highway-env, the model is the *evaluating*
vehicle's: MOBIL asks "what would my model make that vehicle do", so ego and evaluator may differ.
"""

from __future__ import annotations

import numpy as np

from shieldpis.models.control import clip as control_clip
from shieldpis.models.control import not_zero
from shieldpis.models.neighbours import NONE, Objects
from shieldpis.models.state import COMFORT_ACC_MAX, COMFORT_ACC_MIN, DISTANCE_WANTED
from shieldpis.road import Road
from shieldpis.rounding import dot

SQRT_AB = np.sqrt(-COMFORT_ACC_MAX * COMFORT_ACC_MIN)  # [m/s2] sqrt(a_max b)


def _rows(index: np.ndarray, rows: np.ndarray | None) -> np.ndarray:
    """The scene of each query: ``rows`` when given (flat queries), else the leading axis of ``index``."""
    if rows is not None:
        return rows
    e = index.shape[0]
    return np.arange(e).reshape((e,) + (1,) * (index.ndim - 1))


def _take(values: np.ndarray, index: np.ndarray, rows=None) -> np.ndarray:
    """values (E, N) at object indices ``index``; NONE entries give column 0 (masked by the caller)."""
    return values[_rows(index, rows), np.where(index == NONE, 0, index)]


def _flat(values: np.ndarray, rows: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Flat positions ``rows * N + index`` into ``values (E, N)`` (NONE gives column 0), for ``ndarray.take``:
    the same elements as ``values[rows, index]``, with one index computation shared by several arrays."""
    return rows * values.shape[1] + np.where(index == NONE, 0, index)


def desired_gap(ego_speed, ego_heading, front_speed, front_heading, time_wanted) -> np.ndarray:
    """IDMVehicle.desired_gap (projected): d_0 + v T + v dv / (2 sqrt(a_max b)), dv an ``np.dot``."""
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    dv = dot((ego_speed * c - front_speed * np.cos(front_heading), ego_speed * s - front_speed * np.sin(front_heading)),
             (c, s))
    return DISTANCE_WANTED + ego_speed * time_wanted + ego_speed * dv / (2 * SQRT_AB)


def lane_distance(objects: Objects, ego: np.ndarray, other: np.ndarray, rows=None) -> np.ndarray:
    """``ego.lane_distance_to(other)``: s_other - s_ego on the ego's lane; indices (E, ...) into N, or flat
    queries with their scenes ``rows``."""
    rows = _rows(ego, rows)
    ego_i = np.where(ego == NONE, 0, ego)
    other_i = np.where(other == NONE, 0, other)
    lane = objects.lane[rows, ego_i]
    return objects.s[rows, other_i, lane] - objects.s[rows, ego_i, lane]


def acceleration(road: Road, objects: Objects, ego: np.ndarray, front: np.ndarray, linear: np.ndarray,
                 delta: np.ndarray, time_wanted: np.ndarray, theta: np.ndarray, rows=None) -> np.ndarray:
    """The evaluator's model acceleration of ``ego`` behind ``front`` (object indices, NONE allowed).

    Indices are (E, Q) grids, or flat (K,) queries whose scenes are ``rows``; ``linear, delta,
    time_wanted`` (same shape) and ``theta`` (..., 3) are the evaluating vehicles' parameters."""
    rows = _rows(ego, rows)
    has_ego, has_front = ego != NONE, front != NONE
    ego_at, front_at = _flat(objects.speed, rows, ego), _flat(objects.speed, rows, front)
    ego_is_vehicle = has_ego & objects.is_vehicle.take(ego_at)
    v = objects.speed.take(ego_at)
    v0 = objects.target_speed.take(ego_at)
    heading = objects.heading.take(ego_at)
    lane = objects.lane.take(ego_at)
    n_lanes = objects.s.shape[2]
    d = objects.s.take(front_at * n_lanes + lane) - objects.s.take(ego_at * n_lanes + lane)  # lane_distance
    v_front = objects.speed.take(front_at)

    any_linear = bool(linear.any())
    all_linear = any_linear and bool(linear.all())
    idm = lin = None
    if not all_linear:  # IDM
        v0_idm = control_clip(np.where(ego_is_vehicle, v0, 0.0), 0, road.speed_limit[lane])
        free = COMFORT_ACC_MAX * (1 - np.power(np.maximum(v, 0) / np.abs(not_zero(v0_idm)), delta))
        gap = desired_gap(v, heading, v_front, objects.heading.take(front_at), time_wanted)
        interaction = COMFORT_ACC_MAX * np.power(gap / not_zero(d), 2)
        idm = np.where(has_front, free - interaction, free)
        idm = np.where(ego_is_vehicle, idm, 0.0)
    if any_linear:  # linear model: obstacles have no target speed (highway-env's default is the speed itself)
        vt = np.where(ego_is_vehicle, v0 - v, 0.0)
        d_safe = DISTANCE_WANTED + np.maximum(v, 0) * time_wanted
        dv = np.where(has_front, np.minimum(v_front - v, 0), 0.0)
        dp = np.where(has_front, np.minimum(d - d_safe, 0), 0.0)
        lin = dot((theta[..., 0], theta[..., 1], theta[..., 2]), (vt, dv, dp))  # np.dot(ACCELERATION_PARAMETERS, .)
        lin = np.where(has_ego, lin, 0.0)
    if idm is None:
        return lin
    return idm if lin is None else np.where(linear, lin, idm)
