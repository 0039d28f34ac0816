"""The Intention Generator (IGM): a CAV's high-level action -> its predicted trajectory.

An MDPVehicle reacts to nobody: its motion depends only on its own state, its meta-actions and the road. So
the intent of candidate action a for CAV i is its own roll-out under highway-env's controllers and bicycle
(:mod:`shieldpis.models.control`, :mod:`shieldpis.models.kinematics`) over ``horizon`` decision steps of
``frames_per_decision`` simulation samples, sample 0 being the current state:

- intent model ``repeat`` (the default, as the paper's code): the action is re-issued at every decision of
  the horizon (FASTER / SLOWER therefore step the set-point from the current speed each time);
- intent model ``once``: the action at the first decision, then IDLE.

Collisions are not part of an intent (they are the shield's business: the joint roll-out of
:func:`shieldpis.predict.joint_rollout` includes them), except what the scene already holds: a CAV that is
crashed brakes with a = -v and steers 0, and a pending collision impact is applied at the first step, as
highway-env does.

One call computes every candidate of every CAV: the (CAV, candidate) pairs are one flat batch.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from shieldpis.models import TrafficState, _ckernel, control, kinematics
from shieldpis.road import VEHICLE_LENGTH
from shieldpis.scene import ACTIONS, Scene

INTENT_MODELS = ("repeat", "once")
DEFAULT_HORIZON = 8  # [decisions] T_n of the paper
FRAMES_PER_DECISION = 3  # 15 Hz simulation, 5 Hz decisions
SIM_DT = 1 / 15  # [s]


@dataclass(frozen=True)
class Intents:
    """Intent trajectories of every candidate of every CAV.

    ``states (C, K, T + 1, 4)``: x, y, heading, speed per sample; ``candidates (C, K)`` the action codes
    (rows padded with -1 where a CAV has fewer candidates; their states are NaN); ``target_lane (C, K, T+1)``
    and ``target_speed (C, K, T+1)``: the set-points after each sample."""

    cav_ids: tuple[str, ...]
    candidates: np.ndarray
    states: np.ndarray
    target_lane: np.ndarray
    target_speed: np.ndarray
    dt: float
    model: str

    def of(self, cav_id: str, action: int) -> np.ndarray:
        """States ``(T + 1, 4)`` of one CAV's intent for one action."""
        c = self.cav_ids.index(cav_id)
        k = np.flatnonzero(self.candidates[c] == action)
        if not k.size:
            raise KeyError(f"action {action} is not a candidate of {cav_id}")
        return self.states[c, k[0]]


def action_schedule(codes: np.ndarray, horizon: int, model: str) -> np.ndarray:
    """Per-decision actions ``(..., horizon)`` of first actions ``codes (...)`` under an intent model."""
    if model not in INTENT_MODELS:
        raise ValueError(f"intent_model: must be one of {list(INTENT_MODELS)}, got {model!r}")
    sched = np.repeat(np.asarray(codes)[..., None], horizon, axis=-1)
    if model == "once":
        sched[..., 1:] = control.IDLE
    return sched


class _LaneParams:
    """The parameters of a fixed set of lanes (one per vehicle), gathered once: :meth:`Road.lane_coordinates`
    and :meth:`Road.heading_at` without the per-sample gathers."""

    def __init__(self, road, lane: np.ndarray) -> None:
        self.sx, self.sy = road._sx[lane], road._sy[lane]
        self.dx, self.dy, self.nx, self.ny = road._dx[lane], road._dy[lane], road._nx[lane], road._ny[lane]
        self.along_x = road._along_x
        self.sine = road._sine[lane]
        self.any_sine = bool(self.sine.any())
        self.amplitude, self.pulsation, self.phase = road.amplitude[lane], road.pulsation[lane], road.phase[lane]
        self.heading = road.heading[lane]
        self.end = road.length[lane] - VEHICLE_LENGTH / 2  # after_end beyond this s

    def coordinates(self, x, y):
        ex, ey = x - self.sx, y - self.sy
        if self.along_x:  # d = (1, 0), n = (0, 1): the dot products are exact copies
            s, r = ex, ey
        else:
            s = ex * self.dx + ey * self.dy
            r = ex * self.nx + ey * self.ny
        if self.any_sine:
            r = r - self.amplitude * np.sin(self.pulsation * s + self.phase)
        return s, r

    def heading_at(self, s):
        if not self.any_sine:
            return self.heading
        slope = self.amplitude * self.pulsation * np.cos(self.pulsation * s + self.phase)
        return np.where(self.sine, self.heading + np.arctan(slope), self.heading)


def _follow_road(road, target_lane, lane_params: _LaneParams, x, y):
    """control.follow_road on cached lane parameters; returns (target_lane, params, s, r) after it."""
    s, r = lane_params.coordinates(x, y)
    past = s > lane_params.end
    if past.any():
        target_lane = target_lane.copy()
        target_lane[past] = road.next_lane_many(target_lane[past], np.stack([x[past], y[past]], axis=-1))
        lane_params = _LaneParams(road, target_lane)
        s, r = lane_params.coordinates(x, y)
    return target_lane, lane_params, s, r


def rollout_cavs(road, x, y, heading, speed, length, target_lane, target_speed, crashed, grid,
                 schedule: np.ndarray, frames_per_decision: int = FRAMES_PER_DECISION, dt: float = SIM_DT,
                 accelerations: np.ndarray | None = None, impact_x=None, impact_y=None):
    """Roll out independent CAVs (flat arrays ``(B,)``) under per-decision actions ``schedule (B, H)``.

    ``accelerations (B, H * frames)`` optionally replace the speed controller (NaN: keep it). A pending
    collision impact (``impact_x/y``, NaN where none) is applied at the first step, which marks the CAV
    crashed, as in highway-env. Returns ``states (B, T + 1, 4)``, ``target_lane (B, T + 1)``,
    ``target_speed (B, T + 1)``."""
    b, horizon = schedule.shape
    n = horizon * frames_per_decision
    if b and _ckernel.resolve(None) == "c":  # the compiled frame, each CAV alone on the road
        return _rollout_cavs_kernel(road, x, y, heading, speed, length, target_lane, target_speed, crashed, grid,
                                    schedule, frames_per_decision, dt, accelerations, impact_x, impact_y)
    xs, ys, hs, vs = (np.empty((n + 1, b)) for _ in range(4))  # rows are contiguous: cheap to fill
    lanes = np.empty((n + 1, b), dtype=np.int64)
    speeds = np.empty((n + 1, b))
    xs[0], ys[0], hs[0], vs[0], lanes[0], speeds[0] = x, y, heading, speed, target_lane, target_speed
    half_length = length / 2
    crashed_any = bool(np.any(crashed))
    lane_params = _LaneParams(road, target_lane)
    # Without overrides or crashes, v += KP_A (v_target - v) dt with KP_A dt < 1 stays between the initial
    # speeds and the grid speeds: the speed limit and the not_zero guard can then be skipped, exactly.
    has_impact = impact_x is not None and not np.all(np.isnan(impact_x))
    free_speeds = accelerations is None and not crashed_any and not has_impact and b > 0 and (
        control.KP_A * dt < 1)
    lo = min(float(np.min(speed)), float(np.min(grid))) if b else 0.0
    hi = max(float(np.max(np.abs(speed))), float(np.max(np.abs(grid)))) if b else 0.0
    check_limit = not (free_speeds and hi <= kinematics.MAX_SPEED)
    check_zero = not (free_speeds and lo > control.NOT_ZERO_EPS)
    faster, slower = schedule == control.FASTER, schedule == control.SLOWER  # (B, H) per decision
    left, right = schedule == control.LANE_LEFT, schedule == control.LANE_RIGHT
    speed_change, turn = (faster | slower).any(axis=0).tolist(), (left | right).any(axis=0).tolist()
    for k in range(n):
        limit_any = check_limit and bool(np.any(np.abs(speed) > kinematics.MAX_SPEED))
        # follow_road (first thing of every act), the decision's meta-action, then the ControlledVehicle
        # steering law (control.steering_control), with the target lanes' parameters gathered once per lane
        # change rather than at every sample
        target_lane, lane_params, s, r = _follow_road(road, target_lane, lane_params, x, y)
        if k % frames_per_decision == 0:  # MDPVehicle.act(action), as control.apply_meta_actions
            d = k // frames_per_decision
            if speed_change[d]:
                target_speed = control.set_points_after(faster[:, d], slower[:, d], speed, target_speed, grid)
            if turn[d]:
                new_lane = control.lanes_after(road, left[:, d], right[:, d], target_lane, x, y)
                if not np.array_equal(new_lane, target_lane):  # road.act() then calls follow_road again
                    target_lane, lane_params, s, r = _follow_road(road, new_lane, _LaneParams(road, new_lane), x, y)
        future_heading = (lane_params.heading_at(s + speed * control.TAU_PURSUIT) if lane_params.any_sine
                          else lane_params.heading)  # a straight lane's heading is the same everywhere
        v = control.not_zero(speed) if check_zero else speed
        steer = control.steering_law(r, future_heading, heading, v, half_length)
        acc = control.speed_control(target_speed, speed)
        if accelerations is not None:
            override = accelerations[:, k]
            acc = np.where(np.isnan(override), acc, override)
        if crashed_any:
            steer, acc = kinematics.clip_actions(steer, acc, speed, crashed)
        elif limit_any:
            acc = np.where(speed > kinematics.MAX_SPEED, np.minimum(acc, kinematics.MAX_SPEED - speed),
                           np.where(speed < kinematics.MIN_SPEED, np.maximum(acc, kinematics.MIN_SPEED - speed), acc))
        first_impact = k == 0 and has_impact
        x, y, heading, speed = kinematics.bicycle_step(x, y, heading, speed, length, steer, acc, dt,
                                                       impact_x if first_impact else None,
                                                       impact_y if first_impact else None)
        if first_impact:  # a pending impact is applied at the first step and marks the CAV crashed
            crashed = crashed | ~np.isnan(impact_x)
            crashed_any = bool(crashed.any())
        xs[k + 1], ys[k + 1], hs[k + 1], vs[k + 1], lanes[k + 1], speeds[k + 1] = (
            x, y, heading, speed, target_lane, target_speed)
    states = np.stack([xs.T, ys.T, hs.T, vs.T], axis=-1)
    return states, lanes.T.copy(), speeds.T.copy()


_TABLES: dict = {}


def _rollout_cavs_kernel(road, x, y, heading, speed, length, target_lane, target_speed, crashed, grid, schedule,
                         frames_per_decision, dt, accelerations, impact_x, impact_y):
    """:func:`rollout_cavs` on the compiled frame: B scenes of one CAV each, on the road without its obstacles
    (an intent has no collisions); the CAV controllers and bicycle are the frame's, operation for operation.
    A CAV's current lane steers nothing (it drives by its target lane), so its target lane stands in for it."""
    grid = np.asarray(grid, dtype=float)
    key = (id(road), grid.tobytes(), float(dt))
    hit = _TABLES.get(key)
    if hit is None or hit[0] is not road:
        if len(_TABLES) > 32:
            _TABLES.clear()
        hit = _TABLES[key] = (road, _ckernel.RoadTables(road, np.zeros(0, dtype=np.int64), grid, dt, obstacles=False))
    b, horizon = schedule.shape
    n = horizon * frames_per_decision
    # one column per scene; the kernel copies every field into blocks of its own dtype (float64, int64, uint8)
    col = lambda values, fill=None: (np.full((b, 1), fill) if values is None  # noqa: E731
                                     else np.asarray(values).reshape(b, 1))
    unused = np.zeros((b, 1))  # width (no collisions here), the MOBIL timer and the IDM delta (HVs only)
    state = TrafficState(
        x=col(x), y=col(y), heading=col(heading), speed=col(speed), length=col(length), width=unused,
        lane=col(target_lane), target_lane=col(target_lane), target_speed=col(target_speed),
        crashed=col(crashed), timer=unused, delta=unused, impact_x=col(impact_x, np.nan),
        impact_y=col(impact_y, np.nan), is_cav=np.ones((b, 1), dtype=bool), style=np.full((b, 1), -1),
        active=np.ones((b, 1), dtype=bool))
    acc = None if accelerations is None else np.asarray(accelerations, dtype=float).reshape(b, n, 1)
    _, recorded = _ckernel.run(hit[1], state, n, frames_per_decision, np.asarray(schedule)[:, :, None], acc,
                               record=True)
    return recorded[0][:, 0], recorded[3][:, 0], recorded[4][:, 0]


def intents(scene: Scene, candidates: Mapping[str, Sequence[int]] | None = None, horizon: int = DEFAULT_HORIZON,
            model: str = "repeat", frames_per_decision: int = FRAMES_PER_DECISION, dt: float = SIM_DT) -> Intents:
    """The intent of every candidate action of every CAV of ``scene``, in one batched roll-out.

    ``candidates`` maps a CAV id to its candidate action codes (default: all five, for every CAV)."""
    if not isinstance(horizon, (int, np.integer)) or isinstance(horizon, bool) or horizon < 1:
        raise ValueError(f"horizon: must be a positive integer number of decisions, got {horizon!r}")
    if model not in INTENT_MODELS:
        raise ValueError(f"intent_model: must be one of {list(INTENT_MODELS)}, got {model!r}")
    cav_ids = scene.cav_ids
    c = len(cav_ids)
    if candidates is None:  # every action of every CAV: a full (C, 5) grid
        cand = np.broadcast_to(np.arange(len(ACTIONS)), (c, len(ACTIONS))).copy()
    else:
        for cid in candidates:
            if cid not in cav_ids:
                raise ValueError(f"candidates.{cid}: no CAV has this id")
        lists = []
        for cid in cav_ids:
            codes = list(range(len(ACTIONS))) if cid not in candidates else list(candidates[cid])
            for code in codes:
                if isinstance(code, bool) or not isinstance(code, (int, np.integer)) or not 0 <= code < len(ACTIONS):
                    raise ValueError(f"candidates.{cid}: action codes must be integers 0-4, got {code!r}")
            lists.append(codes)
        cand = np.full((c, max((len(codes) for codes in lists), default=0)), -1, dtype=np.int64)
        for i, codes in enumerate(lists):
            cand[i, : len(codes)] = codes
    k_max = cand.shape[1]
    t = horizon * frames_per_decision
    valid = cand >= 0
    if valid.all() and c:  # the common case: no padding, a plain reshape
        idx = np.repeat(scene.cav_indices, k_max)
        out = rollout_cavs(scene.road, scene.x[idx], scene.y[idx], scene.heading[idx], scene.speed[idx],
                           scene.length[idx], scene.target_lane[idx], scene.target_speed[idx], scene.crashed[idx],
                           np.asarray(scene.cav_target_speeds), action_schedule(cand.reshape(-1), horizon, model),
                           frames_per_decision, dt, impact_x=scene.impact_x[idx], impact_y=scene.impact_y[idx])
        states = out[0].reshape(c, k_max, t + 1, 4)
        tl, ts = out[1].reshape(c, k_max, t + 1), out[2].reshape(c, k_max, t + 1)
        return Intents(cav_ids, cand, states, tl, ts, dt, model)
    states = np.full((c, k_max, t + 1, 4), np.nan)
    tl = np.full((c, k_max, t + 1), -1, dtype=np.int64)
    ts = np.full((c, k_max, t + 1), np.nan)
    if valid.any():
        ci, ki = np.nonzero(valid)
        idx = scene.cav_indices[ci]
        sched = action_schedule(cand[ci, ki], horizon, model)
        out = rollout_cavs(scene.road, scene.x[idx], scene.y[idx], scene.heading[idx], scene.speed[idx],
                           scene.length[idx], scene.target_lane[idx], scene.target_speed[idx], scene.crashed[idx],
                           np.asarray(scene.cav_target_speeds), sched, frames_per_decision, dt,
                           impact_x=scene.impact_x[idx], impact_y=scene.impact_y[idx])
        states[ci, ki], tl[ci, ki], ts[ci, ki] = out
    return Intents(cav_ids, cand, states, tl, ts, dt, model)


def available_actions(scene: Scene) -> np.ndarray:
    """``DiscreteMetaAction.get_available_actions`` of every CAV, as a mask ``(C, 5)``.

    IDLE always; LANE_LEFT / LANE_RIGHT when the lane id -/+ 1 of the CAV's current road exists and
    ``is_reachable_from`` its position; FASTER / SLOWER unless its set-point is the top / bottom target speed."""
    idx = scene.cav_indices
    mask = np.zeros((len(idx), len(ACTIONS)), dtype=bool)
    if not len(idx):
        return mask
    road, lane = scene.road, scene.lane[idx]
    mask[:, control.IDLE] = True
    pts = np.stack([scene.x[idx], scene.y[idx]], axis=-1)
    for code, side in ((control.LANE_LEFT, road.side_left[lane]), (control.LANE_RIGHT, road.side_right[lane])):
        exists = side >= 0
        mask[:, code] = exists & road.is_reachable_from(np.where(exists, side, lane), pts)
    grid = np.asarray(scene.cav_target_speeds)
    index = control.speed_to_index(scene.target_speed[idx], grid)
    mask[:, control.FASTER] = index < grid.size - 1
    mask[:, control.SLOWER] = index > 0
    return mask
