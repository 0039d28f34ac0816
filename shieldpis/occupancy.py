"""The ``bounded`` prediction model: where an HV can be under any behaviour within declared bounds.

A certificate under ``idm-mobil`` holds when the HVs do exactly what IDM/MOBIL makes them do. Under
``bounded`` it holds for every HV behaviour within :class:`HVBounds`: longitudinal accelerations in
``[a_min, a_max]``, speeds clipped to ``[v_min, v_max]`` (an HV already outside keeps what it has), along its
lane (and, while it changes lane or with ``lane_changes``, towards the lanes it can reach). Each HV's
*occupancy* over every interval between two samples is a set of oriented boxes that contains every box the
HV can occupy in that interval; a CAV is certified when its intent, swept over each interval and inflated
by the safety distance, stays clear of every HV's occupancy of that interval (and of the other CAVs'
intents and the obstacles, as under the other models). The CAVs keep their exact intents: they share them.

The occupancy, proved piece by piece (what each step assumes is said where it is used):

1. **Speeds.** A speed profile v with v' in [a_min, a_max] and v clipped to [lo, hi] = [min(v_min, v0),
   max(v_max, v0)] lies between l(t) = clip(v0 + a_min t, lo, hi) and u(t) = clip(v0 + a_max t, lo, hi), for
   every t (comparison of the clipped integrals). Both are monotone, so on [t_i, t_i+1] the speed lies in
   [min(l(t_i), l(t_i+1)), max(u(t_i), u(t_i+1))]. v_min >= 0: the HVs do not reverse.
2. **Distance along the lane.** A lane's longitudinal coordinate s is the projection on its base line
   (highway-env's ``StraightLane`` / ``SineLane.local_coordinates``), so |ds| <= |dp| <= v dt: after t_k,
   s - s0 <= S_hi(t_k) = sum over the intervals of dt max(u(t_i), u(t_i+1)), which bounds both the
   continuous motion and highway-env's forward-Euler frames (each frame moves by the speed at its start). And
   ds >= v cos(theta) dt when the HV's velocity makes an angle of at most theta with the lane's base line:
   theta = ``heading_tolerance`` (an assumption about lane keeping: highway-env's HVs follow their lane's
   heading) + the lane's largest slope (a sine lane's atan(amplitude pulsation)) + for an HV that changes or
   may change lane :data:`LANE_CHANGE_HEADING` (highway-env clips the heading command to pi / 4 off the
   lane), so s - s0 >= S_lo(t_k) =
   cos(theta) sum dt min(l(t_i), l(t_i+1)). s is non-decreasing (cos(theta) > 0, v >= 0), so between t_k
   and t_k+1 it lies in [S_lo(t_k), S_hi(t_k+1)] (shifted by s0).
3. **Across the lane.** The HV's lateral offset r (on its lane) stays within the hull of its current
   offset, its lane's centre and, while changing lane, the target lane's centre (with ``lane_changes``:
   the centre of every lane it can reach, :func:`reachable_lanes`), widened by ``lateral_tolerance``
   (lane-keeping overshoot: an assumption about the lateral controller, which the tests check on
   highway-env's own controller under drawn behaviours).
4. **Lane ends.** Past its lane's end an HV is on one of the lanes that continue it (highway-env's
   next-lane candidates; each starts where the lane ends, s measured afresh there, widened by
   ``JUNCTION_SLACK``) or, where none does, on the lane's own extension; the occupancy covers all of them.
5. **Footprint.** Every point of an HV's box lies within its half-diagonal R = hypot(L, W) / 2 of its
   centre, whatever its heading, so the set of boxes whose centres lie in a region is inside the region
   grown by R. For a straight lane the centre region [s_a, s_b] x [r_a, r_b] is a rectangle, and the
   occupancy box is that rectangle grown by R. For a sine lane the centre (s, r + A sin(w s + phi)) of the
   base frame lies, for s in a piece [p, q] of at most :data:`SINE_PIECE` m, within the base-frame rectangle
   [p, q] x [r_a + min sin, r_b + max sin] (the extremes of A sin over [p, q], its critical points
   included), grown by R.
6. **The CAV between samples.** Between samples k and k + 1 a CAV's box moves as highway-env's frame moves
   it: the centre along the chord, the heading at a constant rate. With A_m the interpolated box at the
   midpoint, every point of the box at any time of the interval (and of highway-env's one-frame look-ahead
   polygon, translated by velocity dt) is within rho = |dc| / 2 + 2 r sin(min(|dh| / 4, pi / 2)) of A_m (the
   proof in :mod:`shieldpis.geometry.fcl`). So if SAT separation(A_m, box) - rho > d, the CAV stays more than
   d from the box over the whole interval, and highway-env's collision rule (overlap now, or overlap after
   the frame's displacement) never fires for that pair.

7. **Astray, crashed and hit HVs.** An HV whose state does not meet the lane model's preconditions
   (:func:`lane_model_applies`: near its lane's centre, heading close to its lane's or turned towards its
   target lane) gets the box of half-side S_hi(t_k+1) + R around where it is: any motion at a speed within u
   moves it no farther. So does a crashed HV (highway-env brakes it with a = -v: no farther than v0 t) and one
   with a collision impact pending (which moves it by the impact at its next frame, added to the half-side).
   An HV hit during the horizon by another HV is pushed, which no bound on its own driving covers: the
   certificate assumes the HVs do not collide with each other.

Together: the clearance reported for a CAV, an HV and an interval is a lower bound on their distance at every
instant of the interval, for every HV behaviour the bounds allow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shieldpis.models.kinematics import MAX_SPEED
from shieldpis.models.state import ACC_MAX
from shieldpis.scene import Scene

SINE_PIECE = 2.0  # [m] longest piece of a sine lane covered by one occupancy box
JUNCTION_SLACK = 0.5  # [m] widening of the s-range carried onto a continuing lane
MAX_JUNCTIONS = 3  # lanes followed past their ends within one horizon
LANE_CHANGE_HEADING = math.pi / 4  # [rad] highway-env's clip of the heading command relative to the lane
MAX_LANE_OFFSET = 2.0  # [m] lane model: an HV this close to its lane's centre (else it is astray)
MAX_KEEP_HEADING = 0.1  # [rad] lane model: heading error of an HV keeping its lane
MAX_CHANGE_HEADING = 0.35  # [rad] lane model: heading error of an HV changing lane, turned towards the target


@dataclass(frozen=True)
class HVBounds:
    """What an HV may do under the ``bounded`` model. Defaults: the bounds highway-env's own HVs obey
    (every IDM / linear vehicle clips its acceleration to +-ACC_MAX = 6 m/s2; speeds up to MAX_SPEED = 40 m/s;
    no reversing; MOBIL lane changes into the lanes it may enter). ``lane_changes=False`` claims less of the
    HVs: no lane change starts within the horizon (one under way may finish or be aborted)."""

    acceleration: tuple[float, float] = (-ACC_MAX, ACC_MAX)  # [m/s2] (a_min, a_max)
    speed: tuple[float, float] = (0.0, MAX_SPEED)  # [m/s] (v_min, v_max)
    lane_changes: bool = True  # may start lane changes within the horizon (MOBIL does; False: lanes kept)
    heading_tolerance: float = 0.2  # [rad] angle between an HV's velocity and its lane's heading
    lateral_tolerance: float = 0.5  # [m] lane-keeping overshoot beyond the hull of offsets

    def __post_init__(self) -> None:
        for name, pair in (("hv_acceleration", self.acceleration), ("hv_speed", self.speed)):
            if not isinstance(pair, (tuple, list)) or len(pair) != 2 or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in pair):
                raise ValueError(f"{name}: must be two finite numbers (low, high), got {pair!r}")
            if pair[0] > pair[1]:
                raise ValueError(f"{name}: low must not exceed high, got {tuple(pair)}")
            object.__setattr__(self, "acceleration" if name == "hv_acceleration" else "speed",
                               (float(pair[0]), float(pair[1])))
        if self.speed[0] < 0:
            raise ValueError(f"hv_speed: the low bound must be >= 0 (HVs do not reverse), got {self.speed[0]}")
        if self.speed[1] > 100:
            raise ValueError(f"hv_speed: the high bound must be at most 100 m/s, got {self.speed[1]}")
        if max(abs(self.acceleration[0]), abs(self.acceleration[1])) > 100:
            raise ValueError(f"hv_acceleration: bounds must lie within +-100 m/s2, got {self.acceleration}")
        if not isinstance(self.lane_changes, (bool, np.bool_)):
            raise ValueError(f"hv_lane_changes: must be true or false, got {self.lane_changes!r}")
        for name, value, high in (("heading_tolerance", self.heading_tolerance, 1.0),
                                  ("lateral_tolerance", self.lateral_tolerance, 5.0)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= high:
                raise ValueError(f"hv_{name}: must be a number in [0, {high}], got {value!r}")

    def to_dict(self) -> dict:
        return {"hv_acceleration": list(self.acceleration), "hv_speed": list(self.speed),
                "hv_lane_changes": bool(self.lane_changes), "hv_heading_tolerance": self.heading_tolerance,
                "hv_lateral_tolerance": self.lateral_tolerance}


def _clipped_line(v0: np.ndarray, a: float, t: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.clip(v0[:, None] + a * t[None, :], lo[:, None], hi[:, None])


def speed_envelope(v0: np.ndarray, t: np.ndarray, bounds: HVBounds) -> tuple[np.ndarray, np.ndarray]:
    """(l, u) ``(H, T + 1)``: the lowest and highest speed [m/s] each HV can have at the times ``t`` (step 1)."""
    v0 = np.asarray(v0, dtype=float)
    lo = np.minimum(bounds.speed[0], v0)
    hi = np.maximum(bounds.speed[1], v0)
    return (_clipped_line(v0, bounds.acceleration[0], t, lo, hi),
            _clipped_line(v0, bounds.acceleration[1], t, lo, hi))


def distance_envelope(v0: np.ndarray, n_samples: int, dt: float, bounds: HVBounds,
                      cos_theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S_lo, S_hi) ``(H, T + 1)``: bounds on each HV's advance along its lane [m] at every sample (step 2)."""
    t = np.arange(n_samples) * dt
    low, high = speed_envelope(v0, t, bounds)
    step_hi = dt * np.maximum(high[:, :-1], high[:, 1:])
    step_lo = dt * np.minimum(low[:, :-1], low[:, 1:])
    zeros = np.zeros((len(v0), 1))
    s_hi = np.concatenate([zeros, np.cumsum(step_hi, axis=1)], axis=1)
    s_lo = np.concatenate([zeros, np.cumsum(step_lo, axis=1)], axis=1) * np.asarray(cos_theta)[:, None]
    return s_lo, s_hi


@dataclass(frozen=True)
class Occupancy:
    """Boxes ``(N, 5)`` [x, y, heading, length, width] covering the HVs over the intervals: box n covers HV
    ``hv[n]`` (a scene vehicle index) over the interval ``interval[n]`` (samples k to k + 1)."""

    boxes: np.ndarray
    hv: np.ndarray
    interval: np.ndarray
    n_intervals: int
    bounds: HVBounds

    def terms(self) -> tuple[np.ndarray, ...]:
        """The SAT terms of the boxes (:func:`_box_terms`), computed once."""
        cached = self.__dict__.get("_terms")
        if cached is None:
            cached = _box_terms(self.boxes)
            object.__setattr__(self, "_terms", cached)
        return cached


def _sine_offset_range(amp: float, w: float, phase: float, p: float, q: float) -> tuple[float, float]:
    vals = [amp * math.sin(w * p + phase), amp * math.sin(w * q + phase)]
    if w != 0 and amp != 0:
        lo, hi = sorted((w * p + phase, w * q + phase))
        n = math.ceil((lo - math.pi / 2) / math.pi)
        while n * math.pi + math.pi / 2 <= hi:  # critical points of sin inside the piece
            vals.append(amp * math.sin(n * math.pi + math.pi / 2))
            n += 1
    return min(vals), max(vals)


def _lane_boxes(road, lane: int, sa: float, sb: float, ra: float, rb: float, grow: float) -> list[list[float]]:
    """Boxes covering every point within ``grow`` of a centre at (s, r) in [sa, sb] x [ra, rb] of ``lane``."""
    ux, uy = road.direction[lane]
    nx, ny = road.lateral[lane]
    x0, y0 = road.start[lane]
    heading = float(road.heading[lane])
    if road.amplitude[lane] == 0:
        pieces = [(sa, sb, 0.0, 0.0)]
    else:
        amp, w, ph = float(road.amplitude[lane]), float(road.pulsation[lane]), float(road.phase[lane])
        n = max(1, math.ceil((sb - sa) / SINE_PIECE))
        edges = np.linspace(sa, sb, n + 1)
        pieces = [(float(p), float(q), *_sine_offset_range(amp, w, ph, float(p), float(q)))
                  for p, q in zip(edges[:-1], edges[1:])]
    out = []
    for p, q, off_lo, off_hi in pieces:
        sc, rc = (p + q) / 2, (ra + off_lo + rb + off_hi) / 2
        out.append([x0 + sc * ux + rc * nx, y0 + sc * uy + rc * ny, heading, (q - p) + 2 * grow,
                    (rb + off_hi) - (ra + off_lo) + 2 * grow])
    return out


def _pieces(road, lane: int, sa: float, sb: float, depth: int = 0) -> list[tuple[int, float, float]]:
    """(lane, s_a, s_b) pieces covering an advance from sa to sb along ``lane`` and the lanes after it (step 4)."""
    length = float(road.length[lane])
    if sb <= length or depth >= MAX_JUNCTIONS:
        return [(lane, sa, sb)]
    out = [(lane, sa, sb)]  # the lane's own extension (where no lane continues it, or the HV goes astray)
    for nxt in road.next_candidates[lane]:
        if nxt < 0 or nxt == lane:
            continue
        out += _pieces(road, int(nxt), max(sa - length, 0.0) - JUNCTION_SLACK, sb - length + JUNCTION_SLACK,
                       depth + 1)
    return out


def reachable_lanes(road, lane: int, target: int, lane_changes: bool) -> set[int]:
    """The lanes an HV on ``lane`` heading for ``target`` can be on within the horizon (step 3): those two
    (a lane change under way may be aborted), and with ``lane_changes`` every lane two side steps away that
    MOBIL may enter (highway-env's ``is_reachable_from``: never a ``forbidden`` lane); two, since MOBIL
    decides at most every LANE_CHANGE_DELAY = 1 s, so at most twice in a horizon under 2 s."""
    reach = {lane, target}
    if lane_changes:
        for _ in range(2):
            reach |= {side for known in reach for side in road.side_lanes(known) if not road.forbidden[side]}
    return reach


def lane_model_applies(scene: Scene, bounds: HVBounds) -> np.ndarray:
    """``(H,)`` for each HV: does its state meet the lane model's preconditions (step 3): within
    ``MAX_LANE_OFFSET`` of its lane's centre, heading within ``MAX_KEEP_HEADING`` of the lane's (a lane
    change under way: ``MAX_CHANGE_HEADING``, turned towards its target lane or within the keep limit)?"""
    road = scene.road
    hvs = scene.hv_indices
    lanes, targets = scene.lane[hvs], scene.target_lane[hvs]
    s0, r0 = road.lane_coordinates(lanes, scene.x[hvs], scene.y[hvs])
    err = (scene.heading[hvs] - road.heading_at(lanes, s0) + np.pi) % (2 * np.pi) - np.pi
    changing = lanes != targets
    _, r_target = road.lane_coordinates(targets, scene.x[hvs], scene.y[hvs])  # < 0: target to the right? sign
    towards = np.sign(err) == np.sign(-r_target)  # heading turns towards the target lane's centre
    keep = np.abs(err) <= MAX_KEEP_HEADING
    change = changing & (np.abs(err) <= MAX_CHANGE_HEADING) & towards
    return (np.abs(r0) <= MAX_LANE_OFFSET) & (keep | change) & np.isfinite(err)


def lane_slope(road, lane: int) -> float:
    """The largest angle [rad] between ``lane`` and its base line (0 for straight lanes)."""
    return float(math.atan(abs(road.amplitude[lane] * road.pulsation[lane])))


@dataclass(frozen=True)
class Envelopes:
    """Every HV's reach along and across its lane (steps 1-3 and 7), ``H`` HVs and ``T + 1`` samples:

    ``hv (H,)`` the HVs' indices (scene vehicle indices, or what the caller numbered them), ``lane (H,)``,
    ``s0, r0 (H,)`` lane coordinates now [m], ``s_lo, s_hi (H, T + 1)`` bounds on the advance along the lane
    since sample 0 [m] (a crashed HV's ``s_hi`` covers its braking), ``ra, rb (H,)`` the lateral hull of
    offsets [m], ``grow (H,)`` the half-diagonal R [m], ``v_low, v_high (H, T + 1)`` the speed envelope
    [m/s], ``lane_model (H,)`` whether the lane model applies (live, its preconditions met, no impact
    pending; the others get the reach box), ``impact (H,)`` [m] a pending impact's displacement (0: none),
    ``x, y (H,)`` the HVs' positions [m]."""

    hv: np.ndarray
    lane: np.ndarray
    s0: np.ndarray
    r0: np.ndarray
    s_lo: np.ndarray
    s_hi: np.ndarray
    ra: np.ndarray
    rb: np.ndarray
    grow: np.ndarray
    v_low: np.ndarray
    v_high: np.ndarray
    lane_model: np.ndarray
    impact: np.ndarray
    x: np.ndarray
    y: np.ndarray

    def reach_half_side(self) -> np.ndarray:
        """``(H, T)``: the half side of the reach box of each interval (step 7), S_hi(t_k+1) + impact + R."""
        return self.s_hi[:, 1:] + self.impact[:, None] + self.grow[:, None]


class _RoadTables:
    """What the occupancy reads of a road, per lane, computed once per road object: the largest slope
    ``(L,)``, per (lane, target lane) and ``lane_changes`` the extremes of the reachable lanes' centre offsets in
    the lane's frame (0, its own centre, included) and whether more than one lane is reachable ``(2, L, L)``,
    and per starting lane the tree of lanes an advance can run onto (step 4): nodes (lane, parent node,
    depth), the root first, children after their parents, in :func:`_pieces`' order."""

    def __init__(self, road) -> None:
        n = road.n_lanes
        self.road = road
        self.slope = np.array([lane_slope(road, lane) for lane in range(n)])
        centre = np.empty((n, n))  # centre[lane, other]: other's centre offset in lane's frame
        for lane in range(n):
            for other in range(n):
                ox, oy = road.start[other]
                centre[lane, other] = float(road.lane_coordinates(np.array(lane), ox, oy)[1])
        self.offset_lo = np.zeros((2, n, n))
        self.offset_hi = np.zeros((2, n, n))
        self.turning = np.zeros((2, n, n), dtype=bool)
        for changes in (0, 1):
            for lane in range(n):
                for target in range(n):
                    reach = reachable_lanes(road, lane, target, bool(changes))
                    values = [0.0] + [centre[lane, other] for other in reach if other != lane]
                    self.offset_lo[changes, lane, target] = min(values)
                    self.offset_hi[changes, lane, target] = max(values)
                    self.turning[changes, lane, target] = len(reach) > 1
        self.trees = []
        for lane in range(n):
            nodes = [(lane, -1, 0)]
            for idx, (node_lane, _, depth) in enumerate(nodes):  # grows while it is read: breadth first
                if depth >= MAX_JUNCTIONS:
                    continue
                for nxt in road.next_candidates[node_lane]:
                    if nxt >= 0 and nxt != node_lane:
                        nodes.append((int(nxt), idx, depth + 1))
            self.trees.append(nodes)


_TABLES: dict = {}  # id(road) -> _RoadTables


def _tables(road) -> _RoadTables:
    """The road's tables: by identity, else those of an equal road (every scene of an env has its own
    :class:`~shieldpis.road.Road` object of the same road)."""
    hit = _TABLES.get(id(road))
    if hit is not None and hit.road is road:
        return hit
    tables = next((t for t in _TABLES.values() if t.road == road), None) or _RoadTables(road)
    if len(_TABLES) > 64:
        _TABLES.clear()
    _TABLES[id(road)] = tables
    return tables


def _lane_model_applies(road, x, y, heading, lane, target) -> np.ndarray:
    """:func:`lane_model_applies` on arrays ``(H,)``."""
    s0, r0 = road.lane_coordinates(lane, x, y)
    err = (heading - road.heading_at(lane, s0) + np.pi) % (2 * np.pi) - np.pi
    changing = lane != target
    _, r_target = road.lane_coordinates(target, x, y)
    towards = np.sign(err) == np.sign(-r_target)  # heading turns towards the target lane's centre
    keep = np.abs(err) <= MAX_KEEP_HEADING
    change = changing & (np.abs(err) <= MAX_CHANGE_HEADING) & towards
    return (np.abs(r0) <= MAX_LANE_OFFSET) & (keep | change) & np.isfinite(err)


def envelopes_of(road, bounds: HVBounds, n_samples: int, dt: float, hv, x, y, heading, speed, lane, target,
                 length, width, crashed, impact_x, impact_y) -> Envelopes:
    """The :class:`Envelopes` of HVs given as arrays ``(H,)`` (of one scene or of many on the same road)."""
    tables = _tables(road)
    lane = np.asarray(lane, dtype=np.int64)
    target = np.asarray(target, dtype=np.int64)
    s0, r0 = road.lane_coordinates(lane, x, y)
    changes = int(bool(bounds.lane_changes))
    # an HV that changes lane heads up to LANE_CHANGE_HEADING off its lane (highway-env's heading command)
    turning = tables.turning[changes, lane, target]
    cos_theta = np.cos(np.minimum(bounds.heading_tolerance + tables.slope[lane]
                                  + np.where(turning, LANE_CHANGE_HEADING, 0.0), 1.5))
    live = ~np.asarray(crashed, dtype=bool)
    kept = _lane_model_applies(road, x, y, heading, lane, target)  # the others: anywhere their speed takes them
    v0 = np.maximum(speed, 0.0)
    s_lo, s_hi = distance_envelope(v0, n_samples, dt, bounds, cos_theta)
    t = np.arange(n_samples) * dt
    v_low, v_high = speed_envelope(v0, t, bounds)
    # a crashed HV brakes (a = -v each frame): no farther than v0 t
    s_hi = np.where(live[:, None], s_hi, np.maximum(s_hi, v0[:, None] * t[None, :]))
    grow = np.hypot(length, width) / 2
    impact = np.hypot(impact_x, impact_y)
    impact = np.where(np.isfinite(impact), impact, 0.0)  # a pending impact moves the HV at its next frame
    ra = np.minimum(r0, tables.offset_lo[changes, lane, target]) - bounds.lateral_tolerance
    rb = np.maximum(r0, tables.offset_hi[changes, lane, target]) + bounds.lateral_tolerance
    return Envelopes(np.asarray(hv), lane, s0, r0, s_lo, s_hi, ra, rb, grow, v_low, v_high,
                     live & kept & (impact == 0), impact, np.asarray(x, dtype=float), np.asarray(y, dtype=float))


def envelopes(scene: Scene, bounds: HVBounds, n_samples: int, dt: float) -> Envelopes:
    """The HVs' :class:`Envelopes` over ``n_samples`` samples ``dt`` seconds apart (module docstring)."""
    h = scene.hv_indices
    return envelopes_of(scene.road, bounds, n_samples, dt, h, scene.x[h], scene.y[h], scene.heading[h],
                        scene.speed[h], scene.lane[h], scene.target_lane[h], scene.length[h], scene.width[h],
                        scene.crashed[h], scene.impact_x[h], scene.impact_y[h])


def _sine_range(amp, w, phase, p, q) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_sine_offset_range` on arrays (at most two critical points per piece: pieces are far shorter
    than half a period, which :func:`occupancy_boxes` checks)."""
    a, b = amp * np.sin(w * p + phase), amp * np.sin(w * q + phase)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    u, v = np.minimum(w * p + phase, w * q + phase), np.maximum(w * p + phase, w * q + phase)
    first = np.ceil((u - math.pi / 2) / math.pi)
    live = (w != 0) & (amp != 0)
    for m in (first, first + 1):
        at = m * math.pi + math.pi / 2
        inside = live & (at <= v)
        value = amp * np.sin(at)
        lo, hi = np.where(inside, np.minimum(lo, value), lo), np.where(inside, np.maximum(hi, value), hi)
    return lo, hi


def occupancy_boxes(road, bounds: HVBounds, env: Envelopes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The occupancy boxes of HVs with envelopes ``env`` (module docstring, steps 4, 5 and 7): boxes ``(N, 5)``,
    the HV of each (``env.hv``'s entries) and its interval, ordered HV by HV (as ``env.hv`` is), interval by
    interval. Array operations per lane of the road's piece trees, not per HV or interval."""
    tables = _tables(road)
    h, t1 = env.s_lo.shape
    t = t1 - 1
    k = np.arange(t)
    parts = []  # (boxes (M, 5), hv position (M,), interval (M,))
    astray = np.flatnonzero(~env.lane_model)
    if astray.size:
        side = 2 * env.reach_half_side()[astray]  # (A, T)
        boxes = np.zeros((astray.size, t, 5))
        boxes[..., 0], boxes[..., 1] = env.x[astray][:, None], env.y[astray][:, None]
        boxes[..., 3] = boxes[..., 4] = side
        parts.append((boxes.reshape(-1, 5), np.repeat(astray, t), np.tile(k, astray.size)))
    tol = bounds.lateral_tolerance
    for root in np.unique(env.lane[env.lane_model]).tolist():
        mine = np.flatnonzero(env.lane_model & (env.lane == root))  # (G,)
        ra, rb, grow = env.ra[mine][:, None], env.rb[mine][:, None], env.grow[mine][:, None]  # (G, 1)
        sa_nodes, sb_nodes, on_nodes = [], [], []
        for node_lane, parent, _depth in tables.trees[root]:
            if parent < 0:
                sa = env.s0[mine][:, None] + env.s_lo[mine][:, :-1]  # (G, T) the intervals' s-ranges
                sb = env.s0[mine][:, None] + env.s_hi[mine][:, 1:]
                on = np.ones(sa.shape, dtype=bool)
            else:  # past its parent's end (_pieces): s measured afresh on the continuing lane
                length = float(road.length[tables.trees[root][parent][0]])
                p_sa, p_sb, p_on = sa_nodes[parent], sb_nodes[parent], on_nodes[parent]
                on = None if p_on is None else p_on & (p_sb > length)
                if on is not None and on.any():
                    sa = np.maximum(p_sa - length, 0.0) - JUNCTION_SLACK
                    sb = p_sb - length + JUNCTION_SLACK
                else:  # no HV runs past its parent's end: nor past its own
                    on = sa = sb = None
            sa_nodes.append(sa)
            sb_nodes.append(sb)
            on_nodes.append(on)
            if on is None:
                continue
            lo, hi = (ra, rb) if node_lane == root else (-np.abs(ra) - tol, np.abs(rb) + tol)
            g, kk = np.nonzero(on)
            p_lo, p_hi = np.broadcast_to(lo, on.shape)[g, kk], np.broadcast_to(hi, on.shape)[g, kk]
            pa, pb, pg = sa[g, kk], sb[g, kk], grow[g, 0]
            if road.amplitude[node_lane] == 0:
                off_lo = off_hi = np.zeros(len(g))
                p_a, p_b, owner, interval = pa, pb, g, kk
            else:  # pieces of at most SINE_PIECE m: n of them on [sa, sb], the last ending at sb exactly
                amp, w, ph = (float(road.amplitude[node_lane]), float(road.pulsation[node_lane]),
                              float(road.phase[node_lane]))
                if w * SINE_PIECE >= math.pi:
                    raise ValueError("road: a sine lane's period is too short for the occupancy's pieces")
                n = np.maximum(1, np.ceil((pb - pa) / SINE_PIECE)).astype(np.int64)
                rep = np.repeat(np.arange(len(g)), n)
                i = np.arange(rep.size) - np.repeat(np.cumsum(n) - n, n)  # piece index within its range
                step = (pb - pa)[rep] / n[rep]
                p_a = pa[rep] + step * i
                p_b = np.where(i == n[rep] - 1, pb[rep], pa[rep] + step * (i + 1))
                off_lo, off_hi = _sine_range(amp, w, ph, p_a, p_b)
                p_lo, p_hi, pg, owner, interval = p_lo[rep], p_hi[rep], pg[rep], g[rep], kk[rep]
            ux, uy = road.direction[node_lane]
            nx, ny = road.lateral[node_lane]
            x0, y0 = road.start[node_lane]
            sc, rc = (p_a + p_b) / 2, (p_lo + off_lo + p_hi + off_hi) / 2
            boxes = np.stack([x0 + sc * ux + rc * nx, y0 + sc * uy + rc * ny,
                              np.full(len(sc), float(road.heading[node_lane])), (p_b - p_a) + 2 * pg,
                              (p_hi + off_hi) - (p_lo + off_lo) + 2 * pg], axis=-1)
            parts.append((boxes, mine[owner], interval))
    if not parts:
        return np.zeros((0, 5)), np.zeros(0, np.int64), np.zeros(0, np.int64)
    boxes = np.concatenate([b for b, _, _ in parts])
    pos = np.concatenate([o for _, o, _ in parts])
    interval = np.concatenate([i for _, _, i in parts])
    order = np.argsort(pos * t + interval, kind="stable")  # HV by HV, interval by interval
    return boxes[order], np.asarray(env.hv)[pos[order]], interval[order]


def occupancy(scene: Scene, bounds: HVBounds, n_samples: int, dt: float) -> Occupancy:
    """The HVs' occupancy boxes over the ``n_samples - 1`` intervals of ``dt`` seconds (module docstring)."""
    hvs = scene.hv_indices
    if not len(hvs) or n_samples < 2:
        return Occupancy(np.zeros((0, 5)), np.zeros(0, np.int64), np.zeros(0, np.int64), max(n_samples - 1, 0),
                         bounds)
    boxes, owner, interval = occupancy_boxes(scene.road, bounds, envelopes(scene, bounds, n_samples, dt))
    return Occupancy(boxes, owner.astype(np.int64), interval.astype(np.int64), n_samples - 1, bounds)


def occupancy_reference(scene: Scene, bounds: HVBounds, n_samples: int, dt: float) -> Occupancy:
    """The occupancy HV by HV and interval by interval, as the module docstring builds it (:func:`_pieces`,
    :func:`_lane_boxes`): the readable statement :func:`occupancy` is tested against, box for box."""
    road = scene.road
    hvs = scene.hv_indices
    if not len(hvs) or n_samples < 2:
        return Occupancy(np.zeros((0, 5)), np.zeros(0, np.int64), np.zeros(0, np.int64), max(n_samples - 1, 0),
                         bounds)
    lanes = scene.lane[hvs]
    s0, r0 = road.lane_coordinates(lanes, scene.x[hvs], scene.y[hvs])
    slopes = np.array([lane_slope(road, int(lane)) for lane in lanes])
    reach = [reachable_lanes(road, int(lane), int(scene.target_lane[i]), bounds.lane_changes)
             for lane, i in zip(lanes, hvs)]
    # an HV that changes lane heads up to LANE_CHANGE_HEADING off its lane (highway-env's heading command)
    turning = np.array([len(r) > 1 for r in reach])
    cos_theta = np.cos(np.minimum(bounds.heading_tolerance + slopes + np.where(turning, LANE_CHANGE_HEADING, 0.0),
                                  1.5))
    live = ~scene.crashed[hvs]
    kept = lane_model_applies(scene, bounds)  # (H,) the others: anywhere their speed can take them
    v0 = np.maximum(scene.speed[hvs], 0.0)
    s_lo, s_hi = distance_envelope(v0, n_samples, dt, bounds, cos_theta)
    # a crashed HV brakes (a = -v each frame): no farther than v0 t
    t = np.arange(n_samples) * dt
    s_hi = np.where(live[:, None], s_hi, np.maximum(s_hi, v0[:, None] * t[None, :]))
    grow = np.hypot(scene.length[hvs], scene.width[hvs]) / 2
    boxes, owner, interval = [], [], []
    impact = np.hypot(scene.impact_x[hvs], scene.impact_y[hvs])
    impact = np.where(np.isfinite(impact), impact, 0.0)  # a pending impact moves the HV at its next frame
    for j, i in enumerate(hvs):
        lane = int(lanes[j])
        if not (live[j] and kept[j] and impact[j] == 0):
            # astray (step 7), crashed (it brakes with a = -v: no farther than v0 t) or hit: within reach of
            # where it is, in any direction
            for k in range(n_samples - 1):
                side = 2 * (float(s_hi[j, k + 1]) + impact[j] + grow[j])
                boxes.append([scene.x[i], scene.y[i], 0.0, side, side])
                owner.append(i)
                interval.append(k)
            continue
        offsets = [float(r0[j]), 0.0]
        for other in reach[j]:
            if other != lane:  # the other lane's centre in this lane's frame (lanes of a road are parallel)
                ox, oy = road.start[other]
                offsets.append(float(road.lane_coordinates(np.array(lane), ox, oy)[1]))
        ra = min(offsets) - bounds.lateral_tolerance
        rb = max(offsets) + bounds.lateral_tolerance
        sa_all, sb_all = s0[j] + s_lo[j, :-1], s0[j] + s_hi[j, 1:]  # (T,) the intervals' s-ranges
        if road.amplitude[lane] == 0 and sb_all[-1] <= road.length[lane]:  # one straight piece per interval
            ux, uy = road.direction[lane]
            nx, ny = road.lateral[lane]
            x0, y0 = road.start[lane]
            sc, rc = (sa_all + sb_all) / 2, (ra + rb) / 2
            t_int = n_samples - 1
            boxes += np.stack([x0 + sc * ux + rc * nx, y0 + sc * uy + rc * ny,
                               np.full(t_int, float(road.heading[lane])), (sb_all - sa_all) + 2 * grow[j],
                               np.full(t_int, (rb - ra) + 2 * grow[j])], axis=-1).tolist()
            owner += [i] * t_int
            interval += list(range(t_int))
            continue
        for k in range(n_samples - 1):
            sa, sb = float(s0[j] + s_lo[j, k]), float(s0[j] + s_hi[j, k + 1])
            for piece_lane, pa, pb in _pieces(road, lane, sa, sb):
                piece_ra, piece_rb = (ra, rb) if piece_lane == lane else (
                    -abs(ra) - bounds.lateral_tolerance, abs(rb) + bounds.lateral_tolerance)
                for box in _lane_boxes(road, piece_lane, pa, pb, piece_ra, piece_rb, float(grow[j])):
                    boxes.append(box)
                    owner.append(i)
                    interval.append(k)
    return Occupancy(np.array(boxes, dtype=float).reshape(-1, 5), np.array(owner, np.int64),
                     np.array(interval, np.int64), n_samples - 1, bounds)


def interval_boxes(cav_states: np.ndarray, length: np.ndarray, width: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The midpoint boxes ``(..., T, 5)`` of trajectories ``cav_states (..., T + 1, 4)`` and the radius
    ``(..., T)`` within which every box of each interval lies (module docstring, step 6)."""
    x, y, h = cav_states[..., 0], cav_states[..., 1], cav_states[..., 2]
    dx, dy = np.diff(x, axis=-1), np.diff(y, axis=-1)
    dh = np.diff(h, axis=-1)
    half_diag = (np.hypot(length, width) / 2)[..., None]
    mid = np.stack([x[..., :-1] + dx / 2, y[..., :-1] + dy / 2, h[..., :-1] + dh / 2,
                    np.broadcast_to(np.asarray(length, float)[..., None], dx.shape),
                    np.broadcast_to(np.asarray(width, float)[..., None], dx.shape)], axis=-1)
    rho = np.hypot(dx, dy) / 2 + 2 * half_diag * np.sin(np.minimum(np.abs(dh) / 4, np.pi / 2))
    return mid, rho


def _box_terms(boxes: np.ndarray, take: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """What :func:`~shieldpis.geometry.sat.separation` computes of each box (x, y, cos, sin, half length, half
    width), of ``boxes (..., M, 5)``, then the entries ``take`` of the M axis (the same values as of the
    gathered boxes)."""
    terms = (boxes[..., 0], boxes[..., 1], np.cos(boxes[..., 2]), np.sin(boxes[..., 2]), boxes[..., 3] / 2,
             boxes[..., 4] / 2)
    return terms if take is None else tuple(t[..., take] for t in terms)


def _separation_of(a: tuple, b: tuple) -> np.ndarray:
    """:func:`~shieldpis.geometry.sat.separation` from :func:`_box_terms` (the same expression, bit for bit)."""
    xa, ya, ca, sa, la, wa = a
    xb, yb, cb, sb, lb, wb = b
    dx, dy = xb - xa, yb - ya
    cos_d = np.abs(ca * cb + sa * sb)
    sin_d = np.abs(sa * cb - ca * sb)
    gaps = (
        np.abs(dx * ca + dy * sa) - la - (lb * cos_d + wb * sin_d),
        np.abs(-dx * sa + dy * ca) - wa - (lb * sin_d + wb * cos_d),
        np.abs(dx * cb + dy * sb) - lb - (la * cos_d + wa * sin_d),
        np.abs(-dx * sb + dy * cb) - wb - (la * sin_d + wa * cos_d),
    )
    return np.maximum(np.maximum(gaps[0], gaps[1]), np.maximum(gaps[2], gaps[3]))


def clearances(occ: Occupancy, cav_states: np.ndarray, length: np.ndarray, width: np.ndarray,
               n_vehicles: int) -> np.ndarray:
    """Lower bounds on the distance [m] between each CAV and each vehicle's occupancy, per sample:
    ``(..., C, V, T + 1)`` for CAV trajectories ``cav_states (..., C, T + 1, 4)`` (sizes ``(C,)``); sample k
    takes the intervals k - 1 and k; +inf for vehicles without occupancy (CAVs, absent HVs)."""
    lead = cav_states.shape[:-2]
    t1 = cav_states.shape[-2]
    out = np.full(lead + (n_vehicles, t1 - 1), np.inf)
    if len(occ.boxes):
        mid, rho = interval_boxes(cav_states, length, width)  # (..., C, T, 5), (..., C, T)
        # separation(mid[..., occ.interval, :], occ.boxes), its terms computed once per box and gathered
        gap = _separation_of(_box_terms(mid, occ.interval), occ.terms()) - rho[..., occ.interval]  # (..., C, N)
        cols = occ.hv * (t1 - 1) + occ.interval  # grouped: occupancy() emits the boxes HV by HV, interval by interval
        starts = np.flatnonzero(np.r_[True, cols[1:] != cols[:-1]])
        if np.all(np.diff(cols[starts]) > 0):
            flat = out.reshape(lead + (n_vehicles * (t1 - 1),))
            flat[..., cols[starts]] = np.minimum.reduceat(gap, starts, axis=-1)
        else:  # boxes in another order: one minimum at a time
            flat = out.reshape(-1, n_vehicles * (t1 - 1))
            for row, g in zip(flat, gap.reshape(-1, gap.shape[-1])):
                np.minimum.at(row, cols, g)
    per_sample = np.full(lead + (n_vehicles, t1), np.inf)
    per_sample[..., :-1] = out
    per_sample[..., 1:] = np.minimum(per_sample[..., 1:], out)
    return per_sample


def nominal_states_of(road, x, y, heading, speed, lane, crashed, n_samples: int, dt: float) -> np.ndarray:
    """:func:`nominal_hv_states` of HVs given as arrays ``(H,)``: ``(H, T + 1, 4)``."""
    out = np.empty((len(x), n_samples, 4))
    if not len(x):
        return out
    s0, r0 = road.lane_coordinates(lane, x, y)
    v0 = np.maximum(speed, 0.0)
    t = np.arange(n_samples) * dt
    live = ~np.asarray(crashed, dtype=bool)
    s = s0[:, None] + np.where(live, v0, 0.0)[:, None] * t[None, :]
    pos = road.position(lane[:, None], s, r0[:, None])
    out[..., 0], out[..., 1] = pos[..., 0], pos[..., 1]
    out[..., 2] = road.heading_at(lane[:, None], s)
    out[..., 3] = np.where(live, v0, 0.0)[:, None]
    out[:, 0] = np.stack([x, y, heading, speed], -1)
    return out


def nominal_hv_states(scene: Scene, n_samples: int, dt: float) -> np.ndarray:
    """A member of the occupancy, reported as the HVs' trajectories ``(H, T + 1, 4)``: along the lane at
    the current speed (clipped at 0) and lateral offset, with the lane's heading."""
    h = scene.hv_indices
    return nominal_states_of(scene.road, scene.x[h], scene.y[h], scene.heading[h], scene.speed[h], scene.lane[h],
                             scene.crashed[h], n_samples, dt)


__all__ = ["Envelopes", "HVBounds", "Occupancy", "clearances", "distance_envelope", "envelopes", "envelopes_of",
           "interval_boxes", "nominal_hv_states", "nominal_states_of", "occupancy", "occupancy_boxes",
           "speed_envelope"]
