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

from shieldpis.models import control, kinematics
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
    states = np.empty((b, n + 1, 4))
    lanes = np.empty((b, n + 1), dtype=np.int64)
    speeds = np.empty((b, n + 1))
    states[:, 0] = np.stack([x, y, heading, speed], axis=-1)
    lanes[:, 0], speeds[:, 0] = target_lane, target_speed
    half_length = length / 2
    for k in range(n):
        if k % frames_per_decision == 0:
            target_lane, target_speed = control.apply_meta_actions(
                road, schedule[:, k // frames_per_decision], target_lane, target_speed, x, y, speed, grid)
        target_lane = control.follow_road(road, target_lane, x, y)
        steer = control.steering_control(road, target_lane, x, y, heading, speed, length)
        acc = control.speed_control(target_speed, speed)
        if accelerations is not None:
            override = accelerations[:, k]
            acc = np.where(np.isnan(override), acc, override)
        steer, acc = kinematics.clip_actions(steer, acc, speed, crashed)
        beta = np.arctan(1 / 2 * np.tan(steer))
        x = x + speed * np.cos(heading + beta) * dt
        y = y + speed * np.sin(heading + beta) * dt
        if k == 0 and impact_x is not None and not np.all(np.isnan(impact_x)):
            has = ~np.isnan(impact_x)
            x = np.where(has, x + np.where(has, impact_x, 0.0), x)
            y = np.where(has, y + np.where(has, impact_y, 0.0), y)
            crashed = crashed | has
        heading = heading + speed * np.sin(beta) / half_length * dt
        speed = speed + acc * dt
        states[:, k + 1, 0], states[:, k + 1, 1], states[:, k + 1, 2], states[:, k + 1, 3] = x, y, heading, speed
        lanes[:, k + 1], speeds[:, k + 1] = target_lane, target_speed
    return states, lanes, speeds


def intents(scene: Scene, candidates: Mapping[str, Sequence[int]] | None = None, horizon: int = DEFAULT_HORIZON,
            model: str = "repeat", frames_per_decision: int = FRAMES_PER_DECISION, dt: float = SIM_DT) -> Intents:
    """The intent of every candidate action of every CAV of ``scene``, in one batched roll-out.

    ``candidates`` maps a CAV id to its candidate action codes (default: all five, for every CAV)."""
    if not isinstance(horizon, (int, np.integer)) or isinstance(horizon, bool) or horizon < 1:
        raise ValueError(f"horizon: must be a positive integer number of decisions, got {horizon!r}")
    cav_ids = scene.cav_ids
    lists = []
    for cid in cav_ids:
        codes = list(range(len(ACTIONS))) if candidates is None or cid not in candidates else list(candidates[cid])
        for code in codes:
            if isinstance(code, bool) or not isinstance(code, (int, np.integer)) or not 0 <= code < len(ACTIONS):
                raise ValueError(f"candidates.{cid}: action codes must be integers 0-4, got {code!r}")
        lists.append(codes)
    if candidates is not None:
        for cid in candidates:
            if cid not in cav_ids:
                raise ValueError(f"candidates.{cid}: no CAV has this id")
    c = len(cav_ids)
    k_max = max((len(codes) for codes in lists), default=0)
    cand = np.full((c, k_max), -1, dtype=np.int64)
    for i, codes in enumerate(lists):
        cand[i, : len(codes)] = codes
    t = horizon * frames_per_decision
    states = np.full((c, k_max, t + 1, 4), np.nan)
    tl = np.full((c, k_max, t + 1), -1, dtype=np.int64)
    ts = np.full((c, k_max, t + 1), np.nan)
    valid = cand >= 0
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
