"""The ``qp`` shield over a batch of states: what :meth:`QPShield.correct` decides for each scene, for E scenes
at once (the fast env's path, :func:`shieldpis.shields.batch.correct_state`).

1. **The proposals.** Every scene's proposal is rolled out in one batched simulation and tested with the
   batched SEM's lean geometry (the certificate's rule: some SAT margin within ``TOUCH_TOL`` of the safety
   distance, or a crash under the simulator's rule; the same roll-outs and test as the per-scene shield). A
   conflict-free scene is returned by ``correct`` as it is (the proposed actions, every CAV certified, no
   override); its only other effect is its draw of priority noise.
2. **The QP procedure, all conflicting scenes in lockstep** (``QPShield._correct``): the priorities of every
   scene in one array (the noise drawn in scene order), then pass by pass and rank by rank, the CAVs of that
   rank that are in conflict: their reference and final own roll-outs in one batched call each, one
   :func:`~shieldpis.shields.qp.build_instance` and one OSQP solve per CAV from one loop (a dropped lane change
   solved again), and at the end of the pass the joint roll-outs of every scene with its profiles in one
   batched simulation, tested as in 1. A scene whose outcome is certified (no solve failed, no conflict left)
   is decided: its actions and profiles are ``correct``'s.
3. **The others** (a solve failed, or a conflict is left: ``correct`` then searches other starts, falls back on
   the SEM and tries alternatives) are asked of ``correct``, the generator set to its state at that scene (a
   decision draws its priorities once, one value per CAV, so the state at scene k is the one after the draws
   of the scenes before it).

Each OSQP solve is a function of its instance alone (:meth:`~shieldpis.shields.qp.OSQPSolver.solve` starts
every solve from the same point), so the order of the solves does not matter; the generator's draws are the
per-scene sequence and it ends where the per-scene decisions leave it; every answer (actions, certificates,
acceleration profiles) is the per-scene one.
"""

from __future__ import annotations

import numpy as np

from shieldpis.geometry.sat import TOUCH_TOL
from shieldpis.models.state import TrafficState


def batchable(shield) -> bool:
    """Whether the batched QP path applies: the QP shield itself, prediction model ``idm-mobil`` (its joint
    roll-outs are the full traffic's; under ``bounded`` the shield judges against the occupancy, scene by
    scene), without a per-decision ``time_budget_ms`` (a budget is kept scene by scene, by ``correct``)."""
    from shieldpis.shields.qp import QPShield

    return (type(shield) is QPShield and shield.prediction_model == "idm-mobil"
            and getattr(shield, "time_budget_ms", None) is None)


def correct_state(shield, road, state: TrafficState, valid: np.ndarray, codes: np.ndarray, sim, keep_next: bool):
    """:func:`shieldpis.shields.batch.correct_state` for the QP shield (``valid (E, C)``: the real CAV slots,
    ``codes (E, C)`` the proposals, IDLE on padded slots). The next state is left to the env (None): where
    a profile overrides a CAV's speed controller the step is not the proposal's roll-out."""
    from shieldpis.shields import batch

    e, c = codes.shape
    cav_cols = np.broadcast_to(np.arange(c), (e, c))
    if sim is None or sim.dt != shield.dt:
        sim = batch._simulator(shield, road, None if sim is None else tuple(sim.grid))
    lean = batch._Batch(shield, road, state, cav_cols, valid, codes, sim, False, False)
    states0, crashed0, _, _, failing, _ = lean.rollouts(np.arange(e), codes)
    conflicted = (failing & valid).any(axis=1)
    counts = valid.sum(axis=1)
    actions = codes.copy()
    certified = valid.copy()
    overrides: dict[tuple[int, int], list[float]] = {}
    sem = shield._sem
    start = sem.rng.bit_generator.state
    # every scene's priorities, the noise drawn in scene order: a decision draws once, one value per CAV
    prio = batch._priorities(sem, road, state, cav_cols, valid, sim)
    order = np.argsort(np.where(valid, -prio, np.inf), axis=1, kind="stable")
    rows = np.flatnonzero(conflicted)
    outcomes = _Lockstep(shield, road, state, sim, codes, counts, states0, crashed0, failing).run(rows, order)
    for k, outcome in zip(rows.tolist(), outcomes):
        if outcome is None:  # correct's fallbacks decide it, from the generator's state at this scene
            sem.rng.bit_generator.state = start
            _draw(sem, int(counts[:k].sum()))
            batch.correct_scene(shield, road, state, k, int(counts[k]), codes, actions, certified, overrides)
            continue
        acts, profiles = outcome
        actions[k, : counts[k]] = acts
        for i, values in profiles.items():
            overrides[(k, i)] = values
    if any(outcome is None for outcome in outcomes):  # the generator after every scene's draw
        sem.rng.bit_generator.state = start
        _draw(sem, int(counts.sum()))
    return batch.BatchDecision(actions, codes.copy(), certified, valid,
                               accelerations=batch.override_array(overrides, e, c))


class _Lockstep:
    """``QPShield._correct`` for many scenes of a batch state at once (module docstring, step 2)."""

    def __init__(self, shield, road, state: TrafficState, sim, codes, counts, states0, crashed0, failing):
        self.shield, self.road, self.state, self.sim = shield, road, state, sim
        self.codes, self.counts = codes, counts
        self.states0, self.crashed0, self.failing = states0, crashed0, failing
        self.n = shield.horizon * shield.frames_per_decision
        self.grid = tuple(float(g) for g in sim.grid)
        obst = road.obstacle_boxes
        self.obst_states = np.zeros((len(obst), self.n + 1, 4))
        self.obst_states[..., :3] = obst[:, None, :3]
        self.obst_sizes = obst[:, 3:5]

    def run(self, rows, order) -> list:
        """Per scene of ``rows`` (each in conflict on its proposal), with CAV priority ``order (E, C)``: its
        outcome ``(actions (C,), {CAV slot: profile})`` where ``_correct``'s is certified, else None."""
        from shieldpis.models import control
        from shieldpis.shields.qp import _uncrashed, build_instance

        shield, n = self.shield, self.n
        scenes = [_Scene(self, int(k), order[k, : self.counts[k]]) for k in rows]
        solver = shield._solver_for(n, scenes[0]) if scenes else None
        for _ in range(shield.max_passes):
            live = [sc for sc in scenes if sc.alive and sc.conflict.any()]
            if not live:
                break
            for sc in live:
                sc.others = np.concatenate([_uncrashed(sc, sc.crashed_at0), self.obst_states], axis=0)
            for r in range(max(sc.c for sc in live)):
                items = [(sc, int(sc.order[r])) for sc in live if sc.alive and r < sc.c
                         and sc.conflict[sc.order[r]] and not sc.crashed_at0[sc.order[r]]]
                tries = [(sc, i, int(sc.current[i])) for sc, i in items]
                solved = []
                while tries:
                    refs = self._own(tries, None)
                    again = []
                    for (sc, i, action), ref in zip(tries, refs):
                        a_ref = np.diff(ref[:, 3]) / shield.dt
                        lin = sc.others[i] if i in sc.decided and action == sc.current[i] else ref
                        inst = build_instance(sc, i, lin, a_ref, np.delete(sc.others, i, axis=0),
                                              np.delete(sc.sizes, i, axis=0), shield.dt, shield.time_headway,
                                              shield.standstill_distance, shield.hard_gap,
                                              a_bounds=shield.a_bounds)
                        _, a_sol, _ = solver.solve(inst)
                        if a_sol is not None:
                            sc.current[i] = action
                            solved.append((sc, i, np.clip(a_sol, *shield.a_bounds)))
                        elif action in (control.LANE_LEFT, control.LANE_RIGHT) and action == sc.current[i]:
                            again.append((sc, i, control.IDLE))
                        else:
                            sc.alive = False  # OSQP found no profile: correct's fallbacks decide this scene
                    tries = again
                if solved:
                    finals = self._own([(sc, i, int(sc.current[i])) for sc, i, _ in solved],
                                       np.stack([a for _, _, a in solved]))
                    for (sc, i, a_star), final in zip(solved, finals):
                        sc.acc[:, i] = a_star
                        sc.decided.add(i)
                        sc.others[i] = final
            self._joint([sc for sc in live if sc.alive])
        return [(sc.current.copy(), sc.profiles()) if sc.alive and not sc.conflict.any() else None for sc in scenes]

    def _own(self, items, acc) -> list:
        """The CAVs' own roll-outs ``(N + 1, 4)`` (``QPShield._cav_states``) of ``items`` (scene, slot, action),
        with profiles ``acc (B, N)`` or without (None), in one batched call."""
        from shieldpis.intent import action_schedule, rollout_cavs

        shield, st = self.shield, self.state
        k = np.array([sc.k for sc, _, _ in items])
        i = np.array([col for _, col, _ in items])
        sched = action_schedule(np.array([a for _, _, a in items], dtype=np.int64), shield.horizon,
                                shield.intent_model)
        states, _, _ = rollout_cavs(self.road, st.x[k, i], st.y[k, i], st.heading[k, i], st.speed[k, i],
                                    st.length[k, i], st.target_lane[k, i], st.target_speed[k, i], st.crashed[k, i],
                                    np.asarray(self.grid), sched, shield.frames_per_decision, shield.dt, acc,
                                    impact_x=st.impact_x[k, i], impact_y=st.impact_y[k, i])
        return list(states)

    def _joint(self, scenes) -> None:
        """The joint roll-outs of ``scenes`` with their actions and profiles, in one batched simulation; each
        scene's trajectories and conflicts (the certificate's rule) updated."""
        from shieldpis.intent import action_schedule
        from shieldpis.models import control
        from shieldpis.shields import batch

        if not scenes:
            return
        shield, st = self.shield, self.state
        rows = np.array([sc.k for sc in scenes])
        v, c = st.shape[1], self.codes.shape[1]
        sets = np.full((len(rows), c), control.IDLE, dtype=np.int64)
        valid = np.zeros((len(rows), c), dtype=bool)
        acc = np.full((len(rows), self.n, v), np.nan)
        for j, sc in enumerate(scenes):
            sets[j, : sc.c], valid[j, : sc.c] = sc.current, True
            acc[j][:, sc.active] = sc.acc
        cav_cols = np.broadcast_to(np.arange(c), (len(rows), c))
        schedule = np.full((len(rows), shield.horizon, v), control.NO_ACTION, dtype=np.int64)
        schedule[:, :, :c] = np.where(valid[:, None, :], np.swapaxes(
            action_schedule(sets, shield.horizon, shield.intent_model), 1, 2), control.NO_ACTION)
        override = acc if np.isfinite(acc).any() else None
        _, (states, crashed, _, _, _) = self.sim.run(st, self.n, shield.frames_per_decision, schedule, override,
                                                     record=("states", "crashed"), rows=rows)
        every = np.zeros((st.shape[0], c), dtype=bool)  # _near_separations reads the slots of the rows
        every[rows] = valid
        near = batch._near_separations(self.road, st, rows, np.broadcast_to(np.arange(c), every.shape), every, states,
                                       shield.safety_distance + TOUCH_TOL)
        _, short = batch._near_flags(shield, (len(rows), c), near)
        cav_crashed = crashed[np.arange(len(rows))[:, None], cav_cols].any(axis=-1)
        failing = (short | cav_crashed) & valid
        for j, sc in enumerate(scenes):
            sc.states, sc.crashed = states[j][sc.active], crashed[j][sc.active]
            sc.conflict = failing[j, : sc.c]


class _Scene:
    """One scene's running QP decision (its active vehicles in road order, as ``scene_of`` gives them; CAV slot
    c is vehicle c); it has what :func:`~shieldpis.shields.qp.build_instance` and ``_uncrashed`` read of a
    scene and of a trajectory."""

    def __init__(self, lock: _Lockstep, k: int, order: np.ndarray) -> None:
        st = lock.state
        self.k, self.c, self.order = k, int(lock.counts[k]), order
        self.active = np.flatnonzero(st.active[k])
        if not np.array_equal(self.active[: self.c], np.arange(self.c)):
            raise ValueError("state: the CAVs must be the first vehicles of each scene")
        self.length, self.width = st.length[k, self.active], st.width[k, self.active]
        self.cav_target_speeds = lock.grid
        self.sizes = np.concatenate([np.stack([self.length, self.width], -1), lock.obst_sizes], axis=0)
        self.crashed_at0 = st.crashed[k, self.active]  # the scene's crashed flags (scene.crashed)
        self.dt = lock.shield.dt
        self.states, self.crashed = lock.states0[k][self.active], lock.crashed0[k][self.active]
        self.conflict = lock.failing[k, : self.c].copy()
        self.current = lock.codes[k, : self.c].copy()
        self.acc = np.full((lock.n, len(self.active)), np.nan)
        self.decided: set[int] = set()
        self.alive = True
        self.others = None

    def profiles(self) -> dict[int, list[float]]:
        """``{CAV slot: profile}`` of the CAVs with an override (``qp._profiles``)."""
        return {i: self.acc[:, i].tolist() for i in range(self.c) if not np.isnan(self.acc[:, i]).all()}


def _draw(sem, n: int) -> None:
    """The priority noise of ``n`` CAVs of conflict-free scenes, as their ``SEMShield.priorities`` draw it (one
    draw of n normals consumes the generator as consecutive draws of their counts)."""
    if n:
        sem.rng.normal(0.0, sem.noise_std, size=n)


__all__ = ["batchable", "correct_state"]
