"""Acceleration overrides for highway-env vehicles: for the next decision step, a vehicle's longitudinal
acceleration is given per simulation frame instead of coming from its speed controller; steering stays with
its lateral controller.

highway-env computes a vehicle's command in ``road.act()`` (``ControlledVehicle.act``: steering and
``speed_control``) and integrates it in ``road.step(dt)`` (``Vehicle.step``: ``clip_actions``, then the
bicycle). An override replaces ``action["acceleration"]`` between the two, at the start of the vehicle's
``step`` for frame k, so ``clip_actions`` still applies (a crashed vehicle brakes with a = -v). That is
exactly what :meth:`shieldpis.models.Simulator.frame` does with ``acceleration_override``, so a shield's
predicted trajectories (``ShieldResult.accelerations`` applied in the joint roll-out) are what the env does.

    with acceleration_overrides(env.unwrapped, {vehicle: [a_0, a_1, a_2]}):   # [m/s2], one per frame
        env.step(action)

The reference env has the same as a method, ``env.unwrapped.set_acceleration_overrides({0: [...]})``
(:class:`~shieldpis.envs.highway_merge.PaperMergeEnv`); :class:`~shieldpis.wrappers.ShieldWrapper` passes a
shield's overrides on through either.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from contextlib import contextmanager

import numpy as np

from shieldpis._validate import check_override_values


def frames_per_decision(env) -> int:
    """Simulation frames per env step of a highway-env env (``simulation_frequency // policy_frequency``)."""
    config = env.config
    return int(config["simulation_frequency"] // config["policy_frequency"])


@contextmanager
def acceleration_overrides(env, overrides: Mapping[object, Sequence[float]]):
    """For the ``env.step`` inside the block, vehicle ``v``'s acceleration at frame k is
    ``overrides[v][k]`` (``frames_per_decision(env)`` values per vehicle). Keys are road vehicles of ``env``."""
    frames = frames_per_decision(env)
    hooked = []
    try:
        for vehicle, values in overrides.items():
            arr = check_override_values(values, frames, f"accelerations[{getattr(vehicle, 'id', vehicle)}]")
            if vehicle not in env.road.vehicles:
                raise ValueError("accelerations: the key is not a vehicle of the env's road")
            vehicle.step = _hook(vehicle, arr)
            hooked.append(vehicle)
        yield
    finally:
        for vehicle in hooked:
            vars(vehicle).pop("step", None)  # back to the class's own step


def _hook(vehicle, values: np.ndarray):
    original = type(vehicle).step
    frame = [0]

    def step(dt: float) -> None:
        k = frame[0]
        if k < len(values):
            vehicle.action["acceleration"] = float(values[k])
        frame[0] = k + 1
        original(vehicle, dt)

    return step


__all__ = ["acceleration_overrides", "check_override_values", "frames_per_decision"]
