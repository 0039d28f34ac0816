"""Lane geometry of highway-env's straight and sine lanes, vectorised over points and lanes.

A :class:`Road` is an ordered set of lanes (each keyed by highway-env's lane index ``(from, to, id)``) and
the static obstacles on it. Every query takes arrays of points and answers for all of them in one call:

- :meth:`Road.position` / :meth:`Road.heading_at`: lane coordinates -> world frame;
- :meth:`Road.local_coordinates`: world frame -> ``(s, r)`` on a given lane (per point);
- :meth:`Road.closest_lane`: highway-env's ``RoadNetwork.get_closest_lane_index`` for many points at once;
- :meth:`Road.next_lane`, :meth:`Road.side_lanes`: the road graph, as ``RoadNetwork`` walks it.

The formulas are highway-env 1.12.1's (``highway_env/road/lane.py``):

    StraightLane:  p(s, r) = start + s d + r n,          d = (end - start)/|end - start|, n = (-d_y, d_x)
                   s = (p - start) . d,  r = (p - start) . n,  heading psi = atan2(d_y, d_x)
    SineLane:      p(s, r) = start + s d + (r + A sin(w s + phi)) n
                   s as straight, r = r_straight - A sin(w s + phi),  psi(s) = psi + atan(A w cos(w s + phi))

Lanes are stored in the iteration order of highway-env's ``RoadNetwork.graph`` (by origin node in order of
first appearance, then destination, then id), so ties in :meth:`closest_lane` break as highway-env's
``argmin`` breaks them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from shieldpis.rounding import dot

LaneKey = tuple[str, str, int]

LANE_WIDTH = 4.0  # [m] highway-env AbstractLane.DEFAULT_WIDTH
VEHICLE_LENGTH = 5.0  # [m] highway-env AbstractLane.VEHICLE_LENGTH, used by on_lane / after_end
OBSTACLE_SIZE = 2.0  # [m] highway-env RoadObject.LENGTH = WIDTH

# highway-env LineType values
LINE_NONE, LINE_STRIPED, LINE_CONTINUOUS, LINE_CONTINUOUS_LINE = 0, 1, 2, 3


@dataclass(frozen=True)
class Lane:
    """One lane: a straight segment, optionally with a sinusoidal lateral offset (highway-env SineLane)."""

    key: LaneKey
    start: tuple[float, float]
    end: tuple[float, float]
    width: float = LANE_WIDTH
    forbidden: bool = False
    speed_limit: float = 20.0
    line_types: tuple[int, int] = (LINE_STRIPED, LINE_STRIPED)
    kind: str = "straight"  # "straight" | "sine"
    amplitude: float = 0.0  # [m]    sine only
    pulsation: float = 0.0  # [rad/m] sine only
    phase: float = 0.0  # [rad]  sine only

    def to_dict(self) -> dict:
        d = {
            "from": self.key[0],
            "to": self.key[1],
            "id": self.key[2],
            "type": self.kind,
            "start": list(self.start),
            "end": list(self.end),
            "width": self.width,
            "forbidden": self.forbidden,
            "speed_limit": self.speed_limit,
            "line_types": list(self.line_types),
        }
        if self.kind == "sine":
            d.update(amplitude=self.amplitude, pulsation=self.pulsation, phase=self.phase)
        return d


@dataclass(frozen=True)
class Obstacle:
    """A static box on the road (highway-env ``Obstacle``): centre, heading, size."""

    x: float
    y: float
    heading: float = 0.0
    length: float = OBSTACLE_SIZE
    width: float = OBSTACLE_SIZE

    def to_dict(self) -> dict:
        return {"x": self.x, "y": self.y, "heading": self.heading, "length": self.length, "width": self.width}


def _wrap_to_pi(angle: np.ndarray) -> np.ndarray:
    """highway-env ``utils.wrap_to_pi``: ((a + pi) mod 2 pi) - pi."""
    return ((angle + np.pi) % (2 * np.pi)) - np.pi


@dataclass(frozen=True, eq=False)
class Road:
    """Lanes and static obstacles, with vectorised geometry. Build with :meth:`preset`, :meth:`from_lanes`,
    :meth:`from_dict` or :meth:`from_highway_env`."""

    lanes: tuple[Lane, ...]
    obstacles: tuple[Obstacle, ...] = ()
    name: str | None = None  # preset name, when the road is one
    # derived arrays, (L,) or (L, 2); filled in __post_init__
    start: np.ndarray = field(init=False, repr=False)
    direction: np.ndarray = field(init=False, repr=False)
    lateral: np.ndarray = field(init=False, repr=False)
    length: np.ndarray = field(init=False, repr=False)
    width: np.ndarray = field(init=False, repr=False)
    heading: np.ndarray = field(init=False, repr=False)
    amplitude: np.ndarray = field(init=False, repr=False)
    pulsation: np.ndarray = field(init=False, repr=False)
    phase: np.ndarray = field(init=False, repr=False)
    forbidden: np.ndarray = field(init=False, repr=False)
    obstacle_boxes: np.ndarray = field(init=False, repr=False)  # (O, 5): x, y, heading, length, width
    speed_limit: np.ndarray = field(init=False, repr=False)
    # graph tables, (L,) lane indices: the lane a LANE_LEFT / LANE_RIGHT command aims at (id -/+ 1 clipped to
    # the road, so the lane itself at the edge); the MOBIL side lanes (id -/+ 1, or -1 when there is none)
    command_left: np.ndarray = field(init=False, repr=False)
    command_right: np.ndarray = field(init=False, repr=False)
    side_left: np.ndarray = field(init=False, repr=False)
    side_right: np.ndarray = field(init=False, repr=False)
    # next-lane candidates (L, K), in the order highway-env's next_lane considers them; -1 pads
    next_candidates: np.ndarray = field(init=False, repr=False)
    road_group: np.ndarray = field(init=False, repr=False)  # (L,) one id per road (from, to)

    def __post_init__(self) -> None:
        if not self.lanes:
            raise ValueError("road.lanes: a road needs at least one lane")
        keys = [lane.key for lane in self.lanes]
        if len(set(keys)) != len(keys):
            raise ValueError("road.lanes: duplicate lane index")
        if keys != _graph_order(keys):
            raise ValueError("road.lanes: lanes must be in road-graph order; build the road with Road.from_lanes")
        start = np.array([lane.start for lane in self.lanes], dtype=float)
        end = np.array([lane.end for lane in self.lanes], dtype=float)
        delta = end - start
        length = np.sqrt(dot((delta[:, 0], delta[:, 1]), (delta[:, 0], delta[:, 1])))  # np.linalg.norm, lane by lane
        if np.any(length <= 0):
            raise ValueError("road.lanes: a lane has zero length")
        direction = (end - start) / length[:, None]
        sine = np.array([lane.kind == "sine" for lane in self.lanes])
        values = {
            "start": start,
            "direction": direction,
            "lateral": np.stack([-direction[:, 1], direction[:, 0]], axis=1),
            "length": length,
            "width": np.array([lane.width for lane in self.lanes], dtype=float),
            "heading": np.arctan2(end[:, 1] - start[:, 1], end[:, 0] - start[:, 0]),
            "amplitude": np.where(sine, [lane.amplitude for lane in self.lanes], 0.0),
            "pulsation": np.where(sine, [lane.pulsation for lane in self.lanes], 0.0),
            "phase": np.where(sine, [lane.phase for lane in self.lanes], 0.0),
            "forbidden": np.array([lane.forbidden for lane in self.lanes], dtype=bool),
            "obstacle_boxes": np.array(
                [[o.x, o.y, o.heading, o.length, o.width] for o in self.obstacles], dtype=float
            ).reshape(-1, 5),
        }
        for name, value in values.items():
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        index = {k: i for i, k in enumerate(keys)}
        object.__setattr__(self, "_index", index)
        object.__setattr__(self, "_sine", sine)
        object.__setattr__(self, "_any_sine", bool(sine.any()))
        object.__setattr__(self, "_along_x", bool(np.all(direction == np.array([1.0, 0.0]))))
        object.__setattr__(self, "_all_lanes", np.arange(len(self.lanes)))
        object.__setattr__(self, "_sine_lanes", np.flatnonzero(sine))
        groups: dict = {}  # straight lanes by the bits of their (constant) heading
        for i in np.flatnonzero(~sine):
            groups.setdefault(values["heading"][i].tobytes(), []).append(i)
        object.__setattr__(self, "_straight_groups", tuple(
            (values["heading"][cols[0]], np.array(cols)) for cols in groups.values()))
        # amplitude * pulsation, the factor of heading_at's slope (the product it forms first, left to right)
        object.__setattr__(self, "_slope_scale", values["amplitude"] * values["pulsation"])
        for name, value in (("_sx", start[:, 0]), ("_sy", start[:, 1]), ("_dx", direction[:, 0]),
                            ("_dy", direction[:, 1]), ("_nx", -direction[:, 1]), ("_ny", direction[:, 0])):
            object.__setattr__(self, name, value.copy())

        tables = _graph_tables(keys, index)
        tables["speed_limit"] = np.array([lane.speed_limit for lane in self.lanes], dtype=float)
        for name, value in tables.items():
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    # ---------------------------------------------------------------- construction and serialisation

    @classmethod
    def from_lanes(
        cls, lanes: Iterable[Lane], obstacles: Iterable[Obstacle] = (), name: str | None = None
    ) -> Road:
        """A road from lanes in any order (they are sorted into road-graph order by first appearance)."""
        lanes = list(lanes)
        order = _graph_order([lane.key for lane in lanes])
        by_key = {lane.key: lane for lane in lanes}
        return cls(tuple(by_key[k] for k in order), tuple(obstacles), name)

    @classmethod
    def preset(cls, name: str) -> Road:
        """A named road: ``paper-merge`` (the MAPPO-PIS merge scenario)."""
        try:
            return PRESETS[name]()
        except KeyError:
            raise ValueError(f"road: unknown road preset {name!r} (known: {sorted(PRESETS)})") from None

    def to_dict(self) -> dict | str:
        """The preset name if this road is one, else ``{"lanes": [...], "obstacles": [...]}``."""
        if self.name is not None:
            return self.name
        return {
            "lanes": [lane.to_dict() for lane in self.lanes],
            "obstacles": [o.to_dict() for o in self.obstacles],
        }

    @classmethod
    def from_dict(cls, data: dict | str, field_name: str = "road") -> Road:
        """Inverse of :meth:`to_dict`; raises ``ValueError`` naming the offending field."""
        from shieldpis._validate import parse_road

        return parse_road(data, field_name)

    @classmethod
    def from_highway_env(cls, road) -> Road:
        """Read a highway-env ``Road`` (or ``RoadNetwork``) made of StraightLane and SineLane lanes.

        The result carries the preset name when its geometry equals a preset exactly."""
        from highway_env.road.lane import SineLane, StraightLane
        from highway_env.vehicle.objects import Landmark

        network = getattr(road, "network", road)
        lanes = []
        for _from, to_dict in network.graph.items():
            for _to, lane_list in to_dict.items():
                for _id, hl in enumerate(lane_list):
                    key = (str(_from), str(_to), int(_id))
                    if type(hl) not in (StraightLane, SineLane):
                        raise ValueError(
                            f"road: lane {key} is a {type(hl).__name__}; only StraightLane and SineLane are supported"
                        )
                    common = {
                        "key": key,
                        "start": (float(hl.start[0]), float(hl.start[1])),
                        "end": (float(hl.end[0]), float(hl.end[1])),
                        "width": float(hl.width),
                        "forbidden": bool(hl.forbidden),
                        "speed_limit": float(hl.speed_limit) if hl.speed_limit is not None else 20.0,
                        "line_types": tuple(int(t) for t in hl.line_types),
                    }
                    if isinstance(hl, SineLane):
                        lanes.append(
                            Lane(
                                kind="sine",
                                amplitude=float(hl.amplitude),
                                pulsation=float(hl.pulsation),
                                phase=float(hl.phase),
                                **common,
                            )
                        )
                    else:
                        lanes.append(Lane(**common))
        obstacles = []
        for obj in getattr(road, "objects", []):
            if isinstance(obj, Landmark) or not getattr(obj, "collidable", True):
                continue
            obstacles.append(
                Obstacle(
                    float(obj.position[0]),
                    float(obj.position[1]),
                    float(obj.heading),
                    float(obj.LENGTH),
                    float(obj.WIDTH),
                )
            )
        return as_preset(cls(tuple(lanes), tuple(obstacles)))

    def to_highway_env(self, np_random: np.random.Generator | None = None, **road_kwargs):
        """A highway-env ``Road`` with the same lanes and obstacles (no vehicles)."""
        from highway_env.road.lane import SineLane, StraightLane
        from highway_env.road.road import Road as HERoad
        from highway_env.road.road import RoadNetwork
        from highway_env.vehicle.objects import Obstacle as HEObstacle

        net = RoadNetwork()
        for lane in self.lanes:
            kwargs = {
                "width": lane.width,
                "line_types": list(lane.line_types),
                "forbidden": lane.forbidden,
                "speed_limit": lane.speed_limit,
            }
            if lane.kind == "sine":
                hl = SineLane(lane.start, lane.end, lane.amplitude, lane.pulsation, lane.phase, **kwargs)
            else:
                hl = StraightLane(lane.start, lane.end, **kwargs)
            net.add_lane(lane.key[0], lane.key[1], hl)
        road = HERoad(network=net, np_random=np_random, **road_kwargs)
        for o in self.obstacles:
            obstacle = HEObstacle(road, [o.x, o.y], heading=o.heading)
            obstacle.LENGTH, obstacle.WIDTH = o.length, o.width
            obstacle.diagonal = math.hypot(o.length, o.width)
            road.objects.append(obstacle)
        return road

    def same_geometry(self, other: Road) -> bool:
        """Equal lanes and obstacles (names aside)."""
        return self.lanes == other.lanes and self.obstacles == other.obstacles

    def __eq__(self, other: object) -> bool:
        # the name is a label: two roads with the same lanes and obstacles are the same road
        return isinstance(other, Road) and self.same_geometry(other)

    def __hash__(self) -> int:
        return hash((self.lanes, self.obstacles))

    # ---------------------------------------------------------------- lane indices

    @property
    def n_lanes(self) -> int:
        return len(self.lanes)

    @property
    def lane_keys(self) -> tuple[LaneKey, ...]:
        return tuple(lane.key for lane in self.lanes)

    def lane_index(self, key: Sequence) -> int:
        """Position of the lane ``(from, to, id)`` in :attr:`lanes`; ``KeyError`` if the road has none."""
        k = (str(key[0]), str(key[1]), int(key[2]))
        return self._index[k]

    def has_lane(self, key: Sequence) -> bool:
        try:
            self.lane_index(key)
        except (KeyError, TypeError, ValueError, IndexError):
            return False
        return True

    def side_lanes(self, lane: int) -> list[int]:
        """Lanes next to ``lane`` on the same road (id - 1, then id + 1), as highway-env's ``side_lanes``."""
        _from, _to, _id = self.lanes[lane].key
        out = []
        for other in (_id - 1, _id + 1):
            if (_from, _to, other) in self._index:
                out.append(self._index[(_from, _to, other)])
        return out

    def next_lane(self, lane: int, position: Sequence[float]) -> int:
        """highway-env ``RoadNetwork.next_lane`` without a route, for one vehicle (see :meth:`next_lane_many`)."""
        return int(self.next_lane_many(np.array([lane]), np.asarray(position, dtype=float)[None])[0])

    def next_lane_many(self, lane, points) -> np.ndarray:
        """highway-env ``RoadNetwork.next_lane`` (no route) for many (lane, position) pairs at once: ``lane
        (...)``, ``points (..., 2)``; the lane itself at a dead end.

        highway-env picks, among the roads leaving the lane's end node (in graph order), the one whose
        candidate lane is closest to the projected position, the first on ties; a road with as many lanes as
        the current one offers only the same id, another road its closest lane (first on ties). Both
        first-on-ties rules together are the first minimum over the candidates in that order."""
        lane = np.asarray(lane)
        points = np.asarray(points, dtype=float)
        s, _ = self.local_coordinates(lane, points)
        projected = self.position(lane, s, 0.0)  # (..., 2)
        cands = self.next_candidates[lane]  # (..., K)
        valid = cands >= 0
        safe = np.where(valid, cands, 0)
        cs, cr = self.local_coordinates(safe, projected[..., None, :])
        dist = np.abs(cr) + np.maximum(cs - self.length[safe], 0.0) + np.maximum(-cs, 0.0)
        dist = np.where(valid, dist, np.inf)
        best = np.take_along_axis(safe, np.argmin(dist, axis=-1)[..., None], axis=-1)[..., 0]
        return np.where(valid.any(axis=-1), best, lane)

    # ---------------------------------------------------------------- vectorised geometry

    def position(self, lane, s, r) -> np.ndarray:
        """World position ``(..., 2)`` of lane coordinates ``(s, r)`` on lanes ``lane`` (broadcast)."""
        lane = np.asarray(lane)
        s, r = np.asarray(s, dtype=float), np.asarray(r, dtype=float)
        r = r + self.amplitude[lane] * np.sin(self.pulsation[lane] * s + self.phase[lane])
        x = self._sx[lane] + s * self._dx[lane] + r * self._nx[lane]
        y = self._sy[lane] + s * self._dy[lane] + r * self._ny[lane]
        return np.stack(np.broadcast_arrays(x, y), axis=-1)

    def heading_at(self, lane, s) -> np.ndarray:
        """Lane heading [rad] at longitudinal coordinate ``s`` (broadcast)."""
        lane = np.asarray(lane)
        s = np.asarray(s, dtype=float)
        if lane is self._all_lanes:
            if not self._any_sine:  # straight lanes: a constant heading
                return np.broadcast_to(self.heading, np.broadcast_shapes(lane.shape, s.shape)).copy()
            if s.ndim and s.shape[-1] == lane.size:  # every lane: evaluate the sine lanes' columns only
                cols = self._sine_lanes
                out = np.broadcast_to(self.heading, s.shape).copy()
                slope = self._slope_scale[cols] * np.cos(self.pulsation[cols] * s[..., cols] + self.phase[cols])
                out[..., cols] = self.heading[cols] + np.arctan(slope)
                return out
        sine = self._sine[lane]
        if not (self._any_sine if lane is self._all_lanes else sine.any()):  # straight lanes: a constant heading
            return np.broadcast_to(self.heading[lane], np.broadcast_shapes(lane.shape, s.shape)).copy()
        pulsation = self.pulsation[lane]
        slope = self._slope_scale[lane] * np.cos(pulsation * s + self.phase[lane])
        heading = self.heading[lane]
        return np.where(sine, heading + np.arctan(slope), heading)

    def _heading_error_all(self, heading: np.ndarray, s: np.ndarray) -> np.ndarray:
        """``|wrap(heading[..., None] - heading_at(all lanes, s))|`` ``(..., L)`` [rad] for ``s (..., L)``, the
        heading term of :meth:`lane_distance`: straight lanes of one heading share one evaluation (the same
        subtraction and wrap, element by element)."""
        if np.shape(s)[:-1] != np.shape(heading) or np.shape(s)[-1:] != (self.n_lanes,):
            return np.abs(_wrap_to_pi(heading[..., None] - self.heading_at(self._all_lanes, s)))
        out = np.empty(np.shape(s))
        for value, cols in self._straight_groups:
            out[..., cols] = np.abs(_wrap_to_pi(heading - value))[..., None]
        cols = self._sine_lanes
        if cols.size:
            slope = self._slope_scale[cols] * np.cos(self.pulsation[cols] * s[..., cols] + self.phase[cols])
            out[..., cols] = np.abs(_wrap_to_pi(heading[..., None] - (self.heading[cols] + np.arctan(slope))))
        return out

    def lane_coordinates(self, lane, x, y) -> tuple[np.ndarray, np.ndarray]:
        """``(s, r)`` of points with coordinates ``x, y`` on lanes ``lane`` (all broadcast together)."""
        ex = x - self._sx[lane]
        ey = y - self._sy[lane]
        if self._along_x:  # every lane points along +x: d = (1, 0), n = (0, 1) make the dot products exact copies
            s, r = ex, ey
        else:  # StraightLane.local_coordinates: np.dot(delta, direction), rounded as numpy's dot
            s = dot((ex, ey), (self._dx[lane], self._dy[lane]))
            r = dot((ex, ey), (self._nx[lane], self._ny[lane]))
        if self._any_sine and lane is self._all_lanes and np.shape(s)[-1:] == lane.shape \
                and np.shape(r) == np.shape(s) and np.isfinite(s).all():
            # every lane, finite s: a straight lane's offset 0 sin(0 s + 0) is +0 and leaves r as it is, so the
            # offset is evaluated on the sine lanes' columns only (a non-finite s would make it NaN)
            cols = self._sine_lanes
            r[..., cols] = r[..., cols] - self.amplitude[cols] * np.sin(self.pulsation[cols] * s[..., cols]
                                                                         + self.phase[cols])
        elif self._any_sine and (lane is self._all_lanes or self._sine[lane].any()):  # straight: no sine offset
            r = r - self.amplitude[lane] * np.sin(self.pulsation[lane] * s + self.phase[lane])
        return s, r

    def local_coordinates(self, lane, points) -> tuple[np.ndarray, np.ndarray]:
        """``(s, r)`` of ``points (..., 2)`` on lanes ``lane (...)`` (broadcast)."""
        points = np.asarray(points, dtype=float)
        return self.lane_coordinates(lane, points[..., 0], points[..., 1])

    def local_coordinates_all(self, points) -> tuple[np.ndarray, np.ndarray]:
        """``(s, r)`` of ``points (..., 2)`` on every lane: two arrays ``(..., L)``."""
        points = np.asarray(points, dtype=float)
        return self.lane_coordinates(self._all_lanes, points[..., 0, None], points[..., 1, None])

    def lane_distance(self, points, headings=None, heading_weight: float = 1.0) -> np.ndarray:
        """highway-env ``distance_with_heading`` of every point to every lane, ``(..., L)``:
        ``|r| + max(s - length, 0) + max(-s, 0) [+ w |wrap(heading - lane heading(s))|]``."""
        s, r = self.local_coordinates_all(points)
        d = np.abs(r) + np.maximum(s - self.length, 0.0) + np.maximum(-s, 0.0)
        if headings is not None:
            angle = _wrap_to_pi(np.asarray(headings, dtype=float)[..., None] - self.heading_at(self._all_lanes, s))
            d = d + heading_weight * np.abs(angle)
        return d

    def closest_lane(self, points, headings=None) -> np.ndarray:
        """highway-env ``get_closest_lane_index`` for many points: lane indices ``(...)`` into :attr:`lanes`."""
        return np.argmin(self.lane_distance(points, headings), axis=-1)

    def on_lane(self, lane, points, margin: float = 0.0) -> np.ndarray:
        """highway-env ``on_lane``: ``|r| <= width/2 + margin`` and ``-5 <= s < length + 5``."""
        s, r = self.local_coordinates(lane, points)
        lane = np.asarray(lane)
        return (np.abs(r) <= self.width[lane] / 2 + margin) & (-VEHICLE_LENGTH <= s) & (
            s < self.length[lane] + VEHICLE_LENGTH
        )

    def is_reachable_from(self, lane, points) -> np.ndarray:
        """highway-env ``is_reachable_from``: not forbidden, ``|r| <= 2 width`` and ``0 <= s < length + 5``."""
        s, r = self.local_coordinates(lane, points)
        lane = np.asarray(lane)
        close = (np.abs(r) <= 2 * self.width[lane]) & (0 <= s) & (s < self.length[lane] + VEHICLE_LENGTH)
        return close & ~self.forbidden[lane]

    def after_end(self, lane, points) -> np.ndarray:
        """highway-env ``after_end``: ``s > length - 5/2``."""
        s, _ = self.local_coordinates(lane, points)
        return s > self.length[np.asarray(lane)] - VEHICLE_LENGTH / 2


def _graph_tables(keys: list[LaneKey], index: dict) -> dict[str, np.ndarray]:
    """Lane-change and next-lane lookup tables of a road graph (see the ``Road`` fields)."""
    size = {}
    for f, t, _ in keys:
        size[(f, t)] = size.get((f, t), 0) + 1
    destinations: dict[str, list[str]] = {}
    for f, t, _ in keys:
        if t not in destinations.setdefault(f, []):
            destinations[f].append(t)
    groups = {ft: g for g, ft in enumerate(dict.fromkeys((f, t) for f, t, _ in keys))}
    left, right, side_left, side_right, nexts = [], [], [], [], []
    for f, t, i in keys:
        n = size[(f, t)]
        left.append(index[(f, t, min(max(i - 1, 0), n - 1))])
        right.append(index[(f, t, min(max(i + 1, 0), n - 1))])
        side_left.append(index[(f, t, i - 1)] if i > 0 else -1)
        side_right.append(index[(f, t, i + 1)] if i < n - 1 else -1)
        cands = []
        for nt in destinations.get(t, []):
            m = size[(t, nt)]
            cands += [index[(t, nt, i)]] if m == n else [index[(t, nt, j)] for j in range(m)]
        nexts.append(cands)
    width = max(1, max(len(c) for c in nexts))
    table = np.full((len(keys), width), -1, dtype=np.int64)
    for row, cands in enumerate(nexts):
        table[row, : len(cands)] = cands
    as_int = lambda values: np.array(values, dtype=np.int64)  # noqa: E731
    return {"command_left": as_int(left), "command_right": as_int(right), "side_left": as_int(side_left),
            "side_right": as_int(side_right), "next_candidates": table,
            "road_group": as_int([groups[(f, t)] for f, t, _ in keys])}


def _graph_order(keys: Sequence[LaneKey]) -> list[LaneKey]:
    """Order lane keys as highway-env's nested ``graph[from][to][id]`` dict iterates them."""
    froms: dict[str, dict[str, list[int]]] = {}
    for f, t, i in keys:
        froms.setdefault(f, {}).setdefault(t, []).append(i)
    out = []
    for f, tos in froms.items():
        for t, ids in tos.items():
            out.extend((f, t, i) for i in sorted(ids))
    return out


# -------------------------------------------------------------------- presets

MERGE_ENDS = (220.0, 100.0, 100.0, 100.0)  # [m] ramp straight, converging sine, merge lane, after the merge
RAMP_Y = 10.5  # [m] ramp centre line before the converging section (4 + 4 + 2.5)
RAMP_AMPLITUDE = 3.25  # [m] amplitude of the converging sine lane
# [m/s] lane speed limit. highway-env 1.12.1's IDM clips an HV's target speed to its lane's limit (default
# 20 m/s); the 2021 code the paper ran had no such clip, and its HVs keep their 25-27 m/s: 30 never binds.
PAPER_SPEED_LIMIT = 30.0


def paper_merge() -> Road:
    """The MAPPO-PIS merge road (as the paper's code builds it).

    Main line ``a-b-c-d`` along y = 0 from x = 0 to 520; the ramp ``j-k`` at y = 10.5 for 0 <= x < 220, the
    converging sine ``k-b`` down to y = 4 at x = 320, the merge lane ``("b","c",1)`` at y = 4 for
    320 <= x < 420 (L = 100 m); a 2 x 2 m obstacle at (420, 4). Ramp, sine and merge lane are forbidden
    (nobody may change lane *into* them), so only ramp -> main line lane changes exist. Speed limit 30 m/s.
    """
    c, s, n = LINE_CONTINUOUS_LINE, LINE_STRIPED, LINE_NONE
    v = PAPER_SPEED_LIMIT
    before, converging, merge, after = MERGE_ENDS
    x_b, x_c = before + converging, before + converging + merge  # 320, 420
    y_low = RAMP_Y - RAMP_AMPLITUDE  # sine centre line y = 7.25
    lanes = [
        Lane(("a", "b", 0), (0.0, 0.0), (x_b, 0.0), line_types=(c, c), speed_limit=v),
        Lane(("b", "c", 0), (x_b, 0.0), (x_c, 0.0), line_types=(c, s), speed_limit=v),
        Lane(("c", "d", 0), (x_c, 0.0), (x_c + after, 0.0), line_types=(c, c), speed_limit=v),
        Lane(("j", "k", 0), (0.0, RAMP_Y), (before, RAMP_Y), forbidden=True, line_types=(c, c), speed_limit=v),
        Lane(
            ("k", "b", 0),
            (before, y_low),
            (x_b, y_low),
            forbidden=True,
            line_types=(c, c),
            speed_limit=v,
            kind="sine",
            amplitude=RAMP_AMPLITUDE,
            pulsation=2 * np.pi / (2 * converging),
            phase=np.pi / 2,
        ),
        Lane(("b", "c", 1), (x_b, LANE_WIDTH), (x_c, LANE_WIDTH), forbidden=True, line_types=(n, c), speed_limit=v),
    ]
    return Road.from_lanes(lanes, [Obstacle(x_c, LANE_WIDTH)], name="paper-merge")


PRESETS = {"paper-merge": paper_merge}


def as_preset(road: Road) -> Road:
    """The named preset when ``road`` has exactly its geometry, else ``road`` itself."""
    for make in PRESETS.values():
        preset = make()
        if road.same_geometry(preset):
            return preset
    return road
MERGE_LANE: LaneKey = ("b", "c", 1)
