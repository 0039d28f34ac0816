"""``ShieldWrapper``: drop a shield into any highway-env gymnasium env of straight and sine lanes.

    env = ShieldWrapper(gym.make("shieldpis/Merge-v0", config={"mode": "hard"}), make_shield("sem"))
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(policy(obs))   # the shield corrects the actions
    info["shield"]  # proposed / executed actions, intervened, certified, margins, overrides, time

At every step the wrapper reads the env's state as a :class:`~shieldpis.scene.Scene`, asks the shield to
correct the proposed actions, steps the env with the corrected ones (and, for a shield that returns
acceleration overrides such as ``qp``, applies the first ``frames_per_decision`` values of each CAV's
override in place of its speed controller for this step; :mod:`shieldpis.envs.overrides`) and reports what
it did. Single-agent
envs (``merge-v0``, ``highway-v0``: one ``DiscreteMetaAction``) take and pass an int; multi-agent envs
(``MultiAgentAction`` of ``DiscreteMetaAction``, our reference env) a tuple, one action per controlled
vehicle, in ``env.controlled_vehicles`` order (the scene's ``cav<k>`` is controlled vehicle k).
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from shieldpis.scene import ACTIONS, Scene
from shieldpis.shields.base import Shield, make_shield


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
        if not isinstance(t, DiscreteMetaAction) or t.actions != DiscreteMetaAction.ACTIONS_ALL:
            raise ValueError("env: the shield needs DiscreteMetaAction actions with both lateral and longitudinal "
                             f"meta-actions {list(ACTIONS)}; got {type(t).__name__}")
    return multi, types


class ShieldWrapper(gym.Wrapper):
    """Corrects the actions of a highway-env env with a shield before every step (see the module docstring).

    ``shield`` is a Shield or a registered name (built with ``shield_config``)."""

    def __init__(self, env: gym.Env, shield: Shield | str = "sem", **shield_config) -> None:
        super().__init__(env)
        self.shield = make_shield(shield, **shield_config) if isinstance(shield, str) else shield
        if not hasattr(self.shield, "correct"):
            raise ValueError("shield: must have a correct(scene, actions) method")
        self.last_scene, self.last_result = None, None  # the state the shield last saw, what it returned
        base = self.env.unwrapped
        _meta_action_types(base)
        self._match_timing(base)

    def _match_timing(self, base) -> None:
        """Make the shield predict with the env's own decision period (frames per decision, frame length)."""
        config = getattr(base, "config", {})
        sim_f, pol_f = config.get("simulation_frequency"), config.get("policy_frequency")
        if sim_f and pol_f and hasattr(self.shield, "frames_per_decision"):
            self.shield.frames_per_decision = int(sim_f // pol_f)
            self.shield.dt = 1 / sim_f

    def _proposals(self, action) -> tuple[bool, list[int]]:
        base = self.env.unwrapped
        multi, _ = _meta_action_types(base)
        n = len(base.controlled_vehicles)
        codes = list(np.asarray(action).ravel()) if multi else [action]
        if multi and len(codes) != n:
            raise ValueError(f"action: expected {n} actions (one per controlled vehicle), got {len(codes)}")
        out = []
        for k, code in enumerate(codes):
            if isinstance(code, (bool, np.bool_)) or not isinstance(code, (int, np.integer)) or not 0 <= code < 5:
                where = f"action[{k}]" if multi else "action"
                raise ValueError(f"{where}: must be an action code 0-4, got {code!r}")
            out.append(int(code))
        return multi, out

    def step(self, action):
        multi, proposed = self._proposals(action)
        scene = Scene.from_highway_env(self.env)
        ids = [f"cav{k}" for k in range(len(proposed))]
        result = self.shield.correct(scene, dict(zip(ids, proposed)))
        executed = [int(result.actions[cid]) for cid in ids]
        self.last_scene, self.last_result = scene, result
        overrides = self._overrides(result, ids)
        step_action = tuple(executed) if multi else executed[0]
        obs, reward, terminated, truncated, info = self._step_with(step_action, overrides)
        info = dict(info)
        info["shield"] = {
            "name": getattr(self.shield, "name", type(self.shield).__name__),
            "proposed": tuple(proposed),
            "executed": tuple(executed),
            "intervened": tuple(cid in result.intervened for cid in ids),
            "certified": tuple(result.certificates[cid].certified for cid in ids),
            "all_certified": result.certified,
            "min_margins": tuple(result.certificates[cid].min_margin for cid in ids),
            "fallbacks": tuple(result.certificates[cid].fallback for cid in ids),
            "accelerations": tuple(None if k not in overrides else tuple(float(a) for a in overrides[k])
                                   for k in range(len(ids))),
            "time_ms": result.timing_ms,
        }
        return obs, reward, terminated, truncated, info

    def _overrides(self, result, ids) -> dict[int, list[float]]:
        """The shield's acceleration overrides for this step: controlled-vehicle index -> the first
        ``frames_per_decision`` values of ``result.accelerations`` (one per simulation frame)."""
        from shieldpis.envs.overrides import frames_per_decision

        if not result.accelerations:
            return {}
        frames = frames_per_decision(self.env.unwrapped)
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

    def correct(self, action) -> Sequence[int] | int:
        """What the shield would execute for ``action`` in the current state, without stepping."""
        multi, proposed = self._proposals(action)
        ids = [f"cav{k}" for k in range(len(proposed))]
        result = self.shield.correct(Scene.from_highway_env(self.env), dict(zip(ids, proposed)))
        executed = tuple(int(result.actions[cid]) for cid in ids)
        return executed if multi else executed[0]
