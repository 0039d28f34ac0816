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


def bench_shield(n_scenes: int = 50, seed: int = 0, shields=("sem", "fcl", "qp"), predictions=("idm-mobil",)) -> dict:
    """Decision time of each shield and of the paper-style look-ahead on the same scenes, interleaved; with
    several ``predictions``, each shield under each prediction model (``sem (bounded)``), in the same loop."""
    from shieldpis.shields import make_shield

    states = _decision_scenes(n_scenes, seed)
    built = {}
    for pm in predictions:
        for name in shields:
            label = name if pm == "idm-mobil" else f"{name} ({pm})"
            try:
                built[label] = make_shield(name, prediction_model=pm)
            except ValueError as err:  # a shield that does not offer the model says so; the rest run
                if not str(err).startswith("prediction_model"):
                    raise
    if not built:
        raise ValueError(f"prediction: no shield of {list(shields)} offers {list(predictions)}")
    times = {name: [] for name in built}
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
        base = figures["shields"].get(name.split(" (")[0])
        versus = f"   {s['median_ms'] / base['median_ms']:.2f}x its idm-mobil median" if " (" in name and base else ""
        lines.append(f"{name:<28} {s['median_ms']:>12.2f} {s['p99_ms']:>10.2f} "
                     f"{look['median_ms'] / s['median_ms']:>15.1f}x{versus}")
    return lines


def bench_sim(seconds: float = 3.0, seed: int = 0, steps: int | None = None, progress=None,
              shield="sem", predictions=()) -> dict:
    """``shieldpis bench sim``: env-steps/s of the reference env and of the fast simulator (E = 1, 16, 64,
    256), without and with the SEM (or ``shield``: a name or several, timed side by side with their ratios to
    the first; with ``predictions``, also under those HV prediction models), hard mode, one core; memory per
    scene; optionally long runs (:mod:`shieldpis.bench_sim`)."""
    from shieldpis import bench_sim as fast_bench

    return fast_bench.bench_sim(seconds=seconds, seed=seed, steps=steps, progress=progress, shield=shield,
                                predictions=predictions)


def format_sim(figures: dict) -> list[str]:
    from shieldpis import bench_sim as fast_bench

    return fast_bench.format_sim(figures)


def bench_parity_sim(episodes: int = 1000, seed: int = 0, shield: str | None = None) -> list[dict]:
    """``shieldpis bench parity-sim``: reference env vs fast simulator, episode by episode, every mode and
    traffic mix (:func:`shieldpis.bench_parity.run_parity`); with ``shield``, the reference env in
    ShieldWrapper vs the shielded fast simulator (:func:`shieldpis.bench_parity.run_shielded_parity`)."""
    from shieldpis import bench_sim as fast_bench

    return fast_bench.bench_parity_sim(episodes, seed, shield=shield)


def format_parity_sim(reports: list[dict]) -> list[str]:
    from shieldpis import bench_sim as fast_bench

    return fast_bench.format_parity_sim(reports)


# ---------------------------------------------------------------------------------- bench scale

SCALE_SIZES = (10, 30, 100, 300, 1000)  # [CAVs] (and as many HVs) of ``shieldpis bench scale``
SCALE_SHIELDS = ("none", "sem", "fcl", "qp")
SCALE_ROAD_LENGTH = 6000.0  # [m] the straight road, longer where the traffic needs it (30 m per vehicle per lane)
SCALE_LANES = 4
SCALE_SPACING = 30.0  # [m] between vehicles on a lane
SCALE_SPEEDS = (22.0, 28.0)  # [m/s] initial speeds, uniform
SCALE_SPEED_LIMIT = 30.0  # [m/s] of every lane (the HVs' IDM target speed is clipped to it)


def scale_scene_dict(n: int, seed: int = 0) -> dict:
    """The scene of ``bench scale``: a straight 4-lane road of 6 km (a custom road; longer when 2 n vehicles
    30 m apart per lane need it), n CAVs and n HVs in random order filling the lanes from x = 50 m, 30 m apart
    per lane (+-2 m), speeds uniform in 22-28 m/s, and a random proposal per CAV."""
    rng = np.random.default_rng(seed)
    total = 2 * n
    per_lane = -(-total // SCALE_LANES)
    length = max(SCALE_ROAD_LENGTH, 50.0 + per_lane * SCALE_SPACING + 200.0)
    lanes = [{"from": "a", "to": "b", "id": k, "start": [0.0, 4.0 * k], "end": [length, 4.0 * k],
              "speed_limit": SCALE_SPEED_LIMIT,
              "line_types": [1 if k == 0 else 2, 1 if k == SCALE_LANES - 1 else 2]} for k in range(SCALE_LANES)]
    kinds = np.array(["cav"] * n + ["hv"] * n)
    rng.shuffle(kinds)
    vehicles, counts = [], {"cav": 0, "hv": 0}
    for j in range(total):
        lane, slot = j % SCALE_LANES, j // SCALE_LANES
        kind = str(kinds[j])
        vid = f"{kind}{counts[kind]}"
        counts[kind] += 1
        vehicle = {"id": vid, "kind": kind, "x": 50.0 + slot * SCALE_SPACING + float(rng.uniform(-2.0, 2.0)),
                   "y": 4.0 * lane, "heading": 0.0, "speed": float(rng.uniform(*SCALE_SPEEDS)),
                   "lane": ["a", "b", lane]}
        if kind == "cav":
            vehicle["target_speed"] = 25.0
        vehicles.append(vehicle)
    actions = {v["id"]: int(rng.integers(0, 5)) for v in vehicles if v["kind"] == "cav"}
    return {"schema": "shieldpis.scene/1", "road": {"lanes": lanes, "obstacles": []}, "vehicles": vehicles,
            "actions": actions, "meta": {"bench": "scale", "n": n, "seed": seed, "road_length": length}}


def scale_scene(n: int, seed: int = 0):
    """:func:`scale_scene_dict` as a :class:`~shieldpis.Scene`. Scenes above the declared size limits
    (``shieldpis.scene.MAX_VEHICLES``, ``MAX_CAVS``) are built all the same: measuring them is the point."""
    from unittest import mock

    import shieldpis.scene as scene_module

    with mock.patch.object(scene_module, "_check_size", lambda n_vehicles, n_cavs: None):
        return scene_module.Scene.from_dict(scale_scene_dict(n, seed))


def _slope(ns, ts) -> float | None:
    """Least-squares slope of log t over log N (the growth exponent), None with fewer than two sizes."""
    pts = [(np.log(n), np.log(t)) for n, t in zip(ns, ts) if t and t > 0]
    if len(pts) < 2:
        return None
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def bench_scale(sizes=SCALE_SIZES, scenes: int = 3, repeats: int = 1, seed: int = 0, shields=SCALE_SHIELDS,
                max_seconds: float = 30.0, progress=None) -> dict:
    """``shieldpis bench scale``: every shield's decision time on :func:`scale_scene` for each N (CAVs and HVs
    each), ``scenes`` seeded scenes x ``repeats`` runs, the shields interleaved on each scene so that machine
    noise hits them alike. A shield whose median at some N exceeds ``max_seconds``, or would at the next N if
    its time grew as N^2 (each candidate of each CAV a roll-out of the whole road), is not run at larger N
    (reported as skipped, with the reason)."""
    from shieldpis.shields import make_shield

    out = {"sizes": list(sizes), "scenes": scenes, "repeats": repeats, "seed": seed, "lanes": SCALE_LANES,
           "spacing_m": SCALE_SPACING, "shields": {name: {} for name in shields}, "skipped": {}, "road_m": {}}
    stopped: dict[str, str] = {}
    warm = scale_scene(4, seed + 10_000)
    for name in shields:  # imports, the compiled kernel's tables, python-fcl: not part of a decision's time
        make_shield(name).correct(warm, warm.actions)
    for n in sizes:
        samples = {name: [] for name in shields if name not in stopped}
        if not samples:
            break
        built = {name: make_shield(name) for name in samples}  # one shield per N: each keeps its own state
        for k in range(scenes):
            scene = scale_scene(n, seed + k)
            out["road_m"][str(n)] = scene.meta["road_length"]
            names = list(samples)
            for r in range(repeats):
                shift = (k * repeats + r) % len(names)
                for name in names[shift:] + names[:shift]:
                    t = time.perf_counter()
                    built[name].correct(scene, scene.actions)
                    samples[name].append(time.perf_counter() - t)
                    if progress:
                        progress(n, name, samples[name][-1])
        for name, ts in samples.items():
            ms = 1000 * np.asarray(ts)
            out["shields"][name][str(n)] = {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
                                            "runs": len(ts)}
            later = [m for m in sizes if m > n]
            projected = np.median(ms) / 1000 * (later[0] / n) ** 2 if later else 0.0  # growth as measured before
            if np.median(ms) > 1000 * max_seconds or projected > max_seconds:
                stopped[name] = (f"median {np.median(ms) / 1000:.1f} s at N = {n}; at N = {later[0] if later else n} "
                                 f"about {projected:.0f} s if it grows as N^2 > {max_seconds:g} s")
        for name, why in stopped.items():
            out["skipped"].setdefault(name, why)
    for name, per_n in out["shields"].items():
        ns = [int(n) for n in per_n]
        per_n_list = [per_n[str(n)]["median_ms"] for n in ns]
        out["shields"][name] = {"by_n": per_n, "exponent": _slope(ns, per_n_list),
                                "t100_over_t10": (per_n["100"]["median_ms"] / per_n["10"]["median_ms"]
                                                  if "100" in per_n and "10" in per_n else None)}
    sem = out["shields"].get("sem", {}).get("by_n", {})
    fcl = out["shields"].get("fcl", {}).get("by_n", {})
    out["fcl_over_sem"] = {n: fcl[n]["median_ms"] / sem[n]["median_ms"] for n in fcl if n in sem}
    return out


def format_scale(figures: dict) -> list[str]:
    sizes = [str(n) for n in figures["sizes"]]
    roads = ", ".join(f"{figures['road_m'][n] / 1000:g} km at N = {n}" for n in sizes if n in figures["road_m"])
    lines = [f"shieldpis bench scale: N CAVs + N HVs on a straight {figures['lanes']}-lane road ({roads}), "
             f"{figures['spacing_m']:g} m apart per lane at 22-28 m/s, random proposals; {figures['scenes']} scene(s) "
             f"x {figures['repeats']} run(s) per N, shields interleaved; median / p99 decision time [ms]",
             f"{'shield':<8}" + "".join(f"{'N=' + n:>20}" for n in sizes) + f"{'exponent':>10}{'t100/t10':>10}"]
    for name, fig in figures["shields"].items():
        cells = []
        for n in sizes:
            s = fig["by_n"].get(n)
            cells.append(f"{s['median_ms']:>10.1f} / {s['p99_ms']:<7.1f}" if s else f"{'skipped':>20}")
        exp = f"{fig['exponent']:.2f}" if fig["exponent"] is not None else "-"
        ratio = f"{fig['t100_over_t10']:.1f}" if fig["t100_over_t10"] is not None else "-"
        lines.append(f"{name:<8}" + "".join(cells) + f"{exp:>10}{ratio:>10}")
    if figures["fcl_over_sem"]:
        lines.append("fcl / sem (median): " + "  ".join(f"N={n}: {r:.2f}x" for n, r in figures["fcl_over_sem"].items()))
    for name, why in figures["skipped"].items():
        lines.append(f"{name}: larger N skipped ({why})")
    return lines
