"""The ``none`` shield: changes nothing and certifies nothing (the baseline)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from shieldpis.intent import DEFAULT_HORIZON, FRAMES_PER_DECISION, SIM_DT
from shieldpis.predict import Trajectories, cav_actions, joint_rollout
from shieldpis.scene import Scene
from shieldpis.shields.base import Certificate, ShieldResult, Timer, base_result, register_shield


@register_shield("none")
class NoShield:
    """Passes the proposal through. ``rollout=True`` still predicts the joint trajectories (and reports the
    margins they have); ``rollout=False`` skips that (trajectories hold sample 0 only), for cheap baselines.
    Every CAV is reported uncertified: this shield checks nothing it could vouch for. The timing
    ``frames_per_decision`` and ``dt``, which :class:`~shieldpis.wrappers.ShieldWrapper` sets from the env, are
    those of the roll-out."""

    name = "none"

    def __init__(self, rollout: bool = True, horizon: int = DEFAULT_HORIZON) -> None:
        if not isinstance(rollout, bool):
            raise ValueError(f"rollout: must be true or false, got {rollout!r}")
        self.rollout = rollout
        self.horizon = horizon
        self.frames_per_decision, self.dt = FRAMES_PER_DECISION, SIM_DT

    def correct(self, scene: Scene, actions=None) -> ShieldResult:
        with Timer() as timer:
            proposed = cav_actions(scene, actions)
            if self.rollout:
                traj = joint_rollout(scene, proposed, self.horizon, frames_per_decision=self.frames_per_decision,
                                     dt=self.dt)
            else:
                traj = Trajectories(scene.ids, np.stack([scene.x, scene.y, scene.heading, scene.speed], -1)[:, None],
                                    scene.crashed[:, None], scene.lane[:, None], scene.target_lane[:, None],
                                    self.dt, "none")
            result = base_result(self.name, scene, proposed, proposed, traj, 0.0, "repeat",
                                 traj.model, self.horizon, 0.0)
            certs = {cid: Certificate(False, c.min_margin if self.rollout else float("nan"), None, None,
                                      "the none shield certifies nothing")
                     for cid, c in result.certificates.items()}
        return replace(result, certificates=certs, timing_ms=timer.ms)
