"""The minimal-deviation QP shield (``make_shield("qp")``): for every CAV in conflict, the longitudinal
acceleration profile over the horizon closest to the one its proposed action would produce, subject to
gap, speed and acceleration constraints; solved with OSQP, re-verified on the joint roll-out.

The QP of one CAV (all quantities along its own path; N = horizon x frames sample intervals of dt seconds):

    variables     a_0 .. a_{N-1}                                     acceleration per interval [m/s2]
    objective     min 1/2 sum_k (a_k - a_ref,k)^2                    a_ref: the proposed action's profile
    dynamics      v_{k+1} = v_k + a_k dt,  v_0 the CAV's speed        (double integrator along the path)
                  ds_{k+1} = ds_k + (v_k - v_lin,k) dt,  ds_0 = 0    ds: shift along the path from the
                                                                     linearisation trajectory (v_lin, p_lin)
    bounds        A_MIN <= a_k <= A_MAX,  v_lo <= v_k <= v_hi        (k = 1 .. N for v)
    leaders       g_k = lon_ok - ext_ok - ds_k >= HARD_GAP                     no contact (hard)
                  h_k = g_k - d_0 - T_h v_k >= min(0, h_lin,k)                  headway (o moving)
    followers     g_k = -lon_ok - ext_ok + ds_k >= HARD_GAP                    no contact (hard)
                  h_k = g_k - d_0 - T_h v_o,k >= min(0, h_lin,k)                headway
    still leader  h_N = g_N - d_0 - T_s v_N >= min(0, h_lin,N)                  can stop before it

For every other vehicle and every obstacle o, and every sample k = 1 .. N: ``lon_ok`` / ``lat_ok`` is o's
centre relative to the CAV's linearisation position, along / across its heading there; ``ext_ok`` the
sum of the two boxes' half extents along the heading; h_lin the same quantity on the linearisation
trajectory (ds = 0). o constrains sample k when it is in the CAV's corridor there, |lat_ok| < w/2 + (o's
half extent across the heading) + LATERAL_MARGIN; o is a leader when it is ahead (lon > 0) at its first
such sample, else a follower. That covers the leader on the CAV's lane, the leader and follower on the
target lane of a lane change (they enter the corridor as the CAV moves across), and the obstacle at the end
of the merge lane. A follower already in the corridor at sample 0 (the vehicle behind on the CAV's own
lane) is not constrained: it is the one that must brake. No contact is hard. The headway (standstill
distance d_0 plus time headway T_h times speed, to leaders that move at that sample and to followers)
is required in full, or, where the trajectory the QP starts from already lacks it, no less than that
trajectory has: with bounded braking a headway deficit cannot always be closed, and demanding it would turn
scenes that can be made collision-free into infeasible ones. A leader standing still at the last sample
(the merge-lane obstacle, a stopped vehicle) gets the stopping row instead: the CAV must be able to stop
before it with braking |A_MIN|, d_0 + v_N^2 / (2 |A_MIN|) <= g_N, made linear by v^2 <= v_top v on
[0, v_top] (T_s = v_top / (2 |A_MIN|), v_top the top CAV target speed), relaxed in the same way. The
constraints are linear in a, so this is a QP with N variables and 4 N + 1 rows: v (N), a (N), ds (N)
with the tightest leader and follower bound of each sample, ds + T_h v (N), ds_N + T_s v_N (1). Its
matrices depend only on (N, dt, T_h, T_s) and are built once; each call updates q, l and u and warm-starts
OSQP. Infeasible means: no profile within the bounds avoids contact (or keeps the headway rows) under the
linear model.

The priorities (:meth:`SEMShield.priorities`) are drawn once per decision; every stage below orders the CAVs
by them, the SEM fallback included (its generator replays the decision's draw). The procedure, in that
priority order, on the joint roll-out of the current actions and overrides (the CAVs of higher priority with
their decided profiles):

1. a CAV conflict-free on the current joint roll-out (SAT, safety distance, the simulator's crash rule)
   keeps its proposal, untouched;
2. a CAV in conflict gets the QP, linearised about its current trajectory, the others' trajectories being
   the current joint roll-out's (the CAVs decided before it: their exact trajectories under their new
   profiles); a lane change whose QP has no solution is dropped (IDLE) and the QP solved again;
3. the joint roll-out of all actions and profiles is the new current one; the passes repeat while a CAV
   is in conflict (up to ``max_passes``);
4. the certificate is computed on the final joint roll-out (:func:`certify_trajectories`, the exact SAT
   check). When it does not certify every CAV, or OSQP reported anything but ``solved`` for a CAV whose
   action could not be dropped, the result is the SEM's (run on the same scene and proposal) and says so:
   ``extra["fallback"] = "sem"``, ``extra["fallback_reason"]``, and each certificate's ``fallback``
   starts with ``sem``. Infeasibility is reported, never absorbed by a slack variable;
5. before that fallback, the procedure is started from each CAV's other available actions in turn; an outcome
   whose final actions are the proposal's and which certifies every CAV is the result
   (``extra["linearised_on"]``): the QP linearises the others on the current joint roll-out, so a start from
   another action can find a certified profile for the proposed one (this keeps certified corrections fixed
   points of the shield);
6. when the SEM's result leaves a CAV uncertified, each of that CAV's other available actions goes through
   steps 1-4 (the other CAVs at the result's actions); the first whose final roll-out certifies every CAV is
   the result (``extra["fallback"] = "alternative"``, ``extra["alternative"]``): a discrete action the SEM
   rejects under its speed controller can be safe with a profile.

With ``time_budget_ms`` (:class:`~shieldpis.shields.base.Deadline`), each piece of work (a CAV's QP, a start of
step 5 or 6, the SEM's fallback) is begun only when it and a final roll-out fit in what is left of the budget,
as measured on the decision's first joint roll-out. When the procedure has to stop, the answer is the first of:
a certified outcome found so far; the SEM's fallback with the rest of the budget (which brakes the CAVs it has
no time to search for); or, when not even that fits, the proposal on its own joint roll-out, with the
certificates that roll-out has (``fallback``: ``time budget``). The OSQP workspace and the simulator are built
by :meth:`QPShield.prepare` (the wrapper calls it at every reset), so the first decision of an episode does
not pay for them.

**Under the ``bounded`` prediction model** (:mod:`shieldpis.occupancy`) the joint roll-out is the CAVs' alone
(:func:`shieldpis.predict.bounded_rollouts`), and the conflicts and the certificate judge every CAV against each
HV's whole occupancy, every interval between samples included (:meth:`QPShield._conflicts`), as the bounded
SEM does. In the QP each HV is replaced by two stand-ins per sample (:meth:`QPShield._worst_cases`): the rear
end of its occupancy at the lowest speed (a leader's worst case) and the front end at the highest (a
follower's). The SEM fallback is the bounded SEM (``exact`` fallback), so an uncertified CAV is one the
bounded certificate does not cover.

The profile is applied as a continuous acceleration override (``ShieldResult.accelerations``: one value per
sample interval, replacing the CAV's speed controller; steering stays with its lateral controller), which
both envs accept for the next decision step (:mod:`shieldpis.envs.overrides`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from shieldpis._validate import check_override_values
from shieldpis.geometry.sat import TOUCH_TOL
from shieldpis.intent import (
    DEFAULT_HORIZON,
    FRAMES_PER_DECISION,
    SIM_DT,
    action_schedule,
    available_actions,
    rollout_cavs,
)
from shieldpis.models import Simulator, TrafficState
from shieldpis.models.control import IDLE, LANE_LEFT, LANE_RIGHT
from shieldpis.predict import Trajectories, bounded_rollouts, cav_actions, joint_rollout_state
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
from shieldpis.shields.sem import SEMShield, bounds_extra

A_MIN = -9.0  # [m/s2] hardest braking the QP may plan (about 0.9 g)
A_MAX = 6.0  # [m/s2] strongest acceleration the QP may plan (highway-env IDM's ACC_MAX)
STANDSTILL_DISTANCE = 2.0  # [m] d_0, bumper-to-bumper gap kept at standstill
TIME_HEADWAY = 1.0  # [s] T_h
HARD_GAP = 0.5  # [m] bumper gap the plan never goes below (room for the double integrator's model error)
LATERAL_MARGIN = 0.5  # [m] added to the half widths when deciding who is in the CAV's corridor
MOVING_SPEED = 1.0  # [m/s] a leader slower than this gets the stopping row instead of the headway rows
OSQP_SETTINGS = {"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 20000, "polishing": False, "verbose": False}


# ---------------------------------------------------------------------------------------- one CAV's QP


@dataclass(frozen=True)
class QPInstance:
    """One CAV's QP (see the module docstring), in the quantities of its statement.

    ``a_ref (N,)`` [m/s2]: the proposed action's profile; ``v_lin (N + 1,)`` [m/s]: speeds of the
    linearisation trajectory (v_lin,0 = v_0); for samples k = 1 .. N: ``lead_room (N,)`` [m]: upper bound
    of ds_k (+inf: none); ``lead_headway_room (N,)`` [m]: upper bound of ds_k + T_h v_k;
    ``follow_room (N,)`` [m]: lower bound of ds_k (-inf: none); ``stop_room`` [m]: upper bound of
    ds_N + T_s v_N (the terminal stopping row, +inf: none). ``dt`` [s], ``time_headway`` T_h [s],
    ``stop_headway`` T_s [s], acceleration bounds [m/s2] and speed bounds [m/s]."""

    a_ref: np.ndarray
    v_lin: np.ndarray
    lead_room: np.ndarray
    lead_headway_room: np.ndarray
    follow_room: np.ndarray
    stop_room: float
    dt: float
    time_headway: float
    stop_headway: float
    a_bounds: tuple[float, float]
    v_bounds: tuple[float, float]

    @property
    def n(self) -> int:
        return self.a_ref.shape[0]

    @property
    def a_lin(self) -> np.ndarray:
        return np.diff(self.v_lin) / self.dt


def _matrices(n: int, dt: float, time_headway: float, stop_headway: float) -> list[np.ndarray]:
    """The condensed constraint blocks (4 N + 1 rows, N columns): v_k - v_0 (N), a (N), ds_k about a_lin = 0
    (N), ds_k + T_h (v_k - v_0) (N), and ds_N + T_s (v_N - v_0) (1). With a_lin = 0, v_k - v_0 =
    dt sum_{j < k} a_j and ds_k = dt^2 sum_{i < k - 1} (k - 1 - i) a_i."""
    lower = np.tril(np.ones((n, n)))  # row k - 1: sum_{j < k} a_j
    k = np.arange(1, n + 1)[:, None]
    i = np.arange(n)[None, :]
    shift = np.where(i < k - 1, (k - 1 - i) * dt * dt, 0.0)
    return [dt * lower, np.eye(n), shift, shift + time_headway * dt * lower,
            shift[-1:] + stop_headway * dt * lower[-1:]]


class OSQPSolver:
    """OSQP on the condensed QP, set up once per (N, dt, T_h, T_s); each :meth:`solve` updates q, l, u and
    starts from the reference profile (clipped to the bounds), a zero dual and the set-up rho: the answer to
    an instance does not depend on the solves before it (so scenes may be solved in any order)."""

    def __init__(self, n: int, dt: float, time_headway: float, stop_headway: float,
                 settings: dict | None = None) -> None:
        import osqp
        from scipy import sparse

        self.key = (n, float(dt), float(time_headway), float(stop_headway))
        blocks = _matrices(n, dt, time_headway, stop_headway)
        self.shift = blocks[2]
        self.a = np.vstack(blocks)  # (4 N + 1, N), dense for the active-set refinement
        self.zero_row = ~self.a.any(axis=1)  # rows no profile moves (ds_1 = 0): their bounds must contain 0
        a = sparse.csc_matrix(self.a)
        self.prob = osqp.OSQP()
        # setup gets a copy: osqp 1.1.3's update(Ax=) writes into the matrix it was set up with
        self.prob.setup(sparse.triu(sparse.eye(n), format="csc"), np.zeros(n), a.copy(),
                        np.full(4 * n + 1, -np.inf), np.full(4 * n + 1, np.inf), **(settings or OSQP_SETTINGS))
        self.n = n
        self.rho = float(self.prob.settings.rho)
        self.y0 = np.zeros(4 * n + 1)
        self.refined = False  # whether the last solve's answer came from the active-set refinement

    def bounds(self, inst: QPInstance) -> tuple[np.ndarray, np.ndarray]:
        """(l, u) of the 4 N + 1 rows of :func:`_matrices` for ``inst``."""
        n, v0, th, ts = self.n, inst.v_lin[0], inst.time_headway, inst.stop_headway
        shift_lin = self.shift @ inst.a_lin  # the rows' ds is about a = 0, the instance's about a_lin
        lo = np.concatenate([np.full(n, inst.v_bounds[0] - v0), np.full(n, inst.a_bounds[0]),
                             inst.follow_room + shift_lin, np.full(n + 1, -np.inf)])
        hi = np.concatenate([np.full(n, inst.v_bounds[1] - v0), np.full(n, inst.a_bounds[1]),
                             inst.lead_room + shift_lin, inst.lead_headway_room + shift_lin - th * v0,
                             [inst.stop_room + shift_lin[-1] - ts * v0]])
        return lo, hi

    def solve(self, inst: QPInstance) -> tuple[str, np.ndarray | None, int]:
        """(OSQP status, solution or None, iterations).

        Crossing bounds (some l > u), and bounds that exclude 0 on a row that is 0 for every profile (ds_1,
        fixed by v_0), are reported as ``primal infeasible`` without calling OSQP, which refuses the first
        and cannot settle the second when it is off by ~1e-7 m. Where OSQP stops short of its tolerance
        (``maximum iterations reached``, ``solved inaccurate``: it happens on instances that brake at A_MIN
        for most of the horizon), :func:`active_set_refinement` is tried from OSQP's last dual iterate; a
        KKT-verified answer is reported as ``solved`` with ``self.refined`` set, otherwise OSQP's status
        stands."""
        if (inst.n, inst.dt, inst.time_headway, inst.stop_headway) != self.key:
            raise ValueError("instance: its (N, dt, T_h, T_s) differ from the solver's")
        self.refined = False
        lo, hi = self.bounds(inst)
        if np.any(lo > hi) or np.any(self.zero_row & ((lo > 0) | (hi < 0))):
            return "primal infeasible", None, 0  # crossing bounds, or a row that is 0 for every profile (ds_1)
        self.prob.update(q=-inst.a_ref, l=lo, u=hi)
        # every solve from the same point: rho as set up (OSQP adapts it during a solve and keeps it), the
        # primal at the clipped reference, the dual at 0, so that an answer is a function of its instance
        # alone, whatever was solved before
        self.prob.update_settings(rho=self.rho)
        self.prob.warm_start(x=np.clip(inst.a_ref, *inst.a_bounds), y=self.y0)
        res = self.prob.solve(raise_error=False)
        status = res.info.status
        if status not in ("solved", "primal infeasible", "dual infeasible"):  # stopped short: max_iter, inaccurate
            x = active_set_refinement(self.a, lo, hi, inst.a_ref, np.array(res.y))
            if x is not None:
                self.refined = True
                return "solved", x, int(res.info.iter)
        return status, (np.array(res.x) if status == "solved" else None), int(res.info.iter)


def active_set_refinement(a: np.ndarray, lo: np.ndarray, hi: np.ndarray, a_ref: np.ndarray, y: np.ndarray,
                          tol: float = 1e-9, max_steps: int = 50) -> np.ndarray | None:
    """The exact minimiser of 1/2 |x - a_ref|^2 subject to lo <= a x <= hi, found from OSQP's dual iterate
    ``y`` (where OSQP stops short of its tolerance on a badly conditioned instance), or None.

    Primal-dual active-set steps: the rows with y_i > 0 (at hi) and y_i < 0 (at lo) are held as equalities
    and the KKT system x = a_ref - a_act^T y, a_act x = b solved (least squares, for dependent rows); the
    most violated row is added, or the row whose multiplier has the wrong sign dropped, until neither is
    left. The answer is returned only when it satisfies the KKT conditions, which for this strictly convex
    QP make it the optimum: a_act x = b to ``tol``, every row within its bounds to ``tol`` (scaled by the
    bound's size) and every multiplier of the right sign. Anything else (cycling, ``max_steps`` reached,
    an inconsistent system) is None, and the caller keeps OSQP's status."""
    scale = np.max(np.abs(y)) if y.size else 0.0
    side = np.where(y > 1e-6 * max(scale, 1.0), 1, np.where(y < -1e-6 * max(scale, 1.0), -1, 0))
    side[(side == 1) & ~np.isfinite(hi)] = 0
    side[(side == -1) & ~np.isfinite(lo)] = 0
    slack = tol * np.maximum(1.0, np.maximum(np.abs(np.where(np.isfinite(lo), lo, 0.0)),
                                             np.abs(np.where(np.isfinite(hi), hi, 0.0))))
    for _ in range(max_steps):
        act = np.flatnonzero(side)
        x, mult = a_ref.copy(), np.zeros(0)
        if act.size:
            rows, b = a[act], np.where(side[act] == 1, hi[act], lo[act])
            mult = np.linalg.lstsq(rows @ rows.T, rows @ a_ref - b, rcond=None)[0]
            x = a_ref - rows.T @ mult
            if np.any(np.abs(rows @ x - b) > slack[act]):
                return None  # the held rows cannot all be equalities
        ax = a @ x
        over, under = ax - hi - slack, lo - ax - slack
        worst = int(np.argmax(np.maximum(over, under)))
        wrong = np.flatnonzero(side[act] * mult < -tol * max(1.0, np.max(np.abs(mult), initial=0.0)))
        if max(over[worst], under[worst]) > 0:
            if side[worst] != 0:
                return None  # a held row violated on its other side
            side[worst] = 1 if over[worst] > 0 else -1
        elif wrong.size:
            drop = act[wrong[np.argmin(side[act][wrong] * mult[wrong])]]
            side[drop] = 0
        else:
            return x if np.all(np.isfinite(x)) else None
    return None


def solve_cvxpy(inst: QPInstance, solver: str = "CLARABEL") -> tuple[str, np.ndarray | None]:
    """The same QP stated in cvxpy, the state trajectories as variables and the dynamics as equalities
    (the reference the OSQP path is tested against). Returns (cvxpy status, a or None); ``"solver_error"``
    where the solver gives up (CLARABEL does on some instances infeasible by a hair, ~1e-10 m)."""
    import cvxpy as cp

    n, dt, th = inst.n, inst.dt, inst.time_headway
    a = cp.Variable(n)  # [m/s2]
    v = cp.Variable(n + 1)  # [m/s]
    ds = cp.Variable(n + 1)  # [m] shift along the path from the linearisation trajectory
    cons = [v[0] == inst.v_lin[0], ds[0] == 0,
            v[1:] == v[:-1] + dt * a,
            ds[1:] == ds[:-1] + dt * (v[:-1] - inst.v_lin[:-1]),
            a >= inst.a_bounds[0], a <= inst.a_bounds[1],
            v[1:] >= inst.v_bounds[0], v[1:] <= inst.v_bounds[1]]
    for room, expr, upper in ((inst.lead_room, ds[1:], True), (inst.lead_headway_room, ds[1:] + th * v[1:], True),
                              (inst.follow_room, ds[1:], False)):
        finite = np.flatnonzero(np.isfinite(room))
        if finite.size:
            cons.append(expr[finite] <= room[finite] if upper else expr[finite] >= room[finite])
    if np.isfinite(inst.stop_room):
        cons.append(ds[n] + inst.stop_headway * v[n] <= inst.stop_room)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(a - inst.a_ref)), cons)
    options = ({"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9} if solver == "CLARABEL" else {})
    try:
        prob.solve(solver=solver, **options)  # CLARABEL's default 1e-8 gaps leave ~1e-4 m/s2 errors at bounds
    except cp.error.SolverError:
        return "solver_error", None
    return prob.status, (np.array(a.value) if prob.status == cp.OPTIMAL else None)


def build_instance(scene: Scene, i: int, lin_states: np.ndarray, a_ref: np.ndarray, others: np.ndarray,
                   other_size: np.ndarray, dt: float, time_headway: float = TIME_HEADWAY,
                   standstill: float = STANDSTILL_DISTANCE, hard_gap: float = HARD_GAP,
                   lateral_margin: float = LATERAL_MARGIN,
                   a_bounds=(A_MIN, A_MAX)) -> QPInstance:
    """The QP of vehicle ``i`` of ``scene``: ``lin_states (N + 1, 4)`` its linearisation trajectory,
    ``a_ref (N,)`` the proposed profile, ``others (M, N + 1, 4)`` every other vehicle's and obstacle's
    trajectory, ``other_size (M, 2)`` their length and width [m] (or ``(M, N + 1, 2)``: per sample, for the
    bounded model's worst cases, whose extent grows along the horizon)."""
    length, width = float(scene.length[i]), float(scene.width[i])
    psi = lin_states[:, 2]  # (N + 1,)
    t = np.stack([np.cos(psi), np.sin(psi)], -1)  # (N + 1, 2) along the heading
    nrm = np.stack([-np.sin(psi), np.cos(psi)], -1)
    rel = others[:, :, :2] - lin_states[None, :, :2]  # (M, N + 1, 2)
    lon = np.einsum("mkj,kj->mk", rel, t)
    lat = np.einsum("mkj,kj->mk", rel, nrm)
    dpsi = others[:, :, 2] - psi[None]
    c, s = np.abs(np.cos(dpsi)), np.abs(np.sin(dpsi))
    other_size = np.asarray(other_size, dtype=float)
    if other_size.ndim == 2:
        half_l, half_w = other_size[:, 0:1] / 2, other_size[:, 1:2] / 2  # (M, 1)
    else:
        half_l, half_w = other_size[:, :, 0] / 2, other_size[:, :, 1] / 2  # (M, N + 1)
    ext = half_l * c + half_w * s + length / 2  # (M, N + 1) both boxes' half extents along the heading
    corridor = np.abs(lat) < width / 2 + half_l * s + half_w * c + lateral_margin  # (M, N + 1)
    ext = np.broadcast_to(ext, lon.shape)
    in_corridor, corridor0 = corridor[:, 1:], corridor[:, 0]
    lon, ext = lon[:, 1:], ext[:, 1:]  # (M, N) samples 1 .. N
    v_lin = lin_states[:, 3]
    v_other = others[:, 1:, 3]  # (M, N)
    first = np.argmax(in_corridor, axis=1)  # (M,) first constrained sample (index 0 is sample 1)
    present = in_corridor.any(axis=1)
    leader = present & (lon[np.arange(others.shape[0]), first] > 0)
    follower = present & ~leader & ~corridor0  # behind on the CAV's own lane at sample 0: not constrained
    gap_ahead = lon - ext  # (M, N) bumper gap to o ahead along the linearisation trajectory
    gap_behind = -lon - ext
    lead_rows = in_corridor & leader[:, None]
    moving = v_other >= MOVING_SPEED
    # highway-env flags contact one frame ahead (boxes swept by the relative displacement): the hard gap
    # grows by the closing speed times dt, taken on the linearisation trajectory
    closing = np.maximum(v_lin[None, 1:] - v_other, 0.0) * dt  # (M, N) leaders
    opening = np.maximum(v_other - v_lin[None, 1:], 0.0) * dt  # followers
    lead_room = np.where(lead_rows, gap_ahead - hard_gap - closing, np.inf).min(axis=0, initial=np.inf)
    # headway h = g - d_0 - T_h v >= min(0, h_lin): full headway, or no less than the linearisation's
    lead_deficit = np.maximum(standstill + time_headway * v_lin[None, 1:] - gap_ahead, 0.0)
    lead_headway_room = np.where(lead_rows & moving, gap_ahead - standstill + lead_deficit,
                                 np.inf).min(axis=0, initial=np.inf)
    need = np.maximum(hard_gap + opening - gap_behind,
                      np.minimum(standstill + time_headway * v_other - gap_behind, 0.0))
    follow_room = np.where(in_corridor & follower[:, None], need, -np.inf).max(axis=0, initial=-np.inf)
    # a leader standing still at the end of the horizon (an obstacle, a stopped vehicle): the CAV should be
    # able to stop before it, d_0 + v_N^2 / (2 b) <= g_N, with v^2 <= v_top v on [0, v_top]: the row
    # ds_N + T_s v_N <= g_lin,N - d_0 (T_s = v_top / 2b), relaxed like the headway to the linearisation's
    still = lead_rows[:, -1] & ~moving[:, -1]
    v_top = float(np.max(scene.cav_target_speeds))
    t_s = stop_headway(v_top, a_bounds[0])
    stop_deficit = np.maximum(standstill + t_s * v_lin[-1] - gap_ahead[:, -1], 0.0)
    stop_room = float(np.min((gap_ahead[:, -1] - standstill + stop_deficit)[still], initial=np.inf))
    v0 = float(v_lin[0])
    v_hi = max(v_top, v0)
    v_lo = min(0.0, v0)
    return QPInstance(np.asarray(a_ref, dtype=float), v_lin.astype(float), lead_room, lead_headway_room,
                      follow_room, stop_room, float(dt), float(time_headway), t_s,
                      (float(a_bounds[0]), float(a_bounds[1])), (v_lo, v_hi))


def stop_headway(v_top: float, a_min: float) -> float:
    """T_s = v_top / (2 |a_min|) [s]: with v <= v_top, v^2 / (2 |a_min|) <= T_s v (the stopping distance)."""
    return float(v_top) / (2.0 * abs(float(a_min)))


# ------------------------------------------------------------------------------------------- the shield


@register_shield("qp")
class QPShield:
    """The minimal-deviation QP shield; see the module docstring. Config keys:

    ``horizon`` (decisions, 8), ``safety_distance`` (m, 0), ``intent_model`` ("repeat" | "once"),
    ``prediction_model`` ("idm-mobil": the profile is checked on the joint roll-out; "bounded", with
    ``hv_acceleration``, ``hv_speed`` and ``hv_lane_changes``: against every HV's occupancy, the gap rows
    against its worst cases, :meth:`_worst_cases`, and the fallback the bounded SEM's), ``time_headway``
    (s, 1.0), ``standstill_distance`` (m, 2.0), ``hard_gap`` (m, 0.5), ``a_min`` / ``a_max`` (m/s2, -9 / 6),
    ``max_passes`` (2), ``seed`` (0, the priority noise and the SEM fallback's), the timing
    ``frames_per_decision`` (3) and ``dt`` (1/15 s), which :class:`~shieldpis.wrappers.ShieldWrapper` sets
    from the env, and ``time_budget_ms`` (None: none; see the module docstring)."""

    name = "qp"

    def __init__(self, horizon: int = DEFAULT_HORIZON, safety_distance: float = 0.0, intent_model: str = "repeat",
                 prediction_model: str = "idm-mobil", time_headway: float = TIME_HEADWAY,
                 standstill_distance: float = STANDSTILL_DISTANCE, hard_gap: float = HARD_GAP,
                 a_min: float = A_MIN, a_max: float = A_MAX, max_passes: int = 2, seed: int = 0,
                 frames_per_decision: int = FRAMES_PER_DECISION, dt: float = SIM_DT,
                 time_budget_ms: float | None = None, hv_acceleration=None, hv_speed=None,
                 hv_lane_changes=None) -> None:
        check_common_config(horizon, safety_distance, intent_model, prediction_model)
        self.time_budget_ms = check_time_budget(time_budget_ms)
        self._deadline, self._unit = Deadline(None), 0.0  # the current decision's budget; [s] one joint roll-out
        if prediction_model not in ("idm-mobil", "bounded"):
            raise ValueError("prediction_model: the qp shield checks its profiles on the joint roll-out "
                             f"('idm-mobil') or against the HVs' occupancy ('bounded'), got {prediction_model!r}")
        for key, value, lo, hi in (("time_headway", time_headway, 0.0, 10.0),
                                   ("standstill_distance", standstill_distance, 0.0, 50.0),
                                   ("hard_gap", hard_gap, 0.0, 50.0), ("a_min", a_min, -50.0, 0.0),
                                   ("a_max", a_max, 0.0, 50.0)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    np.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"{key}: must be a number in [{lo}, {hi}], got {value!r}")
        if a_min >= a_max:
            raise ValueError(f"a_min: must be below a_max, got {a_min!r} >= {a_max!r}")
        if isinstance(max_passes, bool) or not isinstance(max_passes, (int, np.integer)) or not 1 <= max_passes <= 10:
            raise ValueError(f"max_passes: must be an integer in 1-10, got {max_passes!r}")
        # timing and seed checks are the SEM's (it is built with the same values)
        self._sem = SEMShield(horizon, safety_distance, intent_model, prediction_model, seed=seed,
                              frames_per_decision=frames_per_decision, dt=dt, hv_acceleration=hv_acceleration,
                              hv_speed=hv_speed, hv_lane_changes=hv_lane_changes)
        self._worst_cache = None  # (scene, n, dt, bounds, worst cases) of the last decision (bounded)
        self.horizon, self.safety_distance = int(horizon), float(safety_distance)
        self.intent_model, self.prediction_model = intent_model, prediction_model
        self.time_headway, self.standstill_distance, self.hard_gap = (float(time_headway),
                                                                      float(standstill_distance), float(hard_gap))
        self.a_bounds = (float(a_min), float(a_max))
        self.max_passes, self.seed = int(max_passes), int(seed)
        self._frames, self._dt = int(frames_per_decision), float(dt)
        self._solver: OSQPSolver | None = None
        self._simulator: Simulator | None = None
        self._scene_cache = None  # (scene, its TrafficState, {(CAV, action): its own states}) of the last scene

    @property
    def hv_bounds(self):
        """The bounded model's :class:`~shieldpis.occupancy.HVBounds` (None under ``idm-mobil``), shared with
        the SEM fallback: the occupancy is computed once per decision for both."""
        return self._sem.hv_bounds

    @hv_bounds.setter
    def hv_bounds(self, value) -> None:
        self._sem.hv_bounds = value
        self._sem._occupancy_cache = None
        self._worst_cache = None

    # the wrapper sets the timing; the SEM fallback must predict with the same
    @property
    def frames_per_decision(self) -> int:
        return self._frames

    @frames_per_decision.setter
    def frames_per_decision(self, value: int) -> None:
        self._frames = self._sem.frames_per_decision = int(value)

    @property
    def dt(self) -> float:
        return self._dt

    @dt.setter
    def dt(self, value: float) -> None:
        self._dt = self._sem.dt = float(value)

    # ------------------------------------------------------------------ pieces

    def prepare(self, scene: Scene) -> None:
        """Build what decisions on ``scene``'s road and timing use (the OSQP workspace with its factorisation,
        the simulator, the SEM fallback's simulator), so that no decision pays for it. Nothing is solved: the
        workspace is the one the first decision would have built, so decisions are the same with or without
        it."""
        self._solver_for(self.horizon * self.frames_per_decision, scene)
        self._sim(scene)
        self._sem.prepare(scene)

    def _solver_for(self, n: int, scene: Scene) -> OSQPSolver:
        key = (n, self.dt, self.time_headway, stop_headway(max(scene.cav_target_speeds), self.a_bounds[0]))
        if self._solver is None or self._solver.key != key:
            self._solver = OSQPSolver(*key)
        return self._solver

    def _sim(self, scene: Scene) -> Simulator:
        sim = self._simulator
        if sim is None or sim.dt != self.dt or tuple(sim.grid) != scene.cav_target_speeds or not (
                sim.road is scene.road or sim.road == scene.road):
            sim = self._simulator = Simulator(scene.road, scene.cav_target_speeds, self.dt)
        return sim

    def _joint(self, scene: Scene, actions: np.ndarray, acc: np.ndarray):
        """Joint roll-out of CAV ``actions (C,)`` with overrides ``acc (N, V)`` (NaN: none)."""
        v = scene.n_vehicles
        schedule = np.full((1, self.horizon, v), -1, dtype=np.int64)
        schedule[0][:, scene.cav_indices] = action_schedule(actions, self.horizon, self.intent_model).T
        override = acc[None] if np.isfinite(acc).any() else None
        if self.hv_bounds is not None:  # the CAVs among themselves and the obstacles, the HVs' nominal member
            states, crashed, lanes, targets = bounded_rollouts(scene, schedule, self.frames_per_decision, self.dt,
                                                               self._sim(scene), override)
        else:
            states, crashed, lanes, targets, _ = joint_rollout_state(self._sim(scene), self._state_of(scene),
                                                                     schedule, self.frames_per_decision, override)
        return Trajectories(scene.ids, states[0], crashed[0], lanes[0], targets[0], self.dt, self.prediction_model)

    def _state_of(self, scene: Scene) -> TrafficState:
        """``TrafficState.from_scene(scene)``, built once per scene (a decision rolls the scene out many times)."""
        hit = self._scene_cache
        if hit is None or hit[0] is not scene:
            hit = self._scene_cache = (scene, TrafficState.from_scene(scene), {})
        return hit[1]

    def _cav_states(self, scene: Scene, i: int, action: int, acc: np.ndarray | None) -> np.ndarray:
        """Exact states ``(N + 1, 4)`` of CAV ``i`` under ``action`` and optional overrides (a CAV reacts to
        nobody; collisions aside, this is its trajectory in any joint roll-out). Without overrides, computed
        once per scene, CAV, action and timing (the passes and the fallbacks' starts ask again; a copy is
        returned)."""
        if acc is None:
            self._state_of(scene)
            memo = self._scene_cache[2]
            key = (i, int(action), self.dt, self.frames_per_decision, self.horizon, self.intent_model)
            if key not in memo:
                memo[key] = self._cav_states_of(scene, i, action, None)
            return memo[key].copy()
        return self._cav_states_of(scene, i, action, acc)

    def _cav_states_of(self, scene: Scene, i: int, action: int, acc: np.ndarray | None) -> np.ndarray:
        idx = np.array([i])
        states, _, _ = rollout_cavs(
            scene.road, scene.x[idx], scene.y[idx], scene.heading[idx], scene.speed[idx], scene.length[idx],
            scene.target_lane[idx], scene.target_speed[idx], scene.crashed[idx],
            np.asarray(scene.cav_target_speeds), action_schedule(np.array([action]), self.horizon, self.intent_model),
            self.frames_per_decision, self.dt, None if acc is None else acc[None],
            impact_x=scene.impact_x[idx], impact_y=scene.impact_y[idx])
        return states[0]

    def _worst_cases(self, scene: Scene, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The bounded model's stand-ins for the HVs in the QP's gap rows: states ``(2 H, N + 1, 4)`` and
        sizes ``(2 H, N + 1, 2)``, computed once per decision. For each HV, at every sample k, the rear one
        sits where the slowest member of its occupancy can be (the rear end of the occupancy over the intervals
        around k, at s_0 + S_lo(t_k-1), at the lowest speed l(t_k)): the leader row a CAV behind must respect;
        the front one where the fastest can be (s_0 + S_hi(t_k+1), at u(t_k)): the follower row of a CAV
        ahead. Both are boxes of length 2 R + v_top dt (the footprint, and the CAV's own motion over a frame,
        which the certificate's interval bound adds) across the lateral hull grown by R, along the HV's lane
        (its own extension past the lane's end); an HV outside the lane model stands still with its reach box.
        The QP only plans with them: the certificate is the occupancy's (:meth:`_conflicts`)."""
        hit = self._worst_cache
        bounds = self.hv_bounds
        if hit is not None and hit[0] is scene and hit[1] == n and hit[2] == self.dt and hit[3] is bounds:
            return hit[4]
        from shieldpis.occupancy import envelopes

        env = envelopes(scene, bounds, n + 1, self.dt)
        road = scene.road
        h = len(env.hv)
        k = np.arange(n + 1)
        rear_s = env.s0[:, None] + env.s_lo[:, np.maximum(k - 1, 0)]  # (H, N + 1)
        front_s = env.s0[:, None] + env.s_hi[:, np.minimum(k + 1, n)]
        rc = ((env.ra + env.rb) / 2)[:, None]
        lanes = env.lane[:, None]
        states = np.empty((2 * h, n + 1, 4))
        sizes = np.empty((2 * h, n + 1, 2))
        v_top = float(np.max(scene.cav_target_speeds))
        for rows, s_at, speed in ((slice(0, h), rear_s, env.v_low), (slice(h, 2 * h), front_s, env.v_high)):
            pos = road.position(lanes, s_at, rc)
            states[rows, :, 0], states[rows, :, 1] = pos[..., 0], pos[..., 1]
            states[rows, :, 2] = road.heading_at(lanes, s_at)
            states[rows, :, 3] = speed
            sizes[rows, :, 0] = (2 * env.grow + v_top * self.dt)[:, None]
            sizes[rows, :, 1] = (env.rb - env.ra + 2 * env.grow)[:, None]
        astray = np.flatnonzero(~env.lane_model)
        if astray.size:  # the reach box around where it is, growing with the horizon
            i = env.hv[astray]
            side = 2 * np.concatenate([env.reach_half_side()[astray, :1], env.reach_half_side()[astray]], axis=1)
            for rows in (astray, astray + h):
                states[rows, :, 0], states[rows, :, 1] = scene.x[i][:, None], scene.y[i][:, None]
                states[rows, :, 2], states[rows, :, 3] = 0.0, 0.0
                sizes[rows, :, 0] = sizes[rows, :, 1] = side + v_top * self.dt
        self._worst_cache = (scene, n, self.dt, bounds, (states, sizes))
        return states, sizes

    def _conflicts(self, scene: Scene, traj: Trajectories):
        """Per CAV: not certified on ``traj`` (the expression of :func:`certify_trajectories`); and the
        separations the certificate is computed from: under ``bounded``, against each HV the lower bound on
        the distance to its whole occupancy over every interval (:func:`shieldpis.occupancy.clearances`),
        not to the one member ``traj`` reports."""
        sep = pairwise_separation(scene, traj)
        if self.hv_bounds is not None:
            hv = scene.hv_indices
            sep[0][:, hv] = self._sem.occupancy_clearances(scene, traj.states[None])[0][:, hv]
        bad = (sep[0] - self.safety_distance <= TOUCH_TOL).any(axis=(1, 2)) | traj.crashed[scene.cav_indices].any(1)
        return bad, sep

    # ------------------------------------------------------------------ correction

    def correct(self, scene: Scene, actions=None, accelerations=None) -> ShieldResult:
        """Correct the proposed ``actions``; ``accelerations`` (optional, ``{cav id: N values}`` [m/s2], one
        per sample interval, as in :attr:`ShieldResult.accelerations`) are proposed profiles that replace
        those CAVs' speed controllers. A proposal whose joint roll-out is conflict-free, profiles included,
        is returned as it is; so a certified result, proposed again with its accelerations, is a fixed point."""
        self._deadline = deadline = Deadline(self.time_budget_ms)
        with Timer() as timer:
            proposed = cav_actions(scene, actions)
            acc0 = self._proposed_profiles(scene, accelerations)
            self._unit = 0.0
            drawn = self._sem.rng.bit_generator.state  # the generator before the decision's one draw
            order = list(np.argsort(-self._sem.priorities(scene), kind="stable")) if scene.n_cavs else []
            outcome = self._correct(scene, proposed, acc0, order)
            result = self._result(scene, proposed, outcome, acc0)
            if result is None:
                result = self._keeping(scene, proposed, acc0, order)
            if result is None:
                if deadline.allows(3 * self._unit):
                    fallback = self._fallback(scene, proposed, acc0, outcome, drawn)
                    result = self._improve(scene, proposed, acc0, fallback, order)
                else:
                    result = self._out_of_time(scene, proposed, acc0, outcome)
        extra = {**result.extra, **deadline.report(timer.ms)}
        return replace(result, timing_ms=timer.ms, acceleration_bounds=self.a_bounds, extra=extra)

    def _out_of_time(self, scene: Scene, proposed: np.ndarray, acc0: np.ndarray, outcome: dict) -> ShieldResult:
        """No time left for the SEM's fallback: the proposal (with its proposed profiles) on its own joint
        roll-out, which the first step of :meth:`_correct` computed, with the certificates it has."""
        first = outcome["first"]
        fallbacks = {cid: "time budget" for cid, bad in zip(scene.cav_ids, first["conflict"]) if bad}
        extra = {**outcome["extra"], "fallback": "time budget", "fallback_reason": outcome["fallback_reason"]}
        return base_result(self.name, scene, proposed, proposed, first["traj"], self.safety_distance,
                           self.intent_model, self.prediction_model, self.horizon, 0.0, fallbacks,
                           accelerations=_profiles(scene, acc0) or None, extra=extra, separation=first["separation"],
                           proposed_accelerations=_profiles(scene, acc0) or None)

    def _proposed_profiles(self, scene: Scene, accelerations) -> np.ndarray:
        """The proposed profiles as overrides ``(N, V)`` (NaN: none); ValueError naming the field.

        A profile is refused, not clipped, unless it is N finite numbers within the shield's declared
        ``a_min`` .. ``a_max`` (the error names the element, ``accelerations.cav0[3]``): the certificate is
        about the motion the profile gives, and a profile outside the limits is not one this shield plans
        or vouches for (clipping it would certify a proposal nobody made)."""
        n = self.horizon * self.frames_per_decision
        acc = np.full((n, scene.n_vehicles), np.nan)
        if accelerations is None:
            return acc
        if not isinstance(accelerations, Mapping):
            raise ValueError("accelerations: must be a mapping of CAV id -> one acceleration [m/s2] per sample "
                             f"interval, got {type(accelerations).__name__}")
        ids = scene.cav_ids
        for cid, values in accelerations.items():
            if cid not in ids:
                raise ValueError(f"accelerations.{cid}: no CAV has this id")
            acc[:, scene.cav_indices[ids.index(cid)]] = self._check_profile(values, n, f"accelerations.{cid}")
        return acc

    def _check_profile(self, values, n: int, where: str) -> np.ndarray:
        if isinstance(values, (str, bytes, Mapping)) or not hasattr(values, "__len__"):
            raise ValueError(f"{where}: must be a list of {n} finite numbers [m/s2], one per sample interval, "
                             f"got {type(values).__name__}")
        if len(values) != n:
            raise ValueError(f"{where}: must be {n} finite numbers [m/s2], one per sample interval, got {len(values)}")
        lo, hi = self.a_bounds
        for k, a in enumerate(values):
            if isinstance(a, (bool, np.bool_)) or not isinstance(a, (int, float, np.integer, np.floating)):
                raise ValueError(f"{where}[{k}]: must be a number [m/s2], got {type(a).__name__}")
            try:
                x = float(a)
            except OverflowError:  # an integer beyond float range
                x = float("inf")
            if not np.isfinite(x):
                shown = "an integer beyond float range" if isinstance(a, (int, np.integer)) else repr(x)
                raise ValueError(f"{where}[{k}]: must be a finite number [m/s2], got {shown}")
            if not lo <= x <= hi:
                raise ValueError(f"{where}[{k}]: {x!r} m/s2 is outside the shield's limits a_min = {lo:g} .. "
                                 f"a_max = {hi:g} m/s2")
        return check_override_values(values, n, where)

    def _keeping(self, scene: Scene, proposed: np.ndarray, acc0: np.ndarray, order) -> ShieldResult | None:
        """When the proposal's own QP fails: a certified outcome that keeps every proposed action, found by
        starting the procedure from one CAV's other available action (its QP then linearised on that
        action's joint roll-out, the others reacting to it; a dropped lane change, say, ends at the proposed
        IDLE with a profile the proposal's own roll-out did not lead to). ``extra["linearised_on"]`` names
        the start. This is what keeps a certified correction of such a scene a fixed point of the shield.

        Only the starts whose outcome can keep every proposed action are run: ``_correct`` changes an action
        only by dropping a lane change to IDLE, so the start must be a lane change of a CAV that proposed
        IDLE (any other start ends at an action that is not the proposal's, and would be discarded)."""
        def keeps(c: int, a: int) -> bool:
            return proposed[c] == IDLE and a in (LANE_LEFT, LANE_RIGHT)

        for cid, a, outcome in self._single_changes(scene, proposed, acc0, order, range(scene.n_cavs), keeps):
            if not np.array_equal(outcome["actions"], proposed):
                continue
            found = self._result(scene, proposed, outcome, acc0)
            if found is not None:
                return replace(found, extra={**found.extra, "linearised_on": {cid: ACTIONS[a]}})
        return None

    def _single_changes(self, scene: Scene, base: np.ndarray, acc0: np.ndarray, order, cavs, wanted=None):
        """``(cav id, action, outcome of _correct)`` for each other available action of each CAV in ``cavs``
        (indices, in order; with ``wanted(c, a)``, only those it accepts), the other CAVs at ``base`` with their
        profiles in ``acc0`` (the changed CAV without one); lazily, so a caller that stops early pays no more."""
        mask = available_actions(scene)
        for c in cavs:
            for a in np.flatnonzero(mask[c]):
                if a != base[c] and (wanted is None or wanted(c, int(a))):
                    if not self._deadline.allows(4 * self._unit):  # a start and the fallback after it
                        return
                    start, start_acc = base.copy(), acc0.copy()
                    start[c] = a
                    start_acc[:, scene.cav_indices[c]] = np.nan
                    yield scene.cav_ids[c], int(a), self._correct(scene, start, start_acc, order)

    def _result(self, scene: Scene, proposed: np.ndarray, outcome: dict, acc0: np.ndarray) -> ShieldResult | None:
        """The certified result of a QP outcome; None (and the reason in the outcome) when it has none."""
        if outcome["fallback_reason"] is not None:
            return None
        result = base_result(self.name, scene, proposed, outcome["actions"], outcome["traj"], self.safety_distance,
                             self.intent_model, self.prediction_model, self.horizon, 0.0,
                             accelerations=outcome["accelerations"] or None, extra=outcome["extra"],
                             separation=outcome["separation"],
                             proposed_accelerations=_profiles(scene, acc0) or None)
        if not result.certified:
            bad = [cid for cid, c in result.certificates.items() if not c.certified]
            outcome["fallback_reason"] = f"the final joint roll-out does not certify {', '.join(bad)}"
            return None
        return result

    def _improve(self, scene: Scene, proposed: np.ndarray, acc0: np.ndarray, result: ShieldResult,
                 order) -> ShieldResult:
        """After the SEM fallback, a CAV it left uncertified tries each of its other available actions (the
        other CAVs at the result's actions) through the QP path; the first that certifies every CAV is taken
        (``extra["fallback"] = "alternative"``). The SEM judges discrete actions under their own speed
        controllers; with a profile, an action it rejected (a lane change away from the merge-lane end that
        needs braking, say) can be safe. So an uncertified CAV of a QP result has no single action the QP
        path certifies, which is what ``proofs_tests/test_proofs.py`` (fallback honesty) checks."""
        certs = [result.certificates[cid] for cid in scene.cav_ids]
        stuck = [c for c, cert in enumerate(certs)  # uncertified, and not by a conflict no action removes
                 if not cert.certified and not (cert.first_conflict is not None and cert.first_conflict[0] == 0)]
        none = np.full_like(acc0, np.nan)  # the SEM's actions, without profiles
        base = cav_actions(scene, result.actions)
        for cid, a, outcome in self._single_changes(scene, base, none, order, stuck):
            found = self._result(scene, proposed, outcome, acc0)
            if found is not None:
                extra = {**found.extra, "fallback": "alternative", "alternative": {cid: ACTIONS[a]},
                         "fallback_reason": result.extra.get("fallback_reason")}
                return replace(found, extra=extra)
        return result

    def _fallback(self, scene: Scene, proposed: np.ndarray, acc0: np.ndarray, outcome: dict, drawn) -> ShieldResult:
        """The SEM's result on the same scene and proposal, its priorities the decision's own: its generator
        replays the decision's draw (``drawn``: the state before it), the shield's generator left after it."""
        main = self._sem.rng
        replay = np.random.Generator(type(main.bit_generator)())
        replay.bit_generator.state = drawn
        self._sem.rng = replay
        try:
            sem = self._sem.correct(scene, proposed, deadline=self._deadline)
        finally:
            self._sem.rng = main
        certs = {cid: replace(c, fallback="sem" if c.fallback is None else f"sem, {c.fallback}")
                 for cid, c in sem.certificates.items()}
        extra = dict(outcome["extra"])
        extra.update({"fallback": "sem", "fallback_reason": outcome["fallback_reason"], **bounds_extra(self.hv_bounds),
                      "sem": {"priority_order": sem.extra.get("priority_order"),
                              "rollouts": sem.extra.get("rollouts")}})
        return replace(sem, shield=self.name, certificates=certs, extra=extra,
                       proposed_accelerations=_profiles(scene, acc0) or None)

    def _correct(self, scene: Scene, proposed: np.ndarray, acc0: np.ndarray, order) -> dict:
        """The QP procedure (module docstring, steps 1-3) from the actions ``proposed`` and profiles ``acc0``,
        the CAVs in priority ``order`` (the decision's)."""
        n = self.horizon * self.frames_per_decision
        cav = scene.cav_indices
        current = proposed.copy()
        acc = acc0.copy()  # overrides per sample interval and vehicle (NaN: none), from the proposed profiles
        start = time.perf_counter()
        traj = self._joint(scene, current, acc)
        rollouts = 1
        conflict, separation = self._conflicts(scene, traj)
        self._unit = max(self._unit, time.perf_counter() - start)  # [s] one joint roll-out: the budget's unit
        reports: dict[str, dict] = {}
        out = {"actions": current, "traj": traj, "accelerations": _profiles(scene, acc), "separation": separation,
               "fallback_reason": None, "extra": {},
               "first": {"traj": traj, "conflict": conflict, "separation": separation}}
        out["extra"] = {"priority_order": [scene.cav_ids[c] for c in order], "qp": reports,
                        **bounds_extra(self.hv_bounds)}
        if not conflict.any():
            out["extra"].update(rollouts=rollouts, passes=0)
            return out
        obst = scene.road.obstacle_boxes  # (O, 5)
        obst_states = np.zeros((len(obst), n + 1, 4))
        obst_states[..., :3] = obst[:, None, :3]
        sizes = np.concatenate([np.stack([scene.length, scene.width], -1), obst[:, 3:5]], axis=0)  # (V + O, 2)
        solver = self._solver_for(n, scene)
        passes = 0
        decided: set[int] = set()  # CAVs with a profile from an earlier pass: linearised on their joint states
        while conflict.any() and passes < self.max_passes:
            passes += 1
            states = np.concatenate([_uncrashed(traj, scene.crashed), obst_states], axis=0)  # (V + O, N + 1, 4)
            row_sizes = sizes
            if self.hv_bounds is not None:  # each HV's nominal row out, its occupancy's worst cases in
                worst_states, worst_sizes = self._worst_cases(scene, n)
                states = np.concatenate([states, worst_states], axis=0)
                row_sizes = np.concatenate([np.broadcast_to(sizes[:, None], (len(sizes), n + 1, 2)), worst_sizes])
            for c in order:
                if not conflict[c] or scene.crashed[cav[c]]:
                    continue  # a crashed CAV brakes with a = -v whatever it is told
                i, cid = int(cav[c]), scene.cav_ids[c]
                if not self._deadline.allows(4 * self._unit):  # its QP, the joint roll-out, the fallback
                    out["fallback_reason"] = f"{cid}: the time budget ran out before its QP"
                    out["extra"].update(rollouts=rollouts, passes=passes)
                    return out
                report = reports.setdefault(cid, {})
                report.setdefault("solves", [])
                tried = [int(current[c])]
                if current[c] in (LANE_LEFT, LANE_RIGHT):
                    tried.append(IDLE)
                a_star = None
                profile = None if np.isnan(acc0[:, i]).all() else acc0[:, i]  # the proposed one, if any
                for action in tried:
                    ref_states = self._cav_states(scene, i, action, profile)
                    a_ref = np.diff(ref_states[:, 3]) / self.dt if profile is None else profile
                    lin = states[i] if i in decided and action == current[c] else ref_states
                    drop = np.r_[i, scene.hv_indices] if self.hv_bounds is not None else i
                    others = np.delete(states, drop, axis=0)
                    inst = build_instance(scene, i, lin, a_ref, others, np.delete(row_sizes, drop, axis=0), self.dt,
                                          self.time_headway, self.standstill_distance, self.hard_gap,
                                          a_bounds=self.a_bounds)
                    with Timer() as qp_timer:
                        status, a_sol, iters = solver.solve(inst)
                    report["solves"].append({"action": ACTIONS[action], "status": status, "iterations": iters,
                                             "refined": solver.refined, "solve_ms": qp_timer.ms, "pass": passes})
                    if a_sol is not None:
                        a_star = a_sol
                        current[c] = action
                        break
                report["dropped_lane_change"] = report.get("dropped_lane_change", False) or (
                    a_star is not None and len(tried) > 1 and current[c] == IDLE)
                if a_star is None:
                    out["fallback_reason"] = (f"{cid}: OSQP reports {status!r} for "
                                              f"{' and '.join(ACTIONS[a] for a in tried)}")
                    out["extra"].update(rollouts=rollouts, passes=passes)
                    return out
                a_star = np.clip(a_star, *self.a_bounds)  # OSQP keeps its bounds to ~1e-8 only: exactly within
                acc[:, i] = a_star
                decided.add(i)
                report["max_deviation"] = float(np.max(np.abs(a_star - a_ref)))
                states[i] = self._cav_states(scene, i, int(current[c]), a_star)  # exact, for the CAVs after it
            traj = self._joint(scene, current, acc)
            rollouts += 1
            conflict, separation = self._conflicts(scene, traj)
        out.update(actions=current, traj=traj, separation=separation, accelerations=_profiles(scene, acc))
        out["extra"].update(rollouts=rollouts, passes=passes)
        return out


def _profiles(scene: Scene, acc: np.ndarray) -> dict[str, list[float]]:
    """``{cav id: profile}`` of the CAVs with overrides in ``acc (N, V)`` (NaN: none)."""
    return {scene.ids[i]: acc[:, i].tolist() for i in scene.cav_indices if not np.isnan(acc[:, i]).all()}


def _uncrashed(traj: Trajectories, crashed0: np.ndarray) -> np.ndarray:
    """The others' states for a QP ``(V, N + 1, 4)``: a vehicle that becomes crashed during the roll-out
    (typically hit by the CAV in conflict, whose profile is about to change) continues at constant velocity
    from its last sample before the crash, instead of braking to a stop or being displaced by the impact."""
    states = traj.states.copy()
    became = traj.crashed & ~crashed0[:, None]  # (V, N + 1)
    for j in np.flatnonzero(became.any(axis=1)):
        k = max(int(np.argmax(became[j])) - 1, 0)
        x, y, psi, v = states[j, k]
        steps = np.arange(1, states.shape[1] - k) * traj.dt
        states[j, k + 1:, 0] = x + v * np.cos(psi) * steps
        states[j, k + 1:, 1] = y + v * np.sin(psi) * steps
        states[j, k + 1:, 2], states[j, k + 1:, 3] = psi, v
    return states


__all__ = ["OSQPSolver", "QPInstance", "QPShield", "build_instance", "solve_cvxpy"]
