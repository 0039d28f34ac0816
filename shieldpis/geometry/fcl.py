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
dist(A_m, B_m) - rho > threshold. The check first uses a vectorised lower bound on dist(A_m, B_m)
(:func:`distance_bounds`: SAT gaps, so a proof with it is a proof; exact for boxes with parallel edges),
then the exact FCL distance on the sub-intervals the bound did not prove, then halves the sub-intervals
still unproved (rho shrinks with their length), up to :data:`MAX_SPLITS` times. An interval is a
**conflict** when it is not proved; when an interpolated box inside it is itself within the threshold,
the conflict is real (``witness``).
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
    return _distance_objects(_object(a), _object(b), a, b)


def _distance_objects(oa, ob, a, b) -> float:
    """Exact distance of two boxes ``a``, ``b`` (objects ``oa``, ``ob``): FCL's unsigned query; on overlap
    (where it returns -1) minus the penetration depth, which for two convex polygons is the SAT separation
    exactly (the minimum translation that separates them is along an edge normal of one of them).

    FCL's own signed query is not used: its EPA step aborts the whole process (libccd's "origin is outside
    of the polytope", a C++ exception no Python code can catch) on boxes in near-touching contact."""
    d = fcl.distance(oa, ob, fcl.DistanceRequest(), fcl.DistanceResult())
    if d < 0:
        d = float(separation(np.asarray(a, dtype=float), np.asarray(b, dtype=float)))
        return min(d, 0.0)
    return float(d)


def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact FCL distance [m] of each pair of boxes ``a (N, 5)``, ``b (N, 5)``: ``(N,)``, negative on overlap.
    One FCL query per pair (a Python loop): use on few, near pairs."""
    a = np.asarray(a, dtype=float).reshape(-1, 5)
    b = np.asarray(b, dtype=float).reshape(-1, 5)
    return np.array([_distance_objects(_object(p), _object(q), p, q) for p, q in zip(a, b)], dtype=float)


def trajectories_collide(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """Per-sample FCL collision of two box trajectories ``(T, 5)``: ``(T,)`` bool."""
    return np.array([collide(a, b) for a, b in zip(boxes_a, boxes_b)], dtype=bool)


def min_distance(a: np.ndarray, b: np.ndarray, lower: np.ndarray | None = None) -> tuple[float, int]:
    """The smallest exact FCL distance [m] over pairs ``a (N, 5)``, ``b (N, 5)`` and the index of a pair
    attaining it (``(inf, -1)`` for no pairs), with few FCL calls.

    ``lower`` is a lower bound on each pair's distance (default: :func:`distance_bounds`). Pairs are queried in
    increasing order of the bound and the search stops once the next bound is within ``TOUCH_TOL`` of the
    best exact distance found (or above it): every pair left has distance >= its bound >= best - TOUCH_TOL,
    so the answer is exact to TOUCH_TOL (1e-9 m; pairs at equal distances, such as boxes stuck in contact
    over many samples, then cost one query, not one each)."""
    a = np.asarray(a, dtype=float).reshape(-1, 5)
    b = np.asarray(b, dtype=float).reshape(-1, 5)
    if len(a) == 0:
        return float("inf"), -1
    lower = distance_bounds(a, b)[1] if lower is None else np.asarray(lower, dtype=float).reshape(-1)
    best, arg = float("inf"), -1
    for n in np.argsort(lower, kind="stable"):
        if lower[n] >= best - TOUCH_TOL:
            break
        d = _distance_objects(_object(a[n]), _object(b[n]), a[n], b[n])
        if d < best:
            best, arg = d, int(n)
    return best, arg


def distance_bounds(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SAT separation and a tighter lower bound on the distance [m] of boxes ``a, b (..., 5)`` (broadcast).

    With the gaps g_u, g_v of the two boxes' projections on the unit axes u, v of one box (as in
    :func:`~shieldpis.geometry.sat.separation`), every point p of one box and q of the other have
    |(p - q).u| >= g_u and |(p - q).v| >= g_v, so for u perpendicular to v,
    |p - q| >= hypot(max(g_u, 0), max(g_v, 0)). The bound is the larger of that over both boxes' frames and
    the SAT separation (which it equals on overlap); it is the exact distance when the nearest features are
    parallel edges or corners of aligned boxes, the common cases on a road."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ca, sa, cb, sb = np.cos(a[..., 2]), np.sin(a[..., 2]), np.cos(b[..., 2]), np.sin(b[..., 2])
    la, wa, lb, wb = a[..., 3] / 2, a[..., 4] / 2, b[..., 3] / 2, b[..., 4] / 2
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    cos_d = np.abs(ca * cb + sa * sb)
    sin_d = np.abs(sa * cb - ca * sb)
    gua = np.abs(dx * ca + dy * sa) - la - (lb * cos_d + wb * sin_d)
    gva = np.abs(-dx * sa + dy * ca) - wa - (lb * sin_d + wb * cos_d)
    gub = np.abs(dx * cb + dy * sb) - lb - (la * cos_d + wa * sin_d)
    gvb = np.abs(-dx * sb + dy * cb) - wb - (la * sin_d + wa * cos_d)
    sep = np.maximum(np.maximum(gua, gva), np.maximum(gub, gvb))
    pos = lambda g: np.maximum(g, 0.0)  # noqa: E731
    lower = np.where(sep <= 0, sep, np.maximum(np.hypot(pos(gua), pos(gva)), np.hypot(pos(gub), pos(gvb))))
    return sep, lower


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
                found[(i, j)] = _distance_objects(_object(boxes[i]), _object(boxes[j]), boxes[i], boxes[j])
        return False  # keep going: every pair

    manager = fcl.DynamicAABBTreeCollisionManager()
    manager.registerObjects(objects)
    manager.setup()
    manager.collide(fcl.CollisionData(), callback)
    return sorted((i, j, d) for (i, j), d in found.items() if d <= within)


# ---------------------------------------------------------------------------- continuous time


def _parallel(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Boxes whose edges are exactly parallel (heading difference a multiple of pi / 2, in floating point)."""
    ca, sa, cb, sb = np.cos(a[..., 2]), np.sin(a[..., 2]), np.cos(b[..., 2]), np.sin(b[..., 2])
    return ((sa * cb - ca * sb) == 0) | ((ca * cb + sa * sb) == 0)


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
        sep, lower = distance_bounds(am, bm)  # lower bounds on the distance; sep: minus the penetration on overlap
        ok = lower - rho > threshold
        witness[owner[sep < -TOUCH_TOL]] = True  # overlapping at the midpoint: a real conflict
        rest = np.flatnonzero(~ok & ~witness[owner])
        if rest.size:
            # boxes with parallel edges: the bound is the exact distance already (distance_bounds)
            d = lower[rest].copy()
            query = ~_parallel(am[rest], bm[rest])
            if query.any():
                d[query] = np.asarray(exact(am[rest][query], bm[rest][query]), dtype=float)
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
