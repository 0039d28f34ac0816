"""Re-check a shield's result with the other geometry kernel.

    from shieldpis.verify import verify
    violations = verify(scene, result)   # a ShieldResult, or a shieldpis.result/1 dict (e.g. read from JSON)
    assert violations == []

A result certified with SAT separations (``sem``, ``qp``, and any shield built on
:func:`~shieldpis.shields.base.certify_trajectories`) is re-checked with python-fcl (an AABB-tree broadphase
per sample, then exact FCL distances); a result certified with FCL (``fcl``, ``"kernel": "fcl"``) is
re-checked with numpy polygons (the SAT test for overlap, the exact vertex-to-edge distance otherwise), which
share no code with FCL. ``kernel="sat"`` or ``"fcl"`` forces one.

What is checked, each failure one :class:`Violation`:

- the trajectories hold every vehicle of the scene, finite, with sample 0 equal to the scene's state;
- with ``rerun=True`` (default) the trajectories are the declared prediction of the final actions: the
  roll-out is re-run (``idm-mobil``: the joint roll-out, accelerations applied; ``constant-velocity``: that
  model) and must match to :data:`RERUN_TOL`; its crash flags (highway-env's collision rule) are then checked
  for every certified CAV, as are the result's own flags when it carries them (a ``ShieldResult``);
- for every certified CAV, at every sample, the distance from its box to every other vehicle's box and to
  every obstacle of the scene's road (the road's, not the result's list) exceeds the declared safety
  distance (``<=`` is a violation; touching is one at distance 0);
- for every CAV the result says is certified in continuous time (the ``fcl`` shield's
  ``continuous_time_certified``), every interval between samples is proved clear by the bound of
  :mod:`shieldpis.geometry.fcl`, with this kernel's exact distance;
- ``certified`` for the scene is the conjunction of the agents'.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from shieldpis.geometry.sat import boxes_from_states, separation
from shieldpis.scene import Scene

RERUN_TOL = 1e-6  # [m, rad, m/s] re-run trajectories must match the result's to this


@dataclass(frozen=True)
class Violation:
    """One failed check: ``agent`` (a vehicle id, None for the result as a whole), ``sample`` (index, None
    when not about one sample), ``other`` (the other vehicle / ``obstacle<k>``, else None), ``what``."""

    agent: str | None
    sample: int | None
    other: str | None
    what: str

    def to_dict(self) -> dict:
        return {"agent": self.agent, "sample": self.sample, "other": self.other, "what": self.what}


# ------------------------------------------------------------------------------ the polygon kernel


def _corners(boxes: np.ndarray) -> np.ndarray:
    """Corners ``(..., 4, 2)`` of boxes ``(..., 5)``, counter-clockwise."""
    c, s = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    half_l, half_w = boxes[..., 3] / 2, boxes[..., 4] / 2
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float)
    lx = signs[:, 0] * half_l[..., None]  # (..., 4)
    ly = signs[:, 1] * half_w[..., None]
    x = boxes[..., 0, None] + lx * c[..., None] - ly * s[..., None]
    y = boxes[..., 1, None] + lx * s[..., None] + ly * c[..., None]
    return np.stack([x, y], axis=-1)


def _points_to_edges(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Smallest distance from each corner of ``p (..., 4, 2)`` to each edge of polygon ``q (..., 4, 2)``."""
    a = q[..., None, :, :]  # (..., 1, 4, 2) edge starts
    b = np.roll(q, -1, axis=-2)[..., None, :, :]  # edge ends
    pt = p[..., :, None, :]  # (..., 4, 1, 2)
    ab = b - a
    t = np.clip(np.sum((pt - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-300), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.sqrt(np.sum((pt - closest) ** 2, axis=-1)).min(axis=(-2, -1))


def polygon_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance [m] between boxes ``a, b (..., 5)`` (broadcast) without FCL: the SAT separation when they
    overlap (minus the penetration depth; 0 when touching), else the exact distance between the
    rectangles, the smallest distance from a corner of one to an edge of the other (disjoint convex polygons
    are closest at a vertex of one of them)."""
    a, b = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    sep = separation(a, b)
    ca, cb = _corners(a), _corners(b)
    d = np.minimum(_points_to_edges(ca, cb), _points_to_edges(cb, ca))
    return np.where(sep <= 0, sep, d)


def _polygon_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return polygon_distance(np.asarray(a).reshape(-1, 5), np.asarray(b).reshape(-1, 5))


# ------------------------------------------------------------------------------ reading results


@dataclass
class _Claim:
    shield: str
    kernel: str
    ids: tuple[str, ...]
    states: np.ndarray  # (V, T + 1, 4)
    crashed: np.ndarray | None  # (V, T + 1)
    certified: dict[str, bool]
    scene_certified: bool
    safety_distance: float
    dt: float
    horizon: int
    actions: dict[str, int]
    accelerations: dict | None
    prediction_model: str
    intent_model: str
    continuous: list[str]


def _field(d: Mapping, key: str, where: str = "result"):
    if not isinstance(d, Mapping) or key not in d:
        raise ValueError(f"{where}.{key}: missing")
    return d[key]


def _claim_from_dict(d: Mapping, scene: Scene) -> _Claim:
    if not isinstance(d, Mapping):
        raise ValueError("result: must be a JSON object")
    if d.get("schema") != "shieldpis.result/1":
        raise ValueError(f"result.schema: must be 'shieldpis.result/1', got {d.get('schema')!r}")
    trajs = _field(d, "trajectories")
    if not isinstance(trajs, Mapping):
        raise ValueError("result.trajectories: must be an object of id -> [[x, y, heading, speed], ...]")
    rows, length = [], None
    for vid in scene.ids:
        if vid not in trajs:
            raise ValueError(f"result.trajectories.{vid}: missing (every vehicle of the scene needs one)")
        try:
            arr = np.asarray(trajs[vid], dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"result.trajectories.{vid}: must be a list of [x, y, heading, speed]") from None
        if arr.ndim != 2 or arr.shape[1] != 4 or arr.shape[0] < 1:
            raise ValueError(f"result.trajectories.{vid}: must be a list of [x, y, heading, speed]")
        if length is not None and arr.shape[0] != length:
            raise ValueError(f"result.trajectories.{vid}: {arr.shape[0]} samples, the others have {length}")
        length = arr.shape[0]
        rows.append(arr)
    agents = _field(d, "agents")
    if not isinstance(agents, Mapping):
        raise ValueError("result.agents: must be an object of CAV id -> certificate")
    certified = {}
    for cid, cert in agents.items():
        ok = _field(cert, "certified", f"result.agents.{cid}")
        if not isinstance(ok, bool):
            raise ValueError(f"result.agents.{cid}.certified: must be true or false")
        certified[str(cid)] = ok
    sd = d.get("safety_distance", 0.0)
    if isinstance(sd, bool) or not isinstance(sd, (int, float)) or not np.isfinite(sd) or sd < 0:
        raise ValueError(f"result.safety_distance: must be a number >= 0, got {sd!r}")
    dt = _field(d, "dt")
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"result.dt: must be a positive number, got {dt!r}")
    actions = d.get("actions", {})
    if not isinstance(actions, Mapping):
        raise ValueError("result.actions: must be an object of CAV id -> action code")
    acc = d.get("accelerations")
    if acc is not None and not isinstance(acc, Mapping):
        raise ValueError("result.accelerations: must be an object of CAV id -> list of accelerations")
    horizon = d.get("horizon", 8)
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"result.horizon: must be a positive integer, got {horizon!r}")
    scene_ok = d.get("certified", all(certified.values()))
    if not isinstance(scene_ok, bool):
        raise ValueError("result.certified: must be true or false")
    continuous = d.get("continuous_time_certified", []) if d.get("continuous", False) else []
    if not isinstance(continuous, list):
        raise ValueError("result.continuous_time_certified: must be a list of CAV ids")
    return _Claim(str(d.get("shield", "")), str(d.get("kernel", "sat")), tuple(scene.ids), np.stack(rows), None,
                  certified, scene_ok, float(sd), float(dt), horizon, dict(actions), acc,
                  str(d.get("prediction_model", "idm-mobil")), str(d.get("intent_model", "repeat")),
                  [str(c) for c in continuous])


def _claim_from_result(result, scene: Scene) -> _Claim:
    traj = result.trajectories
    if tuple(traj.ids) != tuple(scene.ids):
        index = {vid: k for k, vid in enumerate(traj.ids)}
        missing = [vid for vid in scene.ids if vid not in index]
        if missing:
            raise ValueError(f"result.trajectories.{missing[0]}: missing (every vehicle of the scene needs one)")
        order = [index[vid] for vid in scene.ids]
        states, crashed = traj.states[order], traj.crashed[order]
    else:
        states, crashed = traj.states, traj.crashed
    extra = result.extra or {}
    continuous = list(extra.get("continuous_time_certified", [])) if extra.get("continuous", False) else []
    return _Claim(result.shield, str(extra.get("kernel", "sat")), tuple(scene.ids), np.asarray(states, dtype=float),
                  np.asarray(crashed, dtype=bool), {cid: c.certified for cid, c in result.certificates.items()},
                  result.certified, float(result.safety_distance), float(traj.dt), int(result.horizon),
                  dict(result.actions), result.accelerations, result.prediction_model, result.intent_model,
                  continuous)


# ------------------------------------------------------------------------------ the checks


def verify(scene: Scene, result, kernel: str | None = None, rerun: bool = True) -> list[Violation]:
    """Violations of ``result``'s claims about ``scene`` found by the other kernel (module docstring).

    ``result``: a :class:`~shieldpis.shields.base.ShieldResult` or a ``shieldpis.result/1`` dict. Raises
    ``ValueError`` naming the field when the result cannot be read."""
    claim = _claim_from_dict(result, scene) if isinstance(result, Mapping) else _claim_from_result(result, scene)
    kernel = kernel or ("sat" if claim.kernel == "fcl" else "fcl")
    if kernel not in ("sat", "fcl"):
        raise ValueError(f"kernel: must be 'sat' or 'fcl', got {kernel!r}")
    out: list[Violation] = []
    states = claim.states
    if not np.all(np.isfinite(states)):
        bad = np.argwhere(~np.isfinite(states).all(axis=-1))[0]
        return [Violation(scene.ids[int(bad[0])], int(bad[1]), None, "trajectory is not finite")]
    start = np.stack([scene.x, scene.y, scene.heading, scene.speed], -1)
    for i in np.flatnonzero(~np.all(states[:, 0] == start, axis=-1)):
        out.append(Violation(scene.ids[i], 0, None, "sample 0 is not the scene's state"))
    for cid in scene.cav_ids:
        if cid not in claim.certified:
            out.append(Violation(cid, None, None, "no certificate for this CAV"))
    if claim.scene_certified != all(claim.certified.get(cid, False) for cid in scene.cav_ids):
        out.append(Violation(None, None, None, "'certified' is not the conjunction of the agents' certificates"))
    crash_flags = [claim.crashed] if claim.crashed is not None else []
    if rerun:
        rerun_out, flags = _rerun(scene, claim)
        out += rerun_out
        if flags is not None:
            crash_flags.append(flags)
    certified = [int(i) for i, cid in zip(scene.cav_indices, scene.cav_ids) if claim.certified.get(cid, False)]
    for flags in crash_flags:
        for i in certified:
            if flags[i].any():
                k = int(np.argmax(flags[i]))
                out.append(Violation(scene.ids[i], k, None, "certified but crashed under the simulator's rule"))
    if certified:
        out += _distances(scene, claim, certified, kernel)
        cont = [i for i in certified if scene.ids[i] in set(claim.continuous)]
        if cont and states.shape[1] > 1:
            out += _continuous(scene, claim, cont, kernel)
    return out


def _others(scene: Scene, states: np.ndarray) -> tuple[np.ndarray, list[str]]:
    boxes = boxes_from_states(states, scene.length[:, None], scene.width[:, None])  # (V, T + 1, 5)
    obst = scene.road.obstacle_boxes
    t1 = states.shape[1]
    allb = np.concatenate([boxes, np.broadcast_to(obst[:, None], (len(obst), t1, 5))], axis=0)
    return allb, list(scene.ids) + [f"obstacle{k}" for k in range(len(obst))]


def _distances(scene: Scene, claim: _Claim, certified: list[int], kernel: str) -> list[Violation]:
    allb, names = _others(scene, claim.states)
    sd = claim.safety_distance
    out = []
    if kernel == "sat":
        d = polygon_distance(allb[certified][:, None], allb[None])  # (C', V + O, T + 1)
        for row, i in enumerate(certified):
            d[row, i] = np.inf
            bad = np.argwhere(d[row] <= sd)
            if bad.size:
                j, k = bad[np.argmin(bad[:, 1])]
                out.append(Violation(scene.ids[i], int(k), names[int(j)],
                                     f"distance {d[row, j, k]:.6g} m is not above the safety distance {sd} m (SAT)"))
        return out
    from shieldpis.geometry.fcl import near_pairs

    first: dict[int, tuple[int, int, float]] = {}
    for k in range(allb.shape[1]):
        for i, j, dist in near_pairs(allb[:, k], within=sd, queries=certified):
            for me, other in ((i, j), (j, i)):
                if me in certified and me not in first:
                    first[me] = (k, other, dist)
    for me, (k, other, dist) in sorted(first.items()):
        out.append(Violation(scene.ids[me], k, names[other],
                             f"distance {dist:.6g} m is not above the safety distance {sd} m (FCL)"))
    return out


def _continuous(scene: Scene, claim: _Claim, cavs: list[int], kernel: str) -> list[Violation]:
    from shieldpis.geometry import fcl as gfcl

    exact = _polygon_pairs if kernel == "sat" else gfcl.distances
    allb, names = _others(scene, claim.states)
    out = []
    for i in cavs:
        js = [j for j in range(allb.shape[0]) if j != i]
        a = np.broadcast_to(allb[i][None], (len(js),) + allb.shape[1:])
        b = allb[js]
        proved, _ = gfcl.interval_clearance(a[:, :-1].reshape(-1, 5), a[:, 1:].reshape(-1, 5),
                                            b[:, :-1].reshape(-1, 5), b[:, 1:].reshape(-1, 5),
                                            claim.safety_distance, exact)
        bad = np.argwhere(~proved.reshape(len(js), -1))
        if bad.size:
            r, k = bad[np.argmin(bad[:, 1])]
            out.append(Violation(scene.ids[i], int(k), names[js[int(r)]],
                                 f"between samples {k} and {k + 1}: not proved farther than the safety distance"))
    return out


def _rerun(scene: Scene, claim: _Claim):
    """Re-run the declared prediction of the final actions; violations and the re-run's crash flags."""
    from shieldpis.predict import PREDICTION_MODELS, joint_rollout, make_prediction_model

    if claim.prediction_model not in PREDICTION_MODELS:
        return [Violation(None, None, None, f"unknown prediction model {claim.prediction_model!r}: not re-run")], None
    t = claim.states.shape[1] - 1
    if t % claim.horizon:
        return [Violation(None, None, None, f"{t} sample intervals do not split into {claim.horizon} decisions")], None
    frames = t // claim.horizon
    try:
        if claim.prediction_model == "idm-mobil":
            traj = joint_rollout(scene, claim.actions, claim.horizon, claim.intent_model, frames, claim.dt,
                                 claim.accelerations)
        else:
            if claim.accelerations:
                return [Violation(None, None, None, "accelerations with a model that cannot apply them")], None
            traj = make_prediction_model(claim.prediction_model).predict(scene, claim.actions, claim.horizon,
                                                                         claim.intent_model, frames, claim.dt)
    except ValueError as err:
        return [Violation(None, None, None, f"the final actions cannot be re-run: {err}")], None
    out = []
    diff = np.abs(traj.states - claim.states).max(axis=(1, 2))
    for i in np.flatnonzero(diff > RERUN_TOL):
        out.append(Violation(scene.ids[i], None, None, f"trajectory differs from the re-run {claim.prediction_model} "
                                                       f"roll-out of the final actions by {diff[i]:.3g}"))
    return out, traj.crashed
