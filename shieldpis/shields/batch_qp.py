"""The ``qp`` shield over a batch of states: what :meth:`QPShield.correct` decides for each scene, for E scenes
at once (the fast env's path, :func:`shieldpis.shields.batch.correct_state`).

A scene whose proposal is conflict-free on its joint roll-out (the certificate's rule: some SAT margin within
``TOUCH_TOL`` of the safety distance, or a crash under the simulator's rule) is returned by ``correct`` as it
is: the proposed actions, every CAV certified, no acceleration override; its only other effect is the
priority noise drawn from the shield's SEM generator (``QPShield._correct`` orders the CAVs before it looks
for conflicts). So the batch

1. rolls every scene's proposal out in one batched simulation and tests it with the batched SEM's lean
   geometry (the same roll-outs and the same test as the per-scene shield, bit for bit: the SEM's batch
   certificates are this rule);
2. settles the conflict-free scenes from those arrays, drawing their priority noise in scene order, and
   asks ``correct`` scene by scene, in order, for the others (the QP, its fallbacks).

The generator's draws and the OSQP workspace's sequence of solves (its warm start) are the per-scene
sequence, so every answer (actions, certificates, acceleration profiles) is the per-scene one.
"""

from __future__ import annotations

import numpy as np

from shieldpis.models.state import TrafficState


def batchable(shield) -> bool:
    """Whether the batched QP path applies: the QP shield itself."""
    from shieldpis.shields.qp import QPShield

    return type(shield) is QPShield


def correct_state(shield, road, state: TrafficState, valid: np.ndarray, codes: np.ndarray, sim, keep_next: bool):
    """:func:`shieldpis.shields.batch.correct_state` for the QP shield (``valid (E, C)``: the real CAV slots,
    ``codes (E, C)`` the proposals, IDLE on padded slots). The next state is left to the env (None): where
    a profile overrides a CAV's speed controller the step is not the proposal's roll-out."""
    from shieldpis.envs.fast_merge import scene_of
    from shieldpis.shields import batch

    e, c = codes.shape
    cav_cols = np.broadcast_to(np.arange(c), (e, c))
    if sim is None or sim.dt != shield.dt:
        sim = batch._simulator(shield, road, None if sim is None else tuple(sim.grid))
    lean = batch._Batch(shield, road, state, cav_cols, valid, codes, sim, False, False)
    failing = lean.rollouts(np.arange(e), codes)[4]  # (E, C) the certificate's rule fails on the proposal
    conflicted = (failing & valid).any(axis=1)
    counts = valid.sum(axis=1)
    actions = codes.copy()
    certified = valid.copy()
    overrides: dict[tuple[int, int], list[float]] = {}
    sem = shield._sem
    free = np.where(conflicted, 0, counts)  # the priority draws of each conflict-free scene
    done = 0  # the scenes before this one are accounted for
    for k in np.flatnonzero(conflicted).tolist():
        _draw(sem, int(free[done:k].sum()))
        done = k + 1
        n = int(counts[k])
        result = shield.correct(scene_of(road, state, k, n), {f"cav{i}": int(codes[k, i]) for i in range(n)})
        for i in range(n):
            cid = f"cav{i}"
            actions[k, i] = result.actions[cid]
            certified[k, i] = result.certificates[cid].certified
            if result.accelerations and cid in result.accelerations:
                overrides[(k, i)] = list(result.accelerations[cid])
    _draw(sem, int(free[done:].sum()))
    acc = None
    if overrides:
        t = max(len(values) for values in overrides.values())
        acc = np.full((e, c, t), np.nan)
        for (k, i), values in overrides.items():
            acc[k, i, : len(values)] = values
    return batch.BatchDecision(actions, codes.copy(), certified, valid, accelerations=acc)


def _draw(sem, n: int) -> None:
    """The priority noise of ``n`` CAVs of conflict-free scenes, as their ``SEMShield.priorities`` draw it (one
    draw of n normals consumes the generator as consecutive draws of their counts)."""
    if n:
        sem.rng.normal(0.0, sem.noise_std, size=n)


__all__ = ["batchable", "correct_state"]
