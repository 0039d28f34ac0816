"""Which boxes can come near each CAV over a horizon: the SAT separations a shield needs, without the rest.

A conflict is a pair of boxes whose SAT separation (:func:`shieldpis.geometry.sat.separation`) is at most a
threshold at some sample. Computing it for every CAV against every box costs ``C x (V + O) x (T + 1)``, which
grows with the square of the traffic; almost every pair of a long road is kilometres apart over the whole
horizon. This module keeps only the pairs that can matter, and proves that the others cannot.

**The bound.** For a box of centre c and half sizes l, w, the projection on any unit axis n has half extent
r(n) = l |u.n| + w |v.n| <= sqrt(l^2 + w^2) = R (Cauchy-Schwarz; R is half the diagonal). The SAT gap along
an axis n of two boxes is |d.n| - r_a(n) - r_b(n) >= |d.n| - R_a - R_b (d the centre difference); the
candidate axes include two orthogonal unit vectors u_a, v_a, and max(|d.u_a|, |d.v_a|) >= |d| / sqrt(2). So

    separation(A, B) >= |d| / sqrt(2) - R_a - R_b >= g / sqrt(2) - R_a - R_b,

where g = max(g_x, g_y) is the gap between the boxes' centre ranges over a block of samples (g_x = the larger
of x_min,b - x_max,a and x_min,a - x_max,b; likewise y): |d| >= |d_x| >= g_x at every sample of the block. The
horizon is cut into blocks of :data:`BLOCK` samples; a pair is kept for a reach t when, in some block,

    g <= sqrt(2) (R_a + R_b + t) + NEAR_PAD,

so a pair left out has, in exact arithmetic, separation > t + NEAR_PAD / sqrt(2) >= t + 0.7 m at every sample;
the corners' rounding (order 1e-13 m at road coordinates, :data:`~shieldpis.geometry.sat.TOUCH_TOL`) cannot
close 0.7 m, so the computed separation of a left-out pair is above t too. The separations of the kept pairs
are computed by :func:`~shieldpis.geometry.sat.separation` itself, on the same boxes, element by element
(the same operations in the same order, so the same bits as in the full ``(C, V + O, T + 1)`` array).

:func:`near_separation` keeps the pairs within reach of the safety distance: every pair that can conflict.
:func:`near_certificates` reproduces :func:`shieldpis.shields.base.certify_trajectories` exactly (the same
``Certificate`` objects, bit for bit): besides the conflicts, a certificate names the smallest margin over
all other boxes and, at the first conflict, the nearest box; for each CAV the reach is widened to the
smallest separation found among its kept pairs, so every box that could be nearer (or equally near: ties go
to the first box in scene order, as ``np.argmin``) is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shieldpis.geometry.sat import TOUCH_TOL, boxes_from_states, separation

SQRT2 = float(np.sqrt(2.0))
NEAR_PAD = 1.0  # [m] kept beyond the exact bound: far above any rounding of box corners (1e-13 m)
BLOCK = 5  # [samples] per block of centre ranges (a block spans about 1/3 s: a few metres of travel)
# [pairs] C x (V + O) below which the full array is cheaper than the sweep (numpy's per-call overhead: the
# paper road's 6 x 13 pairs take 1.1 ms a decision in full, 2.6 ms by the sweep); the results are the same
NEAR_MIN_PAIRS = 1024


def worth_it(scene) -> bool:
    """Whether the sweep is cheaper than the full array for this scene (:data:`NEAR_MIN_PAIRS`)."""
    return scene.n_cavs * (scene.n_vehicles + len(scene.road.obstacle_boxes)) > NEAR_MIN_PAIRS


@dataclass(frozen=True)
class NearSeparation:
    """SAT separations of the pairs (CAV slot ``cav[p]``, box ``other[p]``) that can come within ``reach``
    ``(P, T + 1)``, pairs sorted by CAV slot then box; ``boxes (V + O, T + 1, 5)`` every vehicle's box then
    every obstacle's; ``cav_rows (C,)`` the CAVs' rows in it; ``lo, hi (V + O, B, 2)`` each box centre's x, y
    range over each block of samples, ``radius (V + O,)`` half its diagonal."""

    cav: np.ndarray
    other: np.ndarray
    sep: np.ndarray
    boxes: np.ndarray
    cav_rows: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    radius: np.ndarray

    def conflicts(self, threshold: float) -> np.ndarray:
        """``(C,)``: some kept pair of the CAV has separation <= ``threshold`` at some sample (the reach must
        be at least ``threshold``: then no left-out pair can)."""
        out = np.zeros(len(self.cav_rows), dtype=bool)
        out[self.cav[(self.sep <= threshold).any(axis=1)]] = True
        return out


def all_boxes(scene, states: np.ndarray) -> np.ndarray:
    """Boxes ``(V + O, T + 1, 5)`` of trajectory states ``(V, T + 1, 4)`` then the road's obstacles, exactly as
    :func:`shieldpis.shields.base.pairwise_separation` builds its ``others``."""
    boxes = boxes_from_states(states, scene.length[:, None], scene.width[:, None])
    t = states.shape[1]
    obst = scene.road.obstacle_boxes
    return np.concatenate([boxes, np.broadcast_to(obst[:, None, :], (len(obst), t, 5))], axis=0)


def near_pairs(lo: np.ndarray, hi: np.ndarray, radius: np.ndarray, cav_rows: np.ndarray, reach) -> tuple:
    """The pairs (CAV slot, box) kept for ``reach`` (a number or one per CAV, in m; module docstring), sorted
    by slot then box, the CAV's own box left out; ``lo, hi (N, B, 2)`` the centre ranges per block. A sweep
    over the boxes sorted by their smallest x (whole-horizon ranges), then the test per block: cost
    O((N + P) log N)."""
    c = len(cav_rows)
    reach = np.broadcast_to(np.asarray(reach, dtype=float), (c,))
    if c == 0 or len(lo) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    x_lo, x_hi = lo[:, :, 0].min(axis=1), hi[:, :, 0].max(axis=1)  # (N,) over the horizon
    order = np.argsort(x_lo, kind="stable")
    xs = x_lo[order]
    span = float((x_hi - x_lo).max())
    pad = SQRT2 * (radius[cav_rows] + radius.max() + reach) + NEAR_PAD  # (C,) the widest any pair needs
    start = np.searchsorted(xs, x_lo[cav_rows] - pad - span, side="left")
    stop = np.searchsorted(xs, x_hi[cav_rows] + pad, side="right")
    counts = stop - start
    slot = np.repeat(np.arange(c), counts)
    offset = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    other = order[np.repeat(start, counts) + offset]
    ego = cav_rows[slot]
    gap = np.maximum(lo[other] - hi[ego], lo[ego] - hi[other]).max(axis=2)  # (P, B) max of the x and y gaps
    bound = SQRT2 * (radius[ego] + radius[other] + reach[slot]) + NEAR_PAD  # (P,)
    keep = (other != ego) & ~(gap > bound[:, None]).all(axis=1)
    slot, other = slot[keep], other[keep]
    by = np.lexsort((other, slot))
    return slot[by], other[by]


def near_separation(scene, states: np.ndarray, reach: float) -> NearSeparation:
    """The separations of one roll-out ``states (V, T + 1, 4)`` that can be at most ``reach`` (m)."""
    boxes = all_boxes(scene, states)
    cav = np.asarray(scene.cav_indices, dtype=np.int64)
    t = boxes.shape[1]
    nb = -(-t // BLOCK)
    centres = np.concatenate([boxes[..., :2], np.repeat(boxes[:, -1:, :2], nb * BLOCK - t, axis=1)], axis=1)
    centres = centres.reshape(len(boxes), nb, BLOCK, 2)  # the last block padded with the last sample
    lo, hi = centres.min(axis=2), centres.max(axis=2)  # (V + O, B, 2)
    radius = 0.5 * np.hypot(boxes[:, 0, 3], boxes[:, 0, 4])
    slot, other = near_pairs(lo, hi, radius, cav, reach)
    sep = separation(boxes[cav[slot]], boxes[other])  # (P, T + 1)
    return NearSeparation(slot, other, sep, boxes, cav, lo, hi, radius)


def near_certificates(scene, crashed: np.ndarray, safety_distance: float, near: NearSeparation,
                      fallbacks=None) -> dict:
    """``certify_trajectories(scene, traj, safety_distance, fallbacks)`` from a :class:`NearSeparation` of the
    same trajectories computed with a reach of at least ``safety_distance + TOUCH_TOL``; ``crashed (V, T + 1)``
    the roll-out's crash flags. The same certificates, bit for bit (module docstring)."""
    from shieldpis.shields.base import Certificate

    fallbacks = fallbacks or {}
    cav = near.cav_rows
    c = len(cav)
    ids = list(scene.ids) + [f"obstacle{k}" for k in range(len(scene.road.obstacle_boxes))]
    bounds = np.searchsorted(near.cav, np.arange(c + 1))
    # the reach each CAV needs: its smallest kept separation, over the horizon, and at its first conflict
    # when that conflict is a crash without any box within the safety distance (the reason names the nearest)
    need = np.full(c, np.inf)
    for s in range(c):
        rows = near.sep[bounds[s]:bounds[s + 1]]  # (P_s, T + 1)
        if not len(rows):
            continue
        m = rows - safety_distance
        bad = (m <= TOUCH_TOL).any(axis=0) | crashed[cav[s]]
        need[s] = rows.min()
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            need[s] = max(need[s], rows[:, k].min())
    reach = np.maximum(need, safety_distance + TOUCH_TOL)
    slot, other = near_pairs(near.lo, near.hi, near.radius, cav, reach)
    sep = separation(near.boxes[cav[slot]], near.boxes[other])
    bounds = np.searchsorted(slot, np.arange(c + 1))
    out = {}
    for s, i in enumerate(cav):
        cid = scene.ids[i]
        m = sep[bounds[s]:bounds[s + 1]] - safety_distance  # (P_s, T + 1), boxes in scene order
        others = other[bounds[s]:bounds[s + 1]]
        if not len(others):  # no other box at all: the full array's only row is the CAV's own (+inf)
            bad = crashed[i].copy()
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                out[cid] = Certificate(False, float("inf"), (k, str(ids[0])), fallbacks.get(cid),
                                       "crashed under the simulator's collision rule")
            else:
                out[cid] = Certificate(True, float("inf"), None, fallbacks.get(cid))
            continue
        bad = (m <= TOUCH_TOL).any(axis=0) | crashed[i]
        min_margin = float(m.min())
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            nearest = str(ids[int(others[np.argmin(m[:, k])])])
            reason = ("crashed under the simulator's collision rule" if crashed[i, k] and m[:, k].min() > TOUCH_TOL
                      else f"box within {safety_distance} m of {nearest}")
            out[cid] = Certificate(False, min_margin, (k, nearest), fallbacks.get(cid), reason)
        else:
            out[cid] = Certificate(True, min_margin, None, fallbacks.get(cid))
    return out
