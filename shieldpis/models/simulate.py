"""One simulation frame of a whole road, in highway-env 1.12.1's order (``AbstractEnv._simulate``).

    1. at a decision frame, each CAV takes its meta-action (``MDPVehicle.act(action)``): target speed/lane;
    2. ``road.act()``: every vehicle in road order computes its controls
       - CAVs: follow_road, steering towards the target lane, a = KP_A (v_target - v)
         (or the given acceleration override);
       - HVs not crashed: follow_road, MOBIL (or the lane-change abort rule), steering (IDM HVs: the
         ControlledVehicle law; linear HVs: their linear law) clipped to +-pi/3, and the model acceleration
         on the current lane, the minimum with the target lane's during a lane change, clipped to +-ACC_MAX;
       - crashed HVs keep their previous command, which step 3 overrides anyway;
    3. ``road.step(dt)``: HV timers += dt; clip_actions (a crashed vehicle steers 0, brakes with -v); the
       bicycle step, with any pending impact (the vehicle is then crashed); the lane becomes the closest
       lane to the new position and heading; then the collision pass sets crashes and new impacts.
"""

from __future__ import annotations

import numpy as np

from shieldpis.models import _ckernel, collision, control, kinematics, mobil
from shieldpis.models.idm import acceleration
from shieldpis.models.neighbours import Objects, neighbours_of
from shieldpis.models.state import ACC_MAX, Behaviour, TrafficState, obstacle_lanes
from shieldpis.road import Road
from shieldpis.scene import speed_grid_problem

RECORDED = tuple(name for name, _, _ in _ckernel.RECORD_LAYOUT)  # what Simulator.run records, in its order


def state_of(fields: dict, cls=TrafficState):
    """A state of class ``cls`` holding the kernel's output ``fields`` as they are (no checks, no copies)."""
    st = object.__new__(cls)
    st.__dict__.update(fields)
    return st


def recorded_items(record) -> frozenset:
    """The names a ``record`` argument asks for: all for True, none for False / None, else those named."""
    if record is True:
        return frozenset(RECORDED)
    if record is False or record is None:
        return frozenset()
    names = frozenset([record] if isinstance(record, str) else record)
    unknown = sorted(names - set(RECORDED))
    if unknown:
        raise ValueError(f"record: unknown item(s) {unknown}; choose from {list(RECORDED)}")
    return names


class Simulator:
    """Steps :class:`TrafficState` batches on one road. Holds what does not change between frames.

    ``kernel``: ``"c"`` (the compiled frame, ``_kernel.c``), ``"numpy"`` (these modules), or ``"auto"`` /
    None (the ``SHIELDPIS_KERNEL`` environment variable, else compiled where it was built). The two compute
    the same formulas in the same order; see :mod:`shieldpis.models._ckernel`."""

    def __init__(self, road: Road, cav_target_speeds=(10.0, 15.0, 20.0, 25.0, 30.0), dt: float = 1 / 15,
                 kernel: str | None = None):
        self.road = road
        self.grid = np.asarray(cav_target_speeds, dtype=float)
        problem = speed_grid_problem(self.grid)
        if problem:
            raise ValueError(f"cav_target_speeds: {problem}")
        self.dt = float(dt)
        self.obstacle_lane = obstacle_lanes(road)
        self.kernel = _ckernel.resolve(kernel)
        self._tables = _ckernel.RoadTables(road, self.obstacle_lane, self.grid, self.dt) if self.kernel == "c" \
            else None
        self._coords = None  # (x, y, s, r, active, on) of the positions the last frame ended with
        self._behaviour_of = None  # (style array, Behaviour)
        self._kinds_of = None  # (is_cav, active, CAV mask, HV mask)

    def _kinds(self, state: TrafficState) -> tuple[np.ndarray, np.ndarray]:
        """(CAV, HV) masks of the active vehicles, cached while the arrays they come from are the same."""
        cached = self._kinds_of
        if cached is None or cached[0] is not state.is_cav or cached[1] is not state.active:
            cached = (state.is_cav, state.active, state.is_cav & state.active, ~state.is_cav & state.active)
            self._kinds_of = cached
        return cached[2], cached[3]

    def _behaviour(self, state: TrafficState) -> Behaviour:
        cached = self._behaviour_of
        if cached is None or cached[0] is not state.style:
            cached = (state.style, Behaviour.of(state))
            self._behaviour_of = cached
        return cached[1]

    @property
    def exact_tables(self):
        """The road's compiled tables where the kernel runs and rounds as numpy (``_ckernel.EXACT_MATH``): the
        C routines beside the frame (observations, headways, the SEM's tests) then give numpy's values;
        None where numpy must compute them."""
        return self._tables if self.kernel == "c" and _ckernel.EXACT_MATH else None

    def run(self, state: TrafficState, n_frames: int, frames_per_decision: int = 1,
            schedule: np.ndarray | None = None, accelerations: np.ndarray | None = None, record=False,
            keep_at: int | None = None, rows: np.ndarray | None = None):
        """``n_frames`` frames in one go: decisions ``schedule (E, H, V)`` (-1: none) at the frames ``k`` with
        ``k % frames_per_decision == 0`` (row ``k // frames_per_decision``), CAV overrides ``accelerations (E,
        n_frames, V)`` (NaN: none).

        Returns ``(state, recorded)``; with ``record``, recorded is (states ``(E, V, n_frames + 1, 4)`` x, y,
        heading, speed; crashed, lane, target_lane, target_speed ``(E, V, n_frames + 1)``), sample 0 the input;
        else None. ``record`` may also name the items to record (a subset of :data:`RECORDED`); the others are
        then None. With ``keep_at`` (1 .. n_frames), ``(state, recorded, kept)``: kept the state after frame
        ``keep_at`` (what a run of ``keep_at`` frames gives, so that a roll-out need not stop there). With
        ``rows``, it is the run of the scenes ``rows`` of ``state`` (repeats allowed; ``schedule`` and
        ``accelerations`` then have one entry per row)."""
        if keep_at is not None and not 1 <= keep_at <= n_frames:
            raise ValueError(f"keep_at: must lie in 1 .. n_frames = {n_frames}, got {keep_at}")
        wanted = recorded_items(record)
        if self.kernel == "c":  # (the kernel checks rows)
            out = _ckernel.run(self._tables, state, n_frames, frames_per_decision, schedule, accelerations, wanted,
                               keep_at, rows)
            states = [state_of(fields, type(state)) for fields in (out[0],) + out[2:]]
            return (states[0], out[1], *states[1:])
        if rows is not None:
            rows = _ckernel.check_rows(rows, state.shape[0])
            state = TrafficState(**{name: getattr(state, name)[rows] for name in state.__dataclass_fields__})
        kept = None
        e, v = state.shape
        recorded = None
        if wanted:
            t = n_frames + 1
            recorded = tuple(np.empty((e, v, t) + tail, dtype=dtype) if name in wanted else None
                             for name, tail, dtype in _ckernel.RECORD_LAYOUT)
        for k in range(n_frames + 1):
            if k:
                row = k - 1
                decision = None
                if schedule is not None and row % frames_per_decision == 0 and row // frames_per_decision < \
                        schedule.shape[1]:
                    decision = schedule[:, row // frames_per_decision]
                override = accelerations[:, row] if accelerations is not None else None
                state = self.frame(state, decision, override)
                if k == keep_at:
                    kept = state
            if wanted:
                states, crashed, lanes, targets, speeds = recorded
                if states is not None:
                    states[:, :, k, 0], states[:, :, k, 1], states[:, :, k, 2], states[:, :, k, 3] = (
                        state.x, state.y, state.heading, state.speed)
                for arr, values in ((crashed, state.crashed), (lanes, state.lane), (targets, state.target_lane),
                                    (speeds, state.target_speed)):
                    if arr is not None:
                        arr[:, :, k] = values
        return (state, recorded) if keep_at is None else (state, recorded, kept)

    def frame(self, state: TrafficState, cav_actions: np.ndarray | None = None,
              acceleration_override: np.ndarray | None = None, behaviour: Behaviour | None = None) -> TrafficState:
        """The state after one frame. ``cav_actions`` (E, V): meta-action codes for the vehicles that decide
        at this frame (CAVs), -1 elsewhere; ``acceleration_override`` (E, V): a CAV acceleration [m/s2] that
        replaces its speed controller this frame, NaN elsewhere. ``behaviour``: parameters other than the
        styles' (the numpy kernel then runs)."""
        if self.kernel == "c" and behaviour is None:
            schedule = None if cav_actions is None else np.asarray(cav_actions)[:, None, :]
            acc = None if acceleration_override is None else np.asarray(acceleration_override, dtype=float)[:, None]
            return self.run(state, 1, 1, schedule, acc)[0]
        return self._frame_numpy(state, cav_actions, acceleration_override, behaviour)

    def _frame_numpy(self, state: TrafficState, cav_actions=None, acceleration_override=None,
                     behaviour: Behaviour | None = None, hv_acceleration_override=None) -> TrafficState:
        """One frame in numpy. ``hv_acceleration_override (E, V)``: an HV acceleration [m/s2] that replaces
        its IDM / linear model this frame (NaN elsewhere; its steering stays highway-env's), as
        :func:`shieldpis.envs.overrides.acceleration_overrides` does to a highway-env HV: a behaviour drawn
        within the bounded prediction model's bounds, in its tests."""
        road = self.road
        cached = self._coords
        coords = on = None
        if cached is not None and cached[0] is state.x and cached[1] is state.y:
            coords = cached[2:4]
            on = cached[5] if cached[4] is state.active else None  # the on-lane flags include the presence
        st = object.__new__(type(state))  # fields are replaced, never written into: a shallow copy keeps the
        st.__dict__.update(state.__dict__)  # input intact (copy.copy without its reduce protocol)
        beh = behaviour or self._behaviour(st)
        cav, hv = self._kinds(st)
        live_hv = hv & ~st.crashed
        v = st.shape[1]
        if coords is None:  # (s, r) of every object on every lane; positions do not move until step 3
            first = Objects.gather(road, st, self.obstacle_lane)
            coords = (first.s, first.r)
        # the vehicles' rows, contiguous: the lane lookups of the act phase read them with flat takes
        vehicle_coords = (np.ascontiguousarray(coords[0][:, :v]), np.ascontiguousarray(coords[1][:, :v]))

        # 1. decisions
        if cav_actions is not None:
            acting = np.where(cav, cav_actions, control.NO_ACTION)
            st.target_lane, st.target_speed = control.apply_meta_actions(
                road, acting, st.target_lane, st.target_speed, st.x, st.y, st.speed, self.grid, vehicle_coords)
        target_before = st.target_lane

        # 2. act
        target = control.follow_road(road, target_before, st.x, st.y, cav | live_hv, coords_all=vehicle_coords)
        objects = Objects.gather(road, st, self.obstacle_lane, coords=coords, on=on)
        mid = live_hv & (st.lane != target)
        due = live_hv & ~mid & mobil.timers_due(st.timer)
        if due.any():
            st.timer = np.where(due, 0.0, st.timer)
            target = mobil.mobil_targets(road, objects, beh, st.delta, st.lane, target, st.speed, due)
        if mid.any():
            target = mobil.abort_lane_changes(road, objects, beh, st.lane, target_before, target, mid)
        st.target_lane = np.where(cav | live_hv, target, st.target_lane)

        target_coords = control.coordinates(road, st.target_lane, st.x, st.y, vehicle_coords)
        # both steering laws start from the same lane tracking (r, look-ahead heading, guarded speed)
        tracking = control.lane_tracking(road, st.target_lane, st.x, st.y, st.heading, st.speed, target_coords)
        steer = control.steering_law(tracking[0], tracking[1], st.heading, tracking[2], st.length / 2)
        linear_hv = beh.linear & hv
        if linear_hv.any():
            k_heading, k_lateral = 1 / control.TAU_HEADING, 1 / control.TAU_HEADING * control.KP_LATERAL
            linear_steer = control.linear_steering_law(*tracking[:2], st.heading, tracking[2], st.length,
                                                       k_heading, k_lateral)
            steer = np.where(linear_hv, linear_steer, steer)
        steer = np.where(hv, control.clip(steer, -control.MAX_STEERING_ANGLE, control.MAX_STEERING_ANGLE), steer)

        acc = control.speed_control(st.target_speed, st.speed)
        if acceleration_override is not None:
            acc = np.where(cav & ~np.isnan(acceleration_override), acceleration_override, acc)
        if hv.any():  # flat queries over the HVs only
            rows, ego = np.nonzero(hv)
            params = (beh.linear[rows, ego], st.delta[rows, ego], beh.time_wanted[rows, ego], beh.theta[rows, ego])
            own, tgt = st.lane[rows, ego], st.target_lane[rows, ego]
            changing = own != tgt
            lanes = np.stack([own, tgt], axis=-1) if changing.any() else own[:, None]
            front, _ = neighbours_of(objects, rows, ego, lanes, rear=False)
            hv_acc = acceleration(road, objects, ego, front[:, 0], *params, rows=rows)
            if changing.any():
                target_acc = acceleration(road, objects, ego, front[:, 1], *params, rows=rows)
                hv_acc = np.where(changing, np.minimum(hv_acc, target_acc), hv_acc)
            acc = acc.copy()
            acc[rows, ego] = control.clip(hv_acc, -ACC_MAX, ACC_MAX)
        if hv_acceleration_override is not None:
            acc = np.where(hv & ~np.isnan(hv_acceleration_override), hv_acceleration_override, acc)

        # 3. step
        st.timer = np.where(hv, st.timer + self.dt, st.timer)
        if st.crashed.any() or np.abs(st.speed).max(initial=0.0) > kinematics.MAX_SPEED:
            steer, acc = kinematics.clip_actions(steer, acc, st.speed, st.crashed)
        has_impact = ~np.isnan(st.impact_x)
        pending = bool(has_impact.any())
        st.x, st.y, st.heading, st.speed = kinematics.bicycle_step(
            st.x, st.y, st.heading, st.speed, st.length, steer, acc, self.dt,
            st.impact_x if pending else None, st.impact_y if pending else None)
        if pending:
            st.crashed = st.crashed | (has_impact & st.active)
        objects = Objects.gather(road, st, self.obstacle_lane)
        s, r = objects.s[:, :v], objects.r[:, :v]  # on_state_update: the closest lane, heading included
        distance = np.abs(r) + np.maximum(s - road.length, 0.0) + np.maximum(-s, 0.0) + road._heading_error_all(
            st.heading, s)  # |wrap(heading - lane heading at s)|
        st.lane = np.where(st.active, np.argmin(distance, axis=-1), st.lane)
        hit, st.impact_x, st.impact_y = collision.handle_collisions(objects, v, self.dt)
        st.crashed = st.crashed | hit
        self._coords = (st.x, st.y, objects.s, objects.r, st.active, objects.on)
        return st
