"""The ``fcl`` shield: the SEM's priority procedure on exact oriented-box geometry, optionally in continuous time.

Same procedure as :mod:`shieldpis.shields.sem` (priority of paper eq. 2-5, CAVs checked in descending priority
on joint roll-outs, a conflicting CAV replaced by the best of its available actions that leaves it and every
higher-priority conflict-free CAV conflict-free, ``brake`` / ``max-margin`` fallback, the repair pass), with
three changes:

- **Conflicts** are judged on the exact 2-D distance between oriented boxes (``length x width`` at
  ``(x, y, heading)``), by python-fcl: at a sample, a CAV is in conflict with another box when their distance
  is at most ``safety_distance + TOUCH_TOL``. FCL is queried only where the answer is not already settled:
  the vectorised SAT separation is a lower bound on the distance, so a pair with separation above the
  threshold is clear, and it is exactly minus the penetration depth on overlap, so a pair below
  ``-TOUCH_TOL`` overlaps; the pairs in between get an FCL distance query. The result is the FCL answer.
- **Between samples** (``continuous=True``, the default), every interval from sample k to k + 1 must be
  proved clear of the same threshold by the bound of :mod:`shieldpis.geometry.fcl` (translation and
  rotation of both boxes, exact distances, adaptive halving); an unproved interval is a conflict.
- **Replacement**: the candidate of largest minimum FCL distance over the horizon to any other vehicle or
  obstacle (the true 2-D clearance, not the paper's longitudinal margin); ties go to the first action in
  [IDLE, LEFT, RIGHT, FASTER, SLOWER] order.

**Certificate** (on the joint roll-out of the final actions): a CAV is certified when at every sample its FCL
distance to every other box and obstacle exceeds ``safety_distance + TOUCH_TOL``, it is never crashed under
the simulator's collision rule, and, with ``continuous=True``, every interval between samples is proved
clear. ``min_margin`` is the smallest FCL distance over the horizon minus the safety distance. The result's
``extra["continuous_time"]`` (and ``"continuous_time"`` in ``to_dict``) is true only when the option is on
and every CAV's certificate covers the intervals; ``extra["continuous_time_certified"]`` lists the CAVs it
covers; ``extra["geometry_ms"]`` the time spent on geometry (the rest is the roll-outs, as in the SEM).
``shieldpis.verify.verify`` re-checks the result with the independent SAT / polygon kernel.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from shieldpis.geometry import fcl as gfcl
from shieldpis.geometry.sat import TOUCH_TOL, boxes_from_states
from shieldpis.intent import DEFAULT_HORIZON, FRAMES_PER_DECISION, SIM_DT
from shieldpis.predict import Trajectories, cav_actions
from shieldpis.scene import Scene
from shieldpis.shields.base import Certificate, Deadline, ShieldResult, Timer, register_shield
from shieldpis.shields.sem import SEMShield, bounds_extra


@dataclass(frozen=True)
class FCLResult(ShieldResult):
    """A :class:`ShieldResult` that says which kernel certified it and what it claims between samples."""

    def to_dict(self) -> dict:
        d = super().to_dict()
        d["kernel"] = "fcl"
        d["continuous"] = bool(self.extra.get("continuous", False))
        d["continuous_time"] = bool(self.extra.get("continuous_time", False))
        d["continuous_time_certified"] = list(self.extra.get("continuous_time_certified", []))
        return d


@dataclass
class _Check:
    """The geometry of one roll-out: CAV boxes ``(C, T + 1, 5)``, the other boxes ``(V + O, T + 1, 5)``
    (CAV c's own row is +inf in ``sep`` and ``lower``), SAT separation, a lower bound on the distance and per-sample
    conflicts ``(C, V + O, T + 1)``, between-sample conflicts ``(C, V + O, T)`` (None when not checked),
    crashed ``(C, T + 1)``."""

    cav_boxes: np.ndarray
    others: np.ndarray
    sep: np.ndarray
    lower: np.ndarray
    sample_conflict: np.ndarray
    interval_conflict: np.ndarray | None
    crashed: np.ndarray
    settled: np.ndarray | None = None  # (C, V + O) pairs whose sep is an occupancy clearance (bounded model)

    def cav_conflicts(self) -> np.ndarray:
        bad = self.sample_conflict.any(axis=(1, 2)) | self.crashed.any(axis=1)
        if self.interval_conflict is not None:
            bad |= self.interval_conflict.any(axis=(1, 2))
        return bad

    def min_distance(self, c: int) -> float:
        """CAV ``c``'s smallest exact FCL distance [m] to any other box over the horizon."""
        a = np.broadcast_to(self.cav_boxes[c][None], self.others.shape)
        lower = self.lower[c]
        mask = np.isfinite(lower)  # its own row is +inf
        settled = np.inf
        if self.settled is not None and self.settled[c].any():  # the occupancy's clearance, not a box's
            settled = float(self.sep[c][self.settled[c]].min())
            mask &= ~self.settled[c][:, None]
        if not mask.any():
            return settled
        return min(gfcl.min_distance(a[mask], self.others[mask], lower[mask])[0], settled)


@register_shield("fcl")
class FCLShield(SEMShield):
    """The SEM's procedure on FCL oriented boxes (module docstring). Config keys: those of
    :class:`~shieldpis.shields.sem.SEMShield` and ``continuous`` (true: also prove every interval between
    samples clear)."""

    name = "fcl"

    def __init__(self, continuous: bool = True, horizon: int = DEFAULT_HORIZON, safety_distance: float = 0.0,
                 intent_model: str = "repeat", prediction_model: str = "idm-mobil", fallback: str | None = None,
                 alpha=(1.0, 1.0, 0.5), noise_std: float = 0.001, headway_time: float = 1.2, seed: int = 0,
                 frames_per_decision: int = FRAMES_PER_DECISION, dt: float = SIM_DT, hv_acceleration=None,
                 hv_speed=None, hv_lane_changes=None, time_budget_ms=None) -> None:
        if not isinstance(continuous, (bool, np.bool_)):
            raise ValueError(f"continuous: must be true or false, got {continuous!r}")
        super().__init__(horizon, safety_distance, intent_model, prediction_model, fallback, alpha, noise_std,
                         headway_time, seed, frames_per_decision, dt, hv_acceleration=hv_acceleration,
                         hv_speed=hv_speed, hv_lane_changes=hv_lane_changes, time_budget_ms=time_budget_ms)
        self.continuous = bool(continuous)
        self._geometry_ms = 0.0

    # ------------------------------------------------------------------ geometry of roll-outs

    @property
    def threshold(self) -> float:
        """Distance [m] a certified CAV must exceed to every other box: the safety distance plus TOUCH_TOL."""
        return self.safety_distance + TOUCH_TOL

    def check(self, scene: Scene, states: np.ndarray, crashed: np.ndarray) -> list[_Check]:
        """The geometry of roll-outs ``states (E, V, T + 1, 4)``, ``crashed (E, V, T + 1)``, one per roll-out."""
        e, v, t1, _ = states.shape
        cav = scene.cav_indices
        c = len(cav)
        obst = scene.road.obstacle_boxes
        boxes = boxes_from_states(states, scene.length[None, :, None], scene.width[None, :, None])  # (E, V, T+1, 5)
        others = np.concatenate([boxes, np.broadcast_to(obst[None, :, None], (e, len(obst), t1, 5))], axis=1)
        cav_boxes = boxes[:, cav]  # (E, C, T + 1, 5)
        sep, lower = gfcl.distance_bounds(cav_boxes[:, :, None], others[:, None])  # (E, C, V + O, T + 1)
        sep[:, np.arange(c), cav] = np.inf
        lower[:, np.arange(c), cav] = np.inf
        thr = self.threshold
        settled = np.zeros(sep.shape[1:3], dtype=bool)  # (C, V + O) pairs the occupancy settles (bounded)
        if self.hv_bounds is not None:  # against each HV its whole occupancy, every instant of every interval
            hv = scene.hv_indices
            clear = self.occupancy_clearances(scene, states)  # (E, C, V, T + 1)
            sep[:, :, hv] = clear[:, :, hv]
            lower[:, :, hv] = clear[:, :, hv]
            settled[:, hv] = True
        conflict = sep < -TOUCH_TOL  # overlap, by SAT's exact penetration
        conflict[:, settled] = sep[:, settled] <= thr
        # FCL settles the pairs in the band, at samples before the CAV's first certain conflict (overlap or
        # crash): after it the CAV is in conflict whatever the band holds, and the first conflict is known
        known = conflict.any(axis=2) | crashed[:, cav]  # (E, C, T + 1)
        first_known = np.where(known.any(axis=2), known.argmax(axis=2), t1)  # (E, C)
        before = np.arange(t1)[None, None, None, :] <= first_known[:, :, None, None]
        near = np.argwhere((sep >= -TOUCH_TOL) & (sep <= thr) & before & ~settled[None, :, :, None])
        if len(near):
            en, cn, on, kn = near.T
            d = gfcl.distances(cav_boxes[en, cn, kn], others[en, on, kn])
            conflict[en, cn, on, kn] = d <= thr
        intervals = None
        if self.continuous and t1 > 1:
            # intervals that end before each CAV's first conflicting sample (the CAV is in conflict anyway)
            bad = conflict.any(axis=2) | crashed[:, cav]  # (E, C, T + 1)
            first = np.where(bad.any(axis=2), bad.argmax(axis=2), t1)  # (E, C)
            n_o = others.shape[1]
            own = np.zeros((c, n_o), dtype=bool)
            own[np.arange(c), cav] = True
            own |= settled  # the occupancy clearances hold over the intervals already
            pick = (~own)[None, :, :, None] & (np.arange(1, t1)[None, None, None, :] < first[:, :, None, None])
            en, cn, on, kn = np.nonzero(pick)  # (E, C, V + O, T) intervals to check
            intervals = np.zeros((e, c, n_o, t1 - 1), dtype=bool)
            if en.size:
                proved, _ = gfcl.interval_clearance(cav_boxes[en, cn, kn], cav_boxes[en, cn, kn + 1],
                                                    others[en, on, kn], others[en, on, kn + 1], thr)
                intervals[en, cn, on, kn] = ~proved
        return [_Check(cav_boxes[k], others[k], sep[k], lower[k], conflict[k],
                       None if intervals is None else intervals[k], crashed[k][cav],
                       settled if settled.any() else None) for k in range(e)]

    # ------------------------------------------------------------------ hooks of the SEM's procedure

    def _conflicts(self, scene: Scene, states: np.ndarray, crashed: np.ndarray):
        with Timer() as timer:
            checks = self.check(scene, states, crashed)
            out = np.array([ch.cav_conflicts() for ch in checks], dtype=bool).reshape(len(checks), scene.n_cavs)
        self._geometry_ms += timer.ms
        return out, checks

    def _margins(self, scene, c, cands, states, targets, checks) -> np.ndarray:
        """Largest minimum FCL distance over the horizon: CAV ``c``'s clearance in each candidate roll-out."""
        with Timer() as timer:
            out = np.array([ch.min_distance(c) for ch in checks])
        self._geometry_ms += timer.ms
        return out

    # ------------------------------------------------------------------ the result

    def certificates(self, scene: Scene, check: _Check, fallbacks) -> dict[str, Certificate]:
        """Each CAV's certificate from the geometry of the final roll-out (module docstring)."""
        ids = list(scene.ids) + [f"obstacle{k}" for k in range(len(scene.road.obstacle_boxes))]
        out = {}
        for c, cid in enumerate(scene.cav_ids):
            min_margin = check.min_distance(c) - self.safety_distance
            bad_sample = check.sample_conflict[c].any(axis=0) | check.crashed[c]  # (T + 1,)
            bad_interval = (check.interval_conflict[c].any(axis=0) if check.interval_conflict is not None
                            else np.zeros(max(len(bad_sample) - 1, 0), dtype=bool))
            ks = np.flatnonzero(bad_sample)
            ki = np.flatnonzero(bad_interval)
            if ks.size == 0 and ki.size == 0:
                out[cid] = Certificate(True, min_margin, None, fallbacks.get(cid))
                continue
            if ks.size and (ki.size == 0 or ks[0] <= ki[0]):
                k = int(ks[0])
                hits = np.flatnonzero(check.sample_conflict[c][:, k])
                if hits.size:
                    other = ids[int(hits[np.argmin(check.sep[c][hits, k])])]
                    reason = f"box within {self.safety_distance} m of {other} (FCL)"
                else:
                    other = ids[int(np.argmin(check.sep[c][:, k]))]
                    reason = "crashed under the simulator's collision rule"
            else:
                k = int(ki[0])
                other = ids[int(np.flatnonzero(check.interval_conflict[c][:, k])[0])]
                reason = (f"between samples {k} and {k + 1} not proved farther than {self.safety_distance} m "
                          f"from {other}")
            out[cid] = Certificate(False, min_margin, (k, other), fallbacks.get(cid), reason)
        return out

    def correct(self, scene: Scene, actions=None, *, deadline: Deadline | None = None) -> FCLResult:
        self._deadline = Deadline(self.time_budget_ms) if deadline is None else deadline
        self._geometry_ms = 0.0  # time in the geometry (checks, margins, certificates) of this decision
        with Timer() as timer:
            proposed = cav_actions(scene, actions)
            final, states, crashed, targets, fallbacks, order, n_rollouts, check = self._correct(scene, proposed)
            decided = time.perf_counter()
            # (check is None without CAVs: there is nothing to certify)
            lanes = np.empty(crashed.shape, dtype=np.int64)  # highway-env's lane_index: the closest lane
            lanes[:, 0] = scene.lane
            lanes[:, 1:] = scene.road.closest_lane(states[:, 1:, :2], states[:, 1:, 2])
            traj = Trajectories(scene.ids, states, crashed, lanes, targets, self.dt, self.prediction_model)
            with Timer() as cert_timer:
                certs = self.certificates(scene, check, fallbacks)
            self._geometry_ms += cert_timer.ms
            covered = [cid for cid, cert in certs.items() if cert.certified] if self.continuous else []
            extra = {"priority_order": [scene.cav_ids[c] for c in order], "rollouts": n_rollouts,
                     "trace": [t.tolist() for t in getattr(self, "last_trace", [])],
                     "repaired": list(getattr(self, "last_repaired", [])), "kernel": "fcl",
                     "continuous": self.continuous, "continuous_time": self.continuous and len(covered) == len(certs),
                     "continuous_time_certified": covered, "geometry_ms": self._geometry_ms,
                     **bounds_extra(self.hv_bounds)}
            ids = scene.cav_ids
            result = FCLResult(
                shield=self.name, actions={cid: int(a) for cid, a in zip(ids, final)},
                proposed={cid: int(a) for cid, a in zip(ids, proposed)}, trajectories=traj, certificates=certs,
                obstacles=scene.road.obstacle_boxes, prediction_model=self.prediction_model,
                intent_model=self.intent_model, horizon=self.horizon, safety_distance=self.safety_distance,
                timing_ms=0.0, extra=extra)
            self._certificate_s = time.perf_counter() - decided
        return self._timed(result, timer.ms)  # the certificate's own computation included
