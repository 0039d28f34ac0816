"""A traffic scene as arrays: the vehicles (CAVs and HVs), the road, and the actions the CAVs propose.

Scenes are what shields read and what the models roll out. They come from a file (``shieldpis.scene/1``,
see docs/formats.md), a dict, or a running highway-env environment (:meth:`Scene.from_highway_env`), and go back
to JSON exactly: ``Scene.from_json(scene.to_json()) == scene``.

Per-vehicle arrays, all of shape ``(V,)`` in the scene's vehicle order:

========================  ===========================================================================
``ids``                   unique names (tuple of str)
``is_cav``                True for a connected automated vehicle (an MDPVehicle driven by actions)
``x, y``                  box centre in highway-env's world frame [m]
``heading``               [rad]
``speed``                 [m/s]
``length, width``         box size [m]
``lane, target_lane``     indices into ``road.lanes``; they differ during a lane change
``target_speed``          speed set-point [m/s] (on ``cav_target_speeds`` for CAVs)
``style``                 0 normal (IDMVehicle), 1 aggressive, 2 timid (DefensiveVehicle); -1 for CAVs
``crashed``               highway-env's ``crashed`` flag
``lane_change_timer``     HVs: MOBIL timer [s] (highway-env ``timer``); NaN for CAVs
``delta``                 HVs: IDM acceleration exponent (highway-env ``DELTA``); NaN for CAVs
``impact_x, impact_y``    a collision displacement highway-env has computed but not yet applied (it is
                          applied, and the vehicle marked crashed, at its next step); NaN when none
========================  ===========================================================================
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shieldpis import _validate as v
from shieldpis._validate import SceneError
from shieldpis.road import Road

SCHEMA = "shieldpis.scene/1"
STYLES = ("normal", "aggressive", "timid")
KINDS = ("cav", "hv")
ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")  # highway-env DiscreteMetaAction order
IDLE = 1
CAV_TARGET_SPEEDS = (10.0, 15.0, 20.0, 25.0, 30.0)  # [m/s] MDPVehicle target speeds of the paper
DEFAULT_LENGTH, DEFAULT_WIDTH = 5.0, 2.0  # [m] highway-env Vehicle.LENGTH, WIDTH
IDM_DELTA = 4.0  # [] highway-env IDMVehicle.DELTA
LANE_CHANGE_DELAY = 1.0  # [s] highway-env IDMVehicle.LANE_CHANGE_DELAY
SPEED_LIMIT = 50.0  # [m/s] largest |speed| accepted in a file (highway-env clips at 40)
# Scene size limits, checked at load: a shield's decision on one interaction cluster grows faster than
# linearly with its CAVs and vehicles, and a scene above these is refused at once instead of running for
# minutes (or out of memory). Decision times measured at the limits: docs/guarantees.md, scripts/scene_limits.py.
MAX_VEHICLES = 64  # [] vehicles (CAVs and HVs) in one scene
MAX_CAVS = 16  # [] CAVs in one scene

_VEHICLE_KEYS = {"id", "kind", "style", "x", "y", "heading", "speed", "length", "width", "lane", "target_lane",
                 "target_speed", "crashed", "lane_change_timer", "delta", "impact"}
_SCENE_KEYS = {"schema", "road", "vehicles", "actions", "cav_target_speeds", "meta"}
_FLOAT_FIELDS = ("x", "y", "heading", "speed", "length", "width", "target_speed", "lane_change_timer", "delta",
                 "impact_x", "impact_y")


def default_lane_change_timer(x: float, y: float) -> float:
    """highway-env's initial MOBIL timer of an IDMVehicle at ``(x, y)``: ``(x + y) pi mod 1 s``."""
    return float((np.sum(np.array([x, y], dtype=np.float64)) * np.pi) % LANE_CHANGE_DELAY)


def snap_target_speed(speed: float, target_speeds=CAV_TARGET_SPEEDS) -> float:
    """MDPVehicle's set-point for a speed: the nearest of ``target_speeds`` (first on ties)."""
    grid = np.asarray(target_speeds, dtype=float)
    return float(grid[int(np.argmin(np.abs(grid - speed)))])


@dataclass(frozen=True, eq=False)
class Scene:
    """Vehicles as arrays, the road, the proposed CAV actions. See the module docstring for the fields.

    Build with :meth:`from_dict`, :meth:`from_json` or :meth:`from_highway_env`; the constructor checks
    every value and raises :class:`~shieldpis._validate.SceneError` (a ``ValueError``) naming the field.
    """

    road: Road
    ids: tuple[str, ...]
    is_cav: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    width: np.ndarray
    lane: np.ndarray
    target_lane: np.ndarray
    target_speed: np.ndarray
    style: np.ndarray
    crashed: np.ndarray
    lane_change_timer: np.ndarray
    delta: np.ndarray
    impact_x: np.ndarray
    impact_y: np.ndarray
    actions: Mapping[str, int] = field(default_factory=dict)
    cav_target_speeds: tuple[float, ...] = CAV_TARGET_SPEEDS
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.ids)
        set_ = object.__setattr__
        set_(self, "ids", tuple(self.ids))
        casts = {"is_cav": bool, "lane": np.int64, "target_lane": np.int64, "style": np.int64, "crashed": bool}
        for name in ("is_cav", *_FLOAT_FIELDS, "lane", "target_lane", "style", "crashed"):
            arr = np.array(getattr(self, name), dtype=casts.get(name, np.float64))
            if arr.shape != (n,):
                raise SceneError(name, f"must have shape ({n},), got {arr.shape}")
            arr.setflags(write=False)
            set_(self, name, arr)
        set_(self, "actions", dict(self.actions))
        set_(self, "cav_target_speeds", tuple(float(s) for s in self.cav_target_speeds))
        set_(self, "meta", dict(self.meta))
        self._check()

    def _check(self) -> None:
        _check_size(len(self.ids), int(np.sum(self.is_cav)))
        _check_speed_grid(self.cav_target_speeds)
        seen = set()
        for i, vid in enumerate(self.ids):
            f = f"vehicles[{i}]"
            v.string(vid, f"{f}.id")
            if vid in seen:
                raise SceneError(f"{f}.id", f"duplicate id {vid!r}")
            seen.add(vid)
            for name in _FLOAT_FIELDS:
                value = float(getattr(self, name)[i])
                if name in ("lane_change_timer", "delta") and self.is_cav[i]:
                    continue
                if name in ("impact_x", "impact_y"):
                    if math.isnan(self.impact_x[i]) != math.isnan(self.impact_y[i]):
                        raise SceneError(f"{f}.impact", "both components or none")
                    if math.isnan(value):
                        continue
                v.number(value, f"{f}.{name}", **_RANGES[name])
            for name in ("lane", "target_lane"):
                if not 0 <= getattr(self, name)[i] < self.road.n_lanes:
                    raise SceneError(f"{f}.{name}", f"no lane {int(getattr(self, name)[i])} on this road")
            if self.is_cav[i]:
                if self.style[i] != -1:
                    raise SceneError(f"{f}.style", "a CAV has no driving style")
                if float(self.target_speed[i]) not in self.cav_target_speeds:
                    raise SceneError(f"{f}.target_speed",
                                     f"a CAV's target speed must be one of {list(self.cav_target_speeds)}, "
                                     f"got {float(self.target_speed[i])}")
            elif not 0 <= self.style[i] < len(STYLES):
                raise SceneError(f"{f}.style", f"must be one of {list(STYLES)}")
        for key, code in self.actions.items():
            if key not in seen:
                raise SceneError(f"actions.{key}", "no vehicle has this id")
            if not self.is_cav[self.ids.index(key)]:
                raise SceneError(f"actions.{key}", "only CAVs take actions; this vehicle is an HV")
            v.integer(code, f"actions.{key}", lo=0, hi=len(ACTIONS) - 1)

    # ---------------------------------------------------------------- views

    @property
    def n_vehicles(self) -> int:
        return len(self.ids)

    @property
    def cav_indices(self) -> np.ndarray:
        return np.flatnonzero(self.is_cav)

    @property
    def hv_indices(self) -> np.ndarray:
        return np.flatnonzero(~self.is_cav)

    @property
    def n_cavs(self) -> int:
        return int(self.is_cav.sum())

    @property
    def cav_ids(self) -> tuple[str, ...]:
        return tuple(self.ids[i] for i in self.cav_indices)

    @property
    def positions(self) -> np.ndarray:
        """Box centres ``(V, 2)``."""
        return np.stack([self.x, self.y], axis=-1)

    @property
    def style_names(self) -> tuple[str | None, ...]:
        return tuple(None if s < 0 else STYLES[s] for s in self.style)

    def action_array(self) -> np.ndarray:
        """Proposed action code of each CAV ``(C,)``, in CAV order; IDLE where none is given."""
        return np.array([self.actions.get(vid, IDLE) for vid in self.cav_ids], dtype=np.int64)

    def with_actions(self, actions: Mapping[str, int]) -> Scene:
        """The same scene with other proposed actions (checked)."""
        return _replace(self, actions=dict(actions))

    def index_of(self, vehicle_id: str) -> int:
        try:
            return self.ids.index(vehicle_id)
        except ValueError:
            raise KeyError(f"no vehicle {vehicle_id!r} in the scene") from None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Scene):
            return NotImplemented
        same_arrays = all(
            np.array_equal(getattr(self, n), getattr(other, n), equal_nan=np.issubdtype(getattr(self, n).dtype,
                                                                                        np.floating))
            for n in ("is_cav", *_FLOAT_FIELDS, "lane", "target_lane", "style", "crashed")
        )
        return (same_arrays and self.road == other.road and self.ids == other.ids
                and self.actions == other.actions and self.cav_target_speeds == other.cav_target_speeds
                and self.meta == other.meta)

    __hash__ = None  # mutable-looking contents: scenes are compared, not hashed

    def __repr__(self) -> str:
        return (f"Scene(road={self.road.name or 'inline'}, cavs={self.n_cavs}, "
                f"hvs={self.n_vehicles - self.n_cavs}, actions={self.actions})")

    # ---------------------------------------------------------------- serialisation

    def to_dict(self) -> dict:
        """The ``shieldpis.scene/1`` dict; every optional field written out, so it reloads exactly."""
        keys = self.road.lane_keys
        vehicles = []
        for i, vid in enumerate(self.ids):
            d = {"id": vid, "kind": "cav" if self.is_cav[i] else "hv"}
            if not self.is_cav[i]:
                d["style"] = STYLES[self.style[i]]
            for name in ("x", "y", "heading", "speed", "length", "width"):
                d[name] = float(getattr(self, name)[i])
            d["lane"] = list(keys[self.lane[i]])
            d["target_lane"] = list(keys[self.target_lane[i]])
            d["target_speed"] = float(self.target_speed[i])
            d["crashed"] = bool(self.crashed[i])
            if not self.is_cav[i]:
                d["lane_change_timer"] = float(self.lane_change_timer[i])
                d["delta"] = float(self.delta[i])
            if not math.isnan(self.impact_x[i]):
                d["impact"] = [float(self.impact_x[i]), float(self.impact_y[i])]
            vehicles.append(d)
        out = {"schema": SCHEMA, "road": self.road.to_dict(), "vehicles": vehicles,
               "actions": {k: int(a) for k, a in self.actions.items()}}
        if self.cav_target_speeds != CAV_TARGET_SPEEDS:
            out["cav_target_speeds"] = list(self.cav_target_speeds)
        if self.meta:
            out["meta"] = dict(self.meta)
        return out

    def to_json(self, path: str | Path | None = None, indent: int | None = 2) -> str:
        """JSON text of :meth:`to_dict` (floats written with ``repr``: exact); also written to ``path``."""
        text = json.dumps(self.to_dict(), indent=indent, allow_nan=False)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    @classmethod
    def from_json(cls, source: str | Path) -> Scene:
        """A scene from a file path, or from JSON text (a string starting with ``{``). A file must be a
        regular file of UTF-8 text (a byte-order mark allowed); anything else is refused by what it is."""
        if isinstance(source, str) and source.lstrip("\ufeff \t\r\n").startswith("{"):
            data = v.parse_json(source.lstrip("\ufeff"), "scene", "scene")
        else:  # a regular file only, UTF-8 (BOM or not), other encodings named: _validate.read_json
            data = v.read_json(source, "scene")
        return cls.from_dict(data)  # NaN / Infinity parse to floats, refused by the field they are in

    @classmethod
    def from_dict(cls, data: Any) -> Scene:
        """A scene from a ``shieldpis.scene/1`` dict; raises ``SceneError`` naming the offending field."""
        data = v.mapping(data, "scene")
        v.known_keys(data, _SCENE_KEYS, "")
        schema = v.required(data, "schema", "")
        if schema != SCHEMA:
            raise SceneError("schema", f"must be {SCHEMA!r}, got {v._show(schema)}")
        road = v.parse_road(v.required(data, "road", ""), "road")
        cav_speeds = CAV_TARGET_SPEEDS
        if "cav_target_speeds" in data:
            raw = v.sequence(data["cav_target_speeds"], "cav_target_speeds")
            cav_speeds = tuple(v.number(s, f"cav_target_speeds[{j}]", lo=-SPEED_LIMIT, hi=SPEED_LIMIT)
                               for j, s in enumerate(raw))
            _check_speed_grid(cav_speeds)  # before the vehicles: a CAV without a target speed snaps to it
        columns = {name: [] for name in ("ids", "is_cav", *_FLOAT_FIELDS, "lane", "target_lane", "style",
                                         "crashed")}
        raw_vehicles = v.sequence(v.required(data, "vehicles", ""), "vehicles")
        _check_size(len(raw_vehicles), sum(isinstance(r, Mapping) and r.get("kind") == "cav" for r in raw_vehicles))
        for i, raw in enumerate(raw_vehicles):
            f = f"vehicles[{i}]"
            raw = v.mapping(raw, f)
            v.known_keys(raw, _VEHICLE_KEYS, f)
            row = _parse_vehicle(raw, f, road, cav_speeds)
            for name, value in row.items():
                columns[name].append(value)
        actions = {}
        for key, code in v.mapping(data.get("actions", {}), "actions").items():
            actions[str(key)] = v.integer(code, f"actions.{key}", lo=0, hi=len(ACTIONS) - 1)
        meta = v.mapping(data.get("meta", {}), "meta")
        return cls(road=road, actions=actions, cav_target_speeds=cav_speeds, meta=dict(meta), **columns)

    # ---------------------------------------------------------------- highway-env

    @classmethod
    def from_highway_env(cls, env, actions: Mapping[str, int] | None = None) -> Scene:
        """The current state of a running highway-env env (any wrapper; lanes straight or sine).

        Vehicles keep the road's order (highway-env acts, steps and checks collisions in that order). CAVs
        are ``env.controlled_vehicles`` (MDPVehicles), named ``cav0, cav1, ...`` by their position in that
        list; the other vehicles are HVs ``hv0, hv1, ...`` in road order, of class IDMVehicle (normal),
        AggressiveVehicle or DefensiveVehicle (timid). Raises ``ValueError`` for any other vehicle class."""
        from highway_env.vehicle.behavior import AggressiveVehicle, DefensiveVehicle, IDMVehicle
        from highway_env.vehicle.controller import MDPVehicle

        base = getattr(env, "unwrapped", env)
        road = Road.from_highway_env(base.road)
        controlled = list(base.controlled_vehicles)
        cav_number = {id(c): k for k, c in enumerate(controlled)}
        missing = [k for k, c in enumerate(controlled) if not any(c is veh for veh in base.road.vehicles)]
        if missing:
            raise ValueError(f"controlled vehicle {missing[0]} is not on the road")
        styles = {IDMVehicle: 0, AggressiveVehicle: 1, DefensiveVehicle: 2}
        cav_speeds = None
        columns = {name: [] for name in ("ids", "is_cav", *_FLOAT_FIELDS, "lane", "target_lane", "style",
                                         "crashed")}
        n_hv = 0
        for veh in base.road.vehicles:
            cav = id(veh) in cav_number
            if cav:
                if not isinstance(veh, MDPVehicle):
                    raise ValueError(f"controlled vehicle {cav_number[id(veh)]} is a {type(veh).__name__}; "
                                     "CAVs must be MDPVehicles")
                speeds = tuple(float(s) for s in veh.target_speeds)
                if cav_speeds is not None and speeds != cav_speeds:
                    raise ValueError("controlled vehicles with different target speeds are not supported")
                cav_speeds = speeds
            elif type(veh) not in styles:
                raise ValueError(f"vehicle {veh} is a {type(veh).__name__}; HVs must be IDMVehicle, "
                                 "AggressiveVehicle or DefensiveVehicle")
            columns["ids"].append(f"cav{cav_number[id(veh)]}" if cav else f"hv{n_hv}")
            n_hv += not cav
            columns["is_cav"].append(cav)
            columns["x"].append(float(veh.position[0]))
            columns["y"].append(float(veh.position[1]))
            columns["heading"].append(float(veh.heading))
            columns["speed"].append(float(veh.speed))
            columns["length"].append(float(veh.LENGTH))
            columns["width"].append(float(veh.WIDTH))
            columns["lane"].append(road.lane_index(veh.lane_index))
            columns["target_lane"].append(road.lane_index(veh.target_lane_index))
            columns["target_speed"].append(float(veh.target_speed))
            columns["style"].append(-1 if cav else styles[type(veh)])
            columns["crashed"].append(bool(veh.crashed))
            columns["lane_change_timer"].append(math.nan if cav else float(veh.timer))
            columns["delta"].append(math.nan if cav else float(veh.DELTA))
            impact = getattr(veh, "impact", None)
            columns["impact_x"].append(math.nan if impact is None else float(impact[0]))
            columns["impact_y"].append(math.nan if impact is None else float(impact[1]))
        return cls(road=road, actions=dict(actions or {}), cav_target_speeds=cav_speeds or CAV_TARGET_SPEEDS,
                   **columns)


_RANGES = {
    "x": {"lo": -v.COORD_LIMIT, "hi": v.COORD_LIMIT},
    "y": {"lo": -v.COORD_LIMIT, "hi": v.COORD_LIMIT},
    "heading": {"lo": -1e3, "hi": 1e3},
    "speed": {"lo": -SPEED_LIMIT, "hi": SPEED_LIMIT},
    "target_speed": {"lo": -SPEED_LIMIT, "hi": SPEED_LIMIT},
    # a box of at least 0.1 m: the kinematic bicycle divides by the length (a 5e-324 m vehicle gave NaN states)
    "length": {"lo": 0.1, "hi": 50.0},
    "width": {"lo": 0.1, "hi": 50.0},
    "lane_change_timer": {"lo": 0.0, "hi": 1e3},
    "delta": {"positive": True, "hi": 20.0},
    "impact_x": {"lo": -100.0, "hi": 100.0},
    "impact_y": {"lo": -100.0, "hi": 100.0},
}


def speed_grid_problem(grid) -> str | None:
    """What is wrong with a CAV target-speed grid, or None: it must be a strictly increasing list of at least
    two finite speeds, since ``models.control.speed_to_index`` (highway-env's) divides by the grid's span."""
    g = np.asarray(grid, dtype=float)
    if g.ndim != 1 or g.size < 2 or not np.all(np.isfinite(g)) or np.any(np.diff(g) <= 0):
        return f"must be a strictly increasing list of at least two finite speeds, got {g.tolist()}"
    return None


def _check_size(n_vehicles: int, n_cavs: int) -> None:
    """The declared scene size limits (:data:`MAX_VEHICLES`, :data:`MAX_CAVS`), with the reason."""
    why = "a decision's time grows faster than linearly with the vehicles of one cluster; see docs/guarantees.md"
    if n_vehicles > MAX_VEHICLES:
        raise SceneError("vehicles", f"{n_vehicles} vehicles; a scene holds at most {MAX_VEHICLES} ({why})")
    if n_cavs > MAX_CAVS:
        raise SceneError("vehicles", f"{n_cavs} CAVs; a scene holds at most {MAX_CAVS} ({why})")


def _check_speed_grid(speeds: tuple[float, ...]) -> None:
    problem = speed_grid_problem(speeds)
    if problem:
        raise SceneError("cav_target_speeds", problem)


def _parse_vehicle(raw: Mapping, f: str, road: Road, cav_speeds: tuple[float, ...]) -> dict:
    row = {"ids": v.string(v.required(raw, "id", f), f"{f}.id")}
    kind = v.string(v.required(raw, "kind", f), f"{f}.kind", choices=KINDS)
    cav = kind == "cav"
    row["is_cav"] = cav
    for name in ("x", "y", "heading", "speed"):
        row[name] = v.number(v.required(raw, name, f), f"{f}.{name}", **_RANGES[name])
    for name, default in (("length", DEFAULT_LENGTH), ("width", DEFAULT_WIDTH)):
        row[name] = v.number(raw.get(name, default), f"{f}.{name}", **_RANGES[name])
    for name in ("lane", "target_lane"):
        if name == "target_lane" and name not in raw:
            row[name] = row["lane"]
            continue
        key = v.lane_key(v.required(raw, name, f), f"{f}.{name}")
        if not road.has_lane(key):
            raise SceneError(f"{f}.{name}", f"unknown lane {list(key)} on road {road.name or 'inline'}")
        row[name] = road.lane_index(key)
    default_target = snap_target_speed(row["speed"], cav_speeds) if cav else row["speed"]
    row["target_speed"] = v.number(raw.get("target_speed", default_target), f"{f}.target_speed",
                                   **_RANGES["target_speed"])
    row["crashed"] = v.boolean(raw.get("crashed", False), f"{f}.crashed")
    if cav:
        for name in ("style", "lane_change_timer", "delta"):
            if name in raw:
                raise SceneError(f"{f}.{name}", "only HVs have this field")
        row["style"], row["lane_change_timer"], row["delta"] = -1, math.nan, math.nan
    else:
        row["style"] = STYLES.index(v.string(raw.get("style", "normal"), f"{f}.style", choices=STYLES))
        timer = raw.get("lane_change_timer", default_lane_change_timer(row["x"], row["y"]))
        row["lane_change_timer"] = v.number(timer, f"{f}.lane_change_timer", **_RANGES["lane_change_timer"])
        row["delta"] = v.number(raw.get("delta", IDM_DELTA), f"{f}.delta", **_RANGES["delta"])
    row["impact_x"] = row["impact_y"] = math.nan
    if raw.get("impact") is not None:
        impact = v.sequence(raw["impact"], f"{f}.impact", length=2)
        row["impact_x"] = v.number(impact[0], f"{f}.impact[0]", **_RANGES["impact_x"])
        row["impact_y"] = v.number(impact[1], f"{f}.impact[1]", **_RANGES["impact_y"])
    return row


def _replace(scene: Scene, **changes) -> Scene:
    fields = {name: getattr(scene, name) for name in scene.__dataclass_fields__}
    fields.update(changes)
    return Scene(**fields)
