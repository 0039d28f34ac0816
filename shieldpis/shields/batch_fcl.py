"""The ``fcl`` shield over a batch of states: what :meth:`FCLShield.correct` decides for each scene, for E
scenes at once (the fast env's path, :func:`shieldpis.shields.batch.correct_state`).

The FCL shield is the SEM's procedure with two hooks changed (conflicts on exact box distances, in continuous
time; margins as the smallest exact distance), so the batch is the batched SEM's loop
(:func:`shieldpis.shields.batch._sem_batch`: priorities, candidate roll-outs rank by rank, acceptance, the
first best margin, the fallback, the repair passes) with those two hooks computed for many roll-outs at once:

- **Conflicts** of K roll-outs ``(K, C)``. A pair (CAV, other box) whose centre trajectories stay far apart is
  settled without being looked at: if over a sample interval the ranges of the two centres are farther apart
  than ``sqrt(2) (R_a + R_b + threshold + rho + PRUNE_MARGIN)`` (R the half-diagonals, rho a bound on the
  interval's motion term of :func:`~shieldpis.geometry.fcl.interval_clearance`), then at both samples the SAT
  separation exceeds the threshold and the interval is proved clear at its first level by the per-scene
  check itself (SAT separation >= centre distance / sqrt(2) - R_a - R_b; :mod:`shieldpis.geometry.near`).
  The pairs left are the ones the per-scene check can decide differently from "clear": their SAT separations
  (overlap below ``-TOUCH_TOL``), the FCL distance for the pairs in the band in between (at samples up to the
  CAV's first overlap or crash, as the per-scene check asks), and, for the CAVs with no conflicting sample,
  :func:`~shieldpis.geometry.fcl.interval_clearance` on their near intervals, all roll-outs' intervals in one
  call. Every quantity is computed element by element by the same functions as the per-scene check, so a
  CAV's flag is the per-scene one.
- **Margins** of Q candidate roll-outs: each CAV's smallest exact distance over the horizon, by the search of
  :func:`~shieldpis.geometry.fcl.min_distance` (pairs in increasing order of their lower bound, stopping once
  the next bound is within ``TOUCH_TOL`` of the best found), run for all queries in lockstep, so each query
  asks FCL for the same pairs in the same order and ends with the same value.

The certificate's rule on the final roll-out is the conflict flag negated (``FCLShield.certificates``); the
state after the first decision of the final roll-outs is the next env state, as for the SEM. Only
:class:`~shieldpis.shields.fcl.FCLShield` itself under ``idm-mobil`` takes this path (:func:`batchable`).
"""

from __future__ import annotations

import numpy as np

from shieldpis.geometry import fcl as gfcl
from shieldpis.geometry.sat import TOUCH_TOL, boxes_from_states
from shieldpis.models.state import TrafficState
from shieldpis.shields.batch import _Batch, _rollout

PRUNE_MARGIN = 1e-6  # [m] slack of the far-pair bound over the kernels' rounding (~1e-12 m at |x| < 1e3 m)


def batchable(shield) -> bool:
    """Whether the batched FCL path applies: the FCL shield itself, prediction model ``idm-mobil``, without a
    per-decision ``time_budget_ms`` (a budget is kept scene by scene, by ``correct``)."""
    from shieldpis.shields.fcl import FCLShield

    return (type(shield) is FCLShield and shield.prediction_model == "idm-mobil"
            and getattr(shield, "time_budget_ms", None) is None)


def correct_state(shield, road, state: TrafficState, valid: np.ndarray, codes: np.ndarray, sim, keep_next: bool):
    """:func:`shieldpis.shields.batch.correct_state` for the FCL shield (``valid (E, C)``: the real CAV slots,
    ``codes (E, C)`` the proposals, IDLE on padded slots)."""
    from shieldpis.shields import batch

    e, c = codes.shape
    cav_cols = np.broadcast_to(np.arange(c), (e, c))
    if sim is None or sim.dt != shield.dt:
        sim = batch._simulator(shield, road, None if sim is None else tuple(sim.grid))
    return batch._sem_batch(shield, road, state, cav_cols, valid, codes, sim, keep_next=keep_next,
                            full_separation=False, loop="python", batch_type=FCLBatch)


class FCLBatch(_Batch):
    """The batched SEM's running decision with the FCL shield's conflicts and margins."""

    def rollouts(self, rows, sets):
        """(states, crashed, targets, kept, failing, conflict): ``failing`` the certificate's rule failing per CAV
        slot, which for the FCL shield is the conflict flag itself."""
        every = len(rows) == self.e and np.array_equal(rows, self.rows_all)
        states, crashed, targets, kept = _rollout(self.sim, self.state, self.schedule(rows, sets), self.frames,
                                                  self.keep_next, None if every else rows)
        conflict = conflicts(self.shield, self.road, self.state, rows, self.cav_cols[rows], self.valid[rows],
                             states, crashed)
        return states, crashed, targets, kept, conflict, conflict

    def margins(self, rows, ego, cands, states, targets, srows=None):
        return margins(self.road, self.state, rows, ego, states if srows is None else states[srows])


# ------------------------------------------------------------------------------------------ geometry


def _boxes(road, state: TrafficState, rows: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every vehicle's box then every obstacle's ``(K, V + O, T + 1, 5)`` for roll-outs ``states (K, V, T + 1,
    4)`` of scenes ``rows``, as ``FCLShield.check`` builds them; and which are present ``(K, V + O)``."""
    k, _, t1, _ = states.shape
    boxes = boxes_from_states(states, state.length[rows][:, :, None], state.width[rows][:, :, None])
    obst = road.obstacle_boxes
    others = np.concatenate([boxes, np.broadcast_to(obst[None, :, None], (k, len(obst), t1, 5))], axis=1)
    present = np.concatenate([state.active[rows], np.ones((k, len(obst)), dtype=bool)], axis=1)
    return others, present


def _motion(others: np.ndarray, continuous: bool) -> np.ndarray:
    """Per box and sample interval ``(K, N, T)``, an upper bound on its share of the motion term rho of
    :func:`~shieldpis.geometry.fcl.motion_bound` (half its centre's displacement plus its rotation term),
    with rho <= the sum of the two boxes' shares; 0 without the continuous check."""
    if not continuous:
        return np.zeros(others.shape[:2] + (others.shape[2] - 1,))
    step = np.hypot(np.diff(others[..., 0], axis=-1), np.diff(others[..., 1], axis=-1))
    turn = np.minimum(np.abs(np.diff(others[..., 2], axis=-1)) / 4, np.pi / 2)  # sin(z) <= z for z >= 0
    radius = 0.5 * np.hypot(others[..., 0, 3], others[..., 0, 4])  # (K, N)
    return (0.5 * step + 2 * radius[..., None] * turn) * (1 + 1e-9)


def conflicts(shield, road, state: TrafficState, rows: np.ndarray, cols: np.ndarray, valid: np.ndarray,
              states: np.ndarray, crashed: np.ndarray) -> np.ndarray:
    """``FCLShield._conflicts`` of roll-outs ``states (K, V, T + 1, 4)`` (crash flags ``(K, V, T + 1)``) of
    scenes ``rows (K,)`` whose CAV slots are vehicles ``cols (K, C)`` (``valid (K, C)``): ``(K, C)`` (module
    docstring)."""
    k, _, t1, _ = states.shape
    c = cols.shape[1]
    thr = shield.threshold
    others, present = _boxes(road, state, rows, states)  # (K, N, T + 1, 5), N = V + O
    ks = np.arange(k)[:, None]
    cav_crashed = crashed[ks, cols] & valid[:, :, None]  # (K, C, T + 1)
    out = cav_crashed.any(axis=2)
    x, y = others[..., 0], others[..., 1]  # (K, N, T + 1)
    share = _motion(others, shield.continuous)  # (K, N, T)
    radius = 0.5 * np.hypot(others[..., 0, 3], others[..., 0, 4])  # (K, N)
    # whole-horizon test first: the pairs whose centre ranges are far apart over the horizon
    lo_x, hi_x, lo_y, hi_y = x.min(-1), x.max(-1), y.min(-1), y.max(-1)  # (K, N)
    rho_max = share.max(axis=-1)  # (K, N)
    reach = (radius[ks, cols][:, :, None] + radius[:, None, :] + rho_max[ks, cols][:, :, None]
             + rho_max[:, None, :] + thr + PRUNE_MARGIN)  # (K, C, N)
    gx = np.maximum(np.maximum(lo_x[:, None, :] - hi_x[ks, cols][..., None], lo_x[ks, cols][..., None]
                               - hi_x[:, None, :]), 0.0)
    gy = np.maximum(np.maximum(lo_y[:, None, :] - hi_y[ks, cols][..., None], lo_y[ks, cols][..., None]
                               - hi_y[:, None, :]), 0.0)
    pairs = (gx * gx + gy * gy <= 2 * reach * reach) & present[:, None, :] & valid[:, :, None]
    pairs[ks, np.arange(c)[None, :], cols] = False  # not against itself
    pk, pc, pj = np.nonzero(pairs)
    if not pk.size:
        return out
    # then interval by interval: the ranges of the two centres over [k, k + 1]
    mj = cols[pk, pc]
    xa, ya, xb, yb = x[pk, mj], y[pk, mj], x[pk, pj], y[pk, pj]  # (P, T + 1)

    def span(z):
        return np.minimum(z[:, :-1], z[:, 1:]), np.maximum(z[:, :-1], z[:, 1:])

    (xa0, xa1), (ya0, ya1), (xb0, xb1), (yb0, yb1) = span(xa), span(ya), span(xb), span(yb)
    gx = np.maximum(np.maximum(xb0 - xa1, xa0 - xb1), 0.0)
    gy = np.maximum(np.maximum(yb0 - ya1, ya0 - yb1), 0.0)
    reach = (radius[pk, mj] + radius[pk, pj] + thr + PRUNE_MARGIN)[:, None] + share[pk, mj] + share[pk, pj]
    near_int = gx * gx + gy * gy <= 2 * reach * reach  # (P, T)
    near_smp = np.zeros((len(pk), t1), dtype=bool)  # a sample of no near interval is far at that sample
    near_smp[:, :-1] |= near_int
    near_smp[:, 1:] |= near_int
    # the samples: SAT separation (overlap), FCL for the band, up to each CAV's first certain conflict
    sp, st = np.nonzero(near_smp)
    a = others[pk[sp], mj[sp], st]  # (Ps, 5)
    b = others[pk[sp], pj[sp], st]
    sep, _ = gfcl.distance_bounds(a, b)
    owner = pk[sp] * c + pc[sp]  # the CAV slot of each near sample, flat (K * C)
    overlap = sep < -TOUCH_TOL
    known = cav_crashed.reshape(k * c, t1).copy()
    known[owner[overlap], st[overlap]] = True
    first_known = np.where(known.any(axis=1), known.argmax(axis=1), t1)  # (K * C,)
    bad_sample = known.any(axis=1)
    band = np.flatnonzero(~overlap & (sep <= thr) & (st <= first_known[owner]))
    if band.size:
        d = gfcl.distances(a[band], b[band])
        hit = band[d <= thr]
        bad_sample[owner[hit]] = True
    out = bad_sample.reshape(k, c) & valid
    if not shield.continuous:
        return out
    # the intervals of the CAVs with no conflicting sample: all in one call
    ip, it = np.nonzero(near_int & ~bad_sample[pk * c + pc][:, None])
    if ip.size:
        kk, aa, bb = pk[ip], mj[ip], pj[ip]
        proved, _ = gfcl.interval_clearance(others[kk, aa, it], others[kk, aa, it + 1], others[kk, bb, it],
                                            others[kk, bb, it + 1], thr)
        bad = ~proved
        out.reshape(-1)[(kk * c + pc[ip])[bad]] = True
    return out & valid


def margins(road, state: TrafficState, rows: np.ndarray, ego: np.ndarray, states: np.ndarray) -> np.ndarray:
    """``FCLShield._margins`` of Q candidate roll-outs ``states (Q, V, T + 1, 4)`` of scenes ``rows (Q,)``: the
    smallest exact FCL distance of vehicle ``ego[q]`` to every other present box over the horizon ``(Q,)``
    (:func:`~shieldpis.geometry.fcl.min_distance`'s search, all queries in lockstep; module docstring)."""
    q = len(rows)
    if q == 0:
        return np.empty(0)
    others, present = _boxes(road, state, rows, states)  # (Q, N, T + 1, 5)
    qs = np.arange(q)
    mine = others[qs, ego][:, None]  # (Q, 1, T + 1, 5): as FCLShield.check's cav_boxes[:, :, None]
    _, lower = gfcl.distance_bounds(mine, others)  # (Q, N, T + 1)
    mask = present.copy()
    mask[qs, ego] = False
    mask = np.broadcast_to(mask[:, :, None], lower.shape)
    fq, fj, ft = np.nonzero(mask)  # row-major: the order of a[mask] in the per-scene search
    values = lower[fq, fj, ft]
    by = np.lexsort((values, fq))  # per query, increasing bound, ties in row-major order (a stable argsort)
    fq, fj, ft, values = fq[by], fj[by], ft[by], values[by]
    bounds = np.searchsorted(fq, np.arange(q + 1))
    best = np.full(q, np.inf)
    ptr, end = bounds[:-1].copy(), bounds[1:]
    live = np.flatnonzero(ptr < end)
    while live.size:
        n = ptr[live]
        go = ~(values[n] >= best[live] - TOUCH_TOL)
        live, n = live[go], n[go]
        if not live.size:
            break
        d = gfcl.distances(mine[live, 0, ft[n]], others[live, fj[n], ft[n]])
        best[live] = np.where(d < best[live], d, best[live])
        ptr[live] += 1
        live = live[ptr[live] < end[live]]
    return best


__all__ = ["FCLBatch", "batchable", "conflicts", "correct_state", "margins"]
