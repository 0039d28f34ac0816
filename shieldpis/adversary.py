"""HV behaviours within the bounded model's bounds, and the re-simulation that tests a bounded certificate.

    from shieldpis.adversary import behaviour, resimulate
    hv_acc = behaviour("adversarial", scene, bounds, n_frames=24, dt=1 / 15, rng=rng)   # (V, 24), NaN: CAVs
    states, crashed, hit = resimulate(scene, result.actions, hv_acc, horizon=8)          # numpy kernel

A behaviour is one longitudinal acceleration per HV and simulation frame, applied in place of the HV's IDM /
linear model while its steering stays highway-env's (as :func:`shieldpis.envs.overrides.acceleration_overrides`
does in highway-env itself). Every value lies in the bounds' ``[a_min, a_max]`` and keeps the speed within
``[v_min, v_max]`` (:func:`speed_clipped`). Kinds:

- ``constant``: one acceleration per HV for the whole horizon;
- ``bang-bang``: a_min or a_max, switching at a random frame;
- ``piecewise``: a new uniform draw every few frames;
- ``adversarial``: an HV ahead of a CAV (on its lane or the lane next to it) brakes as hard as allowed, one
  behind accelerates as hard as allowed, the others draw at random.

:func:`resimulate` runs the scene again with the numpy kernel (the independent one), every vehicle
interacting as in highway-env: the CAVs with the result's final actions (and acceleration overrides), the HVs
with the behaviour, and with ``bounds.lane_changes`` False no HV starting a lane change.
"""

from __future__ import annotations

import numpy as np

from shieldpis.occupancy import HVBounds
from shieldpis.scene import Scene

KINDS = ("constant", "bang-bang", "piecewise", "adversarial")


def speed_clipped(acc: np.ndarray, speed: np.ndarray, bounds: HVBounds, dt: float) -> np.ndarray:
    """``acc`` limited so that one frame keeps the speed within the bounds (an HV already outside does not
    leave further), and within [a_min, a_max]."""
    a_lo, a_hi = bounds.acceleration
    lo = np.minimum(bounds.speed[0], speed)
    hi = np.maximum(bounds.speed[1], speed)
    out = np.clip(acc, a_lo, a_hi)
    return np.clip(out, np.minimum((lo - speed) / dt, 0.0), np.maximum((hi - speed) / dt, 0.0))


def behaviour(kind: str, scene: Scene, bounds: HVBounds, n_frames: int, dt: float,
              rng: np.random.Generator) -> np.ndarray:
    """Planned accelerations ``(V, n_frames)`` [m/s2] of the scene's HVs (NaN for CAVs); :func:`resimulate`
    limits them frame by frame to keep the speeds within the bounds."""
    if kind not in KINDS:
        raise ValueError(f"kind: must be one of {list(KINDS)}, got {kind!r}")
    a_lo, a_hi = bounds.acceleration
    v = scene.n_vehicles
    out = np.full((v, n_frames), np.nan)
    hvs = scene.hv_indices
    if not len(hvs):
        return out
    if kind == "constant":
        out[hvs] = rng.uniform(a_lo, a_hi, len(hvs))[:, None]
    elif kind == "bang-bang":
        first = np.where(rng.random(len(hvs)) < 0.5, a_lo, a_hi)
        switch = rng.integers(0, n_frames + 1, len(hvs))
        frames = np.arange(n_frames)[None, :]
        out[hvs] = np.where(frames < switch[:, None], first[:, None], (a_lo + a_hi - first)[:, None])
    elif kind == "piecewise":
        every = int(rng.integers(1, 7))
        draws = rng.uniform(a_lo, a_hi, (len(hvs), -(-n_frames // every)))
        out[hvs] = np.repeat(draws, every, axis=1)[:, :n_frames]
    else:
        out[hvs] = rng.uniform(a_lo, a_hi, (len(hvs), n_frames))
        cav = scene.cav_indices
        road = scene.road
        for j in hvs:
            for c in cav:
                near = scene.lane[j] == scene.lane[c] or road.road_group[scene.lane[j]] == road.road_group[
                    scene.lane[c]]
                if not near or abs(scene.x[j] - scene.x[c]) > 60:
                    continue
                out[j] = a_lo if scene.x[j] >= scene.x[c] else a_hi
                break
    return out


def resimulate(scene: Scene, actions, hv_acc: np.ndarray, horizon: int = 8, frames_per_decision: int = 3,
               dt: float = 1 / 15, bounds: HVBounds | None = None, accelerations=None,
               intent_model: str = "repeat"):
    """The scene over ``horizon`` decisions with the numpy kernel: CAVs taking ``actions`` (a mapping by id,
    as :func:`shieldpis.predict.cav_actions`; ``accelerations``: CAV overrides by id, one per frame), HVs
    driven by ``hv_acc (V, T)`` (speed-limited to ``bounds`` frame by frame). Returns states
    ``(V, T + 1, 4)``, crashed ``(V, T + 1)`` and hit ``(V, T + 1)``: a collision impact is pending on the
    vehicle after that frame (a vehicle hit by another is pushed, which no bound on its own driving covers)."""
    from shieldpis.models import Simulator, TrafficState
    from shieldpis.predict import cav_schedule

    bounds = bounds or HVBounds()
    t = horizon * frames_per_decision
    if hv_acc.shape != (scene.n_vehicles, t):
        raise ValueError(f"hv_acc: must have shape {(scene.n_vehicles, t)}, got {hv_acc.shape}")
    schedule = cav_schedule(scene, actions, horizon, intent_model)  # (H, C)
    sim = Simulator(scene.road, scene.cav_target_speeds, dt, kernel="numpy")
    state = TrafficState.from_scene(scene)
    behaviour_params = None
    if not bounds.lane_changes:  # no lane change starts (MOBIL's gain threshold out of reach)
        from dataclasses import replace

        from shieldpis.models.state import Behaviour

        base = Behaviour.of(state)
        behaviour_params = replace(base, min_acc_gain=np.full_like(base.min_acc_gain, np.inf))
    cav = scene.cav_indices
    hv = scene.hv_indices
    cav_acc = np.full((t, scene.n_vehicles), np.nan)
    for cid, values in (accelerations or {}).items():
        cav_acc[:, scene.index_of(cid)] = np.asarray(values, dtype=float)[:t]
    states = np.empty((scene.n_vehicles, t + 1, 4))
    crashed = np.empty((scene.n_vehicles, t + 1), dtype=bool)
    hit = np.zeros((scene.n_vehicles, t + 1), dtype=bool)
    hit[:, 0] = np.isfinite(state.impact_x[0])
    states[:, 0] = np.stack([state.x[0], state.y[0], state.heading[0], state.speed[0]], -1)
    crashed[:, 0] = state.crashed[0]
    for k in range(t):
        decision = None
        if k % frames_per_decision == 0:
            decision = np.full((1, scene.n_vehicles), -1, dtype=np.int64)
            decision[0, cav] = schedule[k // frames_per_decision]
        hv_now = np.full((1, scene.n_vehicles), np.nan)
        hv_now[0, hv] = speed_clipped(hv_acc[hv, k], state.speed[0, hv], bounds, dt)
        override = cav_acc[k][None] if np.isfinite(cav_acc[k]).any() else None
        state = sim._frame_numpy(state, decision, override, behaviour_params, hv_acceleration_override=hv_now)
        states[:, k + 1] = np.stack([state.x[0], state.y[0], state.heading[0], state.speed[0]], -1)
        crashed[:, k + 1] = state.crashed[0]
        hit[:, k + 1] = np.isfinite(state.impact_x[0])
    return states, crashed, hit


def closed_loop_highway_env(name: str, episodes: int, seed: int = 0, mode: str = "hard",
                        traffic: str = "heterogeneous", bounds: HVBounds | None = None,
                        progress=None) -> dict:
    """Episodes of the reference env inside ShieldWrapper(``name``, bounded), every HV's acceleration
    overridden in highway-env by a behaviour within the bounds at every decision (steering and MOBIL stay
    highway-env's). Counts CAV decisions, certified ones, and crashes of CAVs certified at that decision."""
    import gymnasium as gym

    import shieldpis
    from shieldpis.envs.overrides import acceleration_overrides
    from shieldpis.wrappers import ShieldWrapper

    bounds = bounds or HVBounds()
    rng = np.random.default_rng(seed)
    env = ShieldWrapper(gym.make("shieldpis/Merge-v0", config={"mode": mode, "traffic": traffic}), name,
                        prediction_model="bounded", hv_acceleration=bounds.acceleration, hv_speed=bounds.speed,
                        hv_lane_changes=bounds.lane_changes)
    base = env.unwrapped
    dt = 1 / base.config["simulation_frequency"]
    frames = int(base.config["simulation_frequency"] // base.config["policy_frequency"])
    out = {"decisions": 0, "certified": 0, "certified_crashes": 0, "crashes": 0}
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        while True:
            scene = shieldpis.Scene.from_highway_env(env)
            kind = KINDS[int(rng.integers(len(KINDS)))]
            plan = behaviour(kind, scene, bounds, frames, dt, rng)
            hooks = {}
            controlled = [id(v) for v in base.controlled_vehicles]
            hv_vehicles = [v for v in base.road.vehicles if id(v) not in controlled]  # the scene's HVs, in order
            for j, vehicle in zip(scene.hv_indices, hv_vehicles):
                if vehicle.crashed:
                    continue
                v, values = float(vehicle.speed), []
                for k in range(frames):
                    a = float(speed_clipped(np.array(plan[j, k]), np.array(v), bounds, dt))
                    values.append(a)
                    v += a * dt
                hooks[vehicle] = values
            action = tuple(int(rng.choice(np.flatnonzero(m))) for m in info["action_mask"])
            with acceleration_overrides(base, hooks):
                obs, _, terminated, truncated, info = env.step(action)
            certified = info["shield"]["certified"]
            for cert, crashed in zip(certified, info["agents_crashed"]):
                out["decisions"] += 1
                out["certified"] += bool(cert)
                out["crashes"] += bool(crashed)
                out["certified_crashes"] += bool(cert and crashed)
            if terminated or truncated:
                break
        if progress is not None:
            progress(ep, out)
    return out


__all__ = ["KINDS", "behaviour", "closed_loop_highway_env", "resimulate", "speed_clipped"]
