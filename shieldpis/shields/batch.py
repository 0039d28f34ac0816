"""Shields over a batch of scenes: :func:`correct_batch` gives, for E scenes, what ``shield.correct`` gives
for each, in one call.

- any shield: one ``correct`` per scene, in order (the generic path);
- the SEM (:class:`~shieldpis.shields.sem.SEMShield` itself, prediction model ``idm-mobil``): the paper's
  procedure for all E scenes at once. The priorities of every CAV of every scene are one array (the tie
  noise drawn from the shield's generator in scene order, as E calls would draw it); the initial joint
  roll-outs of all scenes are one batched simulation; then, rank by rank along each scene's priority
  order, the candidate roll-outs of every scene whose CAV of that rank is in conflict are one batched
  simulation, and the choice (acceptable candidates, margins, fallback) is made for all of them in array
  operations; the repair passes go the same way. The results equal the per-scene ones (tested), the
  shield's generator ends in the same state, and ``last_trace`` / ``last_repaired`` are the last scene's.

:func:`correct_state` is the same on a :class:`~shieldpis.models.TrafficState` batch without building
Scene or ShieldResult objects (what :class:`~shieldpis.envs.fast_merge.FastMergeEnv` calls at every step);
it also returns the state after the first decision of the final roll-out, which *is* the next env state
when the roll-out starts at that state (the simulator is deterministic), so the env does not step twice.
With the compiled kernel, its decision loop (the ranks, their candidates and the repair passes) runs in C
scene by scene after the batched initial roll-outs (``_ckernel.sem_loop``; the same decisions and records as
the array loop here, which stays the reference and the fallback). The FCL and QP shields have batched
``correct_state`` paths of their own (:mod:`shieldpis.shields.batch_fcl`, the array loop here with the FCL
shield's conflicts and margins; :mod:`shieldpis.shields.batch_qp`), taken through :func:`_batched_elsewhere`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import numpy as np

from shieldpis.geometry.sat import TOUCH_TOL, separation
from shieldpis.intent import action_schedule
from shieldpis.models import Simulator, TrafficState, _ckernel, control
from shieldpis.models.neighbours import NONE, Objects, neighbours_of
from shieldpis.models.simulate import state_of
from shieldpis.models.state import obstacle_lanes
from shieldpis.predict import Trajectories, cav_actions
from shieldpis.road import Road
from shieldpis.scene import ACTIONS, Scene
from shieldpis.shields.base import ShieldResult, Timer, base_result


@dataclass
class BatchDecision:
    """What a shield decided for E scenes, CAV slots ``(E, C)`` (C the largest CAV count; ``valid`` marks
    real CAVs). ``next_state``: the state after the first decision of each scene's final roll-out (None
    when not computed); the other fields are the final joint roll-outs and the SEM's bookkeeping."""

    actions: np.ndarray  # (E, C) final action codes
    proposed: np.ndarray  # (E, C)
    certified: np.ndarray  # (E, C) bool, the certificate's rule on the final roll-out
    valid: np.ndarray  # (E, C) bool
    next_state: TrafficState | None = None
    states: np.ndarray | None = None  # (E, V, T + 1, 4)
    crashed: np.ndarray | None = None  # (E, V, T + 1)
    targets: np.ndarray | None = None  # (E, V, T + 1)
    separation: np.ndarray | None = None  # (E, C, V + O, T + 1); None from correct_state
    order: list[list[int]] | None = None
    fallbacks: list[dict[int, str]] | None = None
    repaired: list[list[int]] | None = None
    trace: list[list[np.ndarray]] | None = None
    rollouts: np.ndarray | None = None  # (E,)
    accelerations: np.ndarray | None = None  # (E, C, T) a shield's acceleration overrides [m/s2], NaN: none

    @property
    def intervened(self) -> np.ndarray:
        """(E, C): the action was changed, or the shield overrides the CAV's acceleration."""
        changed = self.actions != self.proposed
        if self.accelerations is not None:
            changed = changed | ~np.isnan(self.accelerations).all(axis=-1)
        return changed & self.valid


def batchable(shield) -> bool:
    """Whether :func:`correct_batch` has a batched path for this shield (the SEM itself, ``idm-mobil``, without
    a per-decision ``time_budget_ms``: a budget is kept scene by scene, by ``correct``)."""
    from shieldpis.shields.sem import SEMShield

    return (type(shield) is SEMShield and shield.prediction_model == "idm-mobil"
            and getattr(shield, "time_budget_ms", None) is None)


def correct_batch(shield, scenes: Sequence[Scene], actions_list: Sequence | None = None) -> list[ShieldResult]:
    """``[shield.correct(scene, actions) for scene, actions in zip(scenes, actions_list)]``, batched for
    the SEM (see the module docstring). ``actions_list``: one entry per scene, anything ``correct`` takes
    (a mapping by CAV id, a sequence in CAV order, None for the scenes' own proposals)."""
    scenes = list(scenes)
    actions_list = [None] * len(scenes) if actions_list is None else list(actions_list)
    if len(actions_list) != len(scenes):
        raise ValueError(f"actions_list: expected {len(scenes)} entries (one per scene), got {len(actions_list)}")
    if not scenes:
        return []
    road = scenes[0].road
    same_kind = all(s.road == road and s.cav_target_speeds == scenes[0].cav_target_speeds for s in scenes)
    if not (batchable(shield) and same_kind):
        return [shield.correct(s, a) for s, a in zip(scenes, actions_list)]
    with Timer() as timer:
        proposed = [cav_actions(s, a) for s, a in zip(scenes, actions_list)]
        state = TrafficState.from_scenes(scenes)
        e = len(scenes)
        c = max(s.n_cavs for s in scenes)
        cav_cols = np.zeros((e, c), dtype=np.int64)
        valid = np.zeros((e, c), dtype=bool)
        codes = np.full((e, c), control.IDLE, dtype=np.int64)
        for k, s in enumerate(scenes):
            n = s.n_cavs
            cav_cols[k, :n], valid[k, :n], codes[k, :n] = s.cav_indices, True, proposed[k]
        sim = _simulator(shield, road, scenes[0].cav_target_speeds)
        out = _sem_batch(shield, road, state, cav_cols, valid, codes, sim, keep_next=False)
    results = []
    o = len(road.obstacle_boxes)
    v_max = state.shape[1]
    for k, s in enumerate(scenes):
        n, v = s.n_cavs, s.n_vehicles
        states, crashed, targets = out.states[k, :v], out.crashed[k, :v], out.targets[k, :v]
        lanes = np.empty(crashed.shape, dtype=np.int64)  # highway-env's lane_index: the closest lane
        lanes[:, 0] = s.lane
        lanes[:, 1:] = road.closest_lane(states[:, 1:, :2], states[:, 1:, 2])
        traj = Trajectories(s.ids, states, crashed, lanes, targets, shield.dt, shield.prediction_model)
        sep = None
        if n:
            cols = np.concatenate([np.arange(v), v_max + np.arange(o)])
            ids = np.array(list(s.ids) + [f"obstacle{j}" for j in range(o)], dtype=object)
            sep = (out.separation[k, :n][:, cols], ids)
        cav_ids = s.cav_ids
        extra = {"priority_order": [cav_ids[i] for i in out.order[k]], "rollouts": int(out.rollouts[k]),
                 "trace": [t[:n].tolist() for t in out.trace[k]],
                 "repaired": [cav_ids[i] for i in out.repaired[k]]}
        fallbacks = {cav_ids[i]: text for i, text in out.fallbacks[k].items()}
        result = base_result(shield.name, s, proposed[k], out.actions[k, :n], traj, shield.safety_distance,
                             shield.intent_model, shield.prediction_model, shield.horizon, 0.0, fallbacks,
                             extra=extra, separation=sep)
        results.append(replace(result, timing_ms=timer.ms / e))
    last = out.trace[-1]
    shield.last_trace = [t[: scenes[-1].n_cavs].copy() for t in last]
    shield.last_repaired = [scenes[-1].cav_ids[i] for i in out.repaired[-1]]
    return results


def correct_state(shield, road: Road, state: TrafficState, n_cavs: np.ndarray, codes: np.ndarray,
                  sim: Simulator | None = None, keep_next: bool = True) -> BatchDecision:
    """The shield's decision for a batch state whose CAVs are the first ``n_cavs[e]`` vehicles of scene e,
    proposing ``codes (E, C)`` (entries beyond n_cavs ignored). Batched for the SEM (under ``bounded``:
    :mod:`shieldpis.shields.batch_bounded`); any other shield is asked scene by scene (through
    :func:`~shieldpis.models.state.scene_of`)."""
    e, c = codes.shape
    valid = np.arange(c)[None, :] < np.asarray(n_cavs)[:, None]
    codes = np.where(valid, codes, control.IDLE).astype(np.int64)
    from shieldpis.shields.batch_bounded import batchable_bounded, bounded_sem_state

    if batchable_bounded(shield):  # the SEM under the bounded model: shieldpis.shields.batch_bounded
        if sim is None or sim.dt != shield.dt:
            sim = _simulator(shield, road, None if sim is None else tuple(sim.grid))
        return bounded_sem_state(shield, road, state, n_cavs, codes, sim)
    if batchable(shield):
        cav_cols = np.broadcast_to(np.arange(c), (e, c))
        if sim is None or sim.dt != shield.dt:  # the caller's simulator when it steps as the shield predicts
            sim = _simulator(shield, road, None if sim is None else tuple(sim.grid))
        return _sem_batch(shield, road, state, cav_cols, valid, codes, sim, keep_next=keep_next,
                          full_separation=False)
    batched = _batched_elsewhere(shield)
    if batched is not None:
        return batched(shield, road, state, valid, codes, sim, keep_next)
    actions = codes.copy()
    certified = np.zeros((e, c), dtype=bool)
    overrides: dict[tuple[int, int], list[float]] = {}
    for k in range(e):
        correct_scene(shield, road, state, k, int(n_cavs[k]), codes, actions, certified, overrides)
    return BatchDecision(actions, codes, certified, valid, accelerations=override_array(overrides, e, c))


def correct_scene(shield, road: Road, state: TrafficState, k: int, n: int, codes: np.ndarray, actions: np.ndarray,
                  certified: np.ndarray, overrides: dict) -> None:
    """Scene ``k`` of a batch state (its first ``n`` vehicles the CAVs) asked of ``shield.correct`` with the
    proposals ``codes[k]``; its actions and certificates written into row k of ``actions`` and ``certified``,
    its acceleration overrides into ``overrides[(k, slot)]``."""
    from shieldpis.models.state import scene_of

    result = shield.correct(scene_of(road, state, k, n), {f"cav{i}": int(codes[k, i]) for i in range(n)})
    for i in range(n):
        cid = f"cav{i}"
        actions[k, i] = result.actions[cid]
        certified[k, i] = result.certificates[cid].certified
        if result.accelerations and cid in result.accelerations:
            overrides[(k, i)] = list(result.accelerations[cid])


def override_array(overrides: dict, e: int, c: int) -> np.ndarray | None:
    """``{(scene, slot): values}`` as ``(E, C, T)`` accelerations [m/s2], NaN where none; None without any."""
    if not overrides:
        return None
    acc = np.full((e, c, max(len(values) for values in overrides.values())), np.nan)
    for (k, i), values in overrides.items():
        acc[k, i, : len(values)] = values
    return acc


def _batched_elsewhere(shield):
    """The batched ``correct_state`` of a shield whose batch lives in its own module (the FCL and QP
    shields), or None: ``f(shield, road, state, valid, codes, sim, keep_next) -> BatchDecision``."""
    from shieldpis.shields import batch_fcl, batch_qp

    for module in (batch_fcl, batch_qp):
        if module.batchable(shield):
            return module.correct_state
    return None


# ---------------------------------------------------------------------------------- the batched SEM


def _simulator(shield, road: Road, grid) -> Simulator:
    from shieldpis.scene import CAV_TARGET_SPEEDS

    grid = tuple(grid) if grid is not None else CAV_TARGET_SPEEDS
    sim = getattr(shield, "_batch_simulator", None)
    if sim is None or sim.dt != shield.dt or tuple(sim.grid) != grid or not (sim.road is road or sim.road == road):
        sim = Simulator(road, grid, shield.dt)
        shield._batch_simulator = sim
    return sim


_RECORD = ("states", "crashed", "target_lane")  # what the SEM reads of a roll-out


def _rollout(sim: Simulator, state: TrafficState, schedule: np.ndarray, frames: int, keep_next: bool,
             rows: np.ndarray | None = None, near: tuple | None = None):
    """``joint_rollout_state`` (of the scenes ``rows`` of ``state``, or all) that also keeps the state after
    the first decision (``frames`` frames). With ``near`` (the compiled kernel only), the SEM's two tests of
    :func:`_ckernel.near_flags` are run in the same call, each scene's right after its frames.

    Returns states (K, V, T + 1, 4), crashed and target lanes (K, V, T + 1), the kept state (or None), and with
    ``near`` the flags (within, short) (K, C)."""
    horizon = schedule.shape[1]
    if near is not None:
        out = _ckernel.run(sim._tables, state, horizon * frames, frames, schedule, None, _RECORD,
                           frames if keep_next else None, rows, near)
        states, crashed, _, targets, _ = out[1]
        return states, crashed, targets, state_of(out[2], type(state)) if keep_next else None, out[-1]
    if not keep_next:
        _, (states, crashed, _, targets, _) = sim.run(state, horizon * frames, frames, schedule, record=_RECORD,
                                                      rows=rows)
        return states, crashed, targets, None
    _, (states, crashed, _, targets, _), kept = sim.run(state, horizon * frames, frames, schedule, record=_RECORD,
                                                        keep_at=frames, rows=rows)
    return states, crashed, targets, kept


PRUNE_MARGIN = 1e-6  # [m] slack of the far-pair bound over the SAT kernel's rounding (~1e-12 m at |x| < 1e3 m)


def _separation(road: Road, state: TrafficState, rows: np.ndarray, cav_cols: np.ndarray, valid: np.ndarray,
                states: np.ndarray, threshold: float | None = None) -> np.ndarray:
    """``pairwise_separation`` of roll-outs ``states (K, V, T + 1, 4)`` of the scenes ``rows (K,)``:
    ``(K, C, V + O, T + 1)``, +inf against itself, padded vehicles and padded CAV slots. With ``threshold``,
    only the pairs that may be within it are computed (:func:`_near_separations`), the others are +inf."""
    k, v, t1, _ = states.shape
    obst = road.obstacle_boxes
    o = len(obst)
    cols = cav_cols[rows]  # (K, C)
    if threshold is not None:
        kk, cc, jj, tt, values = _near_separations(road, state, rows, cav_cols, valid, states, threshold)
        sep = np.full((k, cols.shape[1], v + o, t1), np.inf)
        sep[kk, cc, jj, tt] = values
        return sep
    ks = np.arange(k)[:, None]
    length, width = state.length[rows], state.width[rows]  # (K, V)
    boxes = np.stack([states[..., 0], states[..., 1], states[..., 2],
                      np.broadcast_to(length[:, :, None], (k, v, t1)),
                      np.broadcast_to(width[:, :, None], (k, v, t1))], axis=-1)  # (K, V, T + 1, 5)
    others = np.concatenate([boxes, np.broadcast_to(obst[None, :, None, :], (k, o, t1, 5))], axis=1)
    sep = separation(boxes[ks, cols][:, :, None], others[:, None])  # (K, C, V + O, T + 1)
    present = np.concatenate([state.active[rows], np.ones((k, len(obst)), dtype=bool)], axis=1)  # (K, V + O)
    sep = np.where(present[:, None, :, None], sep, np.inf)
    sep[np.arange(k)[:, None], np.arange(cols.shape[1])[None, :], cols] = np.inf
    sep[~valid[rows]] = np.inf
    return sep


def _near_separations(road: Road, state: TrafficState, rows: np.ndarray, cav_cols: np.ndarray, valid: np.ndarray,
                      states: np.ndarray, threshold: float):
    """The separations of :func:`_separation` that may be within ``threshold``, as ``(kk, cc, jj, tt,
    values)``: the entries ``[kk, cc, jj, tt]`` of the full array, every other entry of which is beyond it.

    The SAT separation is at least ``|c_b - c_a| / sqrt(2) - R_a - R_b`` (R the half-diagonals; of two
    orthogonal edge axes one carries at least ``1/sqrt(2)`` of the centre offset, and a box projects to at
    most R), so a pair with ``|c_b - c_a|^2 > 2 (R_a + R_b + threshold + PRUNE_MARGIN)^2`` is beyond it.
    Every comparison with the threshold is the same as on the full array."""
    k, v, t1, _ = states.shape
    obst = road.obstacle_boxes
    o = len(obst)
    cols = cav_cols[rows]  # (K, C)
    ks = np.arange(k)[:, None]
    length, width = state.length[rows], state.width[rows]  # (K, V)
    empty = np.empty(0, dtype=np.int64)
    x = np.concatenate([states[..., 0], np.broadcast_to(obst[None, :, None, 0], (k, o, t1))], axis=1)
    y = np.concatenate([states[..., 1], np.broadcast_to(obst[None, :, None, 1], (k, o, t1))], axis=1)
    half_diag = np.concatenate([np.hypot(length, width), np.broadcast_to(np.hypot(obst[:, 3], obst[:, 4]),
                                                                         (k, o))], axis=1) / 2  # (K, V + O)
    reach = half_diag[ks, cols][:, :, None] + half_diag[:, None, :] + (threshold + PRUNE_MARGIN)  # (K, C, V+O)
    # pairs whose trajectories' x / y ranges are too far apart at every sample, then sample by sample
    lo_x, hi_x, lo_y, hi_y = x.min(-1), x.max(-1), y.min(-1), y.max(-1)  # (K, V + O)
    mx_lo, mx_hi, my_lo, my_hi = lo_x[ks, cols], hi_x[ks, cols], lo_y[ks, cols], hi_y[ks, cols]  # (K, C)
    gx = np.maximum(np.maximum(lo_x[:, None, :] - mx_hi[..., None], mx_lo[..., None] - hi_x[:, None, :]), 0.0)
    gy = np.maximum(np.maximum(lo_y[:, None, :] - my_hi[..., None], my_lo[..., None] - hi_y[:, None, :]), 0.0)
    present = np.concatenate([state.active[rows], np.ones((k, o), dtype=bool)], axis=1)  # (K, V + O)
    pairs = (gx * gx + gy * gy <= 2 * reach * reach) & present[:, None, :] & valid[rows][:, :, None]
    pairs[ks, np.arange(cols.shape[1])[None, :], cols] = False  # not against itself
    pk, pc, pj = np.nonzero(pairs)
    if pk.size:
        mj = cols[pk, pc]
        dx, dy = x[pk, pj] - x[pk, mj], y[pk, pj] - y[pk, mj]  # (P, T + 1)
        near = dx * dx + dy * dy <= 2 * (reach[pk, pc, pj] ** 2)[:, None]
        pp, tt = np.nonzero(near)
        if pp.size:
            kk, cc, jj, mm = pk[pp], pc[pp], pj[pp], mj[pp]
            heading = np.concatenate([states[..., 2], np.broadcast_to(obst[None, :, None, 2], (k, o, t1))],
                                     axis=1)
            size_l = np.concatenate([length, np.broadcast_to(obst[:, 3], (k, o))], axis=1)
            size_w = np.concatenate([width, np.broadcast_to(obst[:, 4], (k, o))], axis=1)
            a = np.stack([x[kk, mm, tt], y[kk, mm, tt], heading[kk, mm, tt], size_l[kk, mm], size_w[kk, mm]], -1)
            b = np.stack([x[kk, jj, tt], y[kk, jj, tt], heading[kk, jj, tt], size_l[kk, jj], size_w[kk, jj]], -1)
            return kk, cc, jj, tt, separation(a, b)
    return (empty,) * 4 + (np.empty(0),)


def _near_flags(shield, shape: tuple[int, int], near: tuple) -> tuple[np.ndarray, np.ndarray]:
    """From :func:`_near_separations`' entries, per roll-out and CAV slot ``(K, C)``: whether some separation
    is within the safety distance as :func:`_conflicts` tests it, and as :func:`_certified` tests it (the two
    round differently)."""
    kk, cc, _, _, values = near
    flat = kk * shape[1] + cc
    within = np.zeros(shape[0] * shape[1], dtype=bool)
    within[flat[values <= shield.safety_distance + TOUCH_TOL]] = True
    short = np.zeros(shape[0] * shape[1], dtype=bool)
    short[flat[(values - shield.safety_distance) <= TOUCH_TOL]] = True
    return within.reshape(shape), short.reshape(shape)


def _conflicts(shield, sep: np.ndarray, crashed: np.ndarray, cav_cols: np.ndarray, rows: np.ndarray,
               valid: np.ndarray) -> np.ndarray:
    """``SEMShield._conflicts`` per roll-out and CAV slot ``(K, C)`` (False on padded slots)."""
    cav_crashed = crashed[np.arange(len(rows))[:, None], cav_cols[rows]].any(axis=-1)  # (K, C)
    near = (sep <= shield.safety_distance + TOUCH_TOL).any(axis=(2, 3))
    return (near | cav_crashed) & valid[rows]


def _certified(shield, sep: np.ndarray, crashed: np.ndarray, cav_cols: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``certify_trajectories``' rule per CAV slot ``(E, C)``: margin sep - d > TOUCH_TOL everywhere, never
    crashed (False on padded slots)."""
    rows = np.arange(sep.shape[0])
    cav_crashed = crashed[rows[:, None], cav_cols].any(axis=-1)
    bad = ((sep - shield.safety_distance) <= TOUCH_TOL).any(axis=(2, 3)) | cav_crashed
    return ~bad & valid


def _merge_lanes(road: Road) -> np.ndarray:
    from shieldpis.shields.sem import merge_lanes

    return merge_lanes(road)


def _priorities(shield, road: Road, state: TrafficState, cav_cols: np.ndarray, valid: np.ndarray,
                sim: Simulator | None = None) -> np.ndarray:
    """``SEMShield.priorities`` of every CAV slot ``(E, C)``; the noise drawn in scene order (-inf padded).
    With ``sim`` (on this road) whose kernel rounds as numpy, its headway distances are the kernel's (the
    same values)."""
    from shieldpis.shields.sem import HEADWAY_DEFAULT

    e = state.shape[0]
    rows = np.arange(e)[:, None]
    lane = state.lane[rows, cav_cols]
    x, y, v = state.x[rows, cav_cols], state.y[rows, cav_cols], state.speed[rows, cav_cols]
    merge = _merge_lanes(road)[lane]
    s, _ = road.lane_coordinates(lane, x, y)
    p_m = np.where(merge, 0.5, 0.0)
    p_e = np.where(merge, s / road.length[lane], 0.0)
    tables = sim.exact_tables if sim is not None and sim.road is road else None
    if tables is not None:
        d = _ckernel.headways(tables, state.x, state.y, state.lane, state.active, cav_cols, HEADWAY_DEFAULT)
    else:
        nxt = road.next_lane_many(lane, np.stack([x, y], axis=-1))
        ahead = state.x[:, None, :] > x[..., None]  # (E, C, V)
        same = (state.lane[:, None, :] == lane[..., None]) | (state.lane[:, None, :] == nxt[..., None])
        gap = np.where(ahead & same & state.active[:, None, :], state.x[:, None, :] - x[..., None], np.inf)
        d = np.minimum(gap.min(axis=-1, initial=np.inf), HEADWAY_DEFAULT)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        p_h = np.where(v > 0, -np.log(d / (shield.headway_time * np.where(v > 0, v, 1.0))), 0.0)
    a1, a2, a3 = shield.alpha
    counts = valid.sum(axis=1)
    noise = np.zeros(valid.shape)
    draws = shield.rng.normal(0.0, shield.noise_std, size=int(counts.sum()))  # = one draw of counts[e] per scene
    noise[valid] = draws  # row-major: scene by scene, CAV slots in order
    return np.where(valid, a1 * p_m + a2 * p_e + a3 * p_h + noise, -np.inf)


def _available(road: Road, state: TrafficState, cav_cols: np.ndarray, grid: np.ndarray, tables=None) -> np.ndarray:
    """``intent.available_actions`` of every CAV slot ``(E, C, 5)`` bool; in C with the compiled ``tables`` of
    this road and grid (``_ckernel.available_actions``: the same values)."""
    if tables is not None and np.array_equal(tables.grid, grid):
        return _ckernel.available_actions(tables, state, cav_cols)
    rows = np.arange(state.shape[0])[:, None]
    lane = state.lane[rows, cav_cols]
    pts = np.stack([state.x[rows, cav_cols], state.y[rows, cav_cols]], axis=-1)
    mask = np.zeros(lane.shape + (len(ACTIONS),), dtype=bool)
    mask[..., control.IDLE] = True
    for code, side in ((control.LANE_LEFT, road.side_left[lane]), (control.LANE_RIGHT, road.side_right[lane])):
        exists = side >= 0
        mask[..., code] = exists & road.is_reachable_from(np.where(exists, side, lane), pts)
    index = control.speed_to_index(state.target_speed[rows, cav_cols], grid)
    mask[..., control.FASTER] = index < grid.size - 1
    mask[..., control.SLOWER] = index > 0
    return mask


def _margins(road: Road, objects: Objects | None, state: TrafficState, rows: np.ndarray, ego: np.ndarray,
             cands: np.ndarray, states: np.ndarray, targets: np.ndarray, tables=None,
             srows: np.ndarray | None = None) -> np.ndarray:
    """``sem.safety_margins`` for K candidate roll-outs at once: scene ``rows[k]``, vehicle ``ego[k]``
    taking ``cands[k]``, roll-out ``states[srows[k]]`` (srows None: ``states[k]``), target lanes likewise;
    ``objects`` gathered from the batch's initial state. With the compiled ``tables`` of this road, it is
    computed in C, the neighbour search included (``_ckernel.margins``: the same values; ``objects`` may then
    be None)."""
    k = len(rows)
    target_lane = targets[np.arange(k) if srows is None else srows, ego, -1]
    if tables is not None:
        return _ckernel.margins(tables, state, rows, ego, cands, target_lane, states, _MARGIN_CAP, srows, check=False)
    if srows is not None:
        states = states[srows]
    lane0 = state.lane[rows, ego]  # (K,)
    lanes = np.stack([lane0, target_lane], axis=-1)  # (K, 2)
    front, rear = neighbours_of(objects, rows, ego, lanes)
    obst = road.obstacle_boxes
    v = states.shape[1]
    # the longitudinal coordinates on the ego's lane of the ego and its four neighbours only: (K, 5, T + 1)
    cols = np.stack([ego, front[:, 0], rear[:, 0], front[:, 1], rear[:, 1]], axis=1)  # (K, 5), NONE: none
    change = ((cands == control.LANE_LEFT) | (cands == control.LANE_RIGHT)) & (target_lane != lane0)
    present = cols != NONE
    cols = np.where(present, cols, ego[:, None])
    vehicle = cols < v
    ks = np.arange(k)[:, None]
    picked = states[ks, np.where(vehicle, cols, 0), :, :2]  # (K, 5, T + 1, 2)
    boxes = obst[np.where(vehicle, 0, cols - v)] if len(obst) else np.zeros(cols.shape + (5,))
    xs = np.where(vehicle[..., None], picked[..., 0], boxes[..., None, 0])
    ys = np.where(vehicle[..., None], picked[..., 1], boxes[..., None, 1])
    s, _ = road.lane_coordinates(lane0[:, None, None], xs, ys)
    s_ego = s[:, 0]  # (K, T + 1)

    def gap(j, signed):
        g = s[:, j] - s_ego
        g = g if signed else np.abs(g)
        return np.where(present[:, j, None], g, np.inf)

    lane_change = np.minimum.reduce([gap(1, False), gap(2, False), gap(3, False), gap(4, False)])
    keep = gap(1, True)
    d = np.where(change[:, None], lane_change, keep)
    return np.minimum(d, _MARGIN_CAP).min(axis=1)


def _set_points(state: TrafficState, e: int, i: int, cands: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """``sem.set_points`` of vehicle ``i`` of scene ``e`` for its candidates."""
    index = int(control.speed_to_index(np.array(state.speed[e, i]), grid))
    up, down = grid[min(index + 1, grid.size - 1)], grid[max(index - 1, 0)]
    return np.array([up if a == control.FASTER else down if a == control.SLOWER else state.target_speed[e, i]
                     for a in cands])


class _Batch:
    """The running decision of every scene: actions, conflict flags and the current final roll-out."""

    def __init__(self, shield, road, state, cav_cols, valid, codes, sim, keep_next, full_separation):
        self.shield, self.road, self.state, self.sim = shield, road, state, sim
        self.threshold = None if full_separation else shield.safety_distance + TOUCH_TOL
        self.cav_cols, self.valid, self.keep_next = cav_cols, valid, keep_next
        self.current = codes.copy()
        self.e, self.c = codes.shape
        self.grid = np.asarray(sim.grid)
        self.frames = shield.frames_per_decision
        self.rows_all = np.arange(self.e)
        self.slots_are_columns = self.c <= state.shape[1] and bool(np.array_equal(cav_cols, np.broadcast_to(
            np.arange(self.c), cav_cols.shape)))
        self.objects = None
        self._available = None

    @property
    def available(self) -> np.ndarray:
        """``intent.available_actions`` of every CAV slot ``(E, C, 5)``, computed when first needed."""
        if self._available is None:
            tables = self.sim.exact_tables if self.sim.road is self.road else None
            self._available = _available(self.road, self.state, self.cav_cols, self.grid, tables)
        return self._available

    def schedule(self, rows: np.ndarray, sets: np.ndarray) -> np.ndarray:
        """The roll-outs' action schedule ``(K, horizon, V)`` of scenes ``rows (K,)`` with CAV actions ``sets
        (K, C)`` (NO_ACTION: vehicles that are not CAVs, padded slots)."""
        k = len(rows)
        v = self.state.shape[1]
        schedule = np.full((k, self.shield.horizon, v), control.NO_ACTION, dtype=np.int64)
        if self.slots_are_columns:  # CAV slot c is vehicle column c (the env's batches): padded slots act not
            valid = self.valid[rows][:, None, :]
            schedule[:, :1, : self.c] = np.where(valid, sets[:, None, :], control.NO_ACTION)
            later = sets[:, None, :] if self.shield.intent_model == "repeat" else control.IDLE  # action_schedule
            schedule[:, 1:, : self.c] = np.where(valid, later, control.NO_ACTION)
        else:
            sched = np.swapaxes(action_schedule(sets, self.shield.horizon, self.shield.intent_model), 1, 2)
            kk, jj = np.nonzero(self.valid[rows])  # real CAV slots only: padded slots may alias a real column
            schedule[kk, :, self.cav_cols[rows][kk, jj]] = sched[kk, :, jj]
        return schedule

    def rollouts(self, rows: np.ndarray, sets: np.ndarray):
        """Roll-outs of scenes ``rows (K,)`` with CAV actions ``sets (K, C)``; (states, crashed, targets, kept,
        separation, conflict). Without ``full_separation`` the separation item is ``(K, C)``: whether the
        certificate's rule fails for that CAV slot (some separation within the safety distance, or a crash)."""
        k = len(rows)
        schedule = self.schedule(rows, sets)
        every = k == self.e and np.array_equal(rows, self.rows_all)
        if self.threshold is not None and self.sim.exact_tables is not None:  # lean, in C: the tests in the run
            d = self.shield.safety_distance
            near = (self.cav_cols[rows], self.valid[rows], self.threshold + PRUNE_MARGIN, d + TOUCH_TOL, d, TOUCH_TOL)
            # (the kernel adds the CAVs' recorded crashes to both tests: short | crashed, (within | crashed) & valid)
            states, crashed, targets, kept, (within, short) = _rollout(
                self.sim, self.state, schedule, self.frames, self.keep_next, None if every else rows, near)
            return states, crashed, targets, kept, short, within
        states, crashed, targets, kept = _rollout(self.sim, self.state, schedule, self.frames, self.keep_next,
                                                  None if every else rows)
        if self.threshold is None:
            sep = _separation(self.road, self.state, rows, self.cav_cols, self.valid, states)
            conflict = _conflicts(self.shield, sep, crashed, self.cav_cols, rows, self.valid)
            return states, crashed, targets, kept, sep, conflict
        # lean, in numpy: no separation array, its two tests per CAV slot (the certificate's in the slot)
        near = _near_separations(self.road, self.state, rows, self.cav_cols, self.valid, states, self.threshold)
        within, short = _near_flags(self.shield, (k, self.c), near)
        cav_crashed = crashed[np.arange(k)[:, None], self.cav_cols[rows]].any(axis=-1)  # (K, C)
        return states, crashed, targets, kept, short | cav_crashed, (within | cav_crashed) & self.valid[rows]

    def margins(self, rows, ego, cands, states, targets, srows=None):
        """The candidates' margins (:func:`_margins`), roll-out k in row ``srows[k]`` of ``states`` (None: k)."""
        tables = self.sim.exact_tables if self.sim.road is self.road else None
        if self.objects is None and tables is None:
            self.objects = Objects.gather(self.road, self.state, obstacle_lanes(self.road))
        return _margins(self.road, self.objects, self.state, rows, ego, cands, states, targets, tables, srows)


def _candidate_pairs(available: np.ndarray, current: np.ndarray, scenes: np.ndarray, slots: np.ndarray,
                     skip_current: bool):
    """The SEM's candidates of CAV ``slots[j]`` of scene ``scenes[j]``, every j, in candidate order (without
    its current action with ``skip_current``): ``(pairs_row, pairs_cand, owner, bounds)``, pair p the
    candidate ``pairs_cand[p]`` of scene ``pairs_row[p]`` for query ``owner[p]``; query j owns the pairs
    ``bounds[j]`` to ``bounds[j + 1]``."""
    order = np.array(_CANDIDATE_ORDER, dtype=np.int64)
    avail = available[scenes, slots][:, order]  # (J, 5) in candidate order
    if skip_current:
        avail = avail & (order[None, :] != current[scenes, slots][:, None])
    owner, which = np.nonzero(avail)  # row-major: query by query, candidates in order
    return scenes[owner], order[which], owner, np.searchsorted(owner, np.arange(len(scenes) + 1))


def _first_best(acceptable: np.ndarray, margins: np.ndarray, owner: np.ndarray, n: int) -> np.ndarray:
    """Per query j of pairs ``owner`` (nondecreasing), what ``np.flatnonzero(acc)[np.argmax(m[acc])]`` gives
    on its pairs (acc, m the query's acceptable flags and margins), as a pair index: the first acceptable
    pair of largest margin, a NaN margin counting as the largest (numpy's argmax); -1 where none is
    acceptable."""
    masked = np.where(acceptable, margins, -np.inf)
    best = np.full(n, -np.inf)
    np.maximum.at(best, owner, masked)  # NaN propagates: the query's best is NaN where an acceptable one is
    top = best[owner]
    hit = acceptable & ((masked == top) | (np.isnan(masked) & np.isnan(top)))
    idx = np.flatnonzero(hit)
    starts = np.ones(len(idx), dtype=bool)  # the first hit of each query
    starts[1:] = owner[idx][1:] != owner[idx][:-1]
    first = idx[starts]
    picks = np.full(n, -1, dtype=np.int64)
    picks[owner[first]] = first
    return picks


class _PerScene(Sequence):
    """A per-scene list read off batch arrays when an entry is asked for (``counts[k]``: scene k's CAVs)."""

    def __init__(self, counts: np.ndarray) -> None:
        self._counts = counts

    def __len__(self) -> int:
        return len(self._counts)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[j] for j in range(len(self))[k]]
        return self._entry(range(len(self))[k])

    def _entry(self, k: int):
        raise NotImplementedError


class _Orders(_PerScene):
    """``BatchDecision.order``: per scene, its CAV slots in priority order, read off the ``(E, C)`` order."""

    def __init__(self, order: np.ndarray, counts: np.ndarray) -> None:
        super().__init__(counts)
        self._order = order

    def _entry(self, k: int):
        return list(self._order[k, : self._counts[k]])


class _Sparse(_PerScene):
    """A per-scene list of the entries kept for some scenes, a fresh empty one (``empty()``) for the others."""

    def __init__(self, counts: np.ndarray, entries: dict, empty) -> None:
        super().__init__(counts)
        self._entries, self._empty = entries, empty

    def _entry(self, k: int):
        hit = self._entries.get(k)
        return self._empty() if hit is None else hit


class _Traces(_PerScene):
    """``BatchDecision.trace``: per scene, its CAVs' actions after each of its ranks, read off the snapshots
    of all scenes' actions taken after each rank (one copy per rank, not one per scene and rank)."""

    def __init__(self, counts: np.ndarray, snapshots: list[np.ndarray]) -> None:
        super().__init__(counts)
        self._snapshots = snapshots

    def _entry(self, k: int):
        return [snap[k].copy() for snap in self._snapshots[: int(self._counts[k])]]


def _sem_batch(shield, road: Road, state: TrafficState, cav_cols: np.ndarray, valid: np.ndarray,
               codes: np.ndarray, sim: Simulator, keep_next: bool, full_separation: bool = True,
               loop: str = "auto", batch_type=None) -> BatchDecision:
    """``SEMShield._correct`` for every scene of a batch (see the module docstring). Without
    ``full_separation`` (the env's path) only the separations that may be within the safety distance are
    computed, and the decision keeps no separation array (``separation`` None; the decisions and
    certificates are the same). There, with the compiled kernel, the decision loop (ranks and repair passes)
    runs in C, scene by scene (``_ckernel.sem_loop``: the same decisions, roll-outs and records); ``loop =
    "python"`` runs the loop below instead. ``batch_type``: a :class:`_Batch` whose ``rollouts`` and ``margins``
    are another shield's on the same procedure (:mod:`shieldpis.shields.batch_fcl`; the loop below)."""
    if loop not in ("auto", "python"):
        raise ValueError(f"loop: must be 'auto' or 'python', got {loop!r}")
    if batch_type is not None and loop != "python":
        raise ValueError("loop: another shield's batch runs the loop below ('python'), got 'auto'")
    b = (batch_type or _Batch)(shield, road, state, cav_cols, valid, codes, sim, keep_next, full_separation)
    e, c = codes.shape
    rows_all = np.arange(e)
    states, crashed, targets, kept, sep, conflict = b.rollouts(rows_all, b.current)
    rollouts = np.ones(e, dtype=np.int64)
    counts = valid.sum(axis=1)
    has_cavs = counts > 0
    order = np.zeros((e, c), dtype=np.int64)
    if has_cavs.any():
        prio = _priorities(shield, road, state, cav_cols, valid, sim)
        order = np.argsort(np.where(valid, -prio, np.inf), axis=1, kind="stable")  # valid slots first
    orders = _Orders(order, counts)
    fallbacks: dict[int, dict[int, str]] = {}  # by scene, only the scenes that have some
    snapshots: list[np.ndarray] = []  # the actions of every scene after each rank
    repaired: dict[int, list[int]] = {}
    compiled = None
    if loop == "auto" and b.threshold is not None and sim.exact_tables is not None and sim.road is road:
        d = shield.safety_distance
        compiled = _ckernel.sem_loop(sim.exact_tables, state, cav_cols, valid, order, b.available, _CANDIDATE_ORDER,
                                     b.current, (states, crashed, targets), (conflict, sep),
                                     kept, shield.horizon, b.frames,
                                     shield.intent_model == "repeat", shield.fallback == "brake",
                                     (b.threshold + PRUNE_MARGIN, d + TOUCH_TOL, d, TOUCH_TOL), _MARGIN_CAP)
        if compiled is None:  # the loop below instead, on fresh roll-outs (the compiled one may have begun)
            b.current = codes.copy()
            states, crashed, targets, kept, sep, conflict = b.rollouts(rows_all, b.current)
    if compiled is not None:
        rollouts, snaps, fallback, repaired = compiled
        snapshots = list(snaps)
        for k in np.flatnonzero((fallback >= 0).any(axis=1)).tolist():  # slots in rank order, as the loop below
            fallbacks[k] = {i: f"{shield.fallback}: {ACTIONS[int(fallback[k, i])]}"
                            for i in order[k, : counts[k]].tolist() if fallback[k, i] >= 0}
        return _decision(shield, b, codes, valid, cav_cols, kept, states, crashed, targets,
                         sep, orders, counts, fallbacks, repaired, snapshots, rollouts, full_separation)
    decided = np.zeros((e, c), dtype=bool)  # CAVs of earlier ranks (the 'keep' rule reads them with conflict)
    next_written: dict[str, np.ndarray] = {}  # the next state's written fields, once some scene adopts a candidate
    grid = b.grid

    def adopt(rows_k, pick_rows, rb):
        """Make roll-out ``pick_rows`` of batch ``rb`` the current final roll-out of scenes ``rows_k``."""
        b_states, b_crashed, b_targets, b_kept, b_sep, b_conflict = rb
        states[rows_k], crashed[rows_k], targets[rows_k] = b_states[pick_rows], b_crashed[pick_rows], b_targets[
            pick_rows]
        sep[rows_k], conflict[rows_k] = b_sep[pick_rows], b_conflict[pick_rows]
        if keep_next:  # the rows of the next state: the kept rows of the adopted roll-outs (the fields a frame
            # writes; the others are the batch state's in every kept state)
            if not next_written:
                next_written.update({name: np.array(getattr(kept, name)) for name in _ckernel.WRITTEN})
            for name, values in next_written.items():
                values[rows_k] = getattr(b_kept, name)[pick_rows]

    for r in range(c):
        at_rank = np.flatnonzero(counts > r)
        slot = order[at_rank, r]
        need = conflict[at_rank, slot]
        scenes, slots = at_rank[need], slot[need]
        if len(scenes):
            pairs_row, pairs_cand, owner, bounds = _candidate_pairs(b.available, b.current, scenes, slots, False)
            n, pair_slot = len(pairs_row), slots[owner]
            sets = b.current[pairs_row].copy()
            sets[np.arange(n), pair_slot] = pairs_cand
            # a candidate that is its CAV's current action is its scene's current final roll-out (the same
            # deterministic run): read from there, not simulated again
            same = pairs_cand == b.current[pairs_row, pair_slot]
            run, cur = np.flatnonzero(~same), np.flatnonzero(same)
            ego = cav_cols[pairs_row, pair_slot]
            margins, b_conflict, rb = np.empty(n), np.empty((n, c), dtype=bool), None
            if len(run):
                rb = b.rollouts(pairs_row[run], sets[run])
                b_conflict[run] = rb[5]
                margins[run] = b.margins(pairs_row[run], ego[run], pairs_cand[run], rb[0], rb[2])
            if len(cur):
                b_conflict[cur] = conflict[pairs_row[cur]]
                margins[cur] = b.margins(pairs_row[cur], ego[cur], pairs_cand[cur], states, targets, pairs_row[cur])
            keep = decided & ~conflict  # (E, C) decided CAVs not in conflict now
            acceptable = ~b_conflict[np.arange(n), pair_slot] & ~(b_conflict & keep[pairs_row]).any(axis=1)
            picks = _first_best(acceptable, margins, owner, len(scenes))
            for j in np.flatnonzero(picks < 0).tolist():  # no acceptable candidate: the fallback
                k, i = int(scenes[j]), int(slots[j])
                mine = np.arange(bounds[j], bounds[j + 1])
                if shield.fallback == "max-margin":
                    pick = int(np.argmax(margins[mine]))
                else:
                    pick = int(np.argmin(_set_points(state, k, cav_cols[k, i], pairs_cand[mine], grid)))
                fallbacks.setdefault(k, {})[i] = f"{shield.fallback}: {ACTIONS[pairs_cand[mine][pick]]}"
                picks[j] = mine[pick]
            b.current[scenes, slots] = pairs_cand[picks]
            rollouts[scenes] += np.diff(bounds)  # one query per scene at a rank
            in_run = np.full(n, -1)  # a pair's row in rb (-1: a current roll-out, which its scene keeps)
            in_run[run] = np.arange(len(run))
            moved = in_run[picks] >= 0
            if moved.any():
                adopt(scenes[moved], in_run[picks[moved]], rb)
        decided[at_rank, slot] = True
        snapshots.append(b.current.copy())

    _repair_passes(b, order, counts, conflict, valid, rollouts, fallbacks, repaired, adopt, conflict_field=5)

    next_state = None
    if keep_next:
        next_state = kept
        if next_written:
            next_state = TrafficState(**{f.name: next_written.get(f.name, getattr(kept, f.name)) for f in fields(kept)})
    return _decision(shield, b, codes, valid, cav_cols, next_state, states, crashed, targets, sep, orders, counts,
                     fallbacks, repaired, snapshots, rollouts, full_separation)



def _repair_passes(b, order: np.ndarray, counts: np.ndarray, conflict: np.ndarray, valid: np.ndarray,
                   rollouts: np.ndarray, fallbacks: dict, repaired: dict, adopt, conflict_field: int) -> None:
    """The SEM's repair passes for a batch (``SEMShield._correct``), rank by rank in priority order on the final
    joint roll-outs: a CAV in conflict tries its other available actions, and takes the best that leaves it and
    every conflict-free CAV so; a scene passes again while its last pass repaired a CAV and some CAV is still in
    conflict. ``b``: the batch (``available``, ``current``, ``cav_cols``, ``rollouts``, ``margins``);
    ``conflict (E, C)`` is updated in place by ``adopt(scenes, picks, rb)``, which makes roll-outs of ``rb``
    the scenes' current ones; ``rb[conflict_field]`` is a roll-out batch's ``(K, C)`` conflicts."""
    e, c = conflict.shape
    sweeping = conflict.any(axis=1)
    while sweeping.any():
        repaired_now = np.zeros(e, dtype=bool)
        for r in range(c):
            at_rank = np.flatnonzero((counts > r) & sweeping)
            slot = order[at_rank, r]
            need = conflict[at_rank, slot]
            scenes, slots = at_rank[need], slot[need]
            pairs_row, pairs_cand, owner, bounds = _candidate_pairs(b.available, b.current, scenes, slots, True)
            if not len(pairs_row):
                continue
            n = len(pairs_row)
            sets = b.current[pairs_row].copy()
            sets[np.arange(n), slots[owner]] = pairs_cand
            rb = b.rollouts(pairs_row, sets)
            b_conflict = rb[conflict_field]
            clear = ~conflict & valid  # (E, C)
            acceptable = ~b_conflict[np.arange(n), slots[owner]] & ~(b_conflict & clear[pairs_row]).any(axis=1)
            rollouts[scenes] += np.diff(bounds)
            if not acceptable.any():
                continue
            ego = b.cav_cols[pairs_row, slots[owner]]
            margins = b.margins(pairs_row, ego, pairs_cand, rb[0], rb[2])
            picks = _first_best(acceptable, margins, owner, len(scenes))
            fixed = np.flatnonzero(picks >= 0)
            scenes, slots, picks = scenes[fixed], slots[fixed], picks[fixed]
            b.current[scenes, slots] = pairs_cand[picks]
            for k, i in zip(scenes.tolist(), slots.tolist()):
                fallbacks.get(k, {}).pop(i, None)
                repaired.setdefault(k, []).append(i)
            repaired_now[scenes] = True
            adopt(scenes, picks, rb)
        sweeping = sweeping & repaired_now & conflict.any(axis=1)

def _decision(shield, b: _Batch, codes, valid, cav_cols, next_state, states, crashed, targets, sep, orders, counts,
              fallbacks, repaired, snapshots, rollouts, full_separation: bool) -> BatchDecision:
    """The BatchDecision of a finished loop (``sep``: the separations, or without ``full_separation`` the
    certificate rule's failures per CAV slot)."""
    if full_separation:
        certified = _certified(shield, sep, crashed, cav_cols, valid)
    else:
        certified, sep = ~sep & valid, None
    return BatchDecision(b.current, codes.copy(), certified, valid, next_state, states, crashed, targets, sep,
                         orders, _Sparse(counts, fallbacks, dict), _Sparse(counts, repaired, list),
                         _Traces(counts, snapshots), rollouts)


def _sem_constants() -> tuple[tuple[int, ...], float]:
    from shieldpis.shields.sem import CANDIDATE_ORDER, MARGIN_CAP

    return CANDIDATE_ORDER, MARGIN_CAP


_CANDIDATE_ORDER, _MARGIN_CAP = _sem_constants()


__all__ = ["BatchDecision", "batchable", "correct_batch", "correct_state"]

