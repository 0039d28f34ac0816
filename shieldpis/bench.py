"""Benchmarks anyone can rerun: ``shieldpis bench models`` and ``shieldpis bench parity``.

``models`` times, side by side in one run on seeded hard-mode scenes (6 CAVs + 6 HVs, snapshotted after a
few decisions), interleaving the two sides so that machine noise hits both alike:

- one joint 8-decision roll-out with our models vs the paper's way, ``deepcopy(env)`` then highway-env's
  own vehicles (:func:`shieldpis.envs.adapters.rollout_env_deepcopy`);
- the roll-outs a shield needs per step, every candidate of every CAV (5 C joint roll-outs), batched in
  one call vs one highway-env deep copy each;
- the IGM: the intents of all 5 candidates of all CAVs in one call.

``parity`` runs whole episodes of the reference env (100 decisions unless a CAV crashes) and simulates the
same episode open loop with our models from the reset scene and the same actions, reporting the largest
deviation and the fraction of episodes within 1e-6 and 1e-3 m.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

HORIZON = 8


def _scene_and_env(seed: int, warm: int = 5, n_cavs: int = 6, n_hvs: int = 6):
    import gymnasium as gym

    from shieldpis import ENV_ID, Scene

    env = gym.make(ENV_ID, config={"mode": "hard", "traffic": "heterogeneous", "n_cavs": n_cavs, "n_hvs": n_hvs})
    env.reset(seed=seed)
    for _ in range(warm):
        env.step((1,) * n_cavs)
    return env, Scene.from_highway_env(env)


def _median_ms(samples: list[float]) -> float:
    return 1000 * statistics.median(samples)


def bench_models(n_scenes: int = 5, repeats: int = 15, seed: int = 0) -> list[str]:
    """The ``shieldpis bench models`` table, as lines."""
    from shieldpis.envs.adapters import rollout_env_deepcopy
    from shieldpis.intent import action_schedule, intents
    from shieldpis.models import Simulator, TrafficState
    from shieldpis.predict import joint_rollout, joint_rollout_state

    single_ours, single_theirs, batch_ours, batch_theirs, igm = [], [], [], [], []
    n_candidates = 0
    for k in range(n_scenes):
        env, scene = _scene_and_env(seed + k)
        actions = np.ones(scene.n_cavs, dtype=np.int64)
        c = scene.n_cavs
        # every candidate of every CAV, the others proposing IDLE: E = 5 C joint roll-outs
        codes = np.ones((5 * c, c), dtype=np.int64)
        for i in range(c):
            codes[5 * i: 5 * i + 5, i] = np.arange(5)
        n_candidates = 5 * c
        sim = Simulator(scene.road, scene.cav_target_speeds)
        batch_state = TrafficState.from_scenes([scene] * n_candidates)
        schedule = np.full((n_candidates, HORIZON, scene.n_vehicles), -1, dtype=np.int64)
        schedule[:, :, scene.cav_indices] = np.swapaxes(action_schedule(codes, HORIZON, "repeat"), 1, 2)
        for _ in range(repeats):
            t = time.perf_counter()
            joint_rollout(scene, actions, HORIZON)
            single_ours.append(time.perf_counter() - t)
            t = time.perf_counter()
            rollout_env_deepcopy(env, actions, HORIZON)
            single_theirs.append(time.perf_counter() - t)
            t = time.perf_counter()
            joint_rollout_state(sim, batch_state, schedule)
            batch_ours.append(time.perf_counter() - t)
            t = time.perf_counter()
            intents(scene)
            igm.append(time.perf_counter() - t)
        for _ in range(max(1, repeats // 5)):  # highway-env: one deep copy per candidate, 5 C of them
            t = time.perf_counter()
            for row in codes:
                rollout_env_deepcopy(env, row, HORIZON)
            batch_theirs.append(time.perf_counter() - t)
        env.close()
    ours, theirs = _median_ms(single_ours), _median_ms(single_theirs)
    b_ours, b_theirs = _median_ms(batch_ours), _median_ms(batch_theirs)
    lines = [
        f"shieldpis bench models: {n_scenes} hard-mode scenes (6 CAVs + 6 HVs), {HORIZON}-decision joint "
        f"roll-outs (24 samples), medians of {repeats} interleaved runs per scene",
        f"{'what':<58} {'ours [ms]':>10} {'highway-env [ms]':>17} {'speed-up':>9}",
        f"{'one joint roll-out (highway-env: deepcopy(env) + step)':<58} {ours:>10.3f} {theirs:>17.3f} "
        f"{theirs / ours:>8.1f}x",
        f"{f'all {n_candidates} candidate roll-outs of a step, batched':<58} {b_ours:>10.3f} {b_theirs:>17.3f} "
        f"{b_theirs / b_ours:>8.1f}x",
        f"{'  per roll-out':<58} {b_ours / n_candidates:>10.3f} {b_theirs / n_candidates:>17.3f}",
        f"{f'IGM: intents of all {n_candidates} candidates, one call':<58} {_median_ms(igm):>10.3f}",
    ]
    return lines


def bench_parity(episodes: int = 100, seed: int = 0, idle_bias: float = 0.75) -> list[str]:
    """The ``shieldpis bench parity`` report, as lines."""
    import gymnasium as gym

    from shieldpis import ENV_ID, Scene
    from shieldpis.models import Simulator, TrafficState

    modes = [("easy", "homogeneous"), ("easy", "heterogeneous"), ("hard", "homogeneous"),
             ("hard", "heterogeneous"), ("easy", "released"), ("hard", "released")]
    worst, decisions, crashed_episodes = [], 0, 0
    for k in range(episodes):
        mode, traffic = modes[k % len(modes)]
        env = gym.make(ENV_ID, config={"mode": mode, "traffic": traffic})
        _, info = env.reset(seed=seed + k)
        rng = np.random.default_rng(seed + k)
        scene = Scene.from_highway_env(env)
        sim = Simulator(scene.road, scene.cav_target_speeds)
        state = TrafficState.from_scene(scene)
        err = 0.0
        while True:
            action = np.array([1 if rng.random() < idle_bias else int(rng.choice(np.flatnonzero(m)))
                               for m in info["action_mask"]])
            codes = np.full(state.shape, -1, dtype=np.int64)
            codes[0, scene.cav_indices] = action
            for f in range(3):
                state = sim.frame(state, codes if f == 0 else None)
            _, _, terminated, truncated, info = env.step(tuple(int(a) for a in action))
            decisions += 1
            now = Scene.from_highway_env(env)
            err = max(err, float(np.max(np.abs(np.stack([state.x[0] - now.x, state.y[0] - now.y])))),
                      float(np.max(np.abs(state.heading[0] - now.heading))))
            if terminated or truncated:
                crashed_episodes += bool(terminated)
                break
        worst.append(err)
        env.close()
    w = np.array(worst)
    return [
        f"shieldpis bench parity: {episodes} episodes of {ENV_ID} (all six modes, up to 100 decisions, "
        f"{decisions} decisions in all, {crashed_episodes} ended by a crash), simulated open loop from the reset "
        "scene with our models and the same actions",
        f"largest deviation over all episodes: {w.max():.3g} m / rad",
        f"episodes within 1e-6: {np.mean(w <= 1e-6):.3f}   within 1e-3: {np.mean(w <= 1e-3):.3f}   "
        f"bit-identical: {np.mean(w == 0):.3f}",
    ]
