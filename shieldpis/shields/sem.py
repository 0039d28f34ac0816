"""The paper's Safety Enhanced Module (SEM), done as the paper describes it, with certificates.

For every decision:

1. **Priority** (paper eq. 2-5): p_i = a_1 p_m + a_2 p_e + a_3 p_h + sigma_i with (a_1, a_2, a_3) = (1, 1, 0.5);
   p_m = 0.5 on a merge lane, p_e = x'/L there (x' the distance travelled along the merge lane, L its length),
   p_h = -ln(d / (t_h v)) (d the reward's headway distance, t_h = 1.2 s; 0 when v <= 0); sigma_i ~ N(0, s)
   with s = 0.001 from the shield's own seeded generator. A merge lane is a lane whose end carries one of
   the road's obstacles (the paper road's ``("b","c",1)``; merge-v0's ``("b","c",2)``).
2. **Checking, in descending priority.** Everything is checked on the joint prediction: CAVs follow their
   intents (the IGM; the decided action for CAVs before, the proposal for CAVs after), HVs move by the
   declared prediction model (``idm-mobil``: IDM/MOBIL re-evaluated at every sample, reacting to the CAVs'
   intents; exactly the simulator). A CAV is in conflict when, at any sample of the horizon, its box comes
   within the safety distance of another vehicle's box or an obstacle (SAT), or it crashes under the
   simulator's own collision rule.
3. **Correction** (paper eq. 6-7): a CAV in conflict takes, among its available actions whose prediction
   leaves it conflict-free and keeps every higher-priority CAV that was conflict-free so, the one of largest
   safety margin min_k d_sm,k: for a lane change the smallest |longitudinal gap| to the leaders and followers
   on the current and target lanes, otherwise the gap to the leader (both along the CAV's current lane; 100 m
   when there is no such vehicle). Ties go to the first action in [IDLE, LEFT, RIGHT, FASTER, SLOWER] order.
   When no available action is conflict-free, the fallback applies: ``brake`` (default; the available
   action that brakes hardest, i.e. gives the lowest speed set-point: SLOWER unless at the lowest target
   speed) or ``max-margin`` (the paper's argmax
   over all available actions); the CAV is then uncertified and says which fallback was applied.
4. **Repair**: a CAV still in conflict after the pass (it was judged against lower-priority proposals that
   were corrected after it) tries its other available actions once more, in priority order, on the joint
   prediction of the final actions; it takes the one of largest margin that leaves it conflict-free and
   keeps every conflict-free CAV so (``extra["repaired"]`` lists them). Such passes repeat until one repairs
   nobody (a repair can free a CAV earlier in the order; each repair adds a conflict-free CAV, so there are
   at most as many repairing passes as CAVs). So an uncertified CAV had no available
   action that would certify it with the other CAVs' final actions fixed, without costing another CAV its
   certificate.
5. **Certificate**: computed on the joint prediction of the final actions, which is the roll-out the last
   correction was chosen on, so a replacement is always verified.

Differences from the paper and from its released code are listed in docs/divergences.md.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from shieldpis.geometry.near import NearSeparation, near_certificates, near_separation, worth_it
from shieldpis.geometry.sat import TOUCH_TOL
from shieldpis.intent import DEFAULT_HORIZON, FRAMES_PER_DECISION, SIM_DT, available_actions
from shieldpis.models import Simulator
from shieldpis.models.control import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER
from shieldpis.models.neighbours import NONE, Objects, neighbours_of
from shieldpis.models.state import TrafficState, obstacle_lanes
from shieldpis.predict import Trajectories, cav_actions, rollout_action_sets
from shieldpis.scene import ACTIONS, Scene
from shieldpis.shields.base import (
    Deadline,
    ShieldResult,
    Timer,
    base_result,
    check_common_config,
    check_time_budget,
    pairwise_separation,
    register_shield,
)

FALLBACKS = ("brake", "max-margin", "exact")
CANDIDATE_ORDER = (IDLE, LANE_LEFT, LANE_RIGHT, FASTER, SLOWER)  # the released code's available-action order
MARGIN_CAP = 100.0  # [m] safety margin when no neighbour bounds it (the released code's initial "room")
HEADWAY_DEFAULT = 60.0  # [m] headway distance with no vehicle ahead (the reward's)
MERGE_END_TOLERANCE = 1.0  # [m] an obstacle this close to a lane's end makes it a merge lane


@register_shield("sem")
class SEMShield:
    """The paper's SEM with a certificate; see the module docstring. Config keys:

    ``horizon`` (decisions, 8), ``safety_distance`` (m, 0), ``intent_model`` ("repeat" | "once"),
    ``prediction_model`` ("idm-mobil" | "constant-velocity" | "bounded", with ``hv_acceleration`` (a_min, a_max),
    ``hv_speed`` (v_min, v_max) and ``hv_lane_changes``: :mod:`shieldpis.occupancy`), ``fallback`` ("brake" |
    "max-margin" | "exact": under ``bounded``, and its default, the action the exact ``idm-mobil`` model
    certifies, else ``brake``),
    ``alpha`` (1, 1, 0.5), ``noise_std`` (0.001), ``headway_time`` (1.2 s), ``seed`` (0), the timing
    ``frames_per_decision`` (3) and ``dt`` (1/15 s), which :class:`~shieldpis.wrappers.ShieldWrapper` sets
    from the env's simulation and policy frequencies, and ``time_budget_ms`` (None: none), the wall-clock
    time a decision may take (:class:`~shieldpis.shields.base.Deadline`: when the next CAV's candidates do
    not fit, it and every CAV after it in priority order that is in conflict brake, ``fallbacks`` says
    ``time budget: brake: ...``, and the certificate is the final roll-out's, as always)."""

    name = "sem"
    # conflicts and certificates from the box pairs that can come within the safety distance
    # (shieldpis.geometry.near: the same results, bit for bit, as every CAV against every box)
    near_geometry = True

    def __init__(self, horizon: int = DEFAULT_HORIZON, safety_distance: float = 0.0, intent_model: str = "repeat",
                 prediction_model: str = "idm-mobil", fallback: str | None = None, alpha=(1.0, 1.0, 0.5),
                 noise_std: float = 0.001, headway_time: float = 1.2, seed: int = 0,
                 frames_per_decision: int = FRAMES_PER_DECISION, dt: float = SIM_DT, hv_acceleration=None,
                 hv_speed=None, hv_lane_changes=None, time_budget_ms=None) -> None:
        check_common_config(horizon, safety_distance, intent_model, prediction_model)
        self.time_budget_ms = check_time_budget(time_budget_ms)
        self._deadline = Deadline(None)  # the current decision's
        self._undecided: list[str] = []  # CAVs the current decision's budget left without a search
        self._certificate_s = 0.0  # [s] the last decision's certificate (what the budget keeps for it)
        self.hv_bounds = hv_bounds(prediction_model, hv_acceleration, hv_speed, hv_lane_changes)
        self._occupancy_cache = None  # (scene, n_samples, dt, Occupancy) of the last decision
        if isinstance(frames_per_decision, bool) or not isinstance(frames_per_decision, (int, np.integer)) or not (
                1 <= frames_per_decision <= 100):
            raise ValueError(f"frames_per_decision: must be an integer in 1-100, got {frames_per_decision!r}")
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not (np.isfinite(dt) and 0 < dt <= 1):
            raise ValueError(f"dt: must be a simulation step in (0, 1] s, got {dt!r}")
        self.frames_per_decision, self.dt = int(frames_per_decision), float(dt)
        if fallback is None:  # the bounded model falls back on the exact one first
            fallback = "exact" if prediction_model == "bounded" else "brake"
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback: must be one of {list(FALLBACKS)}, got {fallback!r}")
        if fallback == "exact" and prediction_model != "bounded":
            raise ValueError(f"fallback: 'exact' is the bounded model's (the exact model is idm-mobil), got "
                             f"prediction_model {prediction_model!r}")
        alpha = tuple(alpha) if isinstance(alpha, (list, tuple)) else alpha
        if not isinstance(alpha, tuple) or len(alpha) != 3 or not all(
                isinstance(a, (int, float)) and not isinstance(a, bool) and np.isfinite(a) and a >= 0 for a in alpha):
            raise ValueError(f"alpha: must be three non-negative weights, got {alpha!r}")
        for key, value in (("noise_std", noise_std), ("headway_time", headway_time)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
                raise ValueError(f"{key}: must be a non-negative number, got {value!r}")
        if headway_time == 0:
            raise ValueError("headway_time: must be positive")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed: must be an integer, got {seed!r}")
        self.horizon, self.safety_distance = int(horizon), float(safety_distance)
        self.intent_model, self.prediction_model, self.fallback = intent_model, prediction_model, fallback
        self.alpha, self.noise_std, self.headway_time = tuple(float(a) for a in alpha), float(noise_std), float(
            headway_time)
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self._simulator: Simulator | None = None  # kept while scenes come on the same road

    # ------------------------------------------------------------------ priority

    def priorities(self, scene: Scene) -> np.ndarray:
        """p_i of every CAV ``(C,)`` (draws the tie noise from the shield's generator)."""
        idx = scene.cav_indices
        road = scene.road
        lane = scene.lane[idx]
        merge = merge_lanes(road)[lane]
        s, _ = road.lane_coordinates(lane, scene.x[idx], scene.y[idx])
        p_m = np.where(merge, 0.5, 0.0)
        p_e = np.where(merge, s / road.length[lane], 0.0)
        d = headway_distances(scene)
        v = scene.speed[idx]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            p_h = np.where(v > 0, -np.log(d / (self.headway_time * np.where(v > 0, v, 1.0))), 0.0)
        a1, a2, a3 = self.alpha
        return a1 * p_m + a2 * p_e + a3 * p_h + self.rng.normal(0.0, self.noise_std, size=len(idx))

    # ------------------------------------------------------------------ correction

    def correct(self, scene: Scene, actions=None, *, deadline: Deadline | None = None) -> ShieldResult:
        """The paper's procedure on ``scene`` for the proposed ``actions`` (``deadline``: a budget already
        running, e.g. the rest of the qp shield's; default: ``time_budget_ms`` from now)."""
        self._deadline = Deadline(self.time_budget_ms) if deadline is None else deadline
        with Timer() as timer:
            proposed = cav_actions(scene, actions)
            final, states, crashed, targets, fallbacks, order, n_rollouts, separation = self._correct(scene, proposed)
            decided = time.perf_counter()
            lanes = np.empty(crashed.shape, dtype=np.int64)  # highway-env's lane_index: the closest lane
            lanes[:, 0] = scene.lane
            lanes[:, 1:] = scene.road.closest_lane(states[:, 1:, :2], states[:, 1:, 2])
            traj = Trajectories(scene.ids, states, crashed, lanes, targets, self.dt, self.prediction_model)
            result = base_result(self.name, scene, proposed, final, traj, self.safety_distance, self.intent_model,
                                 self.prediction_model, self.horizon, 0.0, fallbacks,
                                 extra={"priority_order": [scene.cav_ids[c] for c in order], "rollouts": n_rollouts,
                                        "trace": [t.tolist() for t in getattr(self, "last_trace", [])],
                                        "repaired": list(getattr(self, "last_repaired", [])),
                                        **bounds_extra(self.hv_bounds)},
                                 separation=separation if not isinstance(separation, NearSeparation) else (
                                     np.full((scene.n_cavs, 1, states.shape[1]), np.inf), np.array([""])))
            if isinstance(separation, NearSeparation):  # the same certificates from the pairs that can matter
                result = replace(result, certificates=near_certificates(scene, crashed, self.safety_distance,
                                                                        separation, fallbacks))
            self._certificate_s = time.perf_counter() - decided
        return self._timed(result, timer.ms)

    def _timed(self, result: ShieldResult, ms: float) -> ShieldResult:
        """``result`` with its time (the certificate's own computation included) and the budget's report."""
        extra = {**result.extra, **self._deadline.report(ms, self._undecided)}
        return replace(result, timing_ms=ms, extra=extra)

    def prepare(self, scene: Scene) -> None:
        """Build the simulator that decisions on ``scene``'s road and timing use, so that no decision pays for
        it (:class:`~shieldpis.wrappers.ShieldWrapper` calls it at every reset); decisions are the same with or
        without it."""
        self._sim_for(scene)

    def _sim_for(self, scene: Scene) -> Simulator | None:
        if self.prediction_model not in ("idm-mobil", "bounded"):
            return None
        sim = self._simulator
        if sim is None or sim.dt != self.dt or tuple(sim.grid) != scene.cav_target_speeds or not (
                sim.road is scene.road or sim.road == scene.road):
            sim = self._simulator = Simulator(scene.road, scene.cav_target_speeds, self.dt)
        return sim

    def _rollouts(self, scene: Scene, sets: np.ndarray):
        sim = self._sim_for(scene)
        return rollout_action_sets(scene, sets, self.prediction_model, self.horizon, self.intent_model,
                                   self.frames_per_decision, self.dt, sim)

    def _conflicts(self, scene: Scene, states: np.ndarray, crashed: np.ndarray):
        """Per roll-out and CAV ``(E, C)``: in conflict anywhere over the horizon; and each roll-out's
        separations (kept for the certificate of the one that becomes final): a
        :class:`~shieldpis.geometry.near.NearSeparation` of the box pairs that can come within the safety
        distance, which gives the same conflicts and certificates, bit for bit, as :func:`pairwise_separation`
        of every CAV against every box at a cost linear in the traffic (``near_geometry = False``: the full
        array)."""
        out = np.empty((states.shape[0], scene.n_cavs), dtype=bool)
        seps = []
        if self.near_geometry and worth_it(scene) and getattr(self, "hv_bounds", None) is None:
            # only the pairs that can conflict (the same results; the full array on small scenes)
            threshold = self.safety_distance + TOUCH_TOL
            for e in range(states.shape[0]):
                near = near_separation(scene, states[e], threshold)
                seps.append(near)
                out[e] = near.conflicts(threshold) | crashed[e][scene.cav_indices].any(axis=1)
            return out, seps
        if self.hv_bounds is not None:  # against each HV: its whole occupancy, not the one member reported
            sep_all, ids = bounded_separation(scene, states, self.occupancy_clearances(scene, states))
            seps = [(sep_all[e], ids) for e in range(states.shape[0])]
            out[:] = ((sep_all <= self.safety_distance + TOUCH_TOL).any(axis=(2, 3))
                      | crashed[:, scene.cav_indices].any(axis=2))
            return out, seps
        for e in range(states.shape[0]):
            traj = Trajectories(scene.ids, states[e], crashed[e], crashed[e], crashed[e], self.dt, "")
            sep = pairwise_separation(scene, traj)
            seps.append(sep)
            out[e] = ((sep[0] <= self.safety_distance + TOUCH_TOL).any(axis=(1, 2))
                      | crashed[e][scene.cav_indices].any(axis=1))
        return out, seps

    def _exact_pick(self, scene: Scene, current: np.ndarray, c: int, cands: np.ndarray, keep: list) -> int | None:
        """The ``exact`` fallback of the bounded model: among ``cands`` (none certified under the bounded
        model), the index of the one of largest margin that the exact model (``idm-mobil``: the HVs' own
        IDM / MOBIL) finds conflict-free for CAV ``c`` and the CAVs ``keep``; None when there is none. The CAV
        stays uncertified: its certificate is the bounded model's."""
        sets = np.repeat(current[None], len(cands), axis=0)
        sets[:, c] = cands
        states, crashed, targets = rollout_action_sets(scene, sets, "idm-mobil", self.horizon, self.intent_model,
                                                       self.frames_per_decision, self.dt, self._simulator)
        sep = _all_pairs_separation(scene, states)  # (K, C, V + O, T + 1): pairwise_separation per roll-out
        bad = (sep <= self.safety_distance + TOUCH_TOL).any(axis=(2, 3)) | crashed[:, scene.cav_indices].any(axis=2)
        ok = ~bad[:, c] & ~bad[:, keep].any(axis=1)
        if not ok.any():
            return None
        margins = safety_margins(scene, c, cands, states, targets)
        return int(np.flatnonzero(ok)[np.argmax(margins[ok])])

    def occupancy(self, scene: Scene, n_samples: int):
        """The HVs' occupancy under ``hv_bounds`` (:mod:`shieldpis.occupancy`), computed once per decision."""
        from shieldpis.occupancy import occupancy

        hit = self._occupancy_cache
        if hit is not None and hit[0] is scene and hit[1] == n_samples and hit[2] == self.dt:
            return hit[3]
        occ = occupancy(scene, self.hv_bounds, n_samples, self.dt)
        self._occupancy_cache = (scene, n_samples, self.dt, occ)
        return occ

    def occupancy_clearances(self, scene: Scene, states: np.ndarray) -> np.ndarray:
        """Lower bounds on each CAV's distance to each vehicle's occupancy ``(E, C, V, T + 1)`` for roll-outs
        ``states (E, V, T + 1, 4)`` (+inf for the CAVs' own columns: they are judged on their intents)."""
        from shieldpis.occupancy import clearances

        cav = scene.cav_indices
        occ = self.occupancy(scene, states.shape[2])
        return clearances(occ, states[:, cav], scene.length[cav], scene.width[cav], scene.n_vehicles)

    def _margins(self, scene: Scene, c: int, cands: np.ndarray, states: np.ndarray, targets: np.ndarray,
                 checks: list) -> np.ndarray:
        """The replacement criterion of CAV ``c`` for each candidate roll-out ``(K,)`` (larger is better):
        the paper's margin, :func:`safety_margins`. ``checks``: what :meth:`_conflicts` returned for these
        roll-outs. A hook for shields built on the SEM's procedure."""
        return safety_margins(scene, c, cands, states, targets)

    def _candidates(self, scene: Scene, current: np.ndarray, c: int, cands: np.ndarray, now=None):
        """The joint roll-outs of ``current`` with CAV ``c`` taking each of ``cands``, and their conflicts:
        states, crashed, target lanes, conflict ``(K, C)`` and separations, one per candidate. ``now``: the
        current roll-out's (states, crashed, target lanes, conflict, separation), which a candidate that is
        CAV ``c``'s current action takes instead of being simulated again (the simulator is deterministic)."""
        same = np.flatnonzero(cands == current[c]) if now is not None else np.zeros(0, dtype=np.int64)
        run = np.setdiff1d(np.arange(len(cands)), same)
        sets = np.repeat(current[None], len(run), axis=0)
        sets[:, c] = cands[run]
        r_states, r_crashed, r_targets = self._rollouts(scene, sets)
        r_conflict, r_seps = self._conflicts(scene, r_states, r_crashed)
        if not len(same):
            return r_states, r_crashed, r_targets, r_conflict, r_seps
        out = []
        for ran, mine in zip((r_states, r_crashed, r_targets, r_conflict), now[:4]):
            field = np.empty((len(cands),) + ran.shape[1:], dtype=ran.dtype)
            field[run], field[same] = ran, mine
            out.append(field)
        seps = [None] * len(cands)
        for k, sep in zip(run, r_seps):
            seps[k] = sep
        for k in same:
            seps[k] = now[4]
        return (*out, seps)

    def _correct(self, scene: Scene, proposed: np.ndarray):
        c_count = scene.n_cavs
        current = proposed.copy()
        deadline, self._undecided = self._deadline, []
        start = time.perf_counter()
        states, crashed, targets = self._rollouts(scene, current[None])
        state, crash, target = states[0], crashed[0], targets[0]
        n_rollouts = 1
        fallbacks: dict[str, str] = {}
        self.last_repaired = []
        if c_count == 0:
            self.last_trace = []
            return current, state, crash, target, fallbacks, [], n_rollouts, None
        order = list(np.argsort(-self.priorities(scene), kind="stable"))
        conflicts, seps = self._conflicts(scene, states, crashed)
        conflict, separation = conflicts[0], seps[0]
        # [s] one joint roll-out with its conflicts, as this decision measures it: the unit of the budget's
        # estimates (a batch of K candidates: K units); the final certificate: what the last one took, at least
        # a unit
        unit = time.perf_counter() - start
        available = None
        decided: list[int] = []
        self.last_trace = []  # the actions after each CAV was decided, in priority order
        for pos, c in enumerate(order):
            if conflict[c]:
                available = available_actions(scene) if available is None else available
                cands = np.array([a for a in CANDIDATE_ORDER if available[c, a]], dtype=np.int64)
                if not deadline.allows(len(cands) * unit + max(unit, self._certificate_s)):  # brake and stop
                    out = self._out_of_time(scene, current, order[pos:], conflict, available, fallbacks, unit)
                    if out is not None:
                        n_rollouts += 1
                        state, crash, target, conflict, separation = out
                    self.last_trace.append(current.copy())
                    return current, state, crash, target, fallbacks, order, n_rollouts, separation
                t0 = time.perf_counter()
                b_states, b_crashed, b_targets, b_conflict, b_seps = self._candidates(
                    scene, current, c, cands, (state, crash, target, conflict, separation))
                simulated = max(int(np.count_nonzero(cands != current[c])), 1)  # the current one is read, not run
                unit = max(unit, (time.perf_counter() - t0) / simulated)
                n_rollouts += len(cands)
                keep = [h for h in decided if not conflict[h]]
                acceptable = ~b_conflict[:, c] & ~b_conflict[:, keep].any(axis=1)
                margins = self._margins(scene, c, cands, b_states, b_targets, b_seps)
                if acceptable.any():
                    pick = int(np.flatnonzero(acceptable)[np.argmax(margins[acceptable])])
                else:
                    exact = None
                    if self.fallback == "exact" and deadline.allows(len(cands) * unit + max(unit, self._certificate_s)):
                        exact = self._exact_pick(scene, current, c, cands, keep)
                    if exact is not None:
                        pick = exact
                        label = "exact (certified under idm-mobil only)"
                    elif self.fallback == "max-margin":
                        pick, label = int(np.argmax(margins)), "max-margin"
                    else:
                        pick, label = int(np.argmin(set_points(scene, c, cands))), "brake"
                    fallbacks[scene.cav_ids[c]] = f"{label}: {ACTIONS[cands[pick]]}"
                current[c] = cands[pick]
                state, crash, target = b_states[pick], b_crashed[pick], b_targets[pick]
                conflict, separation = b_conflict[pick], b_seps[pick]
            decided.append(c)
            self.last_trace.append(current.copy())
        self.last_repaired = []
        # repair passes on the final joint roll-out, in priority order, until one repairs nobody: a repair
        # makes its CAV conflict-free and keeps every conflict-free CAV so, so there are at most C of them,
        # and after the last pass every CAV still in conflict has tried each other action on the final actions
        repairing = conflict.any()
        while repairing:
            available = available_actions(scene) if available is None else available
            repairing = False
            for c in order:
                if not conflict[c]:
                    continue
                cands = np.array([a for a in CANDIDATE_ORDER if available[c, a] and a != current[c]], dtype=np.int64)
                if not len(cands):
                    continue
                if not deadline.allows(len(cands) * unit + max(unit, self._certificate_s)):
                    # (the roll-out in hand is the current actions': it is the answer)
                    return current, state, crash, target, fallbacks, order, n_rollouts, separation
                t0 = time.perf_counter()
                b_states, b_crashed, b_targets, b_conflict, b_seps = self._candidates(scene, current, c, cands)
                unit = max(unit, (time.perf_counter() - t0) / len(cands))
                n_rollouts += len(cands)
                acceptable = ~b_conflict[:, c] & ~b_conflict[:, ~conflict].any(axis=1)
                if acceptable.any():
                    margins = self._margins(scene, c, cands, b_states, b_targets, b_seps)
                    pick = int(np.flatnonzero(acceptable)[np.argmax(margins[acceptable])])
                    current[c] = cands[pick]
                    state, crash, target = b_states[pick], b_crashed[pick], b_targets[pick]
                    conflict, separation = b_conflict[pick], b_seps[pick]
                    fallbacks.pop(scene.cav_ids[c], None)
                    self.last_repaired.append(scene.cav_ids[c])
                    repairing = bool(conflict.any())
        return current, state, crash, target, fallbacks, order, n_rollouts, separation

    def _out_of_time(self, scene: Scene, current: np.ndarray, rest: list[int], conflict: np.ndarray,
                     available: np.ndarray, fallbacks: dict, unit: float):
        """The budget's fallback for the CAVs ``rest`` (the undecided ones, in priority order): each in conflict
        takes its braking action (the lowest set-point it has), and one joint roll-out gives the state, the
        conflicts and the certificate of the result; when even that roll-out does not fit, or nobody's action
        changes, the actions stay as they are (the roll-out in hand is theirs) and None is returned. Changes
        ``current`` and ``fallbacks`` in place."""
        braking = {}
        for c in (c for c in rest if conflict[c]):
            cands = np.array([a for a in CANDIDATE_ORDER if available[c, a]], dtype=np.int64)
            braking[c] = int(cands[int(np.argmin(set_points(scene, c, cands)))])
        self._undecided = [scene.cav_ids[c] for c in braking]
        if not any(current[c] != a for c, a in braking.items()) or not self._deadline.allows(
                unit + max(unit, self._certificate_s)):
            for c in braking:
                fallbacks[scene.cav_ids[c]] = f"time budget: kept: {ACTIONS[current[c]]}"
            return None
        for c, a in braking.items():
            current[c] = a
            fallbacks[scene.cav_ids[c]] = f"time budget: brake: {ACTIONS[a]}"
        states, crashed, targets = self._rollouts(scene, current[None])
        conflicts, seps = self._conflicts(scene, states, crashed)
        return states[0], crashed[0], targets[0], conflicts[0], seps[0]


# ---------------------------------------------------------------------------------- helpers


def hv_bounds(prediction_model: str, hv_acceleration=None, hv_speed=None, hv_lane_changes=None):
    """The :class:`~shieldpis.occupancy.HVBounds` of a shield's config (None unless ``bounded``); the bound keys
    are refused by name under another prediction model."""
    from shieldpis.occupancy import HVBounds

    given = {k: v for k, v in (("hv_acceleration", hv_acceleration), ("hv_speed", hv_speed),
                               ("hv_lane_changes", hv_lane_changes)) if v is not None}
    if prediction_model != "bounded":
        if given:
            key = next(iter(given))
            raise ValueError(f"{key}: only with prediction_model='bounded' (got {prediction_model!r})")
        return None
    default = HVBounds()
    return HVBounds(given.get("hv_acceleration", default.acceleration), given.get("hv_speed", default.speed),
                    given.get("hv_lane_changes", default.lane_changes))


def _all_pairs_separation(scene: Scene, states: np.ndarray) -> np.ndarray:
    """:func:`~shieldpis.shields.base.pairwise_separation` of every roll-out ``states (K, V, T + 1, 4)`` in one
    call: ``(K, C, V + O, T + 1)`` (the same values)."""
    from shieldpis.geometry.sat import boxes_from_states, separation

    k, _, t1, _ = states.shape
    cav = scene.cav_indices
    obst = scene.road.obstacle_boxes
    boxes = boxes_from_states(states, scene.length[:, None], scene.width[:, None])  # (K, V, T + 1, 5)
    others = np.concatenate([boxes, np.broadcast_to(obst[None, :, None, :], (k, len(obst), t1, 5))], axis=1)
    sep = separation(boxes[:, cav][:, :, None], others[:, None])
    sep[:, np.arange(len(cav)), cav] = np.inf
    return sep


def bounded_separation(scene: Scene, states: np.ndarray, clear: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~shieldpis.shields.base.pairwise_separation` of roll-outs ``states (E, V, T + 1, 4)`` under the
    bounded model: ``(E, C, V + O, T + 1)``, against the CAVs and obstacles their boxes' SAT separation, against
    each HV ``clear (E, C, V, T + 1)``, the lower bound on the distance to its occupancy (the HVs' nominal
    boxes are not looked at); and the ids of the V + O others."""
    from shieldpis.geometry.sat import boxes_from_states, separation

    e, v, t1, _ = states.shape
    cav = scene.cav_indices
    obst = scene.road.obstacle_boxes
    boxes = boxes_from_states(states, scene.length[:, None], scene.width[:, None])  # (E, V, T + 1, 5)
    others = np.concatenate([boxes[:, cav], np.broadcast_to(obst[None, :, None, :], (e, len(obst), t1, 5))],
                            axis=1)  # (E, C + O, T + 1, 5)
    sep = np.empty((e, len(cav), v + len(obst), t1))
    cols = np.concatenate([cav, v + np.arange(len(obst))])
    sep[:, :, cols] = separation(boxes[:, cav][:, :, None], others[:, None])
    sep[:, np.arange(len(cav)), cav] = np.inf
    hv = scene.hv_indices
    sep[:, :, hv] = clear[:, :, hv]
    ids = list(scene.ids) + [f"obstacle{k}" for k in range(len(obst))]
    return sep, np.array(ids, dtype=object)


def bounds_extra(bounds) -> dict:
    """What a result records of the bounded model (``extra["hv_bounds"]``), nothing under the others."""
    return {} if bounds is None else {"hv_bounds": bounds.to_dict()}


def set_points(scene: Scene, c: int, cands: np.ndarray) -> np.ndarray:
    """The speed set-point each candidate gives CAV ``c`` (MDPVehicle: FASTER / SLOWER step the index of the
    current speed, the others keep the set-point): the ``brake`` fallback takes the lowest (first on ties)."""
    from shieldpis.models.control import speed_to_index

    i = scene.cav_indices[c]
    grid = np.asarray(scene.cav_target_speeds)
    index = int(speed_to_index(np.array(scene.speed[i]), grid))
    up, down = grid[min(index + 1, grid.size - 1)], grid[max(index - 1, 0)]
    return np.array([up if a == FASTER else down if a == SLOWER else scene.target_speed[i] for a in cands])


_MERGE_LANES: dict = {}  # id(road) -> (road, its merge lanes): computed once per road object


def merge_lanes(road) -> np.ndarray:
    """``(L,)`` True for lanes whose end carries an obstacle (the end of a merge lane); read-only, computed once
    per road object (the priorities ask for it at every step)."""
    hit = _MERGE_LANES.get(id(road))
    if hit is not None and hit[0] is road:
        return hit[1]
    boxes = road.obstacle_boxes
    if len(boxes) == 0:
        merge = np.zeros(road.n_lanes, dtype=bool)
    else:
        ends = road.position(np.arange(road.n_lanes), road.length, 0.0)  # (L, 2)
        d = np.linalg.norm(ends[:, None, :] - boxes[None, :, :2], axis=-1)
        merge = (d <= MERGE_END_TOLERANCE).any(axis=1)
    merge.setflags(write=False)
    if len(_MERGE_LANES) > 64:
        _MERGE_LANES.clear()
    _MERGE_LANES[id(road)] = (road, merge)
    return merge


def headway_distances(scene: Scene) -> np.ndarray:
    """The reward's headway distance of every CAV ``(C,)``: the x gap to the nearest vehicle ahead on its
    lane or on the lane after it, at most 60 m."""
    idx = scene.cav_indices
    road = scene.road
    nxt = road.next_lane_many(scene.lane[idx], np.stack([scene.x[idx], scene.y[idx]], -1))
    ahead = scene.x[None, :] > scene.x[idx, None]
    same = (scene.lane[None, :] == scene.lane[idx, None]) | (scene.lane[None, :] == nxt[:, None])
    gap = np.where(ahead & same, scene.x[None, :] - scene.x[idx, None], np.inf)
    return np.minimum(gap.min(axis=1, initial=np.inf), HEADWAY_DEFAULT)


def safety_margins(scene: Scene, c: int, cands: np.ndarray, states: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """The paper's margin min_k d_sm,k (eq. 7) of CAV ``c`` for each candidate roll-out ``(K,)``.

    Longitudinal coordinates are along the CAV's current lane; neighbours (leader / follower on the current
    lane and, for a lane change, on the target lane) are taken at sample 0, the road's obstacles included."""
    road = scene.road
    i = scene.cav_indices[c]
    lane0 = scene.lane[i]
    k = len(cands)
    target_lane = targets[:, i, -1]  # where each candidate's intent ends up heading
    lanes = np.stack([np.full(k, lane0), target_lane], axis=-1)  # (K, 2)
    st = TrafficState.from_scene(scene)
    objects = Objects.gather(road, st, obstacle_lanes(road))
    front, rear = neighbours_of(objects, np.zeros(k, dtype=np.int64), np.full(k, i), lanes)
    obst = road.obstacle_boxes
    # longitudinal coordinate along lane0 of every object at every sample: (K, V + O, T + 1)
    t = states.shape[2]
    xs = np.concatenate([states[..., 0], np.broadcast_to(obst[None, :, None, 0], (k, len(obst), t))], axis=1)
    ys = np.concatenate([states[..., 1], np.broadcast_to(obst[None, :, None, 1], (k, len(obst), t))], axis=1)
    s, _ = road.lane_coordinates(lane0, xs, ys)
    s_ego = s[:, i]  # (K, T + 1)
    rows = np.arange(k)

    def gap(idx, signed):
        present = idx != NONE
        g = s[rows, np.where(present, idx, 0)] - s_ego  # (K, T + 1)
        g = g if signed else np.abs(g)
        return np.where(present[:, None], g, np.inf)

    change = np.isin(cands, (LANE_LEFT, LANE_RIGHT)) & (target_lane != lane0)
    lane_change = np.minimum.reduce([gap(front[:, 0], False), gap(rear[:, 0], False),
                                     gap(front[:, 1], False), gap(rear[:, 1], False)])
    keep = gap(front[:, 0], True)
    d = np.where(change[:, None], lane_change, keep)
    return np.minimum(d, MARGIN_CAP).min(axis=1)
