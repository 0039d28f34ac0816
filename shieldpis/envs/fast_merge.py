"""A batched fast simulator of the paper's merge scenario: E scenes stepped at once by :mod:`shieldpis.models`.

:class:`FastMergeEnv` is a gymnasium ``VectorEnv`` of ``num_envs`` independent episodes of the reference env
``shieldpis/Merge-v0`` (:class:`~shieldpis.envs.highway_merge.PaperMergeEnv`): the same road, modes,
traffic mixes, spawn logic and random draws (per-env seeds reproduce the reference env's episode for the
same seed), observation, action masks, reward, termination and info, without any highway-env object in
the step. Every simulation frame is one :meth:`shieldpis.models.Simulator.frame` call for all E scenes; the
observation, reward and masks are computed for all E scenes in a few array operations.

    from shieldpis.envs import make_fast_merge
    env = make_fast_merge(num_envs=64, mode="hard", seed=0)     # or gymnasium.make_vec("shieldpis/FastMerge-v0",
    obs, info = env.reset()                                   #    num_envs=64, config={"mode": "hard"})
    obs, rewards, terminated, truncated, info = env.step(actions)              # actions (E, C) ints 0-4
    obs, rewards, terminated, truncated, info = env.step(actions, accelerations=acc)   # acc (E, C) m/s2, NaN

Shapes, with C = the largest CAV count of the configured episodes (3 easy, 6 hard, or ``n_cavs``):

- ``obs (E, C, 5, 5)`` float32: per CAV, the reference env's Kinematics rows (presence, x, y, vx, vy; ego
  absolute, 4 nearest neighbours within 180 m relative, normalised, not clipped); zero for padded CAV slots;
- ``actions (E, C)``: meta-action codes (0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER) of CAV
  ``c`` of env ``e`` (``env.controlled_vehicles[c]`` in the reference env); entries of padded slots are
  ignored; ``accelerations (E, C)`` or ``(E, C, frames)`` [m/s2] replace a CAV's speed controller at every
  simulation frame of this decision (steering unchanged; NaN: the speed controller), as
  :func:`shieldpis.predict.joint_rollout` ``accelerations``;
- ``rewards (E,)``: the reference env's scalar reward, the mean of the per-CAV rewards r_i, which are in
  ``info["agents_rewards"] (E, C)`` (0 in padded slots);
- ``terminated (E,)``: some CAV crashed; ``truncated (E,)``: ``duration`` decisions taken;
- ``info``: per env (leading axis E) the reference env's keys ``speed``, ``crashed``, ``action``,
  ``rewards`` (dict of the mean reward terms), ``agents_rewards``, ``agents_terminated``,
  ``agents_crashed``, ``agents_speeds``, ``agents_positions (E, C, 2)``, ``action_mask (E, C, 5)`` int8,
  ``average_speed``, ``n_cavs``, ``n_hvs``; plus ``agents_mask (E, C)`` (True for the slots of real CAVs;
  padded slots have only IDLE available in ``action_mask``), ``decisions (E,)`` and, with a shield,
  ``shield`` (``proposed``, ``executed``, ``intervened``, ``certified`` ``(E, C)``, ``all_certified (E,)``,
  ``time_ms``).

Autoreset: ``metadata["autoreset_mode"]`` is ``AutoresetMode.SAME_STEP`` (default) or ``NEXT_STEP``
(``autoreset_mode=`` argument). SAME_STEP: an env whose episode ends at this step is reset in the same
call; ``obs`` holds the new episode's first observation and ``info["final_obs"] (E,)`` (object array,
None elsewhere), ``info["final_info"]`` (the ending step's info, per env) and the masks
``info["_final_obs"]``, ``info["_final_info"]`` say which ended. NEXT_STEP: the step after the end resets
that env (its action is ignored) and returns reward 0, ``terminated = truncated = False``.

Seeds: ``reset(seed=s)`` seeds env k with ``s + k`` (or ``seed=[s_0, ..., s_{E-1}]``); env k then draws every
episode from its own generator exactly as ``PaperMergeEnv.reset(seed=s_k)`` followed by seedless resets.
A shield (``shield="sem"`` or an instance) corrects the actions of all E scenes at every step through
:func:`shieldpis.shields.batch.correct_batch`, as :class:`~shieldpis.wrappers.ShieldWrapper` does one env.
``render_mode="rgb_array"``: ``render(index=k)`` draws scene k (matplotlib, offscreen).
"""

from __future__ import annotations

import numbers
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from shieldpis.models import Simulator, TrafficState, _ckernel, control
from shieldpis.models.state import scene_of
from shieldpis.road import Road
from shieldpis.scene import CAV_TARGET_SPEEDS, LANE_CHANGE_DELAY, STYLES, Scene

MAIN_LANE = ("a", "b", 0)
RAMP_LANE = ("j", "k", 0)
MERGE_LANE = ("b", "c", 1)
OBS_FEATURES = ("presence", "x", "y", "vx", "vy")
OBS_ROWS = 5  # [-] observed vehicles per CAV: ego + 4 neighbours
N_ACTIONS = 5

# the reference env's config keys this simulator reproduces (others are rejected)
_KEYS = ("mode", "traffic", "reward", "n_cavs", "n_hvs", "duration", "simulation_frequency", "policy_frequency",
         "collision_reward", "high_speed_reward", "merging_lane_cost", "headway_cost", "headway_time",
         "reward_speed_range")
_ALIASES = {"COLLISION_REWARD": "collision_reward", "HIGH_SPEED_REWARD": "high_speed_reward",
            "MERGING_LANE_COST": "merging_lane_cost", "HEADWAY_COST": "headway_cost", "HEADWAY_TIME": "headway_time"}
_REWARD_TERMS = ("collision_reward", "high_speed_reward", "merging_lane_cost", "headway_cost")
# the values of an empty vehicle slot (TrafficState.from_scenes pads with the same)
_PAD = {"x": 0.0, "y": 0.0, "heading": 0.0, "speed": 0.0, "length": 5.0, "width": 2.0, "lane": 0, "target_lane": 0,
        "target_speed": 0.0, "crashed": False, "timer": 0.0, "delta": 4.0, "impact_x": np.nan, "impact_y": np.nan,
        "is_cav": False, "style": 0, "active": False}


def _reference():
    from shieldpis.envs.highway_merge import PaperMergeEnv

    return PaperMergeEnv


def default_config() -> dict:
    """The reference env's defaults for the keys the fast simulator reads."""
    ref = _reference()
    cfg = ref.default_config()
    return {k: cfg[k] for k in _KEYS}


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def check_config(config: dict | None) -> dict:
    """The full config (defaults filled in); ``ValueError`` naming the key for anything wrong."""
    ref = _reference()
    cfg = default_config()
    for key, value in (config or {}).items():
        key = _ALIASES.get(key, key)
        if key not in cfg:
            raise ValueError(f"config[{key!r}]: not a key of the fast simulator (known: {sorted(cfg)})")
        cfg[key] = value
    for key, allowed in (("mode", ref.MODES), ("traffic", ref.TRAFFIC), ("reward", ref.REWARDS)):
        if cfg[key] not in allowed:
            raise ValueError(f"config[{key!r}] must be one of {allowed}, got {cfg[key]!r}")
    for key, low, high in (("n_cavs", 1, ref.MAX_CAVS), ("n_hvs", 0, ref.MAX_HVS)):
        value = cfg[key]
        if value is not None and (not _is_int(value) or not low <= value <= high):
            raise ValueError(f"config[{key!r}] must be None or an integer in [{low}, {high}], got {value!r}")
    for key in ("duration", "simulation_frequency", "policy_frequency"):
        if not _is_int(cfg[key]) or cfg[key] < 1:
            raise ValueError(f"config[{key!r}] must be a positive integer, got {cfg[key]!r}")
    if cfg["simulation_frequency"] % cfg["policy_frequency"]:
        raise ValueError("config['simulation_frequency'] must be a multiple of config['policy_frequency']")
    v_range = cfg["reward_speed_range"]
    if len(v_range) != 2 or not v_range[0] < v_range[1]:
        raise ValueError(f"config['reward_speed_range'] must be [v_min, v_max], got {v_range!r}")
    for key in ("collision_reward", "high_speed_reward", "merging_lane_cost", "headway_cost", "headway_time"):
        value = cfg[key]
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not np.isfinite(value):
            raise ValueError(f"config[{key!r}] must be a finite number, got {value!r}")
    if not cfg["headway_time"] > 0:
        raise ValueError(f"config['headway_time'] must be > 0, got {cfg['headway_time']!r}")
    return cfg


class FastMergeEnv(VectorEnv):
    """``num_envs`` episodes of the reference merge env, stepped together (see the module docstring)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, num_envs: int = 1, config: dict | None = None, shield=None, render_mode: str | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP, seed: int | None = None,
                 **shield_config) -> None:
        if not _is_int(num_envs) or num_envs < 1:
            raise ValueError(f"num_envs: must be a positive integer, got {num_envs!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: must be None or 'rgb_array', got {render_mode!r}")
        mode = AutoresetMode(autoreset_mode) if isinstance(autoreset_mode, str) else autoreset_mode
        if mode not in (AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP):
            raise ValueError(f"autoreset_mode: must be SAME_STEP or NEXT_STEP, got {autoreset_mode!r}")
        self.config = check_config(config)
        ref = _reference()
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.autoreset_mode = mode
        self.road = Road.preset("paper-merge")
        self.frames = self.config["simulation_frequency"] // self.config["policy_frequency"]
        self.dt = 1.0 / self.config["simulation_frequency"]
        self.sim = Simulator(self.road, CAV_TARGET_SPEEDS, self.dt)
        self.grid = np.asarray(CAV_TARGET_SPEEDS)
        cfg = self.config
        self.max_cavs = cfg["n_cavs"] if cfg["n_cavs"] is not None else ref.CAV_COUNTS[cfg["mode"]][1]
        if cfg["n_hvs"] is not None:
            max_hvs = cfg["n_hvs"]
        elif cfg["traffic"] == "released":
            max_hvs = ref.RELEASED_IDM_COUNTS[cfg["mode"]][1]
        else:
            max_hvs = ref.HV_COUNTS[cfg["mode"]][1]
        self.max_vehicles = self.max_cavs + max_hvs + (2 if cfg["traffic"] == "released" else 0)
        c = self.max_cavs
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (c, OBS_ROWS, len(OBS_FEATURES)), np.float32)
        self.single_action_space = spaces.MultiDiscrete(np.full(c, N_ACTIONS))
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._lane = {key: self.road.lane_index(key) for key in (MAIN_LANE, RAMP_LANE, MERGE_LANE)}
        self._merge_lane = self._lane[MERGE_LANE]
        self._ref = ref
        self.shield = None
        if shield is not None:
            from shieldpis.shields.base import make_shield

            self.shield = make_shield(shield, **shield_config) if isinstance(shield, str) else shield
            if not hasattr(self.shield, "correct"):
                raise ValueError("shield: must have a correct(scene, actions) method")
            if hasattr(self.shield, "frames_per_decision"):  # predict with the env's own decision period
                self.shield.frames_per_decision, self.shield.dt = self.frames, self.dt
        elif shield_config:
            raise ValueError(f"{sorted(shield_config)[0]}: shield config given without a shield")
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self.state: TrafficState | None = None
        self.n_cavs = np.zeros(self.num_envs, dtype=np.int64)
        self.n_hvs = np.zeros(self.num_envs, dtype=np.int64)
        self.hv_styles: list[list[str]] = [[] for _ in range(self.num_envs)]
        self.decisions = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)  # NEXT_STEP: reset at the next step
        self._episode_counts: dict[str, int] = {}
        self._initial_seed = seed
        self.closed = False

    # ------------------------------------------------------------------ episodes

    def _seeds(self, seed) -> list[int | None]:
        if seed is None:
            return [None] * self.num_envs
        if _is_int(seed):
            return [int(seed) + k for k in range(self.num_envs)]
        seeds = list(seed)
        if len(seeds) != self.num_envs or any(s is not None and not _is_int(s) for s in seeds):
            raise ValueError(f"seed: must be an integer or {self.num_envs} integers (or None), got {seed!r}")
        return [None if s is None else int(s) for s in seeds]

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict | None = None):
        """Start a new episode in every env. ``seed``: int s (env k gets s + k), one seed per env, or None
        (each env goes on with its own generator). ``options``: ``{"n_cavs": k, "n_hvs": m}`` override the
        counts of the episodes this call starts (as the reference env's reset options; autoresets draw from
        the config again); ``{"mask": (E,) bool}`` resets only those envs."""
        options = dict(options or {})
        mask = options.pop("mask", None)
        ref = self._ref
        counts = {}
        for key, low, high in (("n_cavs", 1, self.max_cavs), ("n_hvs", 0, ref.MAX_HVS)):
            if key in options:
                value = options.pop(key)
                if value is not None and (not _is_int(value) or not low <= value <= high):
                    raise ValueError(f"options[{key!r}] must be None or an integer in [{low}, {high}], got {value!r}")
                if value is not None:
                    counts[key] = int(value)
        hv_slots = self.max_vehicles - self.max_cavs - (2 if self.config["traffic"] == "released" else 0)
        if counts.get("n_hvs", 0) > hv_slots:
            raise ValueError(f"options['n_hvs']: this env has {hv_slots} HV slots (set config n_hvs for more)")
        if options:
            raise ValueError(f"options: unknown key {sorted(options)[0]!r} (known: n_cavs, n_hvs, mask)")
        if seed is None and self._initial_seed is not None and self.state is None:
            seed = self._initial_seed
        seeds = self._seeds(seed)
        if self.state is None or mask is None:
            which = np.ones(self.num_envs, dtype=bool)
        else:
            which = np.asarray(mask, dtype=bool)
            if which.shape != (self.num_envs,):
                raise ValueError(f"options['mask']: must have shape ({self.num_envs},), got {which.shape}")
        for k in np.flatnonzero(which):
            if seeds[k] is not None or self._rngs[k] is None:
                self._rngs[k], _ = seeding.np_random(seeds[k])
        self._episode_counts = counts
        try:
            self._reset_rows(which)
        finally:
            self._episode_counts = {}
        self._needs_reset[which] = False
        obs = self._observe()
        return obs, self._info(None)

    def _reset_rows(self, which: np.ndarray) -> None:
        """Spawn new episodes in the envs ``which (E,)``: each env's draws from its own generator, then the
        vehicles of all of them placed at once (elementwise, the same values as one env at a time)."""
        rows = np.flatnonzero(which)
        draws = [self._draw_spawns(self._rngs[k]) for k in rows]
        e, v = self.num_envs, self.max_vehicles
        if self.state is None:
            arrays = {name: np.full((e, v), value, dtype=np.float64 if isinstance(value, float) else
                                    np.asarray(value).dtype) for name, value in _PAD.items()}
        else:
            arrays = {name: getattr(self.state, name).copy() for name in self.state.__dataclass_fields__}
        if len(rows):
            lanes, coords, speeds, style_ids, n_cavs, styles = zip(*draws)
            counts = np.array([len(lane) for lane in lanes], dtype=np.int64)
            scene = np.repeat(rows, counts)  # the env of each spawned vehicle, and its slot
            slot = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
            columns = self._place(*(np.concatenate(parts) for parts in (lanes, coords, speeds, style_ids)))
            for name, arr in arrays.items():
                arr[rows] = _PAD[name]
                arr[scene, slot] = columns[name]
            self.n_cavs[rows], self.n_hvs[rows] = n_cavs, counts - np.array(n_cavs)
            for k, hv_styles in zip(rows, styles):
                self.hv_styles[k] = hv_styles
            self.decisions[rows] = 0
        for arr in arrays.values():
            arr.setflags(write=False)
        self.state = TrafficState(**arrays)

    def _draw_counts(self, rng: np.random.Generator) -> tuple[int, int]:
        """PaperMergeEnv._draw_counts, the same draws in the same order."""
        ref, cfg = self._ref, self.config
        mode, traffic = cfg["mode"], cfg["traffic"]
        n_cavs = self._episode_counts.get("n_cavs", cfg["n_cavs"])
        if n_cavs is None:
            low, high = ref.CAV_COUNTS[mode]
            n_cavs = int(rng.integers(low, high + 1))
        n_hvs = self._episode_counts.get("n_hvs", cfg["n_hvs"])
        if n_hvs is None:
            low, high = (ref.RELEASED_IDM_COUNTS if traffic == "released" else ref.HV_COUNTS)[mode]
            n_hvs = int(rng.integers(low, high + 1))
        return int(n_cavs), int(n_hvs)

    def _draw_spawns(self, rng: np.random.Generator):
        """PaperMergeEnv._make_vehicles' draws, the same in the same order: per vehicle its lane, spawn
        coordinate [m], speed [m/s], CAV flag and style index (CAVs first); the CAV count, the HV styles."""
        ref = self._ref
        n_cavs, n_hvs = self._draw_counts(rng)
        free = {MAIN_LANE: list(ref.MAIN_SLOTS), RAMP_LANE: list(ref.RAMP_SLOTS)}

        def take(lane_key, count):
            chosen = [float(x) for x in rng.choice(free[lane_key], size=count, replace=False)]
            free[lane_key] = [x for x in free[lane_key] if x not in chosen]
            return [(lane_key, x) for x in chosen]

        cav_spawns = take(MAIN_LANE, n_cavs // 2) + take(RAMP_LANE, n_cavs - n_cavs // 2)
        hv_spawns = take(MAIN_LANE, n_hvs // 2) + take(RAMP_LANE, n_hvs - n_hvs // 2)
        traffic = self.config["traffic"]
        if traffic == "heterogeneous":
            styles = [STYLES[int(i)] for i in rng.integers(0, len(STYLES), size=n_hvs)]
        else:
            styles = ["normal"] * n_hvs
        if traffic == "released":
            hv_spawns += [(RAMP_LANE, ref.AGGRESSIVE_SPAWN), (MAIN_LANE, ref.DEFENSIVE_SPAWN)]
            styles += ["aggressive", "timid"]
        spawns = cav_spawns + hv_spawns
        noise = rng.uniform(-ref.SPAWN_NOISE, ref.SPAWN_NOISE, size=len(spawns))
        speeds = rng.uniform(*ref.INITIAL_SPEED_RANGE, size=len(spawns))
        lane = np.array([self._lane[key] for key, _ in spawns], dtype=np.int64)
        s = np.array([x for _, x in spawns], dtype=np.float64) + noise
        style = np.array([-1] * n_cavs + [STYLES.index(st) for st in styles], dtype=np.int64)
        return lane, s, speeds.astype(np.float64), style, n_cavs, styles

    def _place(self, lane: np.ndarray, s: np.ndarray, speed: np.ndarray, style: np.ndarray) -> dict:
        """The spawned vehicles' state columns (``Vehicle.__init__``: the closest lane; ``MDPVehicle``: the
        set-point snapped to the grid; ``IDMVehicle``: the set-point is the initial speed, the MOBIL timer
        ``(x + y) pi mod 1``), for vehicles of any envs at once."""
        road, grid = self.road, self.grid
        if not len(lane):
            return {name: np.zeros(0) for name in _PAD}
        pos = road.position(lane, s, 0.0)  # (n, 2)
        heading = road.heading_at(lane, s)
        closest = road.closest_lane(pos, heading)
        is_cav = style < 0
        snapped = grid[control.speed_to_index(speed, grid)]
        timer = ((pos[:, 0] + pos[:, 1]) * np.pi) % LANE_CHANGE_DELAY  # default_lane_change_timer, elementwise
        return {
            "x": pos[:, 0], "y": pos[:, 1], "heading": heading, "speed": speed, "length": 5.0, "width": 2.0,
            "lane": closest, "target_lane": closest, "target_speed": np.where(is_cav, snapped, speed),
            "crashed": False, "timer": np.where(is_cav, 0.0, timer), "delta": 4.0, "impact_x": np.nan,
            "impact_y": np.nan, "is_cav": is_cav, "style": style, "active": True,
        }

    # ------------------------------------------------------------------ stepping

    @property
    def agents_mask(self) -> np.ndarray:
        """(E, C) True for the slots of real CAVs."""
        return np.arange(self.max_cavs)[None, :] < self.n_cavs[:, None]

    def _check_actions(self, actions) -> np.ndarray:
        arr = np.asarray(actions)
        e, c = self.num_envs, self.max_cavs
        if arr.shape == (e,) and c == 1:
            arr = arr[:, None]
        if arr.shape != (e, c):
            raise ValueError(f"actions: must have shape ({e}, {c}) (one code per CAV slot), got {arr.shape}")
        if not np.issubdtype(arr.dtype, np.integer):
            if not np.issubdtype(arr.dtype, np.floating) or not np.all(np.isfinite(arr) & (arr == np.round(arr))):
                raise ValueError("actions: must be integer action codes 0-4")
            arr = arr.astype(np.int64)
        mask = self.agents_mask
        bad = mask & ((arr < 0) | (arr >= N_ACTIONS))
        if bad.any():
            k, i = np.argwhere(bad)[0]
            raise ValueError(f"actions[{k}, {i}]: must be an action code 0-4, got {arr[k, i]!r}")
        return np.where(mask, arr, control.IDLE).astype(np.int64)

    def _check_accelerations(self, accelerations) -> np.ndarray | None:
        if accelerations is None:
            return None
        acc = np.asarray(accelerations, dtype=np.float64)
        e, c, f = self.num_envs, self.max_cavs, self.frames
        if acc.shape == (e, c):
            acc = np.repeat(acc[:, :, None], f, axis=2)
        if acc.shape != (e, c, f):
            raise ValueError(f"accelerations: must have shape ({e}, {c}) or ({e}, {c}, {f}) [m/s2], got {acc.shape}")
        if np.isinf(acc).any():
            raise ValueError("accelerations: must be finite numbers [m/s2] or NaN (no override)")
        return acc

    def step(self, actions, accelerations=None):
        """Advance every env one decision (``frames`` simulation frames); see the module docstring."""
        codes = self._check_actions(actions)
        acc = self._check_accelerations(accelerations)
        resetting = self._needs_reset.copy() if self.autoreset_mode is AutoresetMode.NEXT_STEP else None
        shield_info = next_state = None
        if self.shield is not None:
            codes, shield_info, next_state, shield_acc = self._shield(codes, keep_next=acc is None)
            if shield_acc is not None:  # the shield's overrides for this step's frames, the caller's elsewhere
                acc = shield_acc if acc is None else np.where(np.isnan(shield_acc), acc, shield_acc)
        if next_state is not None:  # the first decision of the shield's final roll-out is this very step
            self.state = next_state
        else:
            e, v, c = self.num_envs, self.max_vehicles, self.max_cavs
            decision = np.full((e, v), control.NO_ACTION, dtype=np.int64)
            decision[:, :c] = np.where(self.agents_mask, codes, control.NO_ACTION)
            override = None
            if acc is not None:  # (E, frames, V): the CAVs' overrides of each frame, NaN elsewhere
                override = np.full((e, self.frames, v), np.nan)
                override[:, :, :c] = np.where(self.agents_mask[:, None, :], np.moveaxis(acc, 2, 1), np.nan)
            self.state, _ = self.sim.run(self.state, self.frames, self.frames, decision[:, None, :], override)
        self.decisions += 1
        obs = self._observe()
        info = self._info(codes)
        rewards = info.pop("_reward")
        terminated = info["crashed"].copy()
        truncated = self.decisions >= self.config["duration"]
        if shield_info is not None:
            info["shield"] = shield_info
        if self.autoreset_mode is AutoresetMode.NEXT_STEP:
            if resetting.any():
                self._reset_rows(resetting)
                rows = np.flatnonzero(resetting)
                obs[rows] = self._observe(rows)
                _merge_rows(info, self._info(None, rows), rows)
                rewards[resetting], terminated[resetting], truncated[resetting] = 0.0, False, False
            self._needs_reset = terminated | truncated
            return obs, rewards, terminated, truncated, info
        done = terminated | truncated
        if done.any():
            final_obs = np.full(self.num_envs, None, dtype=object)
            for k in np.flatnonzero(done):
                final_obs[k] = obs[k].copy()
            final_info = _select_rows(info, done)
            self._reset_rows(done)
            rows = np.flatnonzero(done)
            obs[rows] = self._observe(rows)
            _merge_rows(info, self._info(None, rows), rows)
            info["final_obs"], info["_final_obs"] = final_obs, done.copy()
            info["final_info"], info["_final_info"] = final_info, done.copy()
        return obs, rewards, terminated, truncated, info

    # ------------------------------------------------------------------ shield

    def scene(self, index: int) -> Scene:
        """Scene ``index`` as a :class:`~shieldpis.scene.Scene` (``cav<k>`` is CAV slot k, ``hv<k>`` HV k)."""
        return scene_of(self.road, self.state, index, int(self.n_cavs[index]))

    def _shield(self, codes: np.ndarray, keep_next: bool):
        from shieldpis.shields.batch import correct_state

        start = time.perf_counter()
        out = correct_state(self.shield, self.road, self.state, self.n_cavs, codes, self.sim, keep_next)
        mask = self.agents_mask
        executed = np.where(mask, out.actions, codes)
        info = {
            "name": getattr(self.shield, "name", type(self.shield).__name__),
            "proposed": codes.copy(),
            "executed": executed,
            "intervened": out.intervened & mask,
            "certified": out.certified & mask,
            "all_certified": (out.certified | ~mask).all(axis=1),
            "time_ms": 1000 * (time.perf_counter() - start),
        }
        acc = None
        if out.accelerations is not None:
            acc = np.full((self.num_envs, self.max_cavs, self.frames), np.nan)
            t = min(self.frames, out.accelerations.shape[2])
            acc[:, :, :t] = np.where(mask[..., None], out.accelerations[:, :, :t], np.nan)
            info["accelerations"] = acc
        return executed, info, (out.next_state if acc is None else None), acc

    # ------------------------------------------------------------------ observation, reward, info

    def _rows(self, rows):
        """(state, agents_mask, n_cavs, n_hvs, decisions) of the envs ``rows`` (all when None)."""
        if rows is None:
            return self.state, self.agents_mask, self.n_cavs, self.n_hvs, self.decisions
        st = TrafficState(**{name: getattr(self.state, name)[rows] for name in self.state.__dataclass_fields__})
        return st, self.agents_mask[rows], self.n_cavs[rows], self.n_hvs[rows], self.decisions[rows]

    def _observe(self, rows=None) -> np.ndarray:
        st, mask, *_ = self._rows(rows)
        return observe(self.road, st, self.max_cavs, mask, self._ref.PERCEPTION_DISTANCE,
                       tables=self.sim.exact_tables)

    def action_masks(self) -> np.ndarray:
        """(E, C, 5) int8: the reference env's ``action_masks`` per env (padded slots: IDLE only)."""
        return action_masks(self.road, self.state, self.max_cavs, self.agents_mask, self.grid, self.sim.exact_tables)

    def _info(self, codes, rows=None) -> dict:
        """The info arrays of the envs ``rows`` (all when None); ``codes``: the executed actions (None: a reset)."""
        st, mask, n, n_hvs, decisions = self._rows(rows)
        c = self.max_cavs
        terms = reward_terms(self.road, st, c, self.config, self._merge_lane, self.sim.exact_tables)
        cfg = self.config
        total = 0.0 + cfg["collision_reward"] * terms["collision_reward"]  # Python sum's order
        for name in _REWARD_TERMS[1:]:
            total = total + cfg[name] * terms[name]
        total = np.where(mask, total, 0.0)
        crashed = st.crashed[:, :c] & mask
        speeds = np.where(mask, st.speed[:, :c], 0.0)
        info = {
            "speed": st.speed[:, 0].copy(),
            "crashed": crashed.any(axis=1),
            "action": codes.copy() if codes is not None else np.full((len(n), c), control.IDLE),
            "rewards": {name: _row_mean(np.where(mask, terms[name], 0.0), n) for name in _REWARD_TERMS},
            "agents_rewards": total,
            "agents_terminated": crashed,
            "agents_crashed": crashed.copy(),
            "agents_speeds": speeds,
            "agents_positions": np.where(mask[..., None], np.stack([st.x[:, :c], st.y[:, :c]], -1), 0.0),
            "action_mask": action_masks(self.road, st, c, mask, self.grid, self.sim.exact_tables),
            "average_speed": _row_mean(speeds, n),
            "n_cavs": n.copy(),
            "n_hvs": n_hvs.copy(),
            "agents_mask": mask,
            "decisions": decisions.copy(),
            "_reward": _row_mean(total, n),
        }
        if codes is None:
            info.pop("_reward")
        return info

    # ------------------------------------------------------------------ rendering

    def render(self, index: int = 0):
        """An RGB image ``(H, W, 3)`` uint8 of scene ``index`` (``render_mode="rgb_array"``), else None."""
        if self.render_mode != "rgb_array":
            return None
        if self.state is None:
            raise ValueError("render: call reset() first")
        if not _is_int(index) or not 0 <= index < self.num_envs:
            raise ValueError(f"index: must be an env index in [0, {self.num_envs}), got {index!r}")
        from shieldpis.envs._render import render_scene

        return render_scene(self.scene(index), title=f"env {index}, decision {int(self.decisions[index])}")

    def close_extras(self, **kwargs) -> None:
        self.state = None


# ---------------------------------------------------------------------------------- batched kernels


def _row_mean(values: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Mean of the first n[e] entries of each row ``values (E, C)`` (zeros beyond), summed left to right as
    ``np.mean`` sums a short vector, so each row equals ``np.mean`` of its n[e] entries bit for bit."""
    total = values[:, 0]
    for k in range(1, values.shape[1]):
        total = total + values[:, k]
    return np.where(n > 0, total / np.maximum(n, 1), 0.0)


def observe(road: Road, st: TrafficState, c: int, agents_mask: np.ndarray, perception: float,
            features_range=((-150.0, 150.0), (-12.0, 12.0), (-45.0, 45.0), (-45.0, 45.0)),
            tables=None) -> np.ndarray:
    """The reference env's observation of every CAV slot of every scene ``(E, C, 5, 5)`` float32.

    For ego e and the other active vehicles j: candidates ``||p_j - p_e|| < perception``; the 4 of smallest
    |s_j - s_e| along e's lane (road order on ties); rows [1, x, y, vx, vy] (ego absolute, others minus
    the ego), each feature ``-1 + (f - f_min) * 2 / (f_max - f_min)``, zero rows where nobody is left. The
    arithmetic follows ``NumpyMultiAgentKinematicObservation`` step by step (bit-identical). With
    ``tables`` (``Simulator.exact_tables``) the kernel computes it, to the same values, except where a
    distance lies at the perception boundary (numpy decides there)."""
    if tables is not None:
        obs = _ckernel.observe(tables, st, c, agents_mask, perception, features_range)
        if obs is not None:
            return obs
    e, v = st.x.shape
    x, y = st.x, st.y
    vx, vy = st.speed * np.cos(st.heading), st.speed * np.sin(st.heading)
    ex, ey = x[:, :c], y[:, :c]  # (E, C)
    dx = x[:, None, :] - ex[:, :, None]  # (E, C, V)
    dy = y[:, None, :] - ey[:, :, None]
    dist = np.sqrt(dx * dx + dy * dy)
    near = np.abs(dist - perception) <= 1e-9 * perception
    if near.any():  # the exact test at the boundary, as highway-env computes the distance
        for k, i, j in np.argwhere(near):
            dist[k, i, j] = np.linalg.norm(np.array([x[k, j], y[k, j]]) - np.array([ex[k, i], ey[k, i]]))
    cand = (dist < perception) & st.active[:, None, :]
    cand[:, np.arange(c), np.arange(c)] = False
    lane = st.lane[:, :c]
    sx, sy, ux, uy = road._sx[lane], road._sy[lane], road._dx[lane], road._dy[lane]  # (E, C)
    s_all = (x[:, None, :] - sx[..., None]) * ux[..., None] + (y[:, None, :] - sy[..., None]) * uy[..., None]
    s_ego = (ex - sx) * ux + (ey - sy) * uy
    key = np.where(cand, np.abs(s_all - s_ego[..., None]), np.inf)
    order = np.argsort(key, axis=-1, kind="stable")[..., : OBS_ROWS - 1]  # (E, C, 4)
    count = np.minimum(cand.sum(axis=-1), OBS_ROWS - 1)  # (E, C)
    rows = np.arange(e)[:, None, None]
    feats = np.stack([x, y, vx, vy], axis=-1)  # (E, V, 4)
    ego = feats[:, :c]  # (E, C, 4)
    others = feats[rows, order] - ego[:, :, None, :]  # (E, C, 4, 4)
    values = np.concatenate([ego[:, :, None, :], others], axis=2)  # (E, C, 5, 4)
    for f, (lo, hi) in enumerate(features_range):
        values[..., f] = -1.0 + (values[..., f] - lo) * (1.0 - -1.0) / (hi - lo)
    present = np.concatenate([np.ones((e, c, 1), dtype=bool), np.arange(OBS_ROWS - 1) < count[..., None]], axis=2)
    present &= agents_mask[:, :, None]
    obs = np.zeros((e, c, OBS_ROWS, len(OBS_FEATURES)))
    obs[..., 0] = 1.0
    obs[..., 1:] = values
    obs = np.where(present[..., None], obs, 0.0)
    return obs.astype(np.float32)


def headway_distances(road: Road, st: TrafficState, c: int, default: float = 60.0, tables=None) -> np.ndarray:
    """``PaperMergeEnv.headway_distance`` of every CAV slot ``(E, C)``: the smallest x gap to an active
    vehicle ahead whose lane is the CAV's or ``next_lane`` of it, at most ``default`` [m]. With ``tables``
    (``Simulator.exact_tables``) computed by the kernel, to the same values."""
    if tables is not None:
        cols = np.broadcast_to(np.arange(c), (st.x.shape[0], c))
        return _ckernel.headways(tables, st.x, st.y, st.lane, st.active, cols, default)
    lane = st.lane[:, :c]
    nxt = road.next_lane_many(lane, np.stack([st.x[:, :c], st.y[:, :c]], axis=-1))
    x = st.x
    ahead = x[:, None, :] > x[:, :c, None]  # (E, C, V)
    same = (st.lane[:, None, :] == lane[..., None]) | (st.lane[:, None, :] == nxt[..., None])
    gap = np.where(ahead & same & st.active[:, None, :], x[:, None, :] - x[:, :c, None], np.inf)
    return np.minimum(gap.min(axis=-1), default)


def reward_terms(road: Road, st: TrafficState, c: int, cfg: dict, merge_lane: int,
                 tables=None) -> dict[str, np.ndarray]:
    """``PaperMergeEnv.agent_reward_terms`` of every CAV slot ``(E, C)`` (unweighted terms by weight key)."""
    paper = cfg["reward"] == "paper"
    v = st.speed[:, :c]
    lo, hi = cfg["reward_speed_range"]
    scaled = 0 + (v - lo) * (1 - 0) / (hi - lo)  # utils.lmap(v, [lo, hi], [0, 1])
    high_speed = np.minimum(scaled, 1.0) if paper else np.clip(scaled, 0.0, 1.0)
    x = st.x[:, :c]
    ref = _reference()
    on_merge = st.lane[:, :c] == merge_lane
    # the square as a scalar power (C pow), as the reference computes it: numpy's array square differs in
    # the last bit for about 1 value in 1,000
    square = np.zeros(x.shape)
    for k, i in zip(*np.nonzero(on_merge)):
        square[k, i] = float(x[k, i] - ref.MERGE_END_X) ** 2
    merging = np.where(on_merge, -np.exp(-square / (10.0 * ref.MERGE_LENGTH)), 0.0)
    d = headway_distances(road, st, c, ref.HEADWAY_DEFAULT_DISTANCE, tables)
    positive = v > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        log_headway = np.log(d / (cfg["headway_time"] * np.where(positive, v, 1.0)))
    headway = np.where(positive, log_headway if paper else np.minimum(log_headway, 0.0), 0.0)
    return {"collision_reward": -st.crashed[:, :c].astype(np.float64), "high_speed_reward": high_speed,
            "merging_lane_cost": merging, "headway_cost": headway}


def action_masks(road: Road, st: TrafficState, c: int, agents_mask: np.ndarray, grid: np.ndarray,
                 tables=None) -> np.ndarray:
    """``DiscreteMetaAction.get_available_actions`` of every CAV slot as ``(E, C, 5)`` int8: IDLE; LANE_LEFT
    / LANE_RIGHT when the side lane of the current lane exists and ``is_reachable_from`` the position;
    FASTER / SLOWER unless the set-point is the top / bottom grid speed. Padded slots: IDLE only. With
    ``tables`` (``Simulator.exact_tables``, this grid) computed by the kernel, to the same values."""
    if tables is not None and np.array_equal(tables.grid, grid):
        cols = np.broadcast_to(np.arange(c), (st.x.shape[0], c))
        return _ckernel.available_actions(tables, st, cols, agents_mask).view(np.int8)
    lane = st.lane[:, :c]
    e = lane.shape[0]
    mask = np.zeros((e, c, N_ACTIONS), dtype=np.int8)
    mask[..., control.IDLE] = 1
    pts = np.stack([st.x[:, :c], st.y[:, :c]], axis=-1)
    for code, side in ((control.LANE_LEFT, road.side_left[lane]), (control.LANE_RIGHT, road.side_right[lane])):
        exists = side >= 0
        mask[..., code] = exists & road.is_reachable_from(np.where(exists, side, lane), pts) & agents_mask
    index = control.speed_to_index(st.target_speed[:, :c], grid)
    mask[..., control.FASTER] = (index < grid.size - 1) & agents_mask
    mask[..., control.SLOWER] = (index > 0) & agents_mask
    return mask


def _select_rows(info: dict, which: np.ndarray) -> dict:
    """A copy of a batched info dict (nested dicts too)."""
    out = {}
    for key, value in info.items():
        out[key] = _select_rows(value, which) if isinstance(value, dict) else np.array(value, copy=True)
    return out


def _merge_rows(info: dict, fresh: dict, rows: np.ndarray) -> None:
    """Write ``fresh`` (the info of the envs ``rows``, in that order) into those rows of ``info``."""
    for key, value in fresh.items():
        if key not in info:
            continue
        if isinstance(value, dict):
            _merge_rows(info[key], value, rows)
        else:
            target = np.array(info[key], copy=True)
            target[rows] = value
            info[key] = target


def make_fast_merge(num_envs: int = 1, mode: str = "easy", traffic: str = "homogeneous", seed: int | None = None,
                    shield=None, config: dict | None = None, **kwargs) -> FastMergeEnv:
    """A :class:`FastMergeEnv` of ``num_envs`` scenes; ``config`` takes any other reference-env key."""
    cfg = {"mode": mode, "traffic": traffic, **(config or {})}
    return FastMergeEnv(num_envs, config=cfg, shield=shield, seed=seed, **kwargs)


__all__ = ["FastMergeEnv", "action_masks", "check_config", "default_config", "headway_distances",
           "make_fast_merge", "observe", "reward_terms", "scene_of"]
