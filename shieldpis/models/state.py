"""TrafficState: the arrays of a batch of ``E`` scenes with ``V`` vehicle slots each (padded by ``active``)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import numpy as np

from shieldpis.road import Road
from shieldpis.scene import Scene

# Per-style behaviour parameters, indexed by Scene.style (0 normal / IDMVehicle, 1 aggressive, 2 timid).
# highway-env IDMVehicle / LinearVehicle / AggressiveVehicle / DefensiveVehicle class attributes.
COMFORT_ACC_MAX = 3.0  # [m/s2]
COMFORT_ACC_MIN = -5.0  # [m/s2]
ACC_MAX = 6.0  # [m/s2]
DISTANCE_WANTED = 5.0 + 5.0  # [m] 5 + ControlledVehicle.LENGTH, a class constant in highway-env
LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0  # [m/s2]
LANE_CHANGE_DELAY = 1.0  # [s]
POLITENESS = 0.0  # [-]
STYLE_IS_LINEAR = np.array([False, True, True])
STYLE_TIME_WANTED = np.array([1.5, 2.5, 2.5])  # [s] IDMVehicle 1.5, LinearVehicle 2.5
STYLE_MIN_ACC_GAIN = np.array([0.2, 1.0, 1.0])  # [m/s2] LANE_CHANGE_MIN_ACC_GAIN
_AGG = (0.8 / ((1 - 0.75) * 30), 0.8 / (0.75 * 30), 0.5)  # AggressiveVehicle ACCELERATION_PARAMETERS
_DEF = (1.2 / ((1 - 0.75) * 30), 1.2 / (0.75 * 30), 2.0)  # DefensiveVehicle ACCELERATION_PARAMETERS
STYLE_THETA = np.array([(0.0, 0.0, 0.0), _AGG, _DEF])  # (3 styles, 3) linear-model gains
LINEAR_STEERING = (1 / 0.2, 1 / 0.2 * 1 / 0.6)  # LinearVehicle STEERING_PARAMETERS: KP_HEADING, KP_H * KP_LAT


@dataclass
class TrafficState:
    """Vehicles of ``E`` scenes on one road, arrays ``(E, V)`` (``impact`` components NaN where none).

    ``is_cav`` rows have ``style == -1``; ``timer`` is the HV MOBIL timer [s]; ``active`` is False on padding.
    The arrays are values: a frame returns new arrays and never writes into those it was given (the
    simulator caches what it derives from arrays that do not change, by identity)."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    width: np.ndarray
    lane: np.ndarray
    target_lane: np.ndarray
    target_speed: np.ndarray
    crashed: np.ndarray
    timer: np.ndarray
    delta: np.ndarray
    impact_x: np.ndarray
    impact_y: np.ndarray
    is_cav: np.ndarray
    style: np.ndarray
    active: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.x.shape

    def copy(self) -> TrafficState:
        return replace(self, **{f.name: getattr(self, f.name).copy() for f in fields(self)})

    @classmethod
    def from_scenes(cls, scenes: Sequence[Scene]) -> TrafficState:
        """Stack scenes of one road (padding to the largest vehicle count)."""
        if not scenes:
            raise ValueError("scenes: need at least one scene")
        road = scenes[0].road
        for k, sc in enumerate(scenes):
            if sc.road != road:
                raise ValueError(f"scenes[{k}]: all scenes of a batch must share one road")
        if all(sc is scenes[0] for sc in scenes):  # one scene, E times (a shield's candidates): views, no copies
            return cls._repeated(scenes[0], len(scenes))
        e, v = len(scenes), max(sc.n_vehicles for sc in scenes)
        defaults = {"x": 0.0, "y": 0.0, "heading": 0.0, "speed": 0.0, "length": 5.0, "width": 2.0, "lane": 0,
                    "target_lane": 0, "target_speed": 0.0, "crashed": False, "timer": 0.0, "delta": 4.0,
                    "impact_x": np.nan, "impact_y": np.nan, "is_cav": False, "style": 0, "active": False}
        out = {}
        for name, fill in defaults.items():
            dtype = np.asarray(fill).dtype if not isinstance(fill, float) else np.float64
            arr = np.full((e, v), fill, dtype=dtype)
            for k, sc in enumerate(scenes):
                n = sc.n_vehicles
                if name == "active":
                    arr[k, :n] = True
                elif name == "timer":
                    arr[k, :n] = np.where(sc.is_cav, 0.0, sc.lane_change_timer)
                elif name == "delta":
                    arr[k, :n] = np.where(sc.is_cav, 4.0, sc.delta)
                else:
                    arr[k, :n] = getattr(sc, name)
            arr.setflags(write=False)  # states are values: frames replace arrays, never write into them
            out[name] = arr
        return cls(**out)

    @classmethod
    def from_scene(cls, scene: Scene) -> TrafficState:
        return cls.from_scenes([scene])

    @classmethod
    def _repeated(cls, scene: Scene, e: int) -> TrafficState:
        v = scene.n_vehicles
        values = {name: getattr(scene, name) for name in ("x", "y", "heading", "speed", "length", "width", "lane",
                                                           "target_lane", "target_speed", "crashed", "impact_x",
                                                           "impact_y", "is_cav", "style")}
        values["timer"] = np.where(scene.is_cav, 0.0, scene.lane_change_timer)
        values["delta"] = np.where(scene.is_cav, 4.0, scene.delta)
        values["active"] = np.ones(v, dtype=bool)
        return cls(**{name: np.broadcast_to(arr, (e, v)) for name, arr in values.items()})  # read-only views


@dataclass(frozen=True)
class Behaviour:
    """Per-vehicle behaviour parameters ``(E, V)`` derived from the styles (CAV rows unused)."""

    linear: np.ndarray
    time_wanted: np.ndarray
    min_acc_gain: np.ndarray
    theta: np.ndarray  # (E, V, 3)

    @classmethod
    def of(cls, state: TrafficState) -> Behaviour:
        style = np.where(state.style < 0, 0, state.style)
        return cls(STYLE_IS_LINEAR[style], STYLE_TIME_WANTED[style], STYLE_MIN_ACC_GAIN[style], STYLE_THETA[style])


def obstacle_lanes(road: Road) -> np.ndarray:
    """The lane highway-env gives each obstacle at creation: the closest lane to its centre and heading."""
    boxes = road.obstacle_boxes
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    return road.closest_lane(boxes[:, :2], boxes[:, 2])


def scene_of(road: Road, state: TrafficState, index: int, n_cavs: int) -> Scene:
    """Row ``index`` of a batch state as a Scene (its active vehicles, road order)."""
    active = np.flatnonzero(state.active[index])
    row = {name: getattr(state, name)[index, active] for name in state.__dataclass_fields__}
    is_cav = row["is_cav"]
    ids, n_hv = [], 0
    for cav in is_cav:
        ids.append(f"cav{len(ids) - n_hv}" if cav else f"hv{n_hv}")
        n_hv += not cav
    return Scene(road=road, ids=tuple(ids), is_cav=is_cav, x=row["x"], y=row["y"], heading=row["heading"],
                 speed=row["speed"], length=row["length"], width=row["width"], lane=row["lane"],
                 target_lane=row["target_lane"], target_speed=row["target_speed"], style=row["style"],
                 crashed=row["crashed"], lane_change_timer=np.where(is_cav, np.nan, row["timer"]),
                 delta=np.where(is_cav, np.nan, row["delta"]), impact_x=row["impact_x"], impact_y=row["impact_y"])
