"""python-fcl oriented boxes: exact collision and distance, a per-sample broadphase, and a continuous-time
check between samples.

A box is ``(x, y, heading, length, width)`` [m, m, rad, m, m] as in :mod:`shieldpis.geometry.sat`. In FCL it
is a 3-D ``fcl.Box(length, width, BOX_HEIGHT)`` rotated about z by the heading. The height is large compared
with the footprint: with a thin box FCL's signed distance saturates at the height (EPA picks the z
direction), so a tall box keeps 2-D answers 2-D. Every query uses fresh request/result objects (a reused
``CollisionResult`` keeps a stale ``is_collision``, a reused ``DistanceResult`` its old minimum).

Continuous time (:func:`interval_clearance`, :func:`continuous_conflicts`)
-------------------------------------------------------------------------
Between two samples k and k + 1 every box is taken to move as highway-env's forward-Euler step moves it: the
centre along the chord at a constant velocity, the heading at a constant rate (linear interpolation of
``x, y, heading`` in time, s in [0, 1]). python-fcl's ``continuousCollide`` is not used: with LINEAR motion
or conservative advancement it misses a box driven straight through a static one (measured with
python-fcl 0.7.0.11), so the check here is a bound proved below, evaluated with exact distances.

**Claim.** For boxes A, B moving so over [s0, s1], with interpolated boxes A_m, B_m at the midpoint
s_m = (s0 + s1) / 2,

    dist(A(s), B(s)) >= dist(A_m, B_m) - rho   for every s in [s0, s1],
    rho = |dc_A - dc_B| / 2 + 2 r_A sin(min(|dh_A| / 4, pi / 2)) + 2 r_B sin(min(|dh_B| / 4, pi / 2)),

where dc is the centre's displacement over the sub-interval, dh the heading change, r the half-diagonal.

**Proof.** A point of A(s) is c_A(s) + R(h_A(s)) q with q in A's body rectangle (|q| <= r_A), and likewise
for B. Distances are invariant under translating both boxes by the same vector, so write the difference of
two points as d(s) + R(h_A(s)) q_A - R(h_B(s)) q_B with d(s) = c_A(s) - c_B(s), which is linear in s:
|d(s) - d(s_m)| <= |s - s_m| |dc_A - dc_B| <= |dc_A - dc_B| / 2 (|s - s_m| <= half the sub-interval, and
dc is the displacement over the sub-interval). A rotation by angle a moves q by |R(a) q - q| =
2 |q| |sin(a / 2)| <= 2 r sin(min(|a| / 2, pi / 2)), and |h(s) - h(s_m)| <= |dh| / 2 (this holds for any
heading change, however large, thanks to the min). By the triangle inequality every point-pair difference
at s is within rho of a point-pair difference of (A_m, B_m), whose norm is at least dist(A_m, B_m). Taking
the minimum over points gives the claim. Translation and rotation are both covered; a static obstacle has
dc = 0 and dh = 0.

So a sub-interval is **proved clear** of a threshold (the safety distance plus :data:`TOUCH_TOL`) when
dist(A_m, B_m) - rho > threshold. The check first uses the vectorised SAT separation (a lower bound on the
distance, so a proof with it is a proof), then the exact FCL distance on the sub-intervals SAT did not
prove, then halves the sub-intervals that are still unproved (rho shrinks with the length), up to
:data:`MAX_SPLITS` times. An interval is a **conflict** when it is not proved; when an interpolated box at a
sub-interval end is itself within the threshold, the conflict is real (a witness instant is reported).
"""

from __future__ import annotations

import math

import fcl
import numpy as np

from shieldpis.geometry.sat import TOUCH_TOL, separation

BOX_HEIGHT = 100.0  # [m] z-extent of the boxes; far taller than any footprint
MAX_SPLITS = 6  # halvings of an unproved interval before it is reported a conflict (64 sub-intervals)


# ------------------------------------------------------------------------------------------- pairs


def box_object(box, geometry: fcl.Box | None = None) -> fcl.CollisionObject:
    """An FCL collision object for ``box`` (x, y, heading, length, width); ``geometry`` may be given (a
    broadphase maps callbacks back to boxes by their geometry instance)."""
    x, y, h, length, width = (float(v) for v in box)
    q = np.array([math.cos(h / 2), 0.0, 0.0, math.sin(h / 2)])  # fcl quaternions are (w, x, y, z)
    geometry = geometry if geometry is not None else fcl.Box(length, width, BOX_HEIGHT)
    return fcl.CollisionObject(geometry, fcl.Transform(q, np.array([x, y, 0.0])))


_object = box_object


def collide(a, b) -> bool:
    """Do boxes ``a`` and ``b`` (x, y, heading, length, width) collide (touching counts), according to FCL?"""
    return fcl.collide(_object(a), _object(b), fcl.CollisionRequest(), fcl.CollisionResult()) > 0


def distance(a, b) -> float:
    """FCL distance between two boxes [m]; negative (minus the penetration depth) when they overlap."""
    request = fcl.DistanceRequest(enable_signed_distance=True)
    return float(fcl.distance(_object(a), _object(b), request, fcl.DistanceResult()))


def _distance_objects(oa, ob) -> float:
    """Exact distance of two objects: the unsigned query (fast), the signed one only on overlap (where the
    unsigned query returns -1)."""
    d = fcl.distance(oa, ob, fcl.DistanceRequest(), fcl.DistanceResult())
    if d < 0:
        d = fcl.distance(oa, ob, fcl.DistanceRequest(enable_signed_distance=True), fcl.DistanceResult())
    return float(d)


def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact FCL distance [m] of each pair of boxes ``a (N, 5)``, ``b (N, 5)``: ``(N,)``, negative on overlap.
    One FCL query per pair (a Python loop): use on few, near pairs."""
    a = np.asarray(a, dtype=float).reshape(-1, 5)
    b = np.asarray(b, dtype=float).reshape(-1, 5)
    return np.array([_distance_objects(_object(p), _object(q)) for p, q in zip(a, b)], dtype=float)


def trajectories_collide(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """Per-sample FCL collision of two box trajectories ``(T, 5)``: ``(T,)`` bool."""
    return np.array([collide(a, b) for a, b in zip(boxes_a, boxes_b)], dtype=bool)


def min_distance(a: np.ndarray, b: np.ndarray, lower: np.ndarray | None = None) -> tuple[float, int]:
    """The smallest exact FCL distance [m] over pairs ``a (N, 5)``, ``b (N, 5)`` and the index of a pair
    attaining it (``(inf, -1)`` for no pairs), with few FCL calls.

    ``lower`` is a lower bound on each pair's distance (default: the SAT separation). Pairs are queried in
    increasing order of the bound and the search stops once the next bound is no smaller than the best exact
    distance found: every pair left has distance >= its bound >= that best, so the answer is exact."""
    a = np.asarray(a, dtype=float).reshape(-1, 5)
    b = np.asarray(b, dtype=float).reshape(-1, 5)
    if len(a) == 0:
        return float("inf"), -1
    lower = separation(a, b) if lower is None else np.asarray(lower, dtype=float).reshape(-1)
    best, arg = float("inf"), -1
    for n in np.argsort(lower, kind="stable"):
        if lower[n] >= best:
            break
        d = _distance_objects(_object(a[n]), _object(b[n]))
        if d < best:
            best, arg = d, int(n)
    return best, arg


# -------------------------------------------------------------------------------- broadphase


def near_pairs(boxes: np.ndarray, within: float = 0.0, queries=None) -> list[tuple[int, int, float]]:
    """Pairs ``(i, j, d)`` (i < j) of ``boxes (N, 5)`` whose exact FCL distance d is ``<= within`` [m] (>= 0;
    0: touching or overlapping), found with an FCL ``DynamicAABBTreeCollisionManager`` (one broadphase for
    the set, e.g. all boxes of one sample).

    ``queries``: only pairs with at least one box among these indices. The broadphase holds boxes grown by
    within / 2 on every side, which contain the within / 2 neighbourhoods of the boxes: a pair it does not
    report, or whose grown boxes do not collide, is farther apart than ``within``; the exact distance of
    the others is then queried on the true boxes."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 5)
    if not (np.isfinite(within) and within >= 0):
        raise ValueError(f"within: must be a distance >= 0 m, got {within!r}")
    grow = within / 2 + TOUCH_TOL
    geoms = [fcl.Box(float(b[3]) + 2 * grow, float(b[4]) + 2 * grow, BOX_HEIGHT) for b in boxes]
    objects = [box_object(b, g) for b, g in zip(boxes, geoms)]
    index = {id(g): k for k, g in enumerate(geoms)}
    wanted = None if queries is None else {int(q) for q in queries}
    found: dict[tuple[int, int], float] = {}

    def callback(o1, o2, _data):
        result = fcl.CollisionResult()
        if fcl.collide(o1, o2, fcl.CollisionRequest(num_max_contacts=1, enable_contact=True), result):
            contact = result.contacts[0]
            i, j = sorted((index[id(contact.o1)], index[id(contact.o2)]))
            if (wanted is None or i in wanted or j in wanted) and (i, j) not in found:
                found[(i, j)] = _distance_objects(_object(boxes[i]), _object(boxes[j]))
        return False  # keep going: every pair

    manager = fcl.DynamicAABBTreeCollisionManager()
    manager.registerObjects(objects)
    manager.setup()
    manager.collide(fcl.CollisionData(), callback)
    return sorted((i, j, d) for (i, j), d in found.items() if d <= within)


# ---------------------------------------------------------------------------- continuous time


def _half_diagonal(boxes: np.ndarray) -> np.ndarray:
    return 0.5 * np.hypot(boxes[..., 3], boxes[..., 4])


def _interpolate(b0: np.ndarray, b1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Boxes at fraction ``s`` of the way from ``b0`` to ``b1`` (x, y, heading linear; sizes of ``b0``)."""
    out = b0.copy()
    out[..., :3] = b0[..., :3] + s[..., None] * (b1[..., :3] - b0[..., :3])
    return out


def motion_bound(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """rho of the module docstring [m] for sub-intervals with end boxes ``a0, a1, b0, b1 (..., 5)``."""
    dc = (a1[..., :2] - a0[..., :2]) - (b1[..., :2] - b0[..., :2])
    rot = lambda b0_, b1_: 2 * _half_diagonal(b0_) * np.sin(  # noqa: E731
        np.minimum(np.abs(b1_[..., 2] - b0_[..., 2]) / 4, np.pi / 2))
    return 0.5 * np.hypot(dc[..., 0], dc[..., 1]) + rot(a0, a1) + rot(b0, b1)


def interval_clearance(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray, threshold: float = 0.0,
                       exact=distances, max_splits: int = MAX_SPLITS) -> tuple[np.ndarray, np.ndarray]:
    """Is each interval proved clear: ``dist(A(s), B(s)) > threshold`` [m] for every s in [0, 1]?

    ``a0, a1, b0, b1 (N, 5)``: boxes at the interval's start and end (moving as the module docstring says).
    ``exact(a (n, 5), b (n, 5)) -> (n,)`` is the exact distance kernel (default FCL; the verifier passes an
    independent one). Returns ``proved (N,)`` and ``witness (N,)``: True where an interpolated box inside the
    interval is itself within the threshold (the conflict is real, not only unproved)."""
    a0, a1, b0, b1 = (np.asarray(z, dtype=float).reshape(-1, 5) for z in (a0, a1, b0, b1))
    n = len(a0)
    unproved = np.zeros(n, dtype=bool)
    witness = np.zeros(n, dtype=bool)
    owner, s0, s1 = np.arange(n), np.zeros(n), np.ones(n)  # live sub-intervals: interval, start, end fraction
    for level in range(max_splits + 1):
        if owner.size == 0:
            break
        ea, eb = a0[owner], b0[owner]
        da, db = a1[owner], b1[owner]
        sm = (s0 + s1) / 2
        am, bm = _interpolate(ea, da, sm), _interpolate(eb, db, sm)
        rho = motion_bound(_interpolate(ea, da, s0), _interpolate(ea, da, s1),
                           _interpolate(eb, db, s0), _interpolate(eb, db, s1))
        ok = separation(am, bm) - rho > threshold  # SAT separation: a lower bound on the distance
        rest = np.flatnonzero(~ok)
        if rest.size:
            d = np.asarray(exact(am[rest], bm[rest]), dtype=float)
            ok[rest] = d - rho[rest] > threshold
            witness[owner[rest[d <= threshold]]] = True  # an instant within the threshold: a real conflict
        bad = ~ok & ~witness[owner]
        if level == max_splits:
            unproved[owner[bad]] = True
            break
        owner, s0, s1, sm = owner[bad], s0[bad], s1[bad], sm[bad]
        owner, s0, s1 = np.concatenate([owner, owner]), np.concatenate([s0, sm]), np.concatenate([sm, s1])
    unproved |= witness
    return ~unproved, witness


def continuous_conflicts(boxes_a: np.ndarray, boxes_b: np.ndarray, threshold: float = 0.0,
                         exact=distances) -> np.ndarray:
    """Between-sample conflicts of two box trajectories ``(..., T + 1, 5)`` (broadcast): ``(..., T)`` True
    where the interval from sample k to k + 1 is not proved clear of ``threshold`` [m]
    (:func:`interval_clearance`)."""
    boxes_a, boxes_b = np.broadcast_arrays(np.asarray(boxes_a, dtype=float), np.asarray(boxes_b, dtype=float))
    shape = boxes_a.shape[:-2] + (boxes_a.shape[-2] - 1,)
    a0, a1 = boxes_a[..., :-1, :].reshape(-1, 5), boxes_a[..., 1:, :].reshape(-1, 5)
    b0, b1 = boxes_b[..., :-1, :].reshape(-1, 5), boxes_b[..., 1:, :].reshape(-1, 5)
    proved, _ = interval_clearance(a0, a1, b0, b1, threshold, exact)
    return ~proved.reshape(shape)
