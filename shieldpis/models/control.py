"""Low-level controllers of highway-env's ``ControlledVehicle`` and ``MDPVehicle`` (``vehicle/controller.py``).

Lateral (``steering_control``), towards the centre line of the target lane, with (s, r) the vehicle's lane
coordinates on it:

    psi_f   = lane heading at s + v TAU_PURSUIT                    look-ahead heading
    v_lat   = -KP_LATERAL r                                         lateral speed command
    psi_ref = psi_f + clip(arcsin(clip(v_lat / v, -1, 1)), -pi/4, pi/4)
    omega   = KP_HEADING wrap(psi_ref - psi)                        heading-rate command
    delta   = arctan(2 tan(arcsin(clip(L / 2 / v omega, -1, 1))))   clipped to +-MAX_STEERING_ANGLE

(v passed through ``not_zero``). Longitudinal (``speed_control``): a = KP_A (v_target - v).

Meta-actions (``MDPVehicle.act``): FASTER / SLOWER set the target speed to the grid speed one index above /
below the index *of the current speed*, ``round((v - v_0) / (v_N - v_0) N)`` clipped; LANE_LEFT / LANE_RIGHT
aim at the lane id -/+ 1 of the target lane's road (clipped), taken only if ``is_reachable_from`` the
position; IDLE keeps the targets. Every ``act`` first calls ``follow_road``: past the end of its target
lane (``after_end``), a vehicle targets the next lane.
"""

from __future__ import annotations

import numpy as np

from shieldpis.road import VEHICLE_LENGTH, Road
from shieldpis.rounding import dot, pow_scalar

TAU_ACC = 0.6  # [s]
TAU_HEADING = 0.2  # [s]
TAU_LATERAL = 0.6  # [s]
TAU_PURSUIT = 0.5 * TAU_HEADING  # [s]
KP_A = 1 / TAU_ACC  # [1/s]
KP_HEADING = 1 / TAU_HEADING  # [1/s]
KP_LATERAL = 1 / TAU_LATERAL  # [1/s]
MAX_STEERING_ANGLE = np.pi / 3  # [rad]
NOT_ZERO_EPS = 1e-2  # highway-env utils.not_zero

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = 0, 1, 2, 3, 4
NO_ACTION = -1


def not_zero(x: np.ndarray, eps: float = NOT_ZERO_EPS) -> np.ndarray:
    """highway-env ``utils.not_zero``: x if |x| > eps, else +eps (x >= 0) or -eps."""
    big = np.abs(x) > eps
    if big.all():
        return x
    return np.where(big, x, np.where(x >= 0, eps, -eps))


try:  # the clip ufunc itself, without np.clip's Python wrapper (numpy >= 1.17 has it)
    from numpy._core.umath import clip as _clip_ufunc
except ImportError:  # pragma: no cover
    from numpy.core.umath import clip as _clip_ufunc


def clip(x, lo, hi):
    """``np.clip`` for the small arrays of the hot paths: the ufunc, without the wrapper's overhead."""
    return _clip_ufunc(x, lo, hi)


def wrap_to_pi(angle: np.ndarray) -> np.ndarray:
    return ((angle + np.pi) % (2 * np.pi)) - np.pi


def lane_tracking(road: Road, lane: np.ndarray, x, y, heading, speed, coords=None):
    """Shared first steps of both steering laws: (r, psi_f - psi wrapped, speed guarded by not_zero).
    ``coords``: the (s, r) of the vehicles on ``lane`` when the caller has them already."""
    s, r = coords if coords is not None else road.lane_coordinates(lane, x, y)
    future_heading = road.heading_at(lane, s + speed * TAU_PURSUIT)
    return r, future_heading, not_zero(speed)


def steering_control(road: Road, lane: np.ndarray, x, y, heading, speed, length, coords=None) -> np.ndarray:
    """ControlledVehicle.steering_control towards ``lane`` (indices), clipped to the steering limit."""
    r, future_heading, v = lane_tracking(road, lane, x, y, heading, speed, coords)
    return steering_law(r, future_heading, heading, v, length / 2)


def steering_law(r, future_heading, heading, v, half_length) -> np.ndarray:
    """The cascade of ``steering_control`` from the lateral offset ``r`` and look-ahead heading on the target
    lane; ``v`` is the speed already passed through ``not_zero``."""
    lateral_speed_command = -KP_LATERAL * r
    heading_command = np.arcsin(clip(lateral_speed_command / v, -1, 1))
    heading_ref = future_heading + clip(heading_command, -np.pi / 4, np.pi / 4)
    heading_rate_command = KP_HEADING * wrap_to_pi(heading_ref - heading)
    slip_angle = np.arcsin(clip(half_length / v * heading_rate_command, -1, 1))
    steering = np.arctan(2 * np.tan(slip_angle))
    return clip(steering, -MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)


def linear_steering_control(road: Road, lane, x, y, heading, speed, length, k_heading, k_lateral,
                            coords=None) -> np.ndarray:
    """LinearVehicle.steering_control: theta . [wrap(psi_f - psi) L / v, -r L / v^2] (not clipped here)."""
    r, future_heading, v = lane_tracking(road, lane, x, y, heading, speed, coords)
    return linear_steering_law(r, future_heading, heading, v, length, k_heading, k_lateral)


def linear_steering_law(r, future_heading, heading, v, length, k_heading, k_lateral) -> np.ndarray:
    """The LinearVehicle law from :func:`lane_tracking`'s outputs (``v`` already passed through ``not_zero``)."""
    f_heading = wrap_to_pi(future_heading - heading) * length / v
    f_lateral = -r * length / pow_scalar(v, 2.0)  # not_zero(self.speed) ** 2 on a scalar: the C library's pow
    return dot((k_heading, k_lateral), (f_heading, f_lateral))  # np.dot(STEERING_PARAMETERS, features)


def speed_control(target_speed: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """ControlledVehicle.speed_control: a = KP_A (v_target - v)."""
    return KP_A * (target_speed - speed)


def at_lane(values_all: np.ndarray, lane: np.ndarray) -> np.ndarray:
    """``values_all (..., L)`` (a coordinate on every lane) taken at ``lane (...)``."""
    if values_all.flags.c_contiguous and values_all.shape[:-1] == lane.shape and lane.dtype.kind in "iu" \
            and lane.min(initial=0) >= 0:  # flat positions into the contiguous block: one take, no index grids
        return values_all.reshape(-1).take(_flat_base(lane.shape, values_all.shape[-1]) + lane)
    return values_all[_grid(lane.shape) + (lane,)]


_BASES: dict = {}


def _flat_base(shape: tuple[int, ...], n_lanes: int) -> np.ndarray:
    """Flat position of lane 0 of every cell of a C-contiguous ``shape + (n_lanes,)`` array, cached."""
    key = (shape, n_lanes)
    hit = _BASES.get(key)
    if hit is None:
        hit = np.arange(int(np.prod(shape)), dtype=np.int64).reshape(shape) * n_lanes
        hit.setflags(write=False)
        if len(_BASES) > 256:
            _BASES.clear()
        _BASES[key] = hit
    return hit


_GRIDS: dict = {}


def _grid(shape: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    """Open index grids for ``shape`` (as ``np.ogrid``), cached: fancy indexing without take_along_axis."""
    hit = _GRIDS.get(shape)
    if hit is None:
        hit = tuple(np.arange(n).reshape((1,) * k + (n,) + (1,) * (len(shape) - k - 1)) for k, n in enumerate(shape))
        if len(_GRIDS) > 256:
            _GRIDS.clear()
        _GRIDS[shape] = hit
    return hit


def coordinates(road: Road, lane, x, y, coords_all=None):
    """(s, r) on ``lane``: gathered from ``coords_all`` ((s, r) on every lane) when given, else computed."""
    if coords_all is None:
        return road.lane_coordinates(lane, x, y)
    return at_lane(coords_all[0], lane), at_lane(coords_all[1], lane)


def follow_road(road: Road, target_lane: np.ndarray, x, y, mask=None, with_coords: bool = False, coords_all=None):
    """ControlledVehicle.follow_road: the next lane for vehicles past the end of their target lane.

    With ``with_coords``, also returns the (s, r) of the vehicles on the resulting target lanes.
    ``coords_all``: the vehicles' (s, r) on every lane, when known."""
    s, r = coordinates(road, target_lane, x, y, coords_all)
    past = s > road.length[target_lane] - VEHICLE_LENGTH / 2  # after_end
    if mask is not None:
        past = past & mask
    if past.any():
        pts = np.stack([x[past], y[past]], axis=-1)
        target_lane = target_lane.copy()
        target_lane[past] = road.next_lane_many(target_lane[past], pts)
        if with_coords:
            s, r = coordinates(road, target_lane, x, y, coords_all)
    return (target_lane, (s, r)) if with_coords else target_lane


def speed_to_index(speed: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """MDPVehicle.speed_to_index for a uniform grid: clip(round((v - v_0) / (v_N - v_0) N), 0, N)."""
    x = (speed - grid[0]) / (grid[-1] - grid[0])
    return clip(np.round(x * (grid.size - 1)), 0, grid.size - 1).astype(np.int64)


def apply_meta_actions(road: Road, action: np.ndarray, target_lane, target_speed, x, y, speed, grid: np.ndarray,
                       coords_all=None, followed: bool = False):
    """MDPVehicle.act(action) for every vehicle with ``action >= 0``; returns (target_lane, target_speed).

    ``action`` uses the DiscreteMetaAction codes; NO_ACTION (-1) leaves a vehicle alone (HVs, or CAVs
    without a decision at this frame). ``followed``: follow_road has been applied to ``target_lane``."""
    acting = action >= 0
    if not acting.any():
        return target_lane, target_speed
    if not followed:
        target_lane = follow_road(road, target_lane, x, y, acting, coords_all=coords_all)
    faster, slower = acting & (action == FASTER), acting & (action == SLOWER)
    if faster.any() or slower.any():
        target_speed = set_points_after(faster, slower, speed, target_speed, grid)
    left, right = acting & (action == LANE_LEFT), acting & (action == LANE_RIGHT)
    if left.any() or right.any():
        target_lane = lanes_after(road, left, right, target_lane, x, y, coords_all)
    return target_lane, target_speed


def set_points_after(faster, slower, speed, target_speed, grid: np.ndarray) -> np.ndarray:
    """MDPVehicle FASTER / SLOWER: the grid speed one index above / below the index of the current speed."""
    index = speed_to_index(speed, grid)
    new_index = clip(np.where(faster, index + 1, index - 1), 0, grid.size - 1)
    return np.where(faster | slower, grid[new_index], target_speed)


def lanes_after(road: Road, left, right, target_lane, x, y, coords_all=None) -> np.ndarray:
    """ControlledVehicle LANE_LEFT / LANE_RIGHT: the lane id -/+ 1 of the target lane's road (clipped), taken
    when it ``is_reachable_from`` the position."""
    candidate = np.where(left, road.command_left[target_lane], road.command_right[target_lane])
    s, r = coordinates(road, candidate, x, y, coords_all)  # is_reachable_from
    ok = ((np.abs(r) <= 2 * road.width[candidate]) & (0 <= s) & (s < road.length[candidate] + VEHICLE_LENGTH)
          & ~road.forbidden[candidate])
    return np.where((left | right) & ok, candidate, target_lane)
