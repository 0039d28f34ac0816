"""The paper's merge scenario ("paper-merge") as a multi-agent highway-env environment.

A one-lane main line and an on-ramp that ends in a 100 m parallel merge lane, populated with connected
automated vehicles (CAVs, controlled by the agents) and human-driven vehicles (HVs, highway-env's own
IDM/MOBIL and Linear models). Geometry, spawn logic and reward follow the code the MAPPO-PIS paper builds on
(the released code); the simulator is highway-env 1.12.1 (collisions, vehicle
models and their default constants). Every place where the paper, the released code and highway-env 1.12.1
differ is listed in ``docs/divergences.md``.

    main line  a -------------------- b ========== c -------------- d      y = 0
                                        merge lane  #  (obstacle)         y = 4
    ramp       j ------------ k ~~~~~~/                                   y = 10.5 -> 4
               x = 0         220     320         420              520  [m]
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from highway_env import utils
from highway_env.envs.common.action import action_factory
from highway_env.envs.common.observation import (
    KinematicObservation,
    MultiAgentObservation,
    observation_factory,
)
from highway_env.envs.merge_env import MergeEnv
from highway_env.road.lane import LineType, SineLane, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import AggressiveVehicle, DefensiveVehicle, IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle

from shieldpis.envs.overrides import acceleration_overrides, check_override_values, frames_per_decision

LaneIndex = tuple[str, str, int]

#: Behaviour models of the HV styles named in scene files and in the paper ("timid" = defensive).
HV_STYLES: dict[str, type[IDMVehicle]] = {
    "normal": IDMVehicle,
    "aggressive": AggressiveVehicle,
    "timid": DefensiveVehicle,
}


def hv_style(vehicle: Vehicle) -> str | None:
    """The style name of an HV (exact class match), or None for any other vehicle."""
    for name, cls in HV_STYLES.items():
        if type(vehicle) is cls:
            return name
    return None


class NumpyMultiAgentKinematicObservation(MultiAgentObservation):
    """
    highway-env's ``MultiAgentObservation`` of ``Kinematics``, computed with NumPy instead of pandas.

    For an observer e and the other road vehicles j (obstacles excluded), s the coordinate along e's lane:

        candidates  = {j != e : ||p_j - p_e|| < PERCEPTION_DISTANCE [, s_j - s_e > -2 L_e unless see_behind]}
        neighbours  = the ``vehicles_count - 1`` candidates of smallest |s_j - s_e| (road order on ties)
        row_e       = [1, x_e, y_e, vx_e, vy_e]                      (absolute)
        row_j       = [1, x_j - x_e, y_j - y_e, vx_j - vx_e, vy_j - vy_e]   (or absolute if ``absolute``)
        feature f   <- -1 + (f - f_min) * 2 / (f_max - f_min)        (lmap to [-1, 1]; optional clip)

    padded with zero rows to ``vehicles_count`` and cast to float32. The arithmetic is done in the same order
    as highway-env's pandas code, so the arrays are bit-identical (tested); on a road whose lanes are not
    aligned with the x axis, a tie in |s_j - s_e| within one ulp could order two neighbours differently.
    """

    SUPPORTED_FEATURES = ("presence", "x", "y", "vx", "vy")
    BOUNDARY_RTOL = 1e-9  # relative band around PERCEPTION_DISTANCE re-checked with np.linalg.norm [-]

    def __init__(self, env, observation_config: dict, **kwargs) -> None:
        config = dict(observation_config)
        if config.get("type") != "Kinematics":
            raise ValueError(
                "observation_backend 'numpy' needs observation_config type 'Kinematics', "
                f"got {config.get('type')!r}; use observation_backend 'highway-env'"
            )
        unsupported = {
            "features": any(f not in self.SUPPORTED_FEATURES for f in config.get("features") or []),
            "order": config.get("order", "sorted") != "sorted",
            "include_obstacles": config.get("include_obstacles", True),
            "vehicles_count": config.get("vehicles_count", 5) < 2,
        }
        bad = [k for k, v in unsupported.items() if v]
        if bad:
            raise ValueError(
                f"observation_backend 'numpy' does not support observation_config {bad}; "
                "use observation_backend 'highway-env'"
            )
        super().__init__(env, observation_config, **kwargs)

    def observe(self) -> tuple[np.ndarray, ...]:
        road = self.env.road
        if not road:
            return tuple(np.zeros(o.space().shape, dtype=np.float32) for o in self.agents_observation_types)
        vehicles = road.vehicles
        # state: (V, 5) presence, x, y, vx, vy of every road vehicle, gathered once per call
        state = np.array([[1.0, *v.position, *v.velocity] for v in vehicles], dtype=np.float64).reshape(-1, 5)
        index = {id(v): k for k, v in enumerate(vehicles)}
        return tuple(self._observe_one(o, vehicles, state, index) for o in self.agents_observation_types)

    def _observe_one(self, obs_type: KinematicObservation, vehicles, state, index) -> np.ndarray:
        ego = obs_type.observer_vehicle
        k = index.get(id(ego))
        ego_row = state[k] if k is not None else np.array([1.0, *ego.position, *ego.velocity])
        positions = state[:, 1:3]  # (V, 2)

        delta = positions - ego.position  # (V, 2)
        dist = np.sqrt(delta[:, 0] * delta[:, 0] + delta[:, 1] * delta[:, 1])  # (V,)
        perception = self.env.PERCEPTION_DISTANCE
        near = np.abs(dist - perception) <= self.BOUNDARY_RTOL * perception
        for j in np.flatnonzero(near):  # exact re-check at the boundary, as highway-env computes it
            dist[j] = np.linalg.norm(vehicles[j].position - ego.position)
        mask = dist < perception
        if k is not None:
            mask[k] = False
        else:
            mask &= np.array([v is not ego for v in vehicles], dtype=bool)

        s_rel = self._lane_distances(ego, vehicles, positions)  # (V,) s_j - s_e along ego's lane
        if not obs_type.see_behind:
            mask &= -2 * ego.LENGTH < s_rel
        candidates = np.flatnonzero(mask)
        order = candidates[np.argsort(np.abs(s_rel[candidates]), kind="stable")]
        order = order[: obs_type.vehicles_count - 1]

        others = state[order]  # (m, 5)
        if not obs_type.absolute:
            others = others.copy()
            others[:, 1:] -= ego_row[1:]
        rows = np.vstack([ego_row[None, :], others])  # (1 + m, 5)
        columns = [self.SUPPORTED_FEATURES.index(f) for f in obs_type.features]
        rows = rows[:, columns]

        if obs_type.normalize:
            if not obs_type.features_range:
                obs_type.normalize_obs({})  # lets highway-env fill in its default ranges, once
            for feature, f_range in obs_type.features_range.items():
                if feature in obs_type.features:
                    c = obs_type.features.index(feature)
                    rows[:, c] = utils.lmap(rows[:, c], [f_range[0], f_range[1]], [-1, 1])
                    if obs_type.clip:
                        rows[:, c] = np.clip(rows[:, c], -1, 1)

        obs = np.zeros((obs_type.vehicles_count, len(obs_type.features)), dtype=np.float64)
        obs[: rows.shape[0]] = rows
        return obs.astype(np.float32)

    @staticmethod
    def _lane_distances(ego: Vehicle, vehicles, positions: np.ndarray) -> np.ndarray:
        """Signed longitudinal distances s_j - s_e along the ego's lane, as ``Vehicle.lane_distance_to``."""
        lane = ego.lane
        if isinstance(lane, StraightLane):  # SineLane too: its longitudinal coordinate is the straight one
            rel = positions - lane.start
            s = rel[:, 0] * lane.direction[0] + rel[:, 1] * lane.direction[1]
            s_ego = lane.local_coordinates(ego.position)[0]
            return s - s_ego
        return np.array([ego.lane_distance_to(v) for v in vehicles], dtype=np.float64)


class PaperMergeEnv(MergeEnv):
    """
    Multi-agent on-ramp merge of the MAPPO-PIS paper, on highway-env 1.12.1.

    Per agent i and decision, with v its speed, x its position, d its headway distance (``headway_distance``):

        r_i = -w_c * crashed + w_s * r_s + w_m * r_m + w_h * r_h
        r_s = clip((v - v_min) / (v_max - v_min), 0, 1)     ("code"; "paper": min(., 1), no lower clip)
        r_m = -exp(-(x - x_end)^2 / (10 L)) on the merge lane, else 0   (x_end = 420 m, L = 100 m)
        r_h = min(ln(d / (t_h v)), 0) if v > 0 else 0         ("code"; "paper": ln(d / (t_h v)) unclipped)

    with w_c = 200, w_s = 1, w_m = 4, w_h = 4, t_h = 1.2 s, [v_min, v_max] = [10, 30] m/s. The scalar step
    reward is the mean of r_i over the CAVs (the released code's global reward); the per-agent rewards are
    in ``info["agents_rewards"]``. The episode terminates when any CAV crashes and is truncated after
    ``duration`` decisions.
    """

    PERCEPTION_DISTANCE = 6.0 * 30.0  # [m] observation radius of the released code (highway-env: 200)

    # Road
    MAIN_LENGTH = 320.0  # [m] main line before the merge lane, a -> b (ramp straight 220 + converging 100)
    RAMP_STRAIGHT_LENGTH = 220.0  # [m] straight part of the ramp, j -> k
    CONVERGE_LENGTH = 100.0  # [m] sine part of the ramp, k -> b
    MERGE_LENGTH = 100.0  # [m] parallel merge lane, b -> c (the paper's L)
    AFTER_LENGTH = 100.0  # [m] main line after the merge, c -> d
    RAMP_Y = 10.5  # [m] lateral position of the straight ramp
    MERGE_Y = 4.0  # [m] lateral position of the merge lane (one lane width from the main line)
    SINE_AMPLITUDE = 3.25  # [m] amplitude of the converging sine lane
    SPEED_LIMIT = 30.0  # [m/s] lane speed limit (highway-env's IDM clips its target speed to it)
    MERGE_LANE_INDEX: LaneIndex = ("b", "c", 1)
    MERGE_END_X = MAIN_LENGTH + MERGE_LENGTH  # [m] x of the merge-lane end and of the obstacle

    # Spawning
    MAIN_SLOTS = (10.0, 50.0, 90.0, 130.0, 170.0, 210.0)  # [m] longitudinal spawn slots on ("a", "b", 0)
    RAMP_SLOTS = (5.0, 45.0, 85.0, 125.0, 165.0, 205.0)  # [m] longitudinal spawn slots on ("j", "k", 0)
    SPAWN_NOISE = 1.5  # [m] uniform longitudinal noise half-width
    INITIAL_SPEED_RANGE = (25.0, 27.0)  # [m/s] uniform initial speed
    AGGRESSIVE_SPAWN = 100.0  # [m] longitudinal position of the released mix's aggressive HV on the ramp
    DEFENSIVE_SPAWN = 120.0  # [m] longitudinal position of the released mix's timid HV on the main line
    CAV_COUNTS = {"easy": (1, 3), "hard": (3, 6)}  # [-] inclusive uniform ranges, paper and released code
    HV_COUNTS = {"easy": (1, 3), "hard": (3, 6)}  # [-] the paper's HV counts
    RELEASED_IDM_COUNTS = {"easy": (0, 1), "hard": (1, 4)}  # [-] IDM HVs of the released mix (+ 2 fixed HVs)
    MAX_CAVS = 6  # [-] largest n_cavs override (fits the slots together with MAX_HVS)
    MAX_HVS = 6  # [-] largest n_hvs override

    # Reward
    HEADWAY_DEFAULT_DISTANCE = 60.0  # [m] headway distance when no vehicle is ahead (or it is farther)

    MODES = ("easy", "hard")
    TRAFFIC = ("homogeneous", "heterogeneous", "released")
    REWARDS = ("code", "paper")
    OBSERVATION_BACKENDS = ("numpy", "highway-env")
    ACTION_IDLE = 1
    N_ACTIONS = 5

    _CONFIG_ALIASES = {
        "COLLISION_REWARD": "collision_reward",
        "HIGH_SPEED_REWARD": "high_speed_reward",
        "MERGING_LANE_COST": "merging_lane_cost",
        "HEADWAY_COST": "headway_cost",
        "HEADWAY_TIME": "headway_time",
    }

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        self._decisions = 0
        self._episode_counts: dict[str, int] = {}
        self._reward_cache: tuple[int, list[dict[str, float]], tuple[float, ...]] | None = None
        self.hv_styles: list[str] = []
        super().__init__(config=config, render_mode=render_mode)

    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        for key in ("right_lane_reward", "merging_speed_reward", "lane_change_reward"):
            cfg.pop(key, None)  # MergeEnv's single-agent reward terms, unused here
        cfg.update(
            {
                "observation": {
                    "type": "MultiAgentObservation",
                    "observation_config": {
                        "type": "Kinematics",
                        "features": ["presence", "x", "y", "vx", "vy"],
                        "vehicles_count": 5,
                        "features_range": {
                            "x": [-150.0, 150.0],
                            "y": [-12.0, 12.0],
                            "vx": [-45.0, 45.0],
                            "vy": [-45.0, 45.0],
                        },
                        "absolute": False,
                        "normalize": True,
                        "clip": False,
                        "see_behind": True,
                        "include_obstacles": False,
                        "order": "sorted",
                    },
                },
                "action": {
                    "type": "MultiAgentAction",
                    "action_config": {
                        "type": "DiscreteMetaAction",
                        "target_speeds": [10.0, 15.0, 20.0, 25.0, 30.0],
                    },
                },
                "observation_backend": "numpy",  # "numpy" (fast, same arrays) or "highway-env" (pandas)
                "simulation_frequency": 15,  # [Hz]
                "policy_frequency": 5,  # [Hz]
                "duration": 100,  # [decisions] episode length before truncation
                "mode": "easy",  # "easy" | "hard"
                "traffic": "homogeneous",  # "homogeneous" | "heterogeneous" | "released"
                "reward": "code",  # "code" | "paper"
                "n_cavs": None,  # override of the CAV count
                "n_hvs": None,  # override of the HV count (IDM HVs only, for "released")
                "collision_reward": 200.0,  # [-] w_c
                "high_speed_reward": 1.0,  # [-] w_s
                "merging_lane_cost": 4.0,  # [-] w_m
                "headway_cost": 4.0,  # [-] w_h
                "headway_time": 1.2,  # [s] t_h
                "reward_speed_range": [10.0, 30.0],  # [m/s] [v_min, v_max]
            }
        )
        return cfg

    # ------------------------------------------------------------------ configuration

    def configure(self, config: dict | None) -> None:
        if config:
            config = {self._CONFIG_ALIASES.get(k, k): v for k, v in config.items()}
        super().configure(config)

    def _validate_config(self) -> None:
        cfg = self.config
        for key, allowed in (
            ("mode", self.MODES),
            ("traffic", self.TRAFFIC),
            ("reward", self.REWARDS),
            ("observation_backend", self.OBSERVATION_BACKENDS),
        ):
            if cfg[key] not in allowed:
                raise ValueError(f"config[{key!r}] must be one of {allowed}, got {cfg[key]!r}")
        self._check_count("n_cavs", cfg["n_cavs"], 1, self.MAX_CAVS, "config")
        self._check_count("n_hvs", cfg["n_hvs"], 0, self.MAX_HVS, "config")
        duration = cfg["duration"]
        if not _is_int(duration) or duration < 1:
            raise ValueError(f"config['duration'] must be a positive integer (decisions), got {duration!r}")
        v_range = cfg["reward_speed_range"]
        if len(v_range) != 2 or not v_range[0] < v_range[1]:
            raise ValueError(f"config['reward_speed_range'] must be [v_min, v_max], got {v_range!r}")
        if not cfg["headway_time"] > 0:
            raise ValueError(f"config['headway_time'] must be > 0, got {cfg['headway_time']!r}")

    @staticmethod
    def _check_count(key: str, value: Any, low: int, high: int, where: str) -> None:
        if value is None:
            return
        if not _is_int(value) or not low <= value <= high:
            raise ValueError(f"{where}[{key!r}] must be None or an integer in [{low}, {high}], got {value!r}")

    @property
    def max_cavs(self) -> int:
        """Largest CAV count of the configured episodes (config n_cavs, else the mode's maximum)."""
        if self.config["n_cavs"] is not None:
            return int(self.config["n_cavs"])
        return self.CAV_COUNTS[self.config["mode"]][1]

    @property
    def decisions(self) -> int:
        """Decisions (env steps) taken in this episode."""
        return self._decisions

    # ------------------------------------------------------------------ gymnasium API

    def define_spaces(self) -> None:
        """Observation and action types from config (the NumPy observation for backend "numpy")."""
        self._validate_config()
        obs_config = self.config["observation"]
        if self.config["observation_backend"] == "numpy":
            if obs_config.get("type") != "MultiAgentObservation":
                raise ValueError(
                    "observation_backend 'numpy' needs observation type 'MultiAgentObservation', "
                    f"got {obs_config.get('type')!r}"
                )
            self.observation_type = NumpyMultiAgentKinematicObservation(self, **obs_config)
        else:
            self.observation_type = observation_factory(self, obs_config)
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """
        Reset to a new episode.

        :param options: ``{"n_cavs": k, "n_hvs": m}`` override the counts for this episode only;
            ``{"config": {...}}`` updates the config (persistently, as in highway-env). Other keys are
            ignored.
        """
        options = dict(options or {})
        overrides = {k: options.pop(k) for k in ("n_cavs", "n_hvs") if k in options}
        self._check_count("n_cavs", overrides.get("n_cavs"), 1, self.MAX_CAVS, "options")
        self._check_count("n_hvs", overrides.get("n_hvs"), 0, self.MAX_HVS, "options")
        self._episode_counts = {k: int(v) for k, v in overrides.items() if v is not None}
        self._acceleration_overrides = None
        return super().reset(seed=seed, options=options)

    def step(self, action):
        """Advance one decision (``simulation_frequency / policy_frequency`` simulation frames), with the
        acceleration overrides set by :meth:`set_acceleration_overrides` for this step, if any."""
        action = self._as_action_tuple(action)
        self._decisions += 1
        pending = getattr(self, "_acceleration_overrides", None)
        self._acceleration_overrides = None
        if not pending:
            return super().step(action)
        with acceleration_overrides(self, pending):
            return super().step(action)

    def set_acceleration_overrides(self, overrides: Mapping[int | str, Sequence[float]] | None) -> None:
        """
        Override CAV accelerations for the next ``step`` only (None or {} clears).

        :param overrides: controlled-vehicle index ``k`` (or the scene id ``"cav<k>"``) -> one longitudinal
            acceleration [m/s2] per simulation frame of the step (``simulation_frequency //
            policy_frequency`` values). For that step the CAV's acceleration at frame j is the j-th value
            instead of its speed controller's; its steering stays with its lateral controller, and
            highway-env's ``clip_actions`` still applies (a crashed vehicle brakes with a = -v). These are
            the semantics of ``ShieldResult.accelerations`` in the joint roll-out
            (:mod:`shieldpis.envs.overrides`).
        """
        if not overrides:
            self._acceleration_overrides = None
            return
        frames = frames_per_decision(self)
        cavs = self.controlled_vehicles
        out = {}
        for key, values in overrides.items():
            k = int(key[3:]) if isinstance(key, str) and key.startswith("cav") and key[3:].isdigit() else key
            if not _is_int(k) or not 0 <= k < len(cavs):
                raise ValueError(f"accelerations[{key!r}]: not a controlled vehicle (0-{len(cavs) - 1} or 'cav<k>')")
            out[cavs[k]] = check_override_values(values, frames, f"accelerations[{key!r}]")
        self._acceleration_overrides = out

    def _as_action_tuple(self, action) -> tuple[int, ...]:
        if np.isscalar(action):
            action = (action,)
        action = tuple(int(a) for a in np.asarray(action).ravel())
        n = len(self.controlled_vehicles)
        if len(action) != n or any(not 0 <= a < self.N_ACTIONS for a in action):
            raise ValueError(f"action must be {n} integers in [0, {self.N_ACTIONS}), got {action}")
        return action

    def _reset(self) -> None:
        self._decisions = 0
        self._reward_cache = None
        self._make_road()
        self._make_vehicles()

    def _is_terminated(self) -> bool:
        """Terminated when any CAV has crashed (into a vehicle or the obstacle)."""
        return any(v.crashed for v in self.controlled_vehicles)

    def _is_truncated(self) -> bool:
        """Truncated after ``duration`` decisions."""
        return self._decisions >= self.config["duration"]

    # ------------------------------------------------------------------ scene

    def _make_road(self) -> None:
        """
        The released code's road, added lane by lane in this order:

            ("a","b",0)  (0, 0)    -> (320, 0)    straight           [c, c]
            ("b","c",0)  (320, 0)  -> (420, 0)    straight           [c, s]
            ("c","d",0)  (420, 0)  -> (520, 0)    straight           [c, c]
            ("j","k",0)  (0, 10.5) -> (220, 10.5) straight, forbidden [c, c]
            ("k","b",0)  y(s) = 7.25 + 3.25 sin(2 pi s / 200 + pi / 2), s in [0, 100]: 10.5 -> 4,
                         forbidden [c, c]
            ("b","c",1)  (320, 4)  -> (420, 4)    straight, forbidden [n, c]

        and an ``Obstacle`` at (420, 4), the end of the merge lane.
        """
        net = RoadNetwork()
        c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
        x_b, x_c = self.MAIN_LENGTH, self.MERGE_END_X
        x_d = x_c + self.AFTER_LENGTH
        x_k = self.RAMP_STRAIGHT_LENGTH
        limit = self.SPEED_LIMIT

        net.add_lane("a", "b", StraightLane([0, 0], [x_b, 0], line_types=[c, c], speed_limit=limit))
        net.add_lane("b", "c", StraightLane([x_b, 0], [x_c, 0], line_types=[c, s], speed_limit=limit))
        net.add_lane("c", "d", StraightLane([x_c, 0], [x_d, 0], line_types=[c, c], speed_limit=limit))
        ljk = StraightLane(
            [0, self.RAMP_Y], [x_k, self.RAMP_Y], line_types=[c, c], forbidden=True, speed_limit=limit
        )
        lkb = SineLane(
            ljk.position(x_k, -self.SINE_AMPLITUDE),
            ljk.position(x_b, -self.SINE_AMPLITUDE),
            self.SINE_AMPLITUDE,
            2 * np.pi / (2 * self.CONVERGE_LENGTH),
            np.pi / 2,
            line_types=[c, c],
            forbidden=True,
            speed_limit=limit,
        )
        lbc = StraightLane(
            [x_b, self.MERGE_Y], [x_c, self.MERGE_Y], line_types=[n, c], forbidden=True, speed_limit=limit
        )
        net.add_lane("j", "k", ljk)
        net.add_lane("k", "b", lkb)
        net.add_lane("b", "c", lbc)
        road = Road(
            network=net,
            np_random=self.np_random,
            record_history=self.config["show_trajectories"],
            neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"],
        )
        road.objects.append(Obstacle(road, lbc.position(self.MERGE_LENGTH, 0)))
        self.road = road

    def _draw_counts(self) -> tuple[int, int]:
        """(n_cavs, n_hvs drawn from the mode; for "released" n_hvs counts the IDM HVs only)."""
        rng, cfg = self.np_random, self.config
        mode, traffic = cfg["mode"], cfg["traffic"]
        n_cavs = self._episode_counts.get("n_cavs", cfg["n_cavs"])
        if n_cavs is None:
            low, high = self.CAV_COUNTS[mode]
            n_cavs = int(rng.integers(low, high + 1))
        n_hvs = self._episode_counts.get("n_hvs", cfg["n_hvs"])
        if n_hvs is None:
            low, high = (self.RELEASED_IDM_COUNTS if traffic == "released" else self.HV_COUNTS)[mode]
            n_hvs = int(rng.integers(low, high + 1))
        return int(n_cavs), int(n_hvs)

    def _make_vehicles(self) -> None:
        """
        Spawn CAVs and HVs, all randomness from ``self.np_random``:

        - counts from the mode (or the n_cavs / n_hvs overrides);
        - CAVs: n_cavs // 2 slots of the main line, the rest of the ramp, without replacement; HVs likewise
          (n_hvs // 2 on the main line) from the remaining slots;
        - HV styles: homogeneous all "normal" (IDMVehicle); heterogeneous one of normal / aggressive / timid
          each, uniformly; released: IDM plus one AggressiveVehicle on the ramp at 100 m and one
          DefensiveVehicle on the main line at 120 m;
        - every vehicle: longitudinal noise U[-1.5, 1.5] m and initial speed U[25, 27] m/s; HVs track their
          initial speed, CAVs the nearest grid speed (25 m/s).

        Road order: CAVs (main line, then ramp), then HVs (spawn order, then the released extras).
        """
        rng, road = self.np_random, self.road
        n_cavs, n_hvs = self._draw_counts()
        main = ("a", "b", 0)
        ramp = ("j", "k", 0)

        free = {main: list(self.MAIN_SLOTS), ramp: list(self.RAMP_SLOTS)}

        def take(lane_index: LaneIndex, count: int) -> list[tuple[LaneIndex, float]]:
            chosen = [float(x) for x in rng.choice(free[lane_index], size=count, replace=False)]
            free[lane_index] = [x for x in free[lane_index] if x not in chosen]
            return [(lane_index, x) for x in chosen]

        cav_spawns = take(main, n_cavs // 2) + take(ramp, n_cavs - n_cavs // 2)
        hv_spawns = take(main, n_hvs // 2) + take(ramp, n_hvs - n_hvs // 2)
        traffic = self.config["traffic"]
        if traffic == "heterogeneous":
            names = list(HV_STYLES)
            styles = [names[int(i)] for i in rng.integers(0, len(names), size=n_hvs)]
        else:
            styles = ["normal"] * n_hvs
        if traffic == "released":
            hv_spawns += [(ramp, self.AGGRESSIVE_SPAWN), (main, self.DEFENSIVE_SPAWN)]
            styles += ["aggressive", "timid"]

        spawns = cav_spawns + hv_spawns
        noise = rng.uniform(-self.SPAWN_NOISE, self.SPAWN_NOISE, size=len(spawns))
        speeds = rng.uniform(*self.INITIAL_SPEED_RANGE, size=len(spawns))

        def place(i: int) -> tuple[np.ndarray, float, float]:
            lane = road.network.get_lane(spawns[i][0])
            s = spawns[i][1] + noise[i]
            return lane.position(s, 0.0), lane.heading_at(s), float(speeds[i])

        cav_class = self.action_type.vehicle_class
        cavs = []
        for i in range(len(cav_spawns)):
            position, heading, speed = place(i)
            cavs.append(cav_class(road, position, heading=heading, speed=speed))
        hvs = []
        for j, style in enumerate(styles):
            position, heading, speed = place(len(cav_spawns) + j)
            hvs.append(HV_STYLES[style](road, position, heading=heading, speed=speed))
        road.vehicles.extend(cavs + hvs)
        self.controlled_vehicles = cavs
        self.hv_styles = styles

    def set_vehicles(self, cavs: list[Vehicle], hvs: list[Vehicle] = ()) -> None:
        """
        Replace the scene's vehicles (e.g. for a hand-made situation); re-links actions and observations.

        The road, the decision counter and the config are kept; ``cavs`` must be ``MDPVehicle``s on
        ``self.road``.
        """
        self.road.vehicles = list(cavs) + list(hvs)
        self.controlled_vehicles = list(cavs)
        self.hv_styles = [hv_style(v) for v in hvs]
        self._reward_cache = None
        self.define_spaces()

    # ------------------------------------------------------------------ reward

    def headway_distance(self, vehicle: Vehicle) -> float:
        """
        Headway distance d [m] of the released code: the smallest centre-to-centre x gap to a road vehicle
        ahead (x_j > x) whose lane index is the vehicle's lane or ``next_lane(lane)``, capped at 60 m (the
        default when no vehicle is ahead). On the merge lane next_lane is ("c","d",0), so the main line after
        the merge counts.
        """
        network = self.road.network
        lanes = (vehicle.lane_index, network.next_lane(vehicle.lane_index, position=vehicle.position))
        x = vehicle.position[0]
        d = self.HEADWAY_DEFAULT_DISTANCE
        for other in self.road.vehicles:
            if other is not vehicle and other.position[0] > x and other.lane_index in lanes:
                d = min(d, other.position[0] - x)
        return float(d)

    def agent_reward_terms(self, vehicle: Vehicle) -> dict[str, float]:
        """
        The unweighted terms of r_i, keyed by the config key of their weight (reward = sum of weight * term):

            collision_reward  = -1 if crashed else 0
            high_speed_reward = clip((v - v_min) / (v_max - v_min), 0, 1)    ("paper": min(., 1))
            merging_lane_cost = -exp(-(x - 420)^2 / (10 * 100)) on ("b","c",1), else 0
            headway_cost      = min(ln(d / (t_h v)), 0) if v > 0 else 0      ("paper": ln(d / (t_h v)))
        """
        cfg = self.config
        paper = cfg["reward"] == "paper"
        v = vehicle.speed
        scaled_speed = utils.lmap(v, cfg["reward_speed_range"], [0, 1])
        high_speed = min(scaled_speed, 1.0) if paper else float(np.clip(scaled_speed, 0.0, 1.0))
        if vehicle.lane_index == self.MERGE_LANE_INDEX:
            x = vehicle.position[0]
            merging = -float(np.exp(-((x - self.MERGE_END_X) ** 2) / (10.0 * self.MERGE_LENGTH)))
        else:
            merging = 0.0
        if v > 0:
            log_headway = float(np.log(self.headway_distance(vehicle) / (cfg["headway_time"] * v)))
            headway = log_headway if paper else min(log_headway, 0.0)
        else:
            headway = 0.0
        return {
            "collision_reward": -float(vehicle.crashed),
            "high_speed_reward": float(high_speed),
            "merging_lane_cost": merging,
            "headway_cost": headway,
        }

    def agent_reward(self, vehicle: Vehicle) -> float:
        """r_i = sum over the terms of ``agent_reward_terms`` of config[term] * term."""
        terms = self.agent_reward_terms(vehicle)
        return float(sum(self.config[name] * value for name, value in terms.items()))

    def _agents_rewards(self) -> tuple[list[dict[str, float]], tuple[float, ...]]:
        """Per-CAV reward terms and rewards for the current state, computed once per simulation frame."""
        if self._reward_cache is not None and self._reward_cache[0] == self.steps:
            return self._reward_cache[1], self._reward_cache[2]
        terms = [self.agent_reward_terms(v) for v in self.controlled_vehicles]
        rewards = tuple(float(sum(self.config[k] * t[k] for k in t)) for t in terms)
        self._reward_cache = (self.steps, terms, rewards)
        return terms, rewards

    def _reward(self, action) -> float:
        """Mean of the per-agent rewards r_i over the CAVs (the released code's global reward)."""
        _, rewards = self._agents_rewards()
        return float(np.mean(rewards)) if rewards else 0.0

    def _rewards(self, action) -> dict[str, float]:
        """Mean over the CAVs of each unweighted reward term (highway-env's info["rewards"])."""
        terms, _ = self._agents_rewards()
        if not terms:
            return {}
        return {k: float(np.mean([t[k] for t in terms])) for k in terms[0]}

    # ------------------------------------------------------------------ info and masks

    def action_masks(self) -> np.ndarray:
        """(n_cavs, 5) int8: 1 where the action is available to that CAV (its own DiscreteMetaAction)."""
        mask = np.zeros((len(self.controlled_vehicles), self.N_ACTIONS), dtype=np.int8)
        for i, action_type in enumerate(self.action_type.agents_action_types):
            mask[i, action_type.get_available_actions()] = 1
        return mask

    def _info(self, obs, action=None) -> dict:
        info = super()._info(obs, action)
        cavs = self.controlled_vehicles
        _, rewards = self._agents_rewards()
        crashed = tuple(bool(v.crashed) for v in cavs)
        speeds = tuple(float(v.speed) for v in cavs)
        info.update(
            {
                "crashed": any(crashed),
                "agents_rewards": rewards,
                "agents_terminated": crashed,
                "agents_crashed": crashed,
                "agents_speeds": speeds,
                "agents_positions": tuple((float(v.position[0]), float(v.position[1])) for v in cavs),
                "action_mask": self.action_masks(),
                "average_speed": float(np.mean(speeds)) if speeds else 0.0,
                "n_cavs": len(cavs),
                "n_hvs": len(self.road.vehicles) - len(cavs),
            }
        )
        return info


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


__all__ = [
    "HV_STYLES",
    "NumpyMultiAgentKinematicObservation",
    "PaperMergeEnv",
    "hv_style",
]
