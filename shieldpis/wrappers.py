"""``ShieldWrapper``: drop a shield into a highway-env gymnasium env, for policies trained anywhere.

    env = ShieldWrapper(gym.make("highway-fast-v0"), "sem")            # or a Shield object
    obs, info = env.reset(seed=0)
    action, _ = model.predict(obs)                                      # e.g. a Stable-Baselines3 agent
    obs, reward, terminated, truncated, info = env.step(action)         # the shield corrects the action
    info["shield"]  # what it proposed, executed, changed, overrode, certified (docs/shields.md, key by key)

At every step the wrapper reads the env's state as a :class:`~shieldpis.scene.Scene`, asks the shield to
correct the proposed actions, steps the env with the corrected ones (and, for a shield that returns
acceleration overrides such as ``qp``, applies the first ``frames_per_decision`` values of each CAV's
override in place of its speed controller for this step; :mod:`shieldpis.envs.overrides`) and reports what
it did.

**Actions.** Single-agent envs (one ``DiscreteMetaAction``: ``highway-v0``, ``merge-v0``, ...) take a Python
or numpy integer, a 0-d integer array (what ``model.predict`` returns) or an integer array or sequence of
shape (1,); multi-agent envs (``MultiAgentAction`` of ``DiscreteMetaAction``, our reference env) a tuple,
list or integer array of shape (n,), one code per controlled vehicle in ``env.controlled_vehicles`` order
(the scene's ``cav<k>`` is controlled vehicle k). Anything else is refused with one line naming ``action``.
In Stable-Baselines3, ``make_vec_env(env_id, n_envs, wrapper_class=ShieldWrapper,
wrapper_kwargs={"shield": "sem"})`` shields every env of the VecEnv.

**Horizon.** ``horizon_s`` seconds (default 1.6 s, the paper's 8 decisions at 5 Hz), converted with the env's
decision period (``simulation_frequency // policy_frequency`` frames of ``1 / simulation_frequency`` s, as
the env steps) to the smallest number of decisions that covers it; or ``horizon`` decisions. A shield passed
as an object keeps a horizon it was built with other than the default 8 decisions, unless ``horizon`` or
``horizon_s`` is given.

**The env.** Every config key of the env that changes how vehicles move is modelled or refused by name
(:func:`shieldpis.envs.adapters.check_env_config` at construction, :func:`~shieldpis.envs.adapters.check_env_state`
at every reset; the keys: :data:`shieldpis.envs.adapters.BEHAVIOUR_KEYS`). Where the env skips the collision
rule between HVs (``highway-fast-v0``), a prediction in which two such HVs come within reach of that rule is
not the env's own, and the wrapper reports every CAV of that step uncertified.

**Braking where the action grid cannot.** When a CAV fell back uncertified and the action it executes gives
the lowest set-point of its grid (``highway-fast-v0``'s lowest target speed is 20 m/s, so its "brake" is
IDLE), the wrapper brakes it with a low-level acceleration override, as the QP does:
``min(KP_A (v_set - v), BRAKE_ACCELERATION)`` per frame, never below standstill; ``info["shield"]`` says so
(``brake_override``, ``overridden``, ``fallbacks``). On by default except in our reference env, whose fast
simulator twin (``shieldpis.envs.fast_merge``) runs the shield without it (``brake_override=True`` turns it on).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from shieldpis.intent import DEFAULT_HORIZON
from shieldpis.scene import ACTIONS, Scene
from shieldpis.shields.base import Shield, make_shield

DEFAULT_HORIZON_S = 1.6  # [s] the paper's T_n = 8 decisions of 0.2 s
BRAKE_ACCELERATION = -5.0  # [m/s2] the brake override (highway-env IDMVehicle.COMFORT_ACC_MIN, its hardest braking)
KP_A = 1 / 0.6  # [1/s] highway-env ControlledVehicle.KP_A, the speed controller's gain

# info["shield"] keys, in order (docs/shields.md, "What the wrapper reports")
INFO_KEYS = ("name", "horizon", "horizon_s", "proposed", "executed", "changed", "overridden", "intervened",
             "certified", "all_certified", "fell_back", "fallbacks", "brake_override", "reasons", "min_margins",
             "accelerations", "intents", "time_ms", "decision_ms", "out_of_time")


def _meta_action_types(env) -> tuple[bool, list]:
    """(multi_agent, the per-vehicle DiscreteMetaAction types) of a highway-env env; ValueError otherwise."""
    from highway_env.envs.common.action import DiscreteMetaAction, MultiAgentAction

    action_type = getattr(env, "action_type", None)
    if isinstance(action_type, MultiAgentAction):
        types, multi = action_type.agents_action_types, True
    elif action_type is not None:
        types, multi = [action_type], False
    else:
        raise ValueError("env: not a highway-env env (it has no action_type)")
    for t in types:
        if not isinstance(t, DiscreteMetaAction):
            raise ValueError("env: the shield needs DiscreteMetaAction actions with both lateral and longitudinal "
                             f"meta-actions {list(ACTIONS)}; got {type(t).__name__}")
        if t.actions != DiscreteMetaAction.ACTIONS_ALL:
            key = "action.lateral" if not t.lateral else "action.longitudinal"
            raise ValueError(f"{key}: the shield needs both lateral and longitudinal meta-actions {list(ACTIONS)}; "
                             f"this env's DiscreteMetaAction has {list(t.actions.values())}")
    return multi, types


def horizon_decisions(horizon_s: float, frames_per_decision: int, simulation_frequency: float) -> int:
    """The smallest number of decisions whose duration covers ``horizon_s`` seconds (at least 1)."""
    period = frames_per_decision / simulation_frequency  # [s] one env step, as the env steps it
    return max(1, math.ceil(horizon_s / period - 1e-9))


def action_codes(action, n: int, multi: bool) -> list[int]:
    """The ``n`` action codes in ``action`` (see the module docstring for what is accepted); ValueError naming
    ``action`` otherwise."""
    want = f"a tuple or an integer array of shape ({n},)" if multi else \
        "an integer, a 0-d integer array or one of shape (1,)"
    if isinstance(action, (bool, np.bool_, str, bytes)) or action is None:
        raise ValueError(f"action: expected {want}, got {action!r}")
    if isinstance(action, (int, np.integer)):
        arr = np.array([action])
    else:
        try:
            arr = np.asarray(action)
        except (ValueError, TypeError):  # ragged nesting
            raise ValueError(f"action: expected {want}, got {action!r}") from None
        if arr.dtype == object or arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"action: expected {want}, got {action!r}")
        if arr.ndim == 0 and not multi:
            arr = arr.reshape(1)
        if arr.ndim != 1:
            raise ValueError(f"action: expected {want}, got shape {arr.shape}")
    if len(arr) != n:
        raise ValueError(f"action: expected {n} actions (one per controlled vehicle), got {len(arr)}")
    for k, code in enumerate(arr):
        if not 0 <= code < len(ACTIONS):
            where = f"action[{k}]" if multi else "action"
            raise ValueError(f"{where}: must be an action code 0-{len(ACTIONS) - 1}, got {int(code)}")
    return [int(c) for c in arr]


class ShieldWrapper(gym.Wrapper):
    """Corrects the actions of a highway-env env with a shield before every step (see the module docstring).

    ``shield`` is a Shield or a registered name (built with ``shield_config``); ``horizon_s`` [s] or
    ``horizon`` [decisions] its horizon; ``brake_override`` the braking fallback (None: on except in our
    reference env); ``allow_keys`` env config keys to accept whose effect the wrapper does not know."""

    def __init__(self, env: gym.Env, shield: Shield | str = "sem", *, horizon_s: float | None = None,
                 horizon: int | None = None, brake_override: bool | None = None, allow_keys: Sequence[str] = (),
                 **shield_config) -> None:
        from shieldpis.envs.adapters import check_env_config

        super().__init__(env)
        if horizon_s is not None and horizon is not None:
            raise ValueError("horizon_s: give the horizon in seconds (horizon_s) or in decisions (horizon), not both")
        if horizon_s is not None and (isinstance(horizon_s, bool) or not isinstance(horizon_s, (int, float))
                                      or not (math.isfinite(horizon_s) and 0 < horizon_s <= 60)):
            raise ValueError(f"horizon_s: must be a number of seconds in (0, 60], got {horizon_s!r}")
        if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer))
                                    or not 1 <= horizon <= 100):
            raise ValueError(f"horizon: must be an integer number of decisions in 1-100, got {horizon!r}")
        if brake_override is not None and not isinstance(brake_override, bool):
            raise ValueError(f"brake_override: must be true, false or None, got {brake_override!r}")
        if isinstance(shield, str):
            self.shield = make_shield(shield, **({"horizon": int(horizon)} if horizon is not None else {}),
                                      **shield_config)
        elif shield_config:
            raise ValueError(f"{next(iter(shield_config))}: shield config keys go with a shield name, not an object")
        else:
            self.shield = shield
        if not hasattr(self.shield, "correct"):
            raise ValueError("shield: must have a correct(scene, actions) method")
        self.last_scene, self.last_result = None, None  # the state the shield last saw, what it returned
        base = self.env.unwrapped
        self._multi, _ = _meta_action_types(base)
        check_env_config(base, allow_keys)
        from shieldpis.envs.highway_merge import PaperMergeEnv

        self.brake_override = not isinstance(base, PaperMergeEnv) if brake_override is None else brake_override
        self.frames_per_decision, self.dt = self._match_timing(base)
        own = getattr(self.shield, "horizon", None)
        if horizon is None and horizon_s is None and not isinstance(shield, str) and own not in (None, DEFAULT_HORIZON):
            horizon = own  # a shield object built with its own horizon keeps it
        if horizon is None:
            horizon = horizon_decisions(DEFAULT_HORIZON_S if horizon_s is None else horizon_s,
                                        self.frames_per_decision, 1 / self.dt)
        self.horizon = int(horizon)
        self.horizon_s = self.horizon * self.frames_per_decision * self.dt  # [s] what the horizon covers
        self._set_horizon(self.horizon)

    def _match_timing(self, base) -> tuple[int, float]:
        """Make the shield predict with the env's own decision period (frames per decision, frame length)."""
        config = base.config
        sim_f, pol_f = config["simulation_frequency"], config["policy_frequency"]
        frames, dt = int(sim_f // pol_f), 1 / sim_f
        if hasattr(self.shield, "frames_per_decision"):
            self.shield.frames_per_decision = frames
            self.shield.dt = dt
        return frames, dt

    def _set_horizon(self, horizon: int) -> None:
        if hasattr(self.shield, "horizon"):
            self.shield.horizon = horizon
        inner = getattr(self.shield, "_sem", None)  # the qp shield's SEM fallback predicts with the same horizon
        if inner is not None and hasattr(inner, "horizon"):
            inner.horizon = horizon

    # ------------------------------------------------------------------ gymnasium API

    def reset(self, **kwargs):
        from shieldpis.envs.adapters import check_env_state

        obs, info = self.env.reset(**kwargs)
        check_env_state(self.env.unwrapped)
        self.last_scene, self.last_result = None, None
        prepare = getattr(self.shield, "prepare", None)
        if prepare is not None:  # the shield's workspaces for this road, outside every decision's time
            prepare(Scene.from_highway_env(self.env))
        info = dict(info)
        info["shield"] = self._report(None)
        return obs, info

    def step(self, action):
        from shieldpis.envs.adapters import check_env_state

        start = time.perf_counter()
        proposed = self._proposals(action)
        check_env_state(self.env.unwrapped)  # vehicles that entered, constants another env changed
        scene = Scene.from_highway_env(self.env)
        ids = [f"cav{k}" for k in range(len(proposed))]
        result = self.shield.correct(scene, dict(zip(ids, proposed)))
        self.last_scene, self.last_result = scene, result
        decision = self._decide(scene, result, ids, proposed)
        decision["decision_ms"] = 1000 * (time.perf_counter() - start)
        executed = decision["executed"]
        step_action = tuple(executed) if self._multi else executed[0]
        obs, reward, terminated, truncated, info = self._step_with(step_action, decision["overrides"])
        info = dict(info)
        info["shield"] = self._report(decision)
        return obs, reward, terminated, truncated, info

    def correct(self, action) -> Sequence[int] | int:
        """What the shield would execute for ``action`` in the current state, without stepping."""
        proposed = self._proposals(action)
        ids = [f"cav{k}" for k in range(len(proposed))]
        result = self.shield.correct(Scene.from_highway_env(self.env), dict(zip(ids, proposed)))
        executed = tuple(int(result.actions[cid]) for cid in ids)
        return executed if self._multi else executed[0]

    # ------------------------------------------------------------------ the decision

    def _proposals(self, action) -> list[int]:
        return action_codes(action, len(self.env.unwrapped.controlled_vehicles), self._multi)

    def _decide(self, scene: Scene, result, ids: list[str], proposed: list[int]) -> dict:
        """Everything the step executes and reports, from the shield's result: executed codes, overrides
        (controlled-vehicle index -> per-frame accelerations), certificates (downgraded where the prediction
        is not the env's own), fallbacks and the brake override."""
        from shieldpis.envs.adapters import hv_pairs_in_reach, unchecked_hvs

        executed = [int(result.actions[cid]) for cid in ids]
        certs = [result.certificates[cid] for cid in ids]
        certified = [bool(c.certified) for c in certs]
        reasons = [c.reason for c in certs]
        fallbacks = [c.fallback for c in certs]
        overrides = self._overrides(result, ids)
        unchecked = unchecked_hvs(self.env.unwrapped)
        if any(certified) and hv_pairs_in_reach(scene, result.trajectories.states, unchecked, self.dt):
            why = "the prediction brings two HVs within reach of the collision rule, which the env skips between HVs"
            certified = [False] * len(ids)
            reasons = [r or why for r in reasons]
        braked = [False] * len(ids)
        if self.brake_override:
            for k in range(len(ids)):
                if certified[k] or fallbacks[k] is None or k in overrides or str(fallbacks[k]).startswith("exact"):
                    continue  # (an exact fallback is certified under the HVs' own model: it is not braked)
                profile = self._brake_profile(scene, k, executed[k])
                if profile is not None:
                    overrides[k], braked[k] = profile, True
                    fallbacks[k] = f"{fallbacks[k]} + brake override ({BRAKE_ACCELERATION} m/s2)"
        return {"proposed": proposed, "executed": executed, "certified": certified, "reasons": reasons,
                "fallbacks": fallbacks, "fell_back": [c.fallback is not None for c in certs], "braked": braked,
                "overrides": overrides, "min_margins": [float(c.min_margin) for c in certs],
                "intents": self._intents(result, ids), "time_ms": float(result.timing_ms),
                "out_of_time": bool(result.extra.get("time_budget", {}).get("exhausted", False))}

    @staticmethod
    def _intents(result, ids: list[str]) -> np.ndarray:
        """The intents the CAVs share after this decision: the x, y of each one's final trajectory in the
        shield's result, ``(n_cavs, samples, 2)`` [m] (what a MAPPO-PIS policy observes at the next decision)."""
        traj = result.trajectories
        rows = [traj.ids.index(cid) for cid in ids]
        out = np.array(traj.states[rows][:, :, :2], dtype=np.float64)
        out.setflags(write=False)
        return out

    def _brake_profile(self, scene: Scene, k: int, code: int) -> list[float] | None:
        """The brake override of CAV ``k`` for this step, or None when its action ``code`` brakes by itself
        (gives a set-point above the lowest of its grid)."""
        from shieldpis.shields.sem import set_points

        i = scene.cav_indices[k]
        grid = np.asarray(scene.cav_target_speeds)
        set_point = float(set_points(scene, k, np.array([code]))[0])
        if set_point > grid[0]:
            return None
        v, out = float(scene.speed[i]), []
        for _ in range(self.frames_per_decision):
            a = max(min(KP_A * (set_point - v), BRAKE_ACCELERATION), -max(v, 0.0) / self.dt)
            out.append(a)
            v += a * self.dt
        return out

    def _report(self, d: dict | None) -> dict:
        """``info["shield"]``: the same keys after a reset (``d`` None: nothing proposed yet) and a step."""
        n = len(self.env.unwrapped.controlled_vehicles)
        name = getattr(self.shield, "name", type(self.shield).__name__)
        if d is None:
            none, false = (None,) * n, (False,) * n
            return {"name": name, "horizon": self.horizon, "horizon_s": self.horizon_s, "proposed": none,
                    "executed": none, "changed": false, "overridden": false, "intervened": false, "certified": none,
                    "all_certified": None, "fell_back": false, "fallbacks": none, "brake_override": false,
                    "reasons": none, "min_margins": none, "accelerations": none, "intents": None, "time_ms": 0.0,
                    "decision_ms": 0.0, "out_of_time": False}
        changed = tuple(e != p for e, p in zip(d["executed"], d["proposed"]))
        overridden = tuple(k in d["overrides"] for k in range(n))
        return {
            "name": name,
            "horizon": self.horizon,
            "horizon_s": self.horizon_s,
            "proposed": tuple(d["proposed"]),
            "executed": tuple(d["executed"]),
            "changed": changed,
            "overridden": overridden,
            "intervened": tuple(c or o for c, o in zip(changed, overridden)),
            "certified": tuple(d["certified"]),
            "all_certified": all(d["certified"]),
            "fell_back": tuple(d["fell_back"]),
            "fallbacks": tuple(d["fallbacks"]),
            "brake_override": tuple(d["braked"]),
            "reasons": tuple(d["reasons"]),
            "min_margins": tuple(d["min_margins"]),
            "accelerations": tuple(None if k not in d["overrides"] else tuple(float(a) for a in d["overrides"][k])
                                   for k in range(n)),
            "intents": d["intents"],
            "time_ms": d["time_ms"],
            "decision_ms": d["decision_ms"],
            "out_of_time": d["out_of_time"],
        }

    # ------------------------------------------------------------------ stepping

    def _overrides(self, result, ids) -> dict[int, list[float]]:
        """The shield's acceleration overrides for this step: controlled-vehicle index -> the first
        ``frames_per_decision`` values of ``result.accelerations`` (one per simulation frame)."""
        if not result.accelerations:
            return {}
        frames = self.frames_per_decision
        return {k: list(result.accelerations[cid][:frames]) for k, cid in enumerate(ids)
                if cid in result.accelerations}

    def _step_with(self, action, overrides: dict[int, list[float]]):
        """``env.step(action)`` with the acceleration overrides applied for this step: through the env's own
        ``set_acceleration_overrides`` (our reference env), else by hooking the controlled vehicles of any
        highway-env env (:func:`shieldpis.envs.overrides.acceleration_overrides`)."""
        from shieldpis.envs.overrides import acceleration_overrides

        base = self.env.unwrapped
        if not overrides:
            return self.env.step(action)
        if hasattr(base, "set_acceleration_overrides"):
            base.set_acceleration_overrides(overrides)
            return self.env.step(action)
        vehicles = base.controlled_vehicles
        with acceleration_overrides(base, {vehicles[k]: values for k, values in overrides.items()}):
            return self.env.step(action)


__all__ = ["BRAKE_ACCELERATION", "DEFAULT_HORIZON_S", "INFO_KEYS", "ShieldWrapper", "action_codes",
           "horizon_decisions"]
