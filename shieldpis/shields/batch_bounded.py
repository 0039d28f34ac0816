"""The SEM under the ``bounded`` prediction model over a batch of scenes: what
``SEMShield(prediction_model="bounded").correct`` decides for each of E scenes, in array operations over all of
them (the fast env's path, :func:`shieldpis.shields.batch.correct_state`).

Per decision, for all E scenes at once:

- the **occupancy** of every HV of every scene is one call of :func:`shieldpis.occupancy.occupancy_boxes`
  (an HV's occupancy depends on its own state, the road and the bounds only, so the boxes are those each
  scene's own call gives, bit for bit);
- a **roll-out** is the CAVs alone (the HVs absent, as :func:`shieldpis.predict.bounded_rollouts` runs
  them), one batched simulation for every scene and candidate of a rank;
- its **conflicts**: for each CAV, the SAT separation from the other CAVs and the obstacles (only the pairs
  a proved distance bound cannot put beyond the safety distance, :func:`shieldpis.shields.batch.
  _near_separations`) and, against every occupancy box of its scene, the interval clearance of
  :func:`shieldpis.occupancy.clearances` (the same expression on the same values); a CAV is in conflict when
  one of them is within the safety distance, or it crashes. A sample's clearance is the minimum over the
  boxes of the intervals on either side, so "some sample within the distance" is "some box within it": the
  per-box values decide exactly as the per-sample minima do;
- the **procedure** is the SEM's (:meth:`~shieldpis.shields.sem.SEMShield._correct`): the CAVs in priority
  order (the priorities and their tie noise as :func:`shieldpis.shields.batch._priorities` draws them, scene
  by scene), each round taking every scene's next CAV in conflict, candidates in the SEM's order, the
  paper's margins on the roll-outs with the HVs at their nominal member
  (:func:`shieldpis.occupancy.nominal_states_of`), the fallbacks (``exact``: the candidates rolled out
  again under ``idm-mobil`` with the scene's own HVs, the first of largest margin that the exact model finds
  conflict-free for the CAV and the conflict-free CAVs decided before it; else ``brake``; or ``max-margin``)
  and the repair passes.

The decisions, certificates, priority orders, fallbacks, repairs and roll-out counts equal the per-scene
shield's (``proofs_tests/test_fast_merge.py``, ``proofs_tests/test_bounded.py``). The next env state is not
kept: the roll-outs leave the HVs out, so their first decision is not the env's step.
"""

from __future__ import annotations

import numpy as np

from shieldpis.geometry.sat import TOUCH_TOL
from shieldpis.intent import action_schedule
from shieldpis.models import Simulator, TrafficState, control
from shieldpis.models.neighbours import Objects
from shieldpis.models.state import obstacle_lanes
from shieldpis.occupancy import _box_terms, _separation_of, envelopes_of, nominal_states_of, occupancy_boxes
from shieldpis.road import Road
from shieldpis.scene import ACTIONS
from shieldpis.shields import batch as _batch
from shieldpis.shields.batch import BatchDecision

EXACT_LABEL = "exact (certified under idm-mobil only)"  # the SEM's label of the exact fallback
CHUNKS = 4  # pieces of the horizon the pruning of far (CAV, box) pairs compares extents over


def batchable_bounded(shield) -> bool:
    """Whether :func:`bounded_sem_state` decides for this shield: the SEM itself under ``bounded``, without a
    per-decision ``time_budget_ms`` (a budget is kept scene by scene, by ``correct``)."""
    from shieldpis.shields.sem import SEMShield

    return (type(shield) is SEMShield and shield.prediction_model == "bounded" and shield.hv_bounds is not None
            and getattr(shield, "time_budget_ms", None) is None)


class _Occupancy:
    """Every HV's occupancy boxes of every scene: the boxes of scene e are ``start[e]`` to ``start[e + 1]``
    (SAT terms ``terms``, intervals ``interval``)."""

    def __init__(self, road: Road, state: TrafficState, hv_mask: np.ndarray, bounds, n_samples: int,
                 dt: float) -> None:
        he, hj = np.nonzero(hv_mask)  # scene by scene, HVs in column order (scene_of's order)
        self.he, self.hj = he, hj
        e = hv_mask.shape[0]
        if len(he) and n_samples >= 2:
            pick = (he, hj)
            env = envelopes_of(road, bounds, n_samples, dt, np.arange(len(he)), state.x[pick], state.y[pick],
                               state.heading[pick], state.speed[pick], state.lane[pick], state.target_lane[pick],
                               state.length[pick], state.width[pick], state.crashed[pick], state.impact_x[pick],
                               state.impact_y[pick])
            boxes, owner, interval = occupancy_boxes(road, bounds, env)
        else:
            boxes, owner, interval = np.zeros((0, 5)), np.zeros(0, np.int64), np.zeros(0, np.int64)
        self.terms = _box_terms(boxes)
        self.interval = np.asarray(interval, dtype=np.int64)
        self.radius = np.hypot(boxes[:, 3], boxes[:, 4]) / 2  # (N,) each box's half-diagonal
        # units: an HV's boxes of one chunk of the horizon (flat, scene by scene, HV by HV, chunk by chunk),
        # unit u's boxes unit_start[u] .. + unit_count[u], and the extent of their centres, grown by sqrt(2) R
        h, t = len(he), max(n_samples - 1, 1)
        self.chunks = chunks = min(CHUNKS, t)
        self.chunk_of = np.arange(t) * chunks // t  # (T,) each interval's chunk, every chunk non-empty
        units = h * chunks
        key = owner * chunks + self.chunk_of[interval] if len(owner) else np.zeros(0, np.int64)
        edges = np.searchsorted(key, np.arange(units + 1))
        self.unit_start, self.unit_count = edges[:-1], np.diff(edges)
        self.unit_lo_x = self.unit_hi_x = self.unit_lo_y = self.unit_hi_y = np.zeros(units)
        if units and len(boxes):
            has = self.unit_count > 0
            starts = self.unit_start[has]
            reach = np.sqrt(2.0) * self.radius  # a box's centre reach along x or y (see _occupancy_flags)
            for name, fn, sign, col in (("unit_lo_x", np.minimum, -1, 0), ("unit_hi_x", np.maximum, 1, 0),
                                        ("unit_lo_y", np.minimum, -1, 1), ("unit_hi_y", np.maximum, 1, 1)):
                values = np.full(units, np.inf if fn is np.minimum else -np.inf)
                values[has] = fn.reduceat(boxes[:, col] + sign * reach, starts)
                setattr(self, name, values)
        # per scene: its units unit0[e] .. + n_units[e]
        self.unit0 = np.searchsorted(he, np.arange(e + 1))[:-1] * chunks
        self.n_units = np.diff(np.searchsorted(he, np.arange(e + 1))) * chunks


def _midpoints(states: np.ndarray, length: np.ndarray, width: np.ndarray):
    """What :func:`shieldpis.occupancy.interval_boxes` gives of CAV trajectories ``states (K, c, T + 1, 4)``
    (the same expressions): the midpoint boxes' x, y and heading and the radius rho, ``(K, c, T)`` each."""
    x, y, h = states[..., 0], states[..., 1], states[..., 2]
    dx, dy = np.diff(x, axis=-1), np.diff(y, axis=-1)
    dh = np.diff(h, axis=-1)
    half_diag = (np.hypot(length, width) / 2)[..., None]
    rho = np.hypot(dx, dy) / 2 + 2 * half_diag * np.sin(np.minimum(np.abs(dh) / 4, np.pi / 2))
    return x[..., :-1] + dx / 2, y[..., :-1] + dy / 2, h[..., :-1] + dh / 2, rho


class _Bounded:
    """The running decision of every scene (actions, conflicts, the current final roll-out) and the pieces
    every roll-out is judged with."""

    def __init__(self, shield, road: Road, state: TrafficState, n_cavs: np.ndarray, codes: np.ndarray,
                 sim: Simulator) -> None:
        self.shield, self.road, self.state, self.sim = shield, road, state, sim
        e, c = codes.shape
        self.e, self.c = e, c
        v = state.shape[1]
        self.valid = np.arange(c)[None, :] < np.asarray(n_cavs)[:, None]
        self.cav_cols = np.broadcast_to(np.arange(c), (e, c))
        self.frames, self.horizon = shield.frames_per_decision, shield.horizon
        self.t1 = self.horizon * self.frames + 1
        d = shield.safety_distance
        self.threshold = d + TOUCH_TOL
        hv_mask = state.active & (np.arange(v)[None, :] >= np.asarray(n_cavs)[:, None])
        self.occ = _Occupancy(road, state, hv_mask, shield.hv_bounds, self.t1, shield.dt)
        # the CAVs alone (1 .. c columns), as bounded_rollouts simulates them
        cav_fields = {name: np.asarray(getattr(state, name))[:, :c] for name in state.__dataclass_fields__}
        cav_fields["active"] = self.valid.copy()
        cav_fields["timer"] = np.zeros((e, c))
        cav_fields["delta"] = np.full((e, c), 4.0)
        self.cav_state = TrafficState(**cav_fields)
        self._template = None
        self.current = np.where(self.valid, codes, control.IDLE).astype(np.int64)
        self.grid = np.asarray(sim.grid)
        self._available = None
        self.objects = None
        self.tables = sim.exact_tables if sim.road is road else None

    @property
    def available(self) -> np.ndarray:
        if self._available is None:
            self._available = _batch._available(self.road, self.state, self.cav_cols, self.grid, self.tables)
        return self._available

    def schedule(self, rows: np.ndarray, sets: np.ndarray, width: int) -> np.ndarray:
        """``(K, H, width)`` decisions of CAV action sets ``sets (K, c)`` of scenes ``rows`` (-1 beyond each
        scene's CAVs)."""
        out = np.full((len(sets), self.horizon, width), -1, dtype=np.int64)
        plan = np.swapaxes(action_schedule(sets, self.horizon, self.shield.intent_model), 1, 2)  # (K, H, c)
        out[:, :, : self.c] = np.where(self.valid[rows][:, None, :], plan, -1)
        return out

    def rollouts(self, rows: np.ndarray, sets: np.ndarray):
        """Bounded roll-outs of scenes ``rows (K,)`` with CAV actions ``sets (K, c)``: CAV states ``(K, c,
        T + 1, 4)``, crashed and target lanes ``(K, c, T + 1)``, and per CAV slot ``(K, c)``: in conflict (the
        SEM's test) and failing the certificate's rule."""
        _, (states, crashed, _, targets, _) = self.sim.run(
            self.cav_state, self.t1 - 1, self.frames, self.schedule(rows, sets, self.c), record=_batch._RECORD,
            rows=rows)
        valid = self.valid[rows]
        near = _batch._near_separations(self.road, self.cav_state, rows, self.cav_cols, self.valid, states,
                                        self.threshold)
        within, short = _batch._near_flags(self.shield, (len(rows), self.c), near)
        hv_within, hv_short = self._occupancy_flags(rows, states)
        cav_crashed = crashed.any(axis=-1)
        conflict = (within | hv_within | cav_crashed) & valid
        uncertified = (short | hv_short | cav_crashed) & valid
        return states, crashed, targets, conflict, uncertified

    def _occupancy_flags(self, rows: np.ndarray, states: np.ndarray):
        """Per roll-out and CAV slot ``(K, c)``: some occupancy box of its scene within the safety distance
        over some interval, as the SEM's conflict test and as the certificate's rule read the clearance.

        Only the (roll-out, CAV, box) triples that may be within it are computed: the SAT separation of two
        boxes is at least ``|c_b - c_a| / sqrt(2) - R_a - R_b`` (:func:`shieldpis.shields.batch.
        _near_separations`), so a box whose centre is farther than ``sqrt(2) (R_a + R_b + rho + d +
        PRUNE_MARGIN)`` from the CAV's midpoint box has a clearance beyond the distance; first per HV and chunk
        of the horizon (the extent of its boxes there against that of the CAV's intervals there), then per
        box."""
        k, c = len(rows), self.c
        within = np.zeros((k, c), dtype=bool)
        short = np.zeros((k, c), dtype=bool)
        occ = self.occ
        n_units = occ.n_units[rows]
        if not n_units.sum():
            return within, short
        valid = self.valid[rows]
        length, width = self.state.length[rows, :c], self.state.width[rows, :c]
        mx, my, mh, rho = _midpoints(states, length, width)  # (K, c, T) each: interval_boxes' values
        slack = self.threshold + _batch.PRUNE_MARGIN
        reach = (np.hypot(length, width) / 2)[..., None] + rho + slack  # (K, c, T) R_a + rho + d + margin
        # a near pair has |dx|, |dy| <= sqrt(2) (reach + R_b): per chunk of the horizon, the CAV's intervals
        # grown by sqrt(2) reach (K, c, CHUNKS) against each unit's boxes grown by sqrt(2) R_b (unit_lo_x ..)
        starts = np.searchsorted(occ.chunk_of, np.arange(occ.chunks))
        grow = np.sqrt(2.0) * np.maximum.reduceat(reach, starts, axis=-1)
        lo_x, hi_x = np.minimum.reduceat(mx, starts, axis=-1) - grow, np.maximum.reduceat(mx, starts, axis=-1) + grow
        lo_y, hi_y = np.minimum.reduceat(my, starts, axis=-1) - grow, np.maximum.reduceat(my, starts, axis=-1) + grow
        # (roll-out, unit) pairs of each roll-out's scene, then the CAVs whose extent meets the unit's
        qk = np.repeat(np.arange(k), n_units)
        qu = np.repeat(occ.unit0[rows] - np.cumsum(n_units) + n_units, n_units) + np.arange(n_units.sum())
        ch = qu % occ.chunks
        gx = np.maximum(occ.unit_lo_x[qu][:, None] - hi_x[qk, :, ch], lo_x[qk, :, ch] - occ.unit_hi_x[qu][:, None])
        gy = np.maximum(occ.unit_lo_y[qu][:, None] - hi_y[qk, :, ch], lo_y[qk, :, ch] - occ.unit_hi_y[qu][:, None])
        meet = (gx <= 0) & (gy <= 0) & valid[qk]  # (Q, c)
        q, cc = np.nonzero(meet)
        if not q.size:
            return within, short
        kq, uq = qk[q], qu[q]
        counts = occ.unit_count[uq]
        kk = np.repeat(kq, counts)
        cc = np.repeat(cc, counts)
        nn = np.repeat(occ.unit_start[uq] - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        iv = occ.interval[nn]
        dx, dy = occ.terms[0][nn] - mx[kk, cc, iv], occ.terms[1][nn] - my[kk, cc, iv]
        bound = reach[kk, cc, iv] + occ.radius[nn]
        near = dx * dx + dy * dy <= 2 * bound * bound
        kk, cc, nn, iv = kk[near], cc[near], nn[near], iv[near]
        if not kk.size:
            return within, short
        heading = mh[kk, cc, iv]
        a = (mx[kk, cc, iv], my[kk, cc, iv], np.cos(heading), np.sin(heading), length[kk, cc] / 2,
             width[kk, cc] / 2)  # _box_terms of the midpoint boxes
        b = tuple(t[nn] for t in occ.terms)
        gap = _separation_of(a, b) - rho[kk, cc, iv]  # clearances() per box
        d = self.shield.safety_distance
        within[kk[gap <= d + TOUCH_TOL], cc[gap <= d + TOUCH_TOL]] = True
        bad = (gap - d) <= TOUCH_TOL
        short[kk[bad], cc[bad]] = True
        return within, short

    @property
    def template(self) -> np.ndarray:
        """``(E, V, T + 1, 4)`` the roll-outs' HV rows for the margins: the nominal member of each HV's
        occupancy (computed when first needed)."""
        if self._template is None:
            state, he, hj = self.state, self.occ.he, self.occ.hj
            self._template = np.zeros((self.e, state.shape[1], self.t1, 4))
            if len(he):
                self._template[he, hj] = nominal_states_of(self.road, state.x[he, hj], state.y[he, hj],
                                                           state.heading[he, hj], state.speed[he, hj],
                                                           state.lane[he, hj], state.crashed[he, hj], self.t1,
                                                           self.shield.dt)
        return self._template

    def full_states(self, rows: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Roll-outs ``(K, V, T + 1, 4)``: the CAV slots' states, the HVs at their nominal member."""
        out = self.template[rows].copy()
        valid = self.valid[rows]
        out[:, : self.c] = np.where(valid[..., None, None], states, out[:, : self.c])
        return out

    def margins(self, rows, ego, cands, states, targets) -> np.ndarray:
        """The paper's margins of candidate roll-outs (:func:`shieldpis.shields.batch._margins`)."""
        if self.objects is None and self.tables is None:
            self.objects = Objects.gather(self.road, self.state, obstacle_lanes(self.road))
        full = self.full_states(rows, states)
        return _batch._margins(self.road, self.objects, self.state, rows, ego, cands, full, targets, self.tables)

    def exact_picks(self, scenes, slots, keep, pairs_row, pairs_cand, owner, bounds) -> np.ndarray:
        """The ``exact`` fallback for the queries ``j`` (scene ``scenes[j]``, CAV slot ``slots[j]``, its
        candidates the pairs ``bounds[j]`` to ``bounds[j + 1]``): per query the pair index of the first
        candidate of largest margin that ``idm-mobil`` (the scene's own HVs by their IDM / MOBIL) finds
        conflict-free for the CAV and for the CAVs ``keep (E, c)``, or -1."""
        n = len(pairs_row)
        pair_slot = slots[owner]
        sets = self.current[pairs_row].copy()
        sets[np.arange(n), pair_slot] = pairs_cand
        v = self.state.shape[1]
        _, (states, crashed, _, targets, _) = self.sim.run(self.state, self.t1 - 1, self.frames,
                                                           self.schedule(pairs_row, sets, v), record=_batch._RECORD,
                                                           rows=pairs_row)
        sep = _batch._separation(self.road, self.state, pairs_row, self.cav_cols, self.valid, states, self.threshold)
        bad = _batch._conflicts(self.shield, sep, crashed, self.cav_cols, pairs_row, self.valid)  # (n, c)
        ok = ~bad[np.arange(n), pair_slot] & ~(bad & keep[pairs_row]).any(axis=1)
        ego = self.cav_cols[pairs_row, pair_slot]
        if self.objects is None and self.tables is None:
            self.objects = Objects.gather(self.road, self.state, obstacle_lanes(self.road))
        margins = _batch._margins(self.road, self.objects, self.state, pairs_row, ego, pairs_cand, states, targets,
                                  self.tables)
        return _batch._first_best(ok, margins, owner, len(scenes))


def bounded_sem_state(shield, road: Road, state: TrafficState, n_cavs: np.ndarray, codes: np.ndarray,
                      sim: Simulator) -> BatchDecision:
    """The bounded SEM's decision for a batch state whose CAVs are the first ``n_cavs[e]`` vehicles of scene
    e, proposing ``codes (E, C)`` (module docstring). ``sim``: a simulator of this road with the shield's dt."""
    b = _Bounded(shield, road, state, n_cavs, codes, sim)
    e, c = b.e, b.c
    valid = b.valid
    proposed = b.current.copy()
    rows_all = np.arange(e)
    states, crashed, targets, conflict, uncertified = b.rollouts(rows_all, b.current)
    rollouts = np.ones(e, dtype=np.int64)
    counts = valid.sum(axis=1)
    order = np.zeros((e, c), dtype=np.int64)
    if (counts > 0).any():
        prio = _batch._priorities(shield, road, state, b.cav_cols, valid, sim)
        order = np.argsort(np.where(valid, -prio, np.inf), axis=1, kind="stable")
    fallbacks: dict[int, dict[int, str]] = {}
    repaired: dict[int, list[int]] = {}
    decided = np.zeros((e, c), dtype=bool)

    def adopt(rows_k, picks, rb):
        states[rows_k], crashed[rows_k], targets[rows_k] = rb[0][picks], rb[1][picks], rb[2][picks]
        conflict[rows_k], uncertified[rows_k] = rb[3][picks], rb[4][picks]

    # each round takes, in every scene, its next CAV in priority order that is in conflict on the scene's current
    # roll-out (the CAVs it passes are conflict-free there, as the SEM finds them when it reaches them: nothing
    # changes the roll-out in between), so there are as many rounds as the most corrections any scene needs
    rank = np.zeros(e, dtype=np.int64)  # each scene's next undecided rank
    ranks = np.arange(c)[None, :]
    while True:
        by_rank = conflict[rows_all[:, None], order] & (ranks < counts[:, None]) & (ranks >= rank[:, None])
        has = by_rank.any(axis=1)
        nxt = np.where(has, by_rank.argmax(axis=1), counts)  # (E,) the next rank in conflict, or the end
        passed = (ranks < nxt[:, None]) & (ranks >= rank[:, None])
        decided[rows_all[:, None].repeat(c, 1)[passed], order[passed]] = True
        rank = nxt
        if not has.any():
            break
        scenes = np.flatnonzero(has)
        slots = order[scenes, nxt[scenes]]
        at_rank, slot = scenes, slots
        pairs_row, pairs_cand, owner, bounds = _batch._candidate_pairs(b.available, b.current, scenes, slots, False)
        n = len(pairs_row)
        pair_slot = slots[owner]
        sets = b.current[pairs_row].copy()
        sets[np.arange(n), pair_slot] = pairs_cand
        # a candidate that is its CAV's current action is its scene's current roll-out (the same deterministic
        # run): read from there, not simulated again
        same = pairs_cand == b.current[pairs_row, pair_slot]
        run = np.flatnonzero(~same)
        rb = tuple(np.empty((n,) + field.shape[1:], dtype=field.dtype)
                   for field in (states, crashed, targets, conflict, uncertified))
        for field, current_field in zip(rb, (states, crashed, targets, conflict, uncertified)):
            field[same] = current_field[pairs_row[same]]
        if len(run):
            for field, values in zip(rb, b.rollouts(pairs_row[run], sets[run])):
                field[run] = values
        ego = b.cav_cols[pairs_row, pair_slot]
        margins = b.margins(pairs_row, ego, pairs_cand, rb[0], rb[2])
        keep = decided & ~conflict
        acceptable = ~rb[3][np.arange(n), pair_slot] & ~(rb[3] & keep[pairs_row]).any(axis=1)
        picks = _batch._first_best(acceptable, margins, owner, len(scenes))
        stuck = np.flatnonzero(picks < 0)
        if len(stuck):  # no acceptable candidate: the fallback
            exact = np.full(len(scenes), -1, dtype=np.int64)
            if shield.fallback == "exact":
                mine = np.isin(owner, stuck)
                sub_owner = np.searchsorted(stuck, owner[mine])
                sub_bounds = np.searchsorted(sub_owner, np.arange(len(stuck) + 1))
                found = b.exact_picks(scenes[stuck], slots[stuck], keep, pairs_row[mine], pairs_cand[mine],
                                      sub_owner, sub_bounds)
                pair_index = np.flatnonzero(mine)
                exact[stuck] = np.where(found >= 0, pair_index[np.maximum(found, 0)], -1)
            for j in stuck.tolist():
                k, i = int(scenes[j]), int(slots[j])
                mine_j = np.arange(bounds[j], bounds[j + 1])
                if exact[j] >= 0:
                    pick, label = int(exact[j]), EXACT_LABEL
                elif shield.fallback == "max-margin":
                    pick, label = int(mine_j[np.argmax(margins[mine_j])]), "max-margin"
                else:
                    sp = _batch._set_points(state, k, int(b.cav_cols[k, i]), pairs_cand[mine_j], b.grid)
                    pick, label = int(mine_j[np.argmin(sp)]), "brake"
                fallbacks.setdefault(k, {})[i] = f"{label}: {ACTIONS[pairs_cand[pick]]}"
                picks[j] = pick
        b.current[scenes, slots] = pairs_cand[picks]
        rollouts[scenes] += np.diff(bounds)
        adopt(scenes, picks, rb)
        decided[at_rank, slot] = True
        rank[scenes] += 1

    _batch._repair_passes(b, order, counts, conflict, valid, rollouts, fallbacks, repaired, adopt, conflict_field=3)

    return BatchDecision(b.current, proposed, ~uncertified & valid, valid, None, None, crashed, None, None,
                         _batch._Orders(order, counts), _batch._Sparse(counts, fallbacks, dict),
                         _batch._Sparse(counts, repaired, list), None, rollouts)


__all__ = ["batchable_bounded", "bounded_sem_state"]
