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
- they are a motion the vehicle model can make (:func:`physical_violations`): acceleration overrides finite,
  one per sample interval and within the result's declared ``acceleration_bounds`` (the ``qp`` shield's
  ``a_min`` / ``a_max``; absent: :data:`DEFAULT_ACCELERATION_BOUNDS`), speeds within highway-env's bounds,
  every speed change one the vehicle's controller (or override) and ``clip_actions`` can produce, every
  heading change and every displacement one its clipped steering can produce;
- with ``rerun=True`` (default) the trajectories are the declared prediction of the final actions
  (:func:`rederive`): the roll-out is re-run from the scene with the numpy kernel, independent of the
  compiled one the shields run (``idm-mobil``: the joint roll-out, accelerations applied;
  ``constant-velocity``: that model) and must equal it bit for bit (to :data:`RERUN_TOL`, 1e-9, where the
  compiled kernel runs the C library's transcendentals: :func:`rederive_tolerance`); its crash flags
  (highway-env's collision rule) must equal the result's when it carries them (a ``ShieldResult``) and are
  then checked for every certified CAV (without the re-run, a JSON result has no crash flags, and only the
  certified CAVs' displacements are checked: an HV's may hold a collision impact);
- for every certified CAV, at every sample, the distance from its box to every other vehicle's box and to
  every obstacle of the scene's road (the road's, not the result's list) exceeds the declared safety
  distance (``<=`` is a violation; touching is one at distance 0);
- for every CAV the result says is certified in continuous time (the ``fcl`` shield's
  ``continuous_time_certified``), every interval between samples is proved clear by the bound of
  :mod:`shieldpis.geometry.fcl`, with this kernel's exact distance;
- ``certified`` for the scene is the conjunction of the agents'.

:func:`motion_violations` is the first three, exactly what :func:`shieldpis.testing.assert_sound` checks of
the trajectories before its own geometry: one function, so the two cannot disagree about a result's motion.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from shieldpis._validate import _show
from shieldpis.geometry.sat import boxes_from_states, separation
from shieldpis.scene import Scene

# [m, rad, m/s] how far a re-derived state may be from a reported one where the compiled kernel runs the C
# library's transcendentals (within an ulp or so of numpy's; proofs_tests/test_kernel.py's bound). Where it
# runs numpy's own (``_ckernel.EXACT_MATH``), or is not in use, the re-derivation must match bit for bit: the
# two kernels then compute the same formulas in the same order and round alike (no difference in 2,400
# results of sem, fcl, qp, none and sem under constant velocity on 400 scenes, JSON round trips included).
# A faked, frozen or shifted trajectory is off by centimetres at least.
RERUN_TOL = 1e-9
DEFAULT_ACCELERATION_BOUNDS = (-9.0, 6.0)  # [m/s2] override limits of a result that declares none (the qp's)
MOTION_TOL = 1e-9  # [m, m/s, rad] per sample: rounding of the model's own arithmetic in the motion checks
# prediction models whose HV trajectories are motions of the vehicle model (constant velocity is one: a = 0,
# straight ahead); under the others (``bounded``: one member of an occupancy set) only the HVs' speeds are
VEHICLE_MODEL_PREDICTIONS = ("idm-mobil", "constant-velocity")
POSITION_LIMIT = 1e7  # [m] largest |x|, |y| of a trajectory handed to a kernel (python-fcl crashes near 1e154)
HEADING_LIMIT = 1e4  # [rad] largest |heading| of a trajectory handed to a kernel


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
    acceleration_bounds: tuple | None = None  # declared override limits [m/s2] (lo, hi), None: not declared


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
        except (TypeError, ValueError, OverflowError, RecursionError):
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
    if isinstance(sd, bool) or not isinstance(sd, (int, float)) or not 0 <= sd <= 50:
        raise ValueError(f"result.safety_distance: must be a number in [0, 50] m, got {_show(sd)}")
    dt = _field(d, "dt")
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not 0 < dt <= 1:
        raise ValueError(f"result.dt: must be a positive number of seconds up to 1, got {_show(dt)}")
    actions = d.get("actions", {})
    if not isinstance(actions, Mapping):
        raise ValueError("result.actions: must be an object of CAV id -> action code")
    acc = d.get("accelerations")
    if acc is not None and not isinstance(acc, Mapping):
        raise ValueError("result.accelerations: must be an object of CAV id -> list of accelerations")
    bounds = d.get("acceleration_bounds")
    if bounds is not None and not (isinstance(bounds, list) and len(bounds) == 2 and all(
            isinstance(b, (int, float)) and not isinstance(b, bool) and np.isfinite(b) for b in bounds)
            and bounds[0] <= 0 <= bounds[1]):
        raise ValueError("result.acceleration_bounds: must be [lo, hi] m/s2 with lo <= 0 <= hi")
    horizon = d.get("horizon", 8)
    if isinstance(horizon, bool) or not isinstance(horizon, int) or not 1 <= horizon <= 100:
        raise ValueError(f"result.horizon: must be an integer in 1-100, got {_show(horizon)}")
    scene_ok = d.get("certified", all(certified.values()))
    if not isinstance(scene_ok, bool):
        raise ValueError("result.certified: must be true or false")
    continuous = d.get("continuous_time_certified", []) if d.get("continuous", False) else []
    if not isinstance(continuous, list):
        raise ValueError("result.continuous_time_certified: must be a list of CAV ids")
    return _Claim(str(d.get("shield", "")), str(d.get("kernel", "sat")), tuple(scene.ids), np.stack(rows), None,
                  certified, scene_ok, float(sd), float(dt), horizon, dict(actions), acc,
                  str(d.get("prediction_model", "idm-mobil")), str(d.get("intent_model", "repeat")),
                  [str(c) for c in continuous], None if bounds is None else (float(bounds[0]), float(bounds[1])))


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
                  continuous, getattr(result, "acceleration_bounds", None))


# ------------------------------------------------------------------------------ the checks


def verify(scene: Scene, result, kernel: str | None = None, rerun: bool = True) -> list[Violation]:
    """Violations of ``result``'s claims about ``scene`` found by the other kernel (module docstring).

    ``result``: a :class:`~shieldpis.shields.base.ShieldResult` or a ``shieldpis.result/1`` dict. Raises
    ``ValueError`` naming the field when the result cannot be read."""
    if not isinstance(result, Mapping) and not hasattr(result, "trajectories"):
        raise ValueError(f"result: must be a shieldpis.result/1 object or a ShieldResult, got {type(result).__name__}")
    claim = _claim_from_dict(result, scene) if isinstance(result, Mapping) else _claim_from_result(result, scene)
    kernel = kernel or ("sat" if claim.kernel == "fcl" else "fcl")
    if kernel not in ("sat", "fcl"):
        raise ValueError(f"kernel: must be 'sat' or 'fcl', got {kernel!r}")
    out: list[Violation] = []
    states = claim.states
    if not np.all(np.isfinite(states)):
        bad = np.argwhere(~np.isfinite(states).all(axis=-1))[0]
        return [Violation(scene.ids[int(bad[0])], int(bad[1]), None, "trajectory is not finite")]
    limits = np.array([POSITION_LIMIT, POSITION_LIMIT, HEADING_LIMIT, np.inf])
    if np.any(np.abs(states) > limits):  # before any kernel: python-fcl's AABB tree crashes on huge coordinates
        bad = np.argwhere((np.abs(states) > limits).any(axis=-1))[0]
        return [Violation(scene.ids[int(bad[0])], int(bad[1]), None,
                          f"trajectory leaves |x|, |y| <= {POSITION_LIMIT:g} m, |heading| <= {HEADING_LIMIT:g} rad")]
    motion, flags = _motion(scene, claim, rerun)  # sample 0, physical bounds, re-derivation: assert_sound's own
    out += motion
    for cid in scene.cav_ids:
        if cid not in claim.certified:
            out.append(Violation(cid, None, None, "no certificate for this CAV"))
    if claim.scene_certified != all(claim.certified.get(cid, False) for cid in scene.cav_ids):
        out.append(Violation(None, None, None, "'certified' is not the conjunction of the agents' certificates"))
    crash_flags = [claim.crashed] if claim.crashed is not None else []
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


# ------------------------------------------------------------------------------ the motion


def motion_violations(scene: Scene, result, rerun: bool = True) -> list[Violation]:
    """The checks of a result's trajectories as a motion, shared by :func:`verify` and
    :func:`shieldpis.testing.assert_sound`: finite, sample 0 the scene's state, within the vehicle model's
    bounds (:func:`physical_violations`) and, with ``rerun``, equal to the declared prediction of the final
    actions and overrides re-derived from the scene (:func:`rederive`)."""
    claim = _claim_from_dict(result, scene) if isinstance(result, Mapping) else _claim_from_result(result, scene)
    return _motion(scene, claim, rerun)[0]


def _motion(scene: Scene, claim: _Claim, rerun: bool):
    """:func:`motion_violations` of a claim, and the re-derived crash flags ``(V, T + 1)`` (None when not
    re-derived)."""
    from shieldpis.predict import PREDICTION_MODELS

    states = claim.states
    if not np.all(np.isfinite(states)):
        bad = np.argwhere(~np.isfinite(states).all(axis=-1))[0]
        return [Violation(scene.ids[int(bad[0])], int(bad[1]), None, "trajectory is not finite")], None
    out: list[Violation] = []
    start = np.stack([scene.x, scene.y, scene.heading, scene.speed], -1)
    for i in np.flatnonzero(~np.all(states[:, 0] == start, axis=-1)):
        out.append(Violation(scene.ids[i], 0, None, "sample 0 is not the scene's state"))
    certified = [int(i) for i, cid in zip(scene.cav_indices, scene.cav_ids) if claim.certified.get(cid, False)]
    flags, rerun_out = None, []
    if rerun and claim.prediction_model not in PREDICTION_MODELS:
        if certified:  # a certificate relative to a model nobody can re-run is no certificate
            rerun_out.append(Violation(None, None, None, f"certified relative to the prediction model "
                                                         f"{claim.prediction_model!r}, which cannot be re-run"))
    elif rerun:
        try:
            redone, flags = rederive(scene, claim.prediction_model, claim.actions, claim.horizon, claim.intent_model,
                                     states.shape[1], claim.dt, claim.accelerations)
        except ValueError as err:
            rerun_out.append(Violation(None, None, None, f"the final actions cannot be re-run: {err}"))
        else:
            tol = rederive_tolerance()
            diff = np.abs(redone - states).max(axis=-1)  # (V, T + 1)
            for i in np.flatnonzero((diff > tol).any(axis=1)):
                k = int(np.argmax(diff[i] > tol))
                rerun_out.append(Violation(scene.ids[i], k, None, (
                    f"trajectory differs from the re-run of its declared {claim.prediction_model} prediction (the "
                    f"final actions re-derived from the scene, numpy kernel) by {diff[i].max():.3g} (first at sample "
                    f"{k})")))
            if claim.crashed is not None and claim.prediction_model == "idm-mobil":
                for i in np.flatnonzero((claim.crashed != flags).any(axis=1)):
                    k = int(np.argmax(claim.crashed[i] != flags[i]))
                    rerun_out.append(Violation(scene.ids[i], k, None,
                                               "crash flags differ from the re-derived roll-out's"))
    crashed = claim.crashed if claim.crashed is not None else flags
    physical = physical_violations(scene, states, claim.dt, crashed, claim.accelerations, claim.acceleration_bounds,
                                   checked=certified,
                                   hvs_by_vehicle_model=claim.prediction_model in VEHICLE_MODEL_PREDICTIONS)
    return out + rerun_out + physical, flags  # the re-derivation's first: it says what the trajectories should be


def _override_rows(scene: Scene, accelerations, n: int, bounds) -> tuple[np.ndarray, list[Violation]]:
    """Acceleration overrides as ``(V, n)`` (NaN: none), and the violations of their form and ``bounds``
    (lo, hi) [m/s2], each naming the field (``accelerations.cav0[3]``)."""
    acc = np.full((scene.n_vehicles, n), np.nan)
    out: list[Violation] = []
    if accelerations is None:
        return acc, out
    if not isinstance(accelerations, Mapping):
        return acc, [Violation(None, None, None, "accelerations: must be an object of CAV id -> accelerations")]
    lo, hi = bounds
    for cid, values in accelerations.items():
        where = f"accelerations.{cid}"
        if cid not in scene.cav_ids:
            out.append(Violation(str(cid), None, None, f"{where}: no CAV has this id"))
            continue
        try:
            arr = np.asarray(values, dtype=float)
        except (TypeError, ValueError, OverflowError, RecursionError):
            arr = None
        if arr is None or arr.shape != (n,):
            out.append(Violation(cid, None, None, f"{where}: must be {n} numbers [m/s2], one per sample interval"))
            continue
        finite = np.isfinite(arr)
        bad = np.flatnonzero(~finite | (arr < lo) | (arr > hi))
        if bad.size:
            k = int(bad[0])
            what = ("is not a finite number" if not finite[k] else
                    f"is below the declared lower bound {lo:g} m/s2" if arr[k] < lo else
                    f"is above the declared upper bound {hi:g} m/s2")
            out.append(Violation(cid, k, None, f"{where}[{k}]: {float(arr[k])!r} m/s2 {what}"))
        acc[scene.index_of(cid)] = np.where(finite, arr, np.nan)
    return acc, out


_EPS = float(np.finfo(float).eps)


def physical_violations(scene: Scene, states: np.ndarray, dt: float, crashed: np.ndarray | None = None,
                        accelerations=None, acceleration_bounds=None, checked=(),
                        hvs_by_vehicle_model: bool = True) -> list[Violation]:
    """Violations of the vehicle model's bounds by finite trajectories ``states (V, T + 1, 4)`` sampled every
    ``dt`` seconds, each naming the vehicle and the first sample (highway-env's ``Vehicle.step``, as
    :mod:`shieldpis.models.kinematics`: p += v [cos(psi + beta), sin(psi + beta)] dt, psi += v sin(beta) /
    (L / 2) dt, v += a dt, beta = arctan(tan(delta) / 2)):

    - ``accelerations`` (CAV overrides) are one finite number per sample interval, within
      ``acceleration_bounds`` (lo, hi) [m/s2] (None: :data:`DEFAULT_ACCELERATION_BOUNDS`);
    - speeds stay within highway-env's [MIN_SPEED, MAX_SPEED] = [-40, 40] m/s, passed by at most one sample of
      the strongest acceleration the model allows (or start beyond it in the scene);
    - every speed change is one the vehicle can make: a CAV's controller KP_A (v_target - v) with v_target on
      the scene's grid, or its override; an HV's acceleration within +-ACC_MAX (6 m/s2); a crashed vehicle
      brakes with a = -v; ``clip_actions`` beyond the speed bounds;
    - every heading change is one the clipped steering (|delta| <= pi/3) allows, |dpsi| <= |v| sin(beta_max)
      / (L / 2) dt, and every displacement is the speed's, |dp| = |v| dt, at most beta_max off the heading
      (backwards when v < 0), except over an interval that begins or ends crashed (a collision impact
      displaces a vehicle).

    ``crashed (V, T + 1)``: the crash flags, when known; where they are not, any interval of a vehicle may
    hold a crash, except for the vehicles ``checked`` (indices: the certified CAVs, never crashed if their
    certificates hold). ``hvs_by_vehicle_model`` False (a prediction model whose HV trajectories are not
    vehicle motions, :data:`VEHICLE_MODEL_PREDICTIONS`): the HVs' speed bounds only. Tolerances:
    :data:`MOTION_TOL` plus a few ulps of the values involved, the rounding of the model's own arithmetic."""
    from shieldpis.models.control import KP_A, MAX_STEERING_ANGLE
    from shieldpis.models.kinematics import MAX_SPEED, MIN_SPEED
    from shieldpis.models.state import ACC_MAX

    n_v, t1 = states.shape[:2]
    n = t1 - 1
    lo_a, hi_a = acceleration_bounds if acceleration_bounds is not None else DEFAULT_ACCELERATION_BOUNDS
    acc, out = _override_rows(scene, accelerations, n, (lo_a, hi_a))
    ids = scene.ids
    grid = np.asarray(scene.cav_target_speeds, dtype=float)
    speed = states[..., 3]  # (V, T + 1)
    up = dt * max(ACC_MAX, hi_a, KP_A * (grid.max() - MAX_SPEED), 0.0)  # one sample past the bounds [m/s]
    down = dt * max(ACC_MAX, -lo_a, KP_A * (MIN_SPEED - grid.min()), 0.0)
    top = np.maximum(speed[:, 0], MAX_SPEED + up) + MOTION_TOL
    bottom = np.minimum(speed[:, 0], MIN_SPEED - down) - MOTION_TOL
    beyond = (speed > top[:, None]) | (speed < bottom[:, None])
    for i in np.flatnonzero(beyond.any(axis=1)):
        k = int(np.argmax(beyond[i]))
        out.append(Violation(ids[i], k, None, f"speed {speed[i, k]:.6g} m/s is beyond highway-env's bounds "
                                              f"[{MIN_SPEED:g}, {MAX_SPEED:g}] m/s (with one sample's acceleration)"))
    if n == 0:
        return out
    by_model = (scene.is_cav | hvs_by_vehicle_model)[:, None]  # (V, 1) rows whose motion is the vehicle model's
    v0, v1 = speed[:, :-1], speed[:, 1:]  # (V, T) at the start and the end of each interval
    if crashed is not None:
        crash = np.asarray(crashed[:, :-1], dtype=bool) | np.asarray(crashed[:, 1:], dtype=bool)
    else:
        crash = np.ones((n_v, n), dtype=bool)
        crash[list(checked)] = False
    # the accelerations the model can apply over each interval: [lo, hi] (V, T) [m/s2]
    cav = scene.is_cav[:, None]
    lo = np.where(cav, KP_A * (grid.min() - v0), -ACC_MAX)
    hi = np.where(cav, KP_A * (grid.max() - v0), ACC_MAX)
    has = ~np.isnan(acc)
    lo, hi = np.where(has, acc, lo), np.where(has, acc, hi)
    lo, hi = np.where(crash, np.minimum(lo, -v0), lo), np.where(crash, np.maximum(hi, -v0), hi)
    over, under = v0 > MAX_SPEED, v0 < MIN_SPEED  # clip_actions: a <= MAX_SPEED - v above, a >= MIN_SPEED - v below
    lo = np.where(over, np.minimum(lo, MAX_SPEED - v0), np.where(under, np.maximum(lo, MIN_SPEED - v0), lo))
    hi = np.where(over, np.minimum(hi, MAX_SPEED - v0), np.where(under, np.maximum(hi, MIN_SPEED - v0), hi))
    dv = v1 - v0
    tol = MOTION_TOL + 4 * _EPS * (np.abs(v0) + np.abs(v1))
    bad = by_model & ((dv < lo * dt - tol) | (dv > hi * dt + tol))
    for i in np.flatnonzero(bad.any(axis=1)):
        k = int(np.argmax(bad[i]))
        out.append(Violation(ids[i], k, None, (
            f"speed changes at {dv[i, k] / dt:.6g} m/s2 from sample {k} to {k + 1}, outside the "
            f"[{lo[i, k]:.6g}, {hi[i, k]:.6g}] m/s2 its {'override' if has[i, k] else 'model'} can apply")))
    beta_max = float(np.arctan(0.5 * np.tan(MAX_STEERING_ANGLE)))  # [rad] the clipped steering's slip angle
    psi0, psi1 = states[:, :-1, 2], states[:, 1:, 2]
    dpsi = psi1 - psi0
    turn = (np.abs(v0) * np.sin(beta_max) / (scene.length[:, None] / 2) * dt + MOTION_TOL
            + 4 * _EPS * (np.abs(psi0) + np.abs(psi1)))
    bad = by_model & (np.abs(dpsi) > turn)
    for i in np.flatnonzero(bad.any(axis=1)):
        k = int(np.argmax(bad[i]))
        out.append(Violation(ids[i], k, None, (
            f"heading turns by {dpsi[i, k]:.6g} rad from sample {k} to {k + 1}, more than the steering "
            f"(|delta| <= pi/3) allows at {v0[i, k]:.6g} m/s ({turn[i, k]:.6g} rad)")))
    p0, p1 = states[:, :-1, :2], states[:, 1:, :2]
    dp = p1 - p0
    dist = np.hypot(dp[..., 0], dp[..., 1])
    ptol = MOTION_TOL + 8 * _EPS * (np.abs(p0).sum(-1) + np.abs(p1).sum(-1) + np.abs(v0) * dt)
    along = np.sign(v0) * (dp[..., 0] * np.cos(psi0) + dp[..., 1] * np.sin(psi0))
    length_off = np.abs(dist - np.abs(v0) * dt) > ptol
    angle_off = along < np.cos(beta_max) * dist - ptol
    bad = by_model & ~crash & (length_off | angle_off)
    for i in np.flatnonzero(bad.any(axis=1)):
        k = int(np.argmax(bad[i]))
        what = (f"moves {dist[i, k]:.6g} m from sample {k} to {k + 1}, where its speed {v0[i, k]:.6g} m/s moves "
                f"it {abs(v0[i, k]) * dt:.6g} m" if length_off[i, k] else
                f"moves more than the steering's {beta_max:.4g} rad off its heading from sample {k} to {k + 1}")
        out.append(Violation(ids[i], k, None, what))
    return out


def rederive_tolerance() -> float:
    """How far [m, rad, m/s] a re-derived state may be from a reported one: 0 (bit for bit) where the compiled
    kernel rounds as numpy or is not in use, :data:`RERUN_TOL` where it runs the C library's transcendentals."""
    from shieldpis.models import _ckernel

    inexact = _ckernel.resolve(None) == "c" and not _ckernel.EXACT_MATH
    return RERUN_TOL if inexact else 0.0


@contextmanager
def _numpy_kernel():
    """``SHIELDPIS_KERNEL=numpy`` inside the block (the CAV intents of :func:`shieldpis.intent.rollout_cavs`
    read it); the previous value after. Not for threads that run shields at the same time."""
    saved = os.environ.get("SHIELDPIS_KERNEL")
    os.environ["SHIELDPIS_KERNEL"] = "numpy"
    try:
        yield
    finally:
        if saved is None:
            del os.environ["SHIELDPIS_KERNEL"]
        else:
            os.environ["SHIELDPIS_KERNEL"] = saved


def rederive(scene: Scene, prediction_model: str, actions, horizon: int, intent_model: str, n_samples: int,
             dt: float, accelerations=None) -> tuple[np.ndarray, np.ndarray]:
    """The declared prediction of final ``actions`` (and CAV ``accelerations`` overrides), re-run from the
    scene with the numpy kernel (``Simulator(kernel="numpy")``, ``SHIELDPIS_KERNEL=numpy`` semantics), not
    the compiled one the shields predict with: ``idm-mobil`` the joint roll-out, ``constant-velocity`` that
    model. ``n_samples`` = horizon x frames per decision + 1. Returns states ``(V, T + 1, 4)`` and crash
    flags ``(V, T + 1)``; ValueError naming the field when it cannot be re-run."""
    from shieldpis.models import Simulator, TrafficState
    from shieldpis.predict import (
        PREDICTION_MODELS,
        cav_actions,
        cav_schedule,
        joint_rollout_state,
        make_prediction_model,
        rollout_action_sets,
    )

    if prediction_model not in PREDICTION_MODELS:
        raise ValueError(f"prediction_model: must be one of {sorted(PREDICTION_MODELS)}, got {prediction_model!r}")
    t = n_samples - 1
    if t < 1 or t % horizon:
        raise ValueError(f"trajectories: {t} sample intervals do not split into {horizon} decisions")
    frames = t // horizon
    acc, problems = _override_rows(scene, accelerations, t, (-np.inf, np.inf))
    if problems:
        raise ValueError(problems[0].what)
    overridden = bool(np.isfinite(acc).any())
    if prediction_model == "idm-mobil":
        schedule = np.full((1, horizon, scene.n_vehicles), -1, dtype=np.int64)
        schedule[0][:, scene.cav_indices] = cav_schedule(scene, actions, horizon, intent_model)
        sim = Simulator(scene.road, scene.cav_target_speeds, dt, kernel="numpy")
        states, crashed, _, _, _ = joint_rollout_state(sim, TrafficState.from_scene(scene), schedule, frames,
                                                       acc.T[None] if overridden else None)
        return states[0], crashed[0]
    if prediction_model == "constant-velocity":  # the SEM's batched path: a pending impact crashes a CAV
        if overridden:
            raise ValueError(f"accelerations: the {prediction_model} prediction cannot apply overrides")
        with _numpy_kernel():
            states, crashed, _ = rollout_action_sets(scene, cav_actions(scene, actions)[None], prediction_model,
                                                     horizon, intent_model, frames, dt)
        return states[0], crashed[0]
    import inspect

    model = make_prediction_model(prediction_model)  # any other registered model, through its own interface
    kwargs = {}
    if overridden:
        if "accelerations" not in inspect.signature(model.predict).parameters:
            raise ValueError(f"accelerations: the {prediction_model} prediction cannot apply overrides")
        kwargs["accelerations"] = {scene.ids[i]: acc[i].tolist() for i in scene.cav_indices
                                   if np.isfinite(acc[i]).any()}
    with _numpy_kernel():  # its simulators and intents built with the default kernel: numpy's
        traj = model.predict(scene, actions, horizon, intent_model, frames, dt, **kwargs)
    return traj.states, traj.crashed
