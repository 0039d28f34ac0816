"""Scenes on highway-env: rebuild a :class:`~shieldpis.scene.Scene` as highway-env vehicles and roll it out.

:func:`scene_to_highway_env` is the inverse of :meth:`Scene.from_highway_env`: it puts one highway-env
vehicle per scene vehicle on a fresh highway-env road, with every state field the simulation reads set
exactly (position, heading, speed, box, current and target lane, set-point, MOBIL timer, IDM exponent,
crash flag and pending collision impact). A snapshot of a running env therefore continues, frame for
frame, as the env itself would (``proofs_tests/test_adapters.py`` checks it to the last bit).

:func:`rollout_highway_env` is the reference roll-out with highway-env's own models, in the env's order
(``AbstractEnv._simulate``): at decision k every CAV takes its meta-action,
``cav.act(ACTION_NAMES[a_k])``, then for each of the ``frames_per_decision`` frames

    road.act()        # IDM/MOBIL, Linear and MDP controllers decide (steering, acceleration)
    road.step(dt)     # bicycle model, then collisions (impacts applied at the next step)

and the state of every vehicle is recorded after every frame. :func:`rollout_env_deepcopy` does the same
roll-out the way the paper's code does, on ``copy.deepcopy(env.unwrapped)``; it exists to measure what
that costs.
"""

from __future__ import annotations

import copy
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from highway_env.envs.common.action import DiscreteMetaAction
from highway_env.road.road import Road as HERoad
from highway_env.vehicle.behavior import AggressiveVehicle, DefensiveVehicle, IDMVehicle
from highway_env.vehicle.controller import MDPVehicle

from shieldpis._validate import SceneError
from shieldpis.scene import IDLE, Scene

ACTION_NAMES: dict[int, str] = DiscreteMetaAction.ACTIONS_ALL  # 0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER
HV_CLASSES = (IDMVehicle, AggressiveVehicle, DefensiveVehicle)  # indexed by Scene.style (normal, aggressive, timid)

N_DECISIONS = 8  # [-] decisions of a roll-out
SIMULATION_FREQUENCY = 15  # [Hz] PaperMergeEnv simulation_frequency
POLICY_FREQUENCY = 5  # [Hz] PaperMergeEnv policy_frequency
FRAMES_PER_DECISION = SIMULATION_FREQUENCY // POLICY_FREQUENCY  # [-] 3 frames per decision
DT = 1 / SIMULATION_FREQUENCY  # [s] frame length, as the env computes it


@dataclass(frozen=True)
class HighwayEnvRollout:
    """States of every vehicle at every frame of a roll-out, sample 0 being the initial scene.

    With V vehicles (scene order) and T = n_decisions * frames_per_decision frames; sample t is the state
    after t frames, i.e. at time t * dt. Decision k starts at sample k * frames_per_decision.
    """

    states: np.ndarray  # (V, T + 1, 4) x [m], y [m], heading [rad], speed [m/s]
    crashed: np.ndarray  # (V, T + 1) bool, highway-env's crashed flag
    lane: np.ndarray  # (V, T + 1) int, index into scene.road.lanes of the vehicle's lane_index
    target_lane: np.ndarray  # (V, T + 1) int, index into scene.road.lanes of its target_lane_index
    target_speed: np.ndarray  # (V, T + 1) [m/s] speed set-point
    dt: float  # [s] frame length
    frames_per_decision: int = FRAMES_PER_DECISION  # [-]

    @property
    def n_frames(self) -> int:
        """T, the number of simulated frames."""
        return self.states.shape[1] - 1

    @property
    def at_decisions(self) -> slice:
        """Samples at the decision boundaries (0, F, 2F, ..., T): what ``env.step`` lets one observe."""
        return slice(None, None, self.frames_per_decision)


# -------------------------------------------------------------------- scene -> highway-env


def scene_to_highway_env(scene: Scene, np_random: np.random.Generator | None = None,
                         **road_kwargs) -> tuple[HERoad, list[MDPVehicle]]:
    """A highway-env ``Road`` holding the scene's vehicles, and its CAVs.

    ``road.vehicles`` holds one vehicle per scene vehicle in scene order: CAVs as ``MDPVehicle`` on
    ``scene.cav_target_speeds``, HVs as ``HV_CLASSES[style]``. Every field is set after construction, as
    the scene says it (a lane change under way keeps its lane and target lane; a timer of 0 stays 0):
    position, heading, speed, ``LENGTH``/``WIDTH`` (and ``diagonal``), ``lane_index``/``lane``,
    ``target_lane_index``, ``target_speed`` (and a CAV's ``speed_index``), ``timer`` and ``DELTA`` (HVs),
    ``crashed``, ``impact``; ``route`` is None. ``road_kwargs`` go to the highway-env ``Road``
    (``record_history``, ``neighbour_vehicles_connected_lanes``; the env's defaults are False).

    Returns ``(road, cavs)``, ``cavs`` in the scene's CAV order.
    """
    road = scene.road.to_highway_env(np_random, **road_kwargs)
    keys = scene.road.lane_keys
    target_speeds = np.array(scene.cav_target_speeds, dtype=np.float64)
    cavs = []
    for i in range(scene.n_vehicles):
        position = [float(scene.x[i]), float(scene.y[i])]
        heading, speed = float(scene.heading[i]), float(scene.speed[i])
        if scene.is_cav[i]:
            vehicle = MDPVehicle(road, position, heading=heading, speed=speed, target_speeds=target_speeds)
            cavs.append(vehicle)
        else:
            vehicle = HV_CLASSES[int(scene.style[i])](road, position, heading=heading, speed=speed)
        _set_state(vehicle, scene, i, keys)
        road.vehicles.append(vehicle)
    return road, cavs


def _set_state(vehicle, scene: Scene, i: int, keys) -> None:
    """Overwrite what the constructor defaulted with the scene's values for vehicle ``i``."""
    cls = type(vehicle)
    length, width = float(scene.length[i]), float(scene.width[i])
    if length != cls.LENGTH or width != cls.WIDTH:
        vehicle.LENGTH, vehicle.WIDTH = length, width
        vehicle.diagonal = np.sqrt(length**2 + width**2)  # RoadObject's formula, bit for bit
    vehicle.lane_index = keys[int(scene.lane[i])]
    vehicle.lane = vehicle.road.network.get_lane(vehicle.lane_index)
    vehicle.target_lane_index = keys[int(scene.target_lane[i])]
    vehicle.target_speed = float(scene.target_speed[i])
    vehicle.route = None
    if scene.is_cav[i]:
        vehicle.speed_index = int(np.flatnonzero(vehicle.target_speeds == vehicle.target_speed)[0])
    else:
        vehicle.timer = float(scene.lane_change_timer[i])  # after construction: IDMVehicle does `timer or default`
        delta = float(scene.delta[i])
        if delta != cls.DELTA:
            vehicle.DELTA = delta
    vehicle.crashed = bool(scene.crashed[i])
    if math.isnan(scene.impact_x[i]):
        vehicle.impact = None
    else:
        vehicle.impact = np.array([scene.impact_x[i], scene.impact_y[i]], dtype=np.float64)


# -------------------------------------------------------------------- roll-outs


def rollout_highway_env(scene: Scene, actions=None, n_decisions: int = N_DECISIONS,
                        frames_per_decision: int = FRAMES_PER_DECISION, dt: float = DT) -> HighwayEnvRollout:
    """Roll the scene out for ``n_decisions`` decisions with highway-env's own vehicle models.

    ``actions`` (codes 0-4, see ``ACTION_NAMES``) is one of
      - a mapping CAV id -> code, held at every decision; a CAV not in it takes ``scene.actions``' code,
        or IDLE (None: all from ``scene.actions``);
      - a sequence of C codes in the scene's CAV order, held at every decision;
      - an integer array ``(n_decisions, C)``: the codes of decision k in row k.
    Raises ``ValueError`` naming ``actions`` for anything else.
    """
    schedule = action_schedule(scene.cav_ids, scene.actions, actions, n_decisions)
    frames_per_decision, dt = _check_timing(frames_per_decision, dt)
    road, cavs = scene_to_highway_env(scene)
    lane_of = {key: k for k, key in enumerate(scene.road.lane_keys)}
    return _simulate(road, list(road.vehicles), cavs, lane_of, schedule, frames_per_decision, dt)


def rollout_env_deepcopy(env, actions=None, n_decisions: int = N_DECISIONS) -> HighwayEnvRollout:
    """The same roll-out as :func:`rollout_highway_env`, done on ``copy.deepcopy(env.unwrapped)``.

    This is how the paper's code looks ahead: copy the whole env, then drive the copy's road by hand
    (frames and frame length from the env's config). Vehicles are recorded in the order of
    :meth:`Scene.from_highway_env`: ``controlled_vehicles``, then the other road vehicles in road order;
    lanes are indexed in road-graph order, as ``Road.from_highway_env(env.road).lanes``. ``actions`` as
    :func:`rollout_highway_env`, with the CAVs named ``cav0, cav1, ...`` and IDLE for a missing one.
    The env itself is left untouched.
    """
    base = copy.deepcopy(getattr(env, "unwrapped", env))
    cavs = list(base.controlled_vehicles)
    schedule = action_schedule(tuple(f"cav{n}" for n in range(len(cavs))), {}, actions, n_decisions)
    frames_per_decision = int(base.config["simulation_frequency"] // base.config["policy_frequency"])
    dt = 1 / base.config["simulation_frequency"]
    controlled = {id(c) for c in cavs}
    vehicles = cavs + [v for v in base.road.vehicles if id(v) not in controlled]
    lane_of = {}
    for _from, to_dict in base.road.network.graph.items():
        for _to, lanes in to_dict.items():
            for _id in range(len(lanes)):
                lane_of[(_from, _to, _id)] = len(lane_of)
    return _simulate(base.road, vehicles, cavs, lane_of, schedule, frames_per_decision, dt)


def _simulate(road: HERoad, vehicles: list, cavs: list, lane_of: Mapping, schedule: np.ndarray,
              frames_per_decision: int, dt: float) -> HighwayEnvRollout:
    """Step ``road`` as ``AbstractEnv._simulate`` does, recording ``vehicles`` after every frame.

    schedule: (K, C) action codes of ``cavs``. Python loops over vehicles are highway-env's own: its
    models are objects, stepped one by one; the recording adds one tuple per vehicle and frame.
    """
    n_frames = schedule.shape[0] * frames_per_decision
    shape = (n_frames + 1, len(vehicles))
    states = np.empty((*shape, 4))  # (T + 1, V, 4), transposed at the end
    crashed = np.empty(shape, dtype=bool)
    lane = np.empty(shape, dtype=np.int64)
    target_lane = np.empty(shape, dtype=np.int64)
    target_speed = np.empty(shape)

    def record(t: int) -> None:
        for j, v in enumerate(vehicles):
            states[t, j] = (v.position[0], v.position[1], v.heading, v.speed)
            crashed[t, j] = v.crashed
            lane[t, j] = lane_of[v.lane_index]
            target_lane[t, j] = lane_of[v.target_lane_index]
            target_speed[t, j] = v.target_speed

    record(0)
    t = 0
    for codes in schedule:
        for cav, code in zip(cavs, codes):
            cav.act(ACTION_NAMES[int(code)])
        for _ in range(frames_per_decision):
            road.act()
            road.step(dt)
            t += 1
            record(t)
    return HighwayEnvRollout(
        states=states.transpose(1, 0, 2).copy(),
        crashed=crashed.T.copy(),
        lane=lane.T.copy(),
        target_lane=target_lane.T.copy(),
        target_speed=target_speed.T.copy(),
        dt=dt,
        frames_per_decision=frames_per_decision,
    )


# -------------------------------------------------------------------- input checking


def action_schedule(cav_ids: Sequence[str], proposed: Mapping[str, int], actions, n_decisions: int) -> np.ndarray:
    """The action code of every CAV at every decision, ``(n_decisions, C)`` int64, from any accepted
    ``actions`` form (see :func:`rollout_highway_env`). Raises ``ValueError`` naming ``actions``."""
    if isinstance(n_decisions, bool) or not isinstance(n_decisions, numbers.Integral) or n_decisions < 1:
        raise SceneError("n_decisions", f"must be a positive integer, got {n_decisions!r}")
    n_decisions, n_cavs = int(n_decisions), len(cav_ids)
    if actions is None:
        actions = {}
    if isinstance(actions, Mapping):
        for key, code in actions.items():
            if key not in cav_ids:
                raise SceneError(f"actions.{key}", f"no CAV has this id (CAVs: {list(cav_ids)})")
            _check_code(code, f"actions.{key}")
        row = [actions.get(vid, proposed.get(vid, IDLE)) for vid in cav_ids]
        return np.tile(np.array(row, dtype=np.int64).reshape(1, n_cavs), (n_decisions, 1))
    if isinstance(actions, (str, bytes)):
        raise SceneError("actions", f"must be a mapping, a sequence or an array of codes, got {actions!r}")
    try:
        codes = np.asarray(actions)
    except ValueError:  # ragged nested sequences
        raise SceneError("actions", "must be a rectangular array of action codes") from None
    if codes.ndim == 1:
        if codes.shape != (n_cavs,):
            raise SceneError("actions", f"needs one code per CAV ({n_cavs}), got {codes.shape[0]}")
    elif codes.ndim == 2:
        if codes.shape != (n_decisions, n_cavs):
            raise SceneError("actions", f"needs shape (n_decisions, n_cavs) = ({n_decisions}, {n_cavs}), "
                                        f"got {codes.shape}")
    else:
        raise SceneError("actions", f"must have 1 or 2 dimensions, got shape {codes.shape}")
    if codes.size and (codes.dtype == bool or not np.issubdtype(codes.dtype, np.integer)):
        raise SceneError("actions", f"codes must be integers, got dtype {codes.dtype}")
    codes = codes.astype(np.int64)
    bad = (codes < 0) | (codes >= len(ACTION_NAMES))
    if bad.any():
        raise SceneError("actions", f"codes must be in 0-{len(ACTION_NAMES) - 1}, got {int(codes[bad][0])}")
    return np.broadcast_to(codes, (n_decisions, n_cavs)).copy()


def _check_code(code, field: str) -> int:
    if isinstance(code, (bool, np.bool_)) or not isinstance(code, numbers.Integral):
        raise SceneError(field, f"must be an integer action code, got {code!r}")
    if not 0 <= code < len(ACTION_NAMES):
        raise SceneError(field, f"must be in 0-{len(ACTION_NAMES) - 1}, got {code!r}")
    return int(code)


def _check_timing(frames_per_decision, dt) -> tuple[int, float]:
    if (isinstance(frames_per_decision, bool) or not isinstance(frames_per_decision, numbers.Integral)
            or frames_per_decision < 1):
        raise SceneError("frames_per_decision", f"must be a positive integer, got {frames_per_decision!r}")
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not (math.isfinite(dt) and dt > 0):
        raise SceneError("dt", f"must be a positive finite number of seconds, got {dt!r}")
    return int(frames_per_decision), float(dt)


def benchmark(n_runs: int = 21, warmup_decisions: int = 10, seed: int = 0) -> dict[str, float]:
    """Median wall time [s] of one 8-decision roll-out of a hard-mode scene with 6 CAVs and 6 HVs
    (heterogeneous traffic, snapshotted after ``warmup_decisions`` IDLE decisions), by
    :func:`rollout_highway_env` and by :func:`rollout_env_deepcopy`. Run ``python -m shieldpis.envs.adapters``."""
    import time

    from shieldpis.envs.highway_merge import PaperMergeEnv

    env = PaperMergeEnv(config={"mode": "hard", "traffic": "heterogeneous", "n_cavs": 6, "n_hvs": 6})
    env.reset(seed=seed)
    for _ in range(warmup_decisions):
        env.step((IDLE,) * 6)
    scene = Scene.from_highway_env(env)
    actions = np.random.default_rng(seed).integers(0, len(ACTION_NAMES), size=(N_DECISIONS, 6))
    timings = {}
    for name, run in (("rollout_highway_env", lambda: rollout_highway_env(scene, actions)),
                      ("rollout_env_deepcopy", lambda: rollout_env_deepcopy(env, actions))):
        samples = []
        for _ in range(n_runs):
            start = time.perf_counter()
            run()
            samples.append(time.perf_counter() - start)
        timings[name] = float(np.median(samples))
    return timings


__all__ = [
    "ACTION_NAMES",
    "HV_CLASSES",
    "HighwayEnvRollout",
    "action_schedule",
    "benchmark",
    "rollout_env_deepcopy",
    "rollout_highway_env",
    "scene_to_highway_env",
]


if __name__ == "__main__":
    for warmup in (10, 60):
        for name, seconds in benchmark(warmup_decisions=warmup).items():
            print(f"{name:22s} after {warmup:3d} decisions: {seconds * 1e3:7.2f} ms (median of 21)")
