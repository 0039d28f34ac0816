"""highway-env's collision rule (``RoadObject.handle_collisions``, ``utils.are_polygons_intersecting``), vectorised.

After every simulation step, each pair (i, j > i) of vehicles and then each (vehicle, obstacle) pair, in road
order, is checked. For boxes A (the earlier object) and B, with displacements u_A = v_A dt and u_B = v_B dt
(velocity along the heading, no slip):

- pre-check: no contact when |p_B - p_A| > (diag_A + diag_B) / 2 + v_A dt;
- every dot product (the norm of the pre-check and of each edge normal, the corner projections, the velocity
  projection, the centre test) is ``np.dot``'s, :func:`~shieldpis.rounding.dot`: its rounding settles ties;
- separating axes: the 4 edge normals of A, then the 4 of B; on each axis n, with projections [a-, a+] and
  [b-, b+], ``interval_distance`` = b- - a+ if a- < b- else a- - b+;
  *intersecting* unless some axis has a positive interval distance; A's projection is then swept by
  n . (u_A - u_B) and *will intersect* unless some axis has a positive swept distance;
- translation: the axis of smallest |swept distance| (first on ties), oriented from B towards A, times that
  distance.

Effects: intersecting boxes are both marked crashed; boxes that will intersect get an impact, applied to the
position (and marking the vehicle crashed) at its next step: t/2 and -t/2 for two vehicles, t for a vehicle
against an obstacle. A later pair overwrites an earlier impact of the same vehicle.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from shieldpis.rounding import dot, pow_scalar


@lru_cache(maxsize=64)
def pair_order(n_vehicles: int, n_obstacles: int) -> tuple[np.ndarray, np.ndarray]:
    """(first, second) object indices of every checked pair, in highway-env's order (obstacles after V)."""
    first, second = [], []
    for i in range(n_vehicles):
        for j in range(i + 1, n_vehicles):
            first.append(i)
            second.append(j)
        for o in range(n_obstacles):
            first.append(i)
            second.append(n_vehicles + o)
    return np.array(first, dtype=np.int64), np.array(second, dtype=np.int64)


def polygons(x, y, heading, length, width) -> np.ndarray:
    """Box corners ``(P, 4, 2)`` in highway-env's order, computed as ``RoadObject.polygon`` does (a rotation
    matrix product, whose rounding differs from the expanded sum: it matters for exactly touching boxes)."""
    c, s = np.cos(heading), np.sin(heading)
    p = c.shape[0]
    rotation = np.empty((p, 2, 2))
    rotation[:, 0, 0], rotation[:, 0, 1], rotation[:, 1, 0], rotation[:, 1, 1] = c, -s, s, c
    half_l, half_w = length / 2, width / 2
    local = np.empty((p, 2, 4))
    local[:, 0, :2], local[:, 0, 2:] = -half_l[:, None], half_l[:, None]
    local[:, 1, 0], local[:, 1, 1], local[:, 1, 2], local[:, 1, 3] = -half_w, half_w, half_w, -half_w
    corners = np.swapaxes(rotation @ local, -1, -2)  # (P, 4, 2)
    corners[..., 0] += x[:, None]
    corners[..., 1] += y[:, None]
    return corners


_NEXT_CORNER = [1, 2, 3, 0]


def edge_normals(polys: np.ndarray) -> np.ndarray:
    """Unit edge normals ``(P, 4, 2)`` of polygons ``(P, 4, 2)``, as ``are_polygons_intersecting`` forms them."""
    p2 = polys[:, _NEXT_CORNER]
    normal = np.empty_like(polys)
    normal[..., 0] = -p2[..., 1] + polys[..., 1]
    normal[..., 1] = p2[..., 0] - polys[..., 0]
    n = (normal[..., 0], normal[..., 1])
    return normal / np.sqrt(dot(n, n))[..., None]  # normal /= np.linalg.norm(normal)


def _interval_distance(min_a, max_a, min_b, max_b):
    return np.where(min_a < min_b, min_b - max_a, min_a - max_b)


def sat_with_lookahead(poly_a, poly_b, disp_a, disp_b, normals=None):
    """``are_polygons_intersecting`` for arrays of pairs: poly (P, 4, 2), disp (P, 2); ``normals (P, 8, 2)``
    (A's four edge normals, then B's) when the caller has them.

    Returns (intersecting (P,), will_intersect (P,), translation (P, 2); zero where not will_intersect)."""
    if normals is None:
        normals = np.concatenate([edge_normals(poly_a), edge_normals(poly_b)], axis=1)  # (P, 8, 2)
    axes = (normals[..., 0, None], normals[..., 1, None])  # (P, 8, 1): against the corners (P, 1, 4)
    proj_a = dot(axes, (poly_a[:, None, :, 0], poly_a[:, None, :, 1]))  # (P, 8, 4) p.dot(normal)
    proj_b = dot(axes, (poly_b[:, None, :, 0], poly_b[:, None, :, 1]))
    min_a, max_a = proj_a.min(axis=-1), proj_a.max(axis=-1)
    min_b, max_b = proj_b.min(axis=-1), proj_b.max(axis=-1)
    intersecting = ~(_interval_distance(min_a, max_a, min_b, max_b) > 0).any(axis=-1)
    rel = disp_a - disp_b
    vp = dot((normals[..., 0], normals[..., 1]), (rel[:, None, 0], rel[:, None, 1]))  # (P, 8)
    min_a = np.where(vp < 0, min_a + vp, min_a)
    max_a = np.where(vp < 0, max_a, max_a + vp)
    distance = _interval_distance(min_a, max_a, min_b, max_b)
    will = ~(distance > 0).any(axis=-1)
    k = np.argmin(np.abs(distance), axis=-1)  # first smallest |distance|
    axis = normals[np.arange(len(k)), k]  # (P, 2)
    centre = poly_a.mean(axis=1) - poly_b.mean(axis=1)
    sign = np.where(dot((centre[:, 0], centre[:, 1]), (axis[:, 0], axis[:, 1])) > 0, 1.0, -1.0)
    min_distance = np.abs(distance[np.arange(len(k)), k])
    translation = np.where(will[:, None], min_distance[:, None] * (sign[:, None] * axis), 0.0)
    return intersecting, will, translation


def handle_collisions(objects, n_vehicles: int, dt: float):
    """One collision pass after a step. ``objects`` as :class:`~shieldpis.models.neighbours.Objects`.

    Returns (newly crashed (E, V) bool, impact_x, impact_y (E, V), NaN where no impact)."""
    e, n = objects.x.shape
    first, second = pair_order(n_vehicles, n - n_vehicles)
    crashed = np.zeros((e, n_vehicles), dtype=bool)
    impact_x = np.full((e, n_vehicles), np.nan)
    impact_y = np.full((e, n_vehicles), np.nan)
    if len(first) == 0:
        return crashed, impact_x, impact_y
    x, y = objects.x, objects.y
    dx, dy = x.take(second, axis=1) - x.take(first, axis=1), y.take(second, axis=1) - y.take(first, axis=1)
    half_diag, both_present = _pair_constants(objects, first, second)
    reach = half_diag + objects.speed.take(first, axis=1) * dt
    # np.linalg.norm: sqrt(dx dx + dy dy) rounded as np.dot, never below max(|dx|, |dy|) (sqrt(fl(x x)) is |x|
    # and rounding is monotonic), so pairs further apart along an axis are out; the exact test runs on the rest
    close = (np.abs(dx) <= reach) & (np.abs(dy) <= reach) & both_present
    maybe = np.flatnonzero(close)
    if maybe.size:
        d = (dx.flat[maybe], dy.flat[maybe])
        close.flat[maybe] = np.sqrt(dot(d, d)) <= reach.flat[maybe]
    if not close.any():
        return crashed, impact_x, impact_y
    ee, pp = np.nonzero(close)  # (K,) the candidate pairs, in (scene, pair) order
    a, b = first[pp], second[pp]
    k = len(pp)
    rows, who = np.concatenate([ee, ee]), np.concatenate([a, b])  # both members of every pair at once
    heading, speed = objects.heading[rows, who], objects.speed[rows, who]
    polys = polygons(x[rows, who], y[rows, who], heading, objects.length[rows, who], objects.width[rows, who])
    normals = edge_normals(polys)
    disp = np.empty((2 * k, 2))
    disp[:, 0], disp[:, 1] = speed * np.cos(heading) * dt, speed * np.sin(heading) * dt
    intersecting, will, translation = sat_with_lookahead(
        polys[:k], polys[k:], disp[:k], disp[k:], np.concatenate([normals[:k], normals[k:]], axis=1))
    b_is_vehicle = b < n_vehicles
    hit = intersecting
    crashed[ee[hit], a[hit]] = True
    crashed[ee[hit & b_is_vehicle], b[hit & b_is_vehicle]] = True
    # impacts: a later pair overwrites an earlier impact of the same vehicle
    share = np.where(b_is_vehicle, 0.5, 1.0)
    writes = [(a, will, share), (b, will & b_is_vehicle, -0.5 * np.ones_like(share))]
    rows = np.concatenate([ee[m] for _, m, _ in writes])
    if rows.size == 0:
        return crashed, impact_x, impact_y
    cols = np.concatenate([who[m] for who, m, _ in writes])
    rank = np.concatenate([pp[m] for _, m, _ in writes])
    value = np.concatenate([translation[m] * f[m][:, None] for _, m, f in writes])
    last = _last_per_cell(rows * n_vehicles + cols, rank)
    impact_x[rows[last], cols[last]] = value[last, 0]
    impact_y[rows[last], cols[last]] = value[last, 1]
    return crashed, impact_x, impact_y


_PAIR_CONSTANTS: dict = {}


def _pair_constants(objects, first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(diag_A + diag_B) / 2 and "both present" of every pair, (E, P): sizes and presence do not change during
    a roll-out (their arrays are the same objects frame after frame), so they are computed once per arrays."""
    key = (id(objects.length), id(objects.width), id(objects.present), id(first))
    hit = _PAIR_CONSTANTS.get(key)
    if hit is not None and hit[0] is objects.length and hit[1] is objects.width and hit[2] is objects.present \
            and hit[3] is first:
        return hit[4]
    diag = np.sqrt(pow_scalar(objects.length, 2.0) + pow_scalar(objects.width, 2.0))  # RoadObject.diagonal
    value = ((diag[:, first] + diag[:, second]) / 2, objects.present[:, first] & objects.present[:, second])
    if len(_PAIR_CONSTANTS) > 16:  # (E, P) arrays: a few batches are live at once
        _PAIR_CONSTANTS.clear()
    _PAIR_CONSTANTS[key] = (objects.length, objects.width, objects.present, first, value)
    return value


def _last_per_cell(cells: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """Indices of the entry of largest rank for each distinct cell."""
    order = np.argsort(rank, kind="stable")[::-1]
    _, first = np.unique(cells[order], return_index=True)
    return order[first]
