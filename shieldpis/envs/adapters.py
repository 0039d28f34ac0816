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


# -------------------------------------------------------------------- stock envs: what the shield models


# Config keys of highway-env's envs (and ours) that change how vehicles move, and how the wrapper takes each:
# modelled (read from the env, so the prediction runs the same world) or refused by name.
BEHAVIOUR_KEYS: dict[str, str] = {
    "action": "DiscreteMetaAction (or a MultiAgentAction of them) with both lateral and longitudinal meta-actions; "
              "other action types refused",
    "action.target_speeds": "modelled: the CAVs' speed set-points are read from the controlled vehicles",
    "simulation_frequency": "modelled: the shield's frame length, 1 / simulation_frequency",
    "policy_frequency": "modelled: frames per decision, simulation_frequency // policy_frequency (as the env "
                        "steps), and the horizon in decisions (horizon_s / decision period)",
    "other_vehicles_type": "modelled for IDMVehicle, AggressiveVehicle, DefensiveVehicle (the prediction's "
                           "styles); any other class refused",
    "controlled_vehicles": "modelled: every controlled vehicle is a CAV; more than one needs a MultiAgentAction",
    "lanes_count": "modelled: the road is read from the env at every step (StraightLane and SineLane lanes)",
    "before_merge_length": "modelled: road geometry, read from the env",
    "converge_merge_length": "modelled: road geometry, read from the env",
    "parallel_merge_length": "modelled: road geometry, read from the env",
    "after_merge_length": "modelled: road geometry, read from the env",
    "length": "modelled: road geometry, read from the env",
    "roundabout_lanes": "road geometry: circular lanes, refused when read",
    "roundabout_radius": "road geometry: circular lanes, refused when read",
    "neighbour_vehicles_connected_lanes": "False only (the models search neighbours on the current and target "
                                          "lanes, as highway-env does by default); True refused",
    "manual_control": "False only (the keyboard would override the executed actions); True refused",
    "spawn_probability": "refused when positive (vehicles that enter during the horizon are not predicted)",
    "vehicles_count": "initial traffic only; the state is read at every step",
    "vehicles_density": "initial traffic only; the state is read at every step",
    "initial_vehicle_count": "initial traffic only; the state is read at every step",
    "initial_lane_id": "initial traffic only; the state is read at every step",
    "ego_spacing": "initial traffic only; the state is read at every step",
}
# keys that do not change vehicle behaviour: observation, reward, termination, rendering
PASSIVE_KEYS = frozenset({
    "observation", "observation_backend", "duration", "collision_reward", "right_lane_reward", "high_speed_reward",
    "lane_change_reward", "reward_speed_range", "normalize_reward", "offroad_terminal", "merging_speed_reward",
    "goal_reward", "arrived_reward", "action_reward", "left_lane_reward", "left_lane_constraint", "reward_weights",
    "success_goal_reward", "headway_time", "headway_cost", "merging_lane_cost", "lane_centering_cost",
    "lane_centering_reward", "terminate_off_road", "destination", "incoming_vehicle_destination", "screen_width",
    "screen_height", "centering_position", "scaling", "show_trajectories", "render_agent", "offscreen_rendering",
    "real_time_rendering", "no_lanes", "speed_limit", "other_vehicles", "block_lane", "force_decision",
})
# the reference env's own keys (shieldpis.envs.highway_merge): traffic draws and reward variants
OWN_ENV_KEYS = frozenset({"mode", "traffic", "reward", "n_cavs", "n_hvs"})
HV_TYPES = {f"{cls.__module__}.{cls.__name__}" for cls in HV_CLASSES}


def check_env_config(env, allow_keys=()) -> None:
    """Refuse, with a ``ValueError`` whose message starts with the key, a highway-env env whose config
    changes vehicle behaviour in a way the shield's prediction does not model (:data:`BEHAVIOUR_KEYS`), or
    holds a key of unknown effect (not in :data:`BEHAVIOUR_KEYS` or :data:`PASSIVE_KEYS`; ``allow_keys``
    accepts such keys on the caller's word). Reads the config only: see :func:`check_env_state` for what the
    env builds at reset."""
    from highway_env import utils

    base = getattr(env, "unwrapped", env)
    config = getattr(base, "config", None)
    if not isinstance(config, Mapping):
        raise ValueError("env: not a highway-env env (it has no config)")
    known = set(BEHAVIOUR_KEYS) | PASSIVE_KEYS | OWN_ENV_KEYS | set(allow_keys)
    for key in config:
        if key not in known:
            raise ValueError(f"{key}: config key of unknown effect on vehicle behaviour; refused (pass "
                             f"allow_keys=[{key!r}] if it changes none)")
    sim_f, pol_f = config.get("simulation_frequency"), config.get("policy_frequency")
    if not (isinstance(sim_f, numbers.Real) and isinstance(pol_f, numbers.Real) and sim_f > 0 and pol_f > 0):
        raise ValueError(f"simulation_frequency: needs positive simulation and policy frequencies, got {sim_f!r}, "
                         f"{pol_f!r}")
    if int(sim_f // pol_f) < 1:
        raise ValueError(f"policy_frequency: {pol_f} Hz is above the simulation frequency {sim_f} Hz")
    if config.get("neighbour_vehicles_connected_lanes", False):
        raise ValueError("neighbour_vehicles_connected_lanes: True is not modelled (the prediction looks for "
                         "neighbours on the current and target lanes only, highway-env's default)")
    if config.get("manual_control", False):
        raise ValueError("manual_control: True lets the keyboard override the executed actions")
    if config.get("spawn_probability", 0):
        raise ValueError(f"spawn_probability: {config['spawn_probability']} > 0 brings vehicles in that no "
                         "prediction contains")
    hv_type = config.get("other_vehicles_type", "highway_env.vehicle.behavior.IDMVehicle")
    try:
        cls = utils.class_from_path(hv_type) if isinstance(hv_type, str) else hv_type
    except (ImportError, AttributeError, ValueError):
        raise ValueError(f"other_vehicles_type: cannot import {hv_type!r}") from None
    if cls not in HV_CLASSES:
        raise ValueError(f"other_vehicles_type: {getattr(cls, '__name__', cls)} is not modelled (the prediction "
                         "knows IDMVehicle, AggressiveVehicle and DefensiveVehicle)")


def check_env_state(env) -> None:
    """Refuse (``ValueError`` naming the attribute) an env whose vehicles, as built at reset, behave in a way
    the prediction does not model: controlled vehicles that are not plain MDPVehicles, more controlled
    vehicles than the action controls, vehicles that cannot collide or HVs whose lane changes are switched
    off, HVs with a route. Lanes and HV classes are checked by :meth:`Scene.from_highway_env`; HVs that do not
    check collisions with each other (``highway-fast-v0``) are modelled (see :func:`hv_pairs_in_reach`)."""
    from highway_env.envs.common.action import MultiAgentAction

    base = getattr(env, "unwrapped", env)
    controlled = list(base.controlled_vehicles)
    if not isinstance(base.action_type, MultiAgentAction) and len(controlled) > 1:
        raise ValueError(f"controlled_vehicles: {len(controlled)} controlled vehicles need a MultiAgentAction "
                         "(a single DiscreteMetaAction drives the first one only)")
    cav_ids = {id(v) for v in controlled}
    for k, vehicle in enumerate(controlled):
        if type(vehicle) is not MDPVehicle:
            raise ValueError(f"action.vehicle_class: controlled vehicle {k} is a {type(vehicle).__name__}; the "
                             "prediction models highway-env's MDPVehicle")
        if not vehicle.check_collisions:
            raise ValueError(f"check_collisions: controlled vehicle {k} does not check collisions")
    for vehicle in base.road.vehicles:
        what = "a controlled vehicle" if id(vehicle) in cav_ids else f"vehicle {type(vehicle).__name__}"
        if not (getattr(vehicle, "collidable", True) and getattr(vehicle, "solid", True)):
            raise ValueError(f"collidable: {what} is not collidable and solid, which the prediction assumes")
        if id(vehicle) in cav_ids:
            continue
        if getattr(vehicle, "enable_lane_change", True) is False:
            raise ValueError(f"enable_lane_change: {what} has lane changes switched off; the prediction's HVs "
                             "change lanes by MOBIL")
        if getattr(vehicle, "route", None):
            raise ValueError(f"route: {what} follows a planned route; the prediction's HVs have none")
    check_vehicle_constants(base)


def _model_constants() -> tuple[dict, list[dict]]:
    """The vehicle constants the prediction is written with: those of every vehicle, and per HV style."""
    from shieldpis.models import control, kinematics, state

    every = {name: getattr(control, name) for name in ("TAU_ACC", "TAU_HEADING", "TAU_LATERAL", "TAU_PURSUIT", "KP_A",
                                                      "KP_HEADING", "KP_LATERAL", "MAX_STEERING_ANGLE")}
    every.update(MAX_SPEED=kinematics.MAX_SPEED, MIN_SPEED=kinematics.MIN_SPEED)
    hv = {name: getattr(state, name) for name in ("ACC_MAX", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DISTANCE_WANTED",
                                                  "LANE_CHANGE_MAX_BRAKING_IMPOSED", "LANE_CHANGE_DELAY", "POLITENESS")}
    styles = []
    for s in range(len(HV_CLASSES)):
        row = {**hv, "TIME_WANTED": state.STYLE_TIME_WANTED[s], "LANE_CHANGE_MIN_ACC_GAIN": state.STYLE_MIN_ACC_GAIN[s]}
        if state.STYLE_IS_LINEAR[s]:
            row.update(ACCELERATION_PARAMETERS=state.STYLE_THETA[s], STEERING_PARAMETERS=state.LINEAR_STEERING)
        styles.append(row)
    return every, styles


def check_vehicle_constants(env) -> None:
    """Refuse (``ValueError`` naming ``Class.CONSTANT``) an env whose vehicles run with behaviour constants
    other than those the prediction models (highway-env's defaults). They are class attributes, shared by
    every env of the process: ``intersection-v0``'s reset sets ``IDMVehicle.COMFORT_ACC_MAX = 6`` and two
    more, for itself and for any highway env made after it; ``u-turn-v0`` sets one on its ego vehicle."""
    base = getattr(env, "unwrapped", env)
    every, styles = _model_constants()
    seen = set()
    for vehicle in base.road.vehicles:
        cls = type(vehicle)
        if cls in seen and not any(name.isupper() for name in vars(vehicle)):
            continue
        seen.add(cls)
        expected = dict(every)
        if cls in HV_CLASSES:
            expected.update(styles[HV_CLASSES.index(cls)])
        for name, want in expected.items():
            got = getattr(vehicle, name, None)
            if got is None or np.shape(got) != np.shape(want) or not np.allclose(got, want, rtol=1e-12, atol=0):
                raise ValueError(f"{cls.__name__}.{name}: {got!r} differs from {np.asarray(want).tolist()!r}, the "
                                 "value the prediction models (vehicle constants are shared by every env of the "
                                 "process: an env such as intersection-v0 changes them at reset)")


def unchecked_hvs(env) -> np.ndarray:
    """``(V,)`` bool in :meth:`Scene.from_highway_env` order: HVs whose ``check_collisions`` is off (between two
    of them, highway-env skips the collision rule; ``highway-fast-v0`` does this to every HV)."""
    base = getattr(env, "unwrapped", env)
    cav_ids = {id(v) for v in base.controlled_vehicles}
    return np.array([id(v) not in cav_ids and not v.check_collisions for v in base.road.vehicles], dtype=bool)


def hv_pairs_in_reach(scene: Scene, states: np.ndarray, unchecked: np.ndarray, dt: float) -> bool:
    """Whether the prediction ``states`` ``(V, T + 1, 4)`` brings two ``unchecked`` HVs within reach of
    highway-env's collision rule at some sample: SAT separation at most their relative displacement in one
    frame, |v_i - v_j| dt (the rule's look-ahead), plus TOUCH_TOL. Where it does not, the rule never fires
    between them, so skipping it (as the env does) changes nothing and the prediction is the env's own."""
    from shieldpis.geometry.sat import TOUCH_TOL, boxes_from_states, separation

    idx = np.flatnonzero(unchecked)
    if len(idx) < 2:
        return False
    st = states[idx]  # (H, T + 1, 4)
    boxes = boxes_from_states(st, scene.length[idx, None], scene.width[idx, None])  # (H, T + 1, 5)
    sep = separation(boxes[:, None], boxes[None])  # (H, H, T + 1)
    vel = st[..., 3:4] * np.stack([np.cos(st[..., 2]), np.sin(st[..., 2])], axis=-1)  # (H, T + 1, 2)
    reach = np.linalg.norm(vel[:, None] - vel[None], axis=-1) * dt  # (H, H, T + 1)
    close = sep <= reach + TOUCH_TOL
    close[np.arange(len(idx)), np.arange(len(idx))] = False
    return bool(close.any())


__all__ = [
    "ACTION_NAMES",
    "BEHAVIOUR_KEYS",
    "HV_CLASSES",
    "HighwayEnvRollout",
    "action_schedule",
    "benchmark",
    "check_env_config",
    "check_env_state",
    "check_vehicle_constants",
    "hv_pairs_in_reach",
    "rollout_env_deepcopy",
    "rollout_highway_env",
    "scene_to_highway_env",
    "unchecked_hvs",
]


if __name__ == "__main__":
    for warmup in (10, 60):
        for name, seconds in benchmark(warmup_decisions=warmup).items():
            print(f"{name:22s} after {warmup:3d} decisions: {seconds * 1e3:7.2f} ms (median of 21)")
