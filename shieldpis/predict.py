"""Prediction: where every vehicle of a scene goes, given one action per CAV.

:func:`joint_rollout` is the simulator itself, vectorised: every vehicle interacting exactly as in
highway-env 1.12.1 (CAV controllers, IDM / linear HVs with MOBIL, highway-env's collision rule), sample by
sample. A shield's final certificate is computed on it.

HV prediction models, behind one small interface (:class:`PredictionModel`, :func:`make_prediction_model`):

- ``idm-mobil`` (default): HVs re-evaluate IDM / MOBIL at every sample, reacting to the other vehicles'
  predicted motion; the CAVs follow their intents. This *is* the joint roll-out.
- ``constant-velocity``: each HV keeps its speed and heading, x += v cos(psi) dt, y += v sin(psi) dt; the
  CAVs follow their intents (:mod:`shieldpis.intent`); nobody interacts.
- ``bounded``: every HV behaviour within declared acceleration and speed bounds (an occupancy set per HV,
  :mod:`shieldpis.occupancy`); the trajectories report one member of each HV's set, and the CAVs' intents
  interacting with each other and the obstacles only.

Trajectories have ``T + 1 = horizon * frames_per_decision + 1`` samples, sample 0 the scene's state.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from shieldpis.intent import DEFAULT_HORIZON, FRAMES_PER_DECISION, SIM_DT, action_schedule, rollout_cavs
from shieldpis.models import Simulator, TrafficState
from shieldpis.scene import ACTIONS, IDLE, Scene


@dataclass(frozen=True)
class Trajectories:
    """Every vehicle's predicted motion: ``states (V, T + 1, 4)`` x, y, heading, speed; ``crashed``,
    ``lane`` and ``target_lane`` ``(V, T + 1)``; ``dt`` between samples; the prediction model's name."""

    ids: tuple[str, ...]
    states: np.ndarray
    crashed: np.ndarray
    lane: np.ndarray
    target_lane: np.ndarray
    dt: float
    model: str

    @property
    def n_samples(self) -> int:
        return self.states.shape[1]

    def to_dict(self) -> dict[str, list[list[float]]]:
        """``{id: [[x, y, heading, speed], ...]}`` as in the ``shieldpis.result/1`` format."""
        return {vid: self.states[i].tolist() for i, vid in enumerate(self.ids)}


def cav_actions(scene: Scene, actions: Mapping[str, int] | Sequence[int] | np.ndarray | None) -> np.ndarray:
    """One action code per CAV ``(C,)``: from a mapping by id (missing: the scene's proposal, else IDLE), a
    sequence in CAV order, or None (the scene's proposals). Raises ``ValueError`` naming ``actions``."""
    ids = scene.cav_ids
    if actions is None:
        return scene.action_array()
    if isinstance(actions, Mapping):
        for key in actions:
            if key not in ids:
                raise ValueError(f"actions.{key}: no CAV has this id")
        codes = [actions.get(cid, scene.actions.get(cid, IDLE)) for cid in ids]
        names = [f"actions.{cid}" for cid in ids]
    else:
        codes = list(np.asarray(actions).ravel()) if isinstance(actions, np.ndarray) else list(actions)
        if len(codes) != len(ids):
            raise ValueError(f"actions: expected {len(ids)} action codes (one per CAV), got {len(codes)}")
        names = [f"actions[{i}]" for i in range(len(ids))]
    out = np.empty(len(ids), dtype=np.int64)
    for i, (code, name) in enumerate(zip(codes, names)):
        is_int = isinstance(code, (int, np.integer)) and not isinstance(code, (bool, np.bool_))
        if not is_int or not 0 <= code < len(ACTIONS):
            raise ValueError(f"{name}: must be an action code 0-4, got {code!r}")
        out[i] = int(code)
    return out


def cav_schedule(scene: Scene, actions, horizon: int, intent_model: str = "repeat") -> np.ndarray:
    """Per-decision CAV actions ``(horizon, C)``: an integer array of that shape is taken as it is (one row
    per decision); anything :func:`cav_actions` accepts is expanded by the intent model."""
    if isinstance(actions, np.ndarray) and actions.ndim == 2:
        if actions.shape != (horizon, scene.n_cavs):
            raise ValueError(f"actions: a per-decision array must have shape ({horizon}, {scene.n_cavs}), "
                             f"got {actions.shape}")
        if not np.issubdtype(actions.dtype, np.integer) or actions.min(initial=0) < 0 or actions.max(initial=0) > 4:
            raise ValueError("actions: per-decision codes must be integers 0-4")
        return actions.astype(np.int64)
    return action_schedule(cav_actions(scene, actions), horizon, intent_model).T


def _check_horizon(horizon, frames_per_decision) -> None:
    for name, value in (("horizon", horizon), ("frames_per_decision", frames_per_decision)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name}: must be a positive integer, got {value!r}")


def joint_rollout_state(sim: Simulator, state: TrafficState, schedule: np.ndarray,
                        frames_per_decision: int = FRAMES_PER_DECISION, accelerations: np.ndarray | None = None):
    """The batched joint roll-out: ``schedule (E, H, V)`` meta-action codes per decision (-1 for HVs),
    ``accelerations (E, H * frames, V)`` optional CAV overrides (NaN: none).

    Returns states ``(E, V, T + 1, 4)``, crashed, lane, target_lane ``(E, V, T + 1)`` and the final state."""
    horizon = schedule.shape[1]
    state_after, recorded = sim.run(state, horizon * frames_per_decision, frames_per_decision, schedule,
                                    accelerations, record=True)
    states, crashed, lanes, targets, _ = recorded
    return states, crashed, lanes, targets, state_after


def joint_rollout(scene: Scene, actions=None, horizon: int = DEFAULT_HORIZON, intent_model: str = "repeat",
                  frames_per_decision: int = FRAMES_PER_DECISION, dt: float = SIM_DT,
                  accelerations: Mapping[str, Sequence[float]] | None = None) -> Trajectories:
    """Every vehicle of ``scene`` over ``horizon`` decisions, the CAVs taking ``actions`` (see
    :func:`cav_actions`) under ``intent_model``, or per-decision actions ``(horizon, C)``, everyone interacting
    as in highway-env.

    ``accelerations`` maps a CAV id to one acceleration per sample interval (``horizon * frames`` values)
    that replaces its speed controller (the QP shield's output)."""
    _check_horizon(horizon, frames_per_decision)
    v = scene.n_vehicles
    schedule = np.full((1, horizon, v), -1, dtype=np.int64)
    schedule[0][:, scene.cav_indices] = cav_schedule(scene, actions, horizon, intent_model)
    acc = _accelerations(scene, accelerations, horizon * frames_per_decision)
    sim = Simulator(scene.road, scene.cav_target_speeds, dt)
    states, crashed, lanes, targets, _ = joint_rollout_state(sim, TrafficState.from_scene(scene), schedule,
                                                             frames_per_decision, acc)
    return Trajectories(scene.ids, states[0], crashed[0], lanes[0], targets[0], dt, "idm-mobil")


def _accelerations(scene: Scene, accelerations, t: int):
    if accelerations is None:
        return None
    acc = np.full((1, t, scene.n_vehicles), np.nan)
    for cid, values in accelerations.items():
        if cid not in scene.cav_ids:
            raise ValueError(f"accelerations.{cid}: no CAV has this id")
        arr = np.asarray(values, dtype=float)
        if arr.shape != (t,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"accelerations.{cid}: must be {t} finite numbers, one per sample interval")
        acc[0, :, scene.index_of(cid)] = arr
    return acc


class PredictionModel(Protocol):
    """Predicts every vehicle of a scene given one action per CAV (CAVs follow their intents)."""

    name: str

    def predict(self, scene: Scene, actions=None, horizon: int = DEFAULT_HORIZON, intent_model: str = "repeat",
                frames_per_decision: int = FRAMES_PER_DECISION, dt: float = SIM_DT) -> Trajectories: ...


class IdmMobilPrediction:
    """HVs by IDM / MOBIL re-evaluated at every sample, reacting to everyone: the joint roll-out."""

    name = "idm-mobil"

    def predict(self, scene, actions=None, horizon=DEFAULT_HORIZON, intent_model="repeat",
                frames_per_decision=FRAMES_PER_DECISION, dt=SIM_DT) -> Trajectories:
        return joint_rollout(scene, actions, horizon, intent_model, frames_per_decision, dt)


class ConstantVelocityPrediction:
    """HVs keep speed and heading; CAVs follow their intents; no interaction, no collisions."""

    name = "constant-velocity"

    def predict(self, scene, actions=None, horizon=DEFAULT_HORIZON, intent_model="repeat",
                frames_per_decision=FRAMES_PER_DECISION, dt=SIM_DT) -> Trajectories:
        _check_horizon(horizon, frames_per_decision)
        codes = cav_actions(scene, actions)
        t = horizon * frames_per_decision
        steps = np.arange(t + 1) * dt  # (T + 1,)
        states = np.empty((scene.n_vehicles, t + 1, 4))
        states[:, :, 0] = scene.x[:, None] + (scene.speed * np.cos(scene.heading))[:, None] * steps
        states[:, :, 1] = scene.y[:, None] + (scene.speed * np.sin(scene.heading))[:, None] * steps
        states[:, :, 2] = scene.heading[:, None]
        states[:, :, 3] = scene.speed[:, None]
        lanes = np.repeat(scene.lane[:, None], t + 1, axis=1)
        targets = np.repeat(scene.target_lane[:, None], t + 1, axis=1)
        idx = scene.cav_indices
        if idx.size:
            cav_states, cav_targets, _ = rollout_cavs(
                scene.road, scene.x[idx], scene.y[idx], scene.heading[idx], scene.speed[idx], scene.length[idx],
                scene.target_lane[idx], scene.target_speed[idx], scene.crashed[idx],
                np.asarray(scene.cav_target_speeds), action_schedule(codes, horizon, intent_model),
                frames_per_decision, dt, impact_x=scene.impact_x[idx], impact_y=scene.impact_y[idx])
            states[idx], targets[idx] = cav_states, cav_targets
            lanes[idx, 1:] = scene.road.closest_lane(cav_states[:, 1:, :2], cav_states[:, 1:, 2])
        crashed = np.repeat(scene.crashed[:, None], t + 1, axis=1)
        return Trajectories(scene.ids, states, crashed, lanes, targets, dt, self.name)


_BOUNDED_BASE: dict = {}  # the last scene's (scene, n_samples, dt, state without its HVs, nominal HV states)


def _cav_state(scene: Scene) -> TrafficState:
    """The scene's CAVs alone ``(1, C)``, in scene order: what a roll-out without the HVs simulates (absent
    vehicles take part in nothing)."""
    cav = scene.cav_indices
    values = {name: np.asarray(getattr(scene, name))[cav] for name in (
        "x", "y", "heading", "speed", "length", "width", "lane", "target_lane", "target_speed", "crashed",
        "impact_x", "impact_y", "is_cav", "style")}
    values["timer"] = np.zeros(len(cav))
    values["delta"] = np.full(len(cav), 4.0)
    values["active"] = np.ones(len(cav), dtype=bool)
    return TrafficState(**{name: arr[None] for name, arr in values.items()})


def _bounded_base(scene: Scene, n_samples: int, dt: float):
    """The scene's CAVs alone ``(1, C)`` (:func:`_cav_state`) and the HVs' nominal states ``(H, T + 1, 4)``,
    kept for the last scene asked (a shield asks for the same scene's roll-outs several times per decision)."""
    from shieldpis.occupancy import nominal_hv_states

    hit = _BOUNDED_BASE.get("last")
    if hit is not None and hit[0] is scene and hit[1] == n_samples and hit[2] == dt:
        return hit[3], hit[4]
    base = _cav_state(scene)
    nominal = nominal_hv_states(scene, n_samples, dt)
    _BOUNDED_BASE["last"] = (scene, n_samples, dt, base, nominal)
    return base, nominal


def bounded_rollouts(scene: Scene, schedule: np.ndarray, frames_per_decision: int, dt: float,
                     simulator: Simulator | None = None, accelerations: np.ndarray | None = None):
    """The ``bounded`` model's trajectories of roll-outs ``schedule (E, H, V)``: the CAVs by the joint roll-out
    of the scene without its HVs (their intents, their collisions with each other and the obstacles under the
    simulator's rule), the HVs at their nominal member of the occupancy (:func:`shieldpis.occupancy.
    nominal_hv_states`). Returns states ``(E, V, T + 1, 4)``, crashed, lanes and target lanes ``(E, V, T + 1)``."""
    e, horizon = schedule.shape[:2]
    sim = simulator or Simulator(scene.road, scene.cav_target_speeds, dt)
    n_frames = horizon * frames_per_decision
    base, nominal = _bounded_base(scene, n_frames + 1, dt)
    cav, hv = scene.cav_indices, scene.hv_indices
    v, t1 = scene.n_vehicles, n_frames + 1
    states = np.empty((e, v, t1, 4))
    crashed = np.empty((e, v, t1), dtype=bool)
    lanes = np.empty((e, v, t1), dtype=np.int64)
    targets = np.empty((e, v, t1), dtype=np.int64)
    if len(cav):
        _, recorded = sim.run(base, n_frames, frames_per_decision, schedule[:, :, cav],
                              None if accelerations is None else accelerations[:, :, cav],
                              record=("states", "crashed", "lane", "target_lane"), rows=np.zeros(e, dtype=np.int64))
        states[:, cav], crashed[:, cav], lanes[:, cav], targets[:, cav] = recorded[:4]
    if len(hv):
        states[:, hv] = nominal[None]
        crashed[:, hv] = scene.crashed[hv][None, :, None]
        targets[:, hv] = scene.target_lane[hv][None, :, None]
        lanes[:, hv] = scene.lane[hv][None, :, None]
    return states, crashed, lanes, targets


class BoundedPrediction:
    """HVs anywhere within declared bounds (:mod:`shieldpis.occupancy`): the reported HV trajectories are
    one member of their occupancy (along the lane at constant speed); the CAVs follow their intents,
    interacting with each other and the obstacles only (no HV can touch a certified CAV)."""

    name = "bounded"

    def predict(self, scene, actions=None, horizon=DEFAULT_HORIZON, intent_model="repeat",
                frames_per_decision=FRAMES_PER_DECISION, dt=SIM_DT, accelerations=None) -> Trajectories:
        _check_horizon(horizon, frames_per_decision)
        schedule = np.full((1, horizon, scene.n_vehicles), -1, dtype=np.int64)
        schedule[0][:, scene.cav_indices] = cav_schedule(scene, actions, horizon, intent_model)
        acc = _accelerations(scene, accelerations, horizon * frames_per_decision)
        states, crashed, lanes, targets = bounded_rollouts(scene, schedule, frames_per_decision, dt,
                                                           accelerations=acc)
        return Trajectories(scene.ids, states[0], crashed[0], lanes[0], targets[0], dt, self.name)


PREDICTION_MODELS: dict[str, type] = {"idm-mobil": IdmMobilPrediction, "constant-velocity": ConstantVelocityPrediction,
                                      "bounded": BoundedPrediction}


def make_prediction_model(name: str = "idm-mobil") -> PredictionModel:
    """A registered HV prediction model by name."""
    try:
        return PREDICTION_MODELS[name]()
    except KeyError:
        raise ValueError(f"prediction_model: must be one of {sorted(PREDICTION_MODELS)}, got {name!r}") from None


def rollout_action_sets(scene: Scene, action_sets: np.ndarray, model: str = "idm-mobil",
                        horizon: int = DEFAULT_HORIZON, intent_model: str = "repeat",
                        frames_per_decision: int = FRAMES_PER_DECISION, dt: float = SIM_DT,
                        simulator: Simulator | None = None):
    """Trajectories of the scene under each of ``action_sets (E, C)`` (one action per CAV), in one batch.

    Returns states ``(E, V, T + 1, 4)``, crashed ``(E, V, T + 1)`` and target lanes ``(E, V, T + 1)``:
    ``idm-mobil`` is the batched joint roll-out; ``constant-velocity`` the CAV intents with HVs at constant
    velocity (crash flags then stay as in the scene: nothing is simulated)."""
    action_sets = np.asarray(action_sets, dtype=np.int64)
    e, c = action_sets.shape
    v, t = scene.n_vehicles, horizon * frames_per_decision
    cav = scene.cav_indices
    if model == "idm-mobil":
        sim = simulator or Simulator(scene.road, scene.cav_target_speeds, dt)
        schedule = np.full((e, horizon, v), -1, dtype=np.int64)
        schedule[:, :, cav] = np.swapaxes(action_schedule(action_sets, horizon, intent_model), 1, 2)
        states, crashed, _, targets, _ = joint_rollout_state(sim, TrafficState.from_scenes([scene] * e), schedule,
                                                             frames_per_decision)
        return states, crashed, targets
    if model == "bounded":
        schedule = np.full((e, horizon, v), -1, dtype=np.int64)
        schedule[:, :, cav] = np.swapaxes(action_schedule(action_sets, horizon, intent_model), 1, 2)
        states, crashed, _, targets = bounded_rollouts(scene, schedule, frames_per_decision, dt, simulator)
        return states, crashed, targets
    if model != "constant-velocity":
        raise ValueError(f"prediction_model: must be one of {sorted(PREDICTION_MODELS)}, got {model!r}")
    base = ConstantVelocityPrediction().predict(scene, None, horizon, intent_model, frames_per_decision, dt)
    states = np.repeat(base.states[None], e, axis=0)
    targets = np.repeat(base.target_lane[None], e, axis=0)
    if c:
        flat = action_sets.reshape(-1)
        rep = np.tile(cav, e)
        cav_states, cav_targets, _ = rollout_cavs(
            scene.road, scene.x[rep], scene.y[rep], scene.heading[rep], scene.speed[rep], scene.length[rep],
            scene.target_lane[rep], scene.target_speed[rep], scene.crashed[rep], np.asarray(scene.cav_target_speeds),
            action_schedule(flat, horizon, intent_model), frames_per_decision, dt,
            impact_x=scene.impact_x[rep], impact_y=scene.impact_y[rep])
        states[:, cav] = cav_states.reshape(e, c, t + 1, 4)
        targets[:, cav] = cav_targets.reshape(e, c, t + 1)
    crashed = np.repeat(base.crashed[None], e, axis=0)
    if c:
        crashed[:, cav] |= ~np.isnan(scene.impact_x[cav])[None, :, None] & (np.arange(t + 1) > 0)
    return states, crashed, targets
