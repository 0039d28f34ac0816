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


def run_episodes(shield: str = "sem", episodes: int = 1000, seed: int = 0, mode: str = "hard",
                 traffic: str = "homogeneous", progress: bool = True, on_step=None, **shield_config) -> dict:
    """Seeded episodes of the reference env with a random policy (uniform over each CAV's available
    actions), wrapped in ``shield``. Metrics:

    - ``collision_rate_as_coded``: the released code's "collision rate" (its evaluation code): per
      episode, the number of crashed road vehicles summed over steps divided by the steps; mean over episodes;
    - ``crash_episode_fraction``: the plain fraction of episodes in which a CAV crashed;
    - ``uncertified_step_fraction``: steps where some CAV was not certified;
    - ``certified_step_collisions``: CAVs that crashed in a step whose certificate covered them (each is a
      deviation of the real env from the prediction model, or a bug);
    - intervention rate, mean CAV speed, shield time.

    ``on_step(env, info)``, when given, is called after every step with the wrapped env (its
    ``last_scene`` / ``last_result``: the state the shield saw and what it returned) and the step's info."""
    import gymnasium as gym

    from shieldpis import ENV_ID
    from shieldpis.demo import _progress
    from shieldpis.wrappers import ShieldWrapper

    env = ShieldWrapper(gym.make(ENV_ID, config={"mode": mode, "traffic": traffic}), shield, **shield_config)
    rng = np.random.default_rng(seed)
    rates, crashed_eps, steps, uncertified, interventions, speeds, times = [], 0, 0, 0, 0, [], []
    certified_crashes: list[tuple[int, int, str]] = []
    bar = _progress(episodes, f"{shield} {mode}", progress)
    for k in range(episodes):
        _, info = env.reset(seed=seed + k)
        crashed_sum, n, episode_crash = 0, 0, False
        while True:
            action = tuple(int(rng.choice(np.flatnonzero(m))) for m in info["action_mask"])
            _, _, terminated, truncated, info = env.step(action)
            if on_step is not None:
                on_step(env, info)
            report = info["shield"]
            base = env.unwrapped
            n += 1
            crashed_sum += sum(bool(v.crashed) for v in base.road.vehicles)
            uncertified += not report["all_certified"]
            interventions += any(report["intervened"])
            times.append(report["time_ms"])
            speeds.extend(float(s) for s in info["agents_speeds"])
            for j, (ok, crash) in enumerate(zip(report["certified"], info["agents_crashed"])):
                if ok and crash and shield != "none":
                    certified_crashes.append((seed + k, n, f"cav{j}"))
            episode_crash = episode_crash or any(info["agents_crashed"])
            if terminated or truncated:
                break
        steps += n
        rates.append(crashed_sum / n)
        crashed_eps += episode_crash
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    env.close()
    return {
        "shield": shield, "mode": mode, "traffic": traffic, "episodes": episodes, "seed": seed, "steps": steps,
        "collision_rate_as_coded": float(np.mean(rates)),
        "crash_episode_fraction": crashed_eps / episodes,
        "uncertified_step_fraction": uncertified / steps,
        "intervention_step_fraction": interventions / steps,
        "certified_step_collisions": len(certified_crashes),
        "certified_step_collision_cases": certified_crashes[:20],
        "mean_cav_speed": float(np.mean(speeds)),
        "shield_median_ms": float(np.median(times)),
    }


def format_episodes(results: list[dict]) -> list[str]:
    head = (f"{'shield':<8} {'episodes':>8} {'steps':>7} {'collision rate (as coded)':>25} {'crash episodes':>14} "
            f"{'uncertified steps':>17} {'interventions':>13} {'certified-step crashes':>22} {'CAV speed':>9} "
            f"{'shield ms':>9}")
    lines = [head]
    for r in results:
        lines.append(f"{r['shield']:<8} {r['episodes']:>8d} {r['steps']:>7d} {r['collision_rate_as_coded']:>25.4f} "
                     f"{r['crash_episode_fraction']:>14.3f} {r['uncertified_step_fraction']:>17.4f} "
                     f"{r['intervention_step_fraction']:>13.4f} {r['certified_step_collisions']:>22d} "
                     f"{r['mean_cav_speed']:>9.2f} {r['shield_median_ms']:>9.2f}")
    return lines


def _decision_scenes(n_scenes: int, seed: int):
    """``n_scenes`` hard-mode decision states with a random proposal each: seeded episodes of the reference
    env under a random policy (uniform over available actions), every 3rd decision kept."""
    import gymnasium as gym

    from shieldpis import ENV_ID, Scene

    out, k = [], 0
    while len(out) < n_scenes:
        env = gym.make(ENV_ID, config={"mode": "hard"})
        _, info = env.reset(seed=seed + k)
        rng = np.random.default_rng(seed + k)
        for step in range(100):
            action = tuple(int(rng.choice(np.flatnonzero(m))) for m in info["action_mask"])
            if step % 3 == 0:
                scene = Scene.from_highway_env(env)
                out.append((env, scene, {f"cav{j}": a for j, a in enumerate(action)}, step))
                if len(out) >= n_scenes:
                    break
            _, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        k += 1
    return out


def _lookahead(env, scene, proposal: dict) -> None:
    """The paper code's way to check candidates: for every CAV and each of its available actions, deep-copy
    the env and roll the candidate out with highway-env's own vehicles (others keeping their proposals)."""
    from shieldpis.envs.adapters import rollout_env_deepcopy
    from shieldpis.intent import available_actions

    mask = available_actions(scene)
    base = [proposal[f"cav{j}"] for j in range(len(proposal))]
    for c, cid in enumerate(scene.cav_ids):
        j = int(cid[3:])
        for a in np.flatnonzero(mask[c]):
            actions = list(base)
            actions[j] = int(a)
            rollout_env_deepcopy(env, actions, HORIZON)


def bench_shield(n_scenes: int = 50, seed: int = 0, shields=("sem", "fcl", "qp")) -> dict:
    """Decision time of each shield and of the paper-style look-ahead on the same scenes, interleaved."""
    from shieldpis.shields import make_shield

    states = _decision_scenes(n_scenes, seed)
    built = {name: make_shield(name) for name in shields}
    times = {name: [] for name in shields}
    look = []
    for env, scene, proposal, _ in states:
        for name, shield in built.items():
            t = time.perf_counter()
            shield.correct(scene, proposal)
            times[name].append(time.perf_counter() - t)
        t = time.perf_counter()
        _lookahead(env, scene, proposal)
        look.append(time.perf_counter() - t)

    def stats(samples):
        ms = 1000 * np.asarray(samples)
        return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99))}

    return {"scenes": len(states), "shields": {name: stats(t) for name, t in times.items()},
            "lookahead": stats(look)}


def format_shield(figures: dict) -> list[str]:
    look = figures["lookahead"]
    lines = [f"shieldpis bench shield: {figures['scenes']} hard-mode decisions (random proposals), each shield and "
             "the paper-style look-ahead (deepcopy(env) + highway-env roll-out of every candidate) on the same "
             "scenes, interleaved",
             f"{'':<28} {'median [ms]':>12} {'p99 [ms]':>10} {'median speed-up':>16}",
             f"{'look-ahead (highway-env)':<28} {look['median_ms']:>12.2f} {look['p99_ms']:>10.2f}"]
    for name, s in figures["shields"].items():
        lines.append(f"{name:<28} {s['median_ms']:>12.2f} {s['p99_ms']:>10.2f} "
                     f"{look['median_ms'] / s['median_ms']:>15.1f}x")
    return lines


def bench_sim(seconds: float = 3.0, seed: int = 0, steps: int | None = None, progress=None,
              shield: str = "sem") -> dict:
    """``shieldpis bench sim``: env-steps/s of the reference env and of the fast simulator (E = 1, 16, 64,
    256), without and with the SEM (or ``shield``), hard mode, one core; memory per scene; optionally long
    runs (:mod:`shieldpis.envs.fast_bench`)."""
    from shieldpis.envs import fast_bench

    return fast_bench.bench_sim(seconds=seconds, seed=seed, steps=steps, progress=progress, shield=shield)


def format_sim(figures: dict) -> list[str]:
    from shieldpis.envs import fast_bench

    return fast_bench.format_sim(figures)


def bench_parity_sim(episodes: int = 1000, seed: int = 0, shield: str | None = None) -> list[dict]:
    """``shieldpis bench parity-sim``: reference env vs fast simulator, episode by episode, every mode and
    traffic mix (:func:`shieldpis.envs.fast_parity.run_parity`); with ``shield``, the reference env in
    ShieldWrapper vs the shielded fast simulator (:func:`shieldpis.envs.fast_parity.run_shielded_parity`)."""
    from shieldpis.envs import fast_bench

    return fast_bench.bench_parity_sim(episodes, seed, shield=shield)


def format_parity_sim(reports: list[dict]) -> list[str]:
    from shieldpis.envs import fast_bench

    return fast_bench.format_parity_sim(reports)
