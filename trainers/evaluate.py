"""Evaluate a trained run on the reference env: with and without the shield, deterministic and stochastic.

    python -m trainers.evaluate runs/pis                 # 30 test episodes, seeds 0, 20, ..., 580
    python -m trainers.evaluate runs/pis --episodes 2    # quick look
    python -m trainers.evaluate t1-mappo-pis-hard-s0     # a shipped policy (python -m trainers.policy list)

Writes ``RUN/eval/``: ``results.md`` (the table), ``results.json`` (every number), ``pet_box.png`` (PET box
plots), ``tms_contour.png`` (the macro analysis' virtual-coil time-mean speed). The shield of the "with"
conditions is the run's own (``sem`` for a run trained without one).

Metrics, first as the paper's released code computes them (``evaluation``), then clean versions:

- **evaluation reward**: per episode the sum over decisions of the env's scalar reward (mean CAV reward,
  unscaled, no intervention penalty); mean and std over episodes;
- **collision rate (as coded)**: per episode (sum over decisions of the number of road vehicles, CAVs and
  HVs, that are crashed) / decisions; mean over episodes;
- **mean CAV speed** [m/s]: per episode the mean over decisions of ``info["average_speed"]``; mean over episodes;
- **PET (as coded)** [decisions]: for every decision and every ordered pair (v1, v2) of road vehicles within
  (L1 + L2) / 2 = 5 m of each other: the first time this happens for v2 sets v2's mark to the decision,
  later ones append (decision - mark). Not a post-encroachment time (see ``docs/training.md``);
- **crash episodes** (clean): the fraction of episodes in which a CAV crashed;
- **PET** [s] (clean): for every merge (a vehicle whose lane changes from the merge lane to the main line,
  at decision k, at x_m): the post-encroachment time at the point x_m on the main line against its nearest
  main-line leader (time the merging vehicle arrives, t_m = k * 0.2 s, minus the time the leader's rear
  passed x_m) and its nearest main-line follower (time the follower's front reaches x_m minus the time the
  merging vehicle's rear passed it); the smaller of the two, 0 when the two occupied x_m at the same time;
  crossing times linearly interpolated between decisions; a follower that never reaches x_m in the episode
  gives no sample.

Macro analysis (as the released code's ``evaluation_macro``): one 150-decision run from seed 0 with the
shielded deterministic policy, IDM vehicles spawned with probability 0.6 per decision (main line at
x = 10 + N(0, 1) m or ramp at x = 5 + N(0, 1) m, speed 26 + N(0, 1.5) m/s, skipped within 15 m of any
vehicle; HVs removed past the road's end), virtual coils at x = 325, 350, ..., 450 m record the speed of
every vehicle within 5 m; the plotted time-mean speed at decision k is the mean of all samples of that coil
up to k (as coded), drawn from decision 55 on.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch

from trainers.nets import Actor
from trainers.rollouts import Encoder, make_env
from trainers.train import env_spec, load_checkpoint, load_run_config

DECISION_S = 0.2  # [s] one decision (5 Hz)
PET_DISTANCE = 5.0  # [m] (L1 + L2) / 2 of the released code's PET
MERGE_LANE = ("b", "c", 1)
MAIN_LANES = {("a", "b", 0), ("b", "c", 0), ("c", "d", 0)}
COILS = (325.0, 350.0, 375.0, 400.0, 425.0, 450.0)  # [m]
COIL_HALF_WIDTH = 5.0  # [m]
MACRO_STEPS, MACRO_DISCARD = 150, 55  # [decisions]
SPAWN_PROB, SPAWN_GAP, ROAD_END = 0.6, 15.0, 520.0  # [-], [m], [m]


class Policy:
    """The run's actor on one env: ``act(env, obs, info, result) -> actions`` (deterministic: argmax)."""

    def __init__(self, actor: Actor, spec, deterministic: bool, seed: int) -> None:
        self.actor, self.encode, self.deterministic = actor, Encoder(spec), deterministic
        self.rng = np.random.default_rng(seed)

    @torch.no_grad()
    def act(self, env, obs, info, result) -> tuple[int, ...]:
        cur = self.encode(env, obs, result)
        n = len(obs)
        avail = np.ones((len(cur["active"]), 5), np.float32)
        avail[:n] = info["action_mask"]
        logits = self.actor(torch.from_numpy(cur["obs"]), torch.from_numpy(avail)).numpy()[:n]
        if self.deterministic:
            return tuple(int(a) for a in logits.argmax(axis=-1))
        from trainers.nets import sample_masked
        return tuple(int(a) for a in sample_masked(logits, self.rng)[0])


def run_episode(env, policy: Policy, seed: int) -> dict:
    """One test episode; the trace needed by every metric."""
    obs, info = env.reset(seed=seed)
    road = env.unwrapped.road
    vehicles = list(road.vehicles)
    result = None
    rewards, crashed_counts, speeds, interventions, decisions = [], [], [], 0, 0
    trace = [_snapshot(vehicles)]
    cav_crash = False
    while True:
        actions = policy.act(env, obs, info, result)
        obs, reward, terminated, truncated, info = env.step(actions)
        result = getattr(env, "last_result", None)
        sh = info.get("shield")
        if sh is not None:
            interventions += int(sum(sh["intervened"]))
        decisions += len(actions)
        rewards.append(float(reward))
        crashed_counts.append(sum(bool(v.crashed) for v in road.vehicles))
        speeds.append(float(info["average_speed"]))
        trace.append(_snapshot(vehicles))
        cav_crash = cav_crash or bool(info["crashed"])
        if terminated or truncated:
            break
    return {"reward": float(np.sum(rewards)), "steps": len(rewards),
            "collision_rate_code": float(np.sum(crashed_counts) / len(rewards)),
            "speed": float(np.mean(speeds)), "crashed": cav_crash,
            "intervention_rate": interventions / max(decisions, 1),
            "pet_code": pet_as_coded(trace), "pet": pet_true(trace, [v.LENGTH for v in vehicles])}


def _snapshot(vehicles) -> list[tuple[float, float, tuple]]:
    return [(float(v.position[0]), float(v.position[1]), tuple(v.lane_index)) for v in vehicles]


def pet_as_coded(trace) -> list[int]:
    """The released code's "PET" samples [decisions] (see the module docstring), over decisions 1..T."""
    n = len(trace[0])
    crossed = [None] * n
    out = []
    for step, snap in enumerate(trace[1:], start=1):
        xy = np.array([(x, y) for x, y, _ in snap])
        for i in range(n):
            for j in range(n):
                if i == j:
                    continue
                near = np.hypot(*(xy[i] - xy[j])) < PET_DISTANCE
                if crossed[j] is None and near:
                    crossed[j] = step
                elif crossed[j] is not None and near:
                    out.append(step - crossed[j])
    return out


def _crossing_time(xs: np.ndarray, level: float) -> float | None:
    """First time [s] at which the sampled track ``xs`` (one per decision) reaches ``level``, interpolated."""
    xs = np.maximum.accumulate(xs)
    if xs[-1] < level:
        return None
    if xs[0] >= level:
        return 0.0
    k = int(np.argmax(xs >= level))
    frac = (level - xs[k - 1]) / (xs[k] - xs[k - 1]) if xs[k] > xs[k - 1] else 0.0
    return (k - 1 + frac) * DECISION_S


def pet_true(trace, lengths) -> list[float]:
    """Post-encroachment times [s] of the merges of an episode (see the module docstring)."""
    xs = np.array([[x for x, _, _ in snap] for snap in trace])  # (T + 1, V)
    lanes = [[lane for _, _, lane in snap] for snap in trace]
    out = []
    for k in range(1, len(trace)):
        for m in range(xs.shape[1]):
            if not (lanes[k - 1][m] == MERGE_LANE and lanes[k][m] in MAIN_LANES):
                continue
            x_m, t_m = xs[k, m], k * DECISION_S
            others = [o for o in range(xs.shape[1]) if o != m and lanes[k][o] in MAIN_LANES]
            pets = []
            ahead = [o for o in others if xs[k, o] >= x_m]
            behind = [o for o in others if xs[k, o] < x_m]
            if ahead:
                lead = min(ahead, key=lambda o: xs[k, o])
                t_exit = _crossing_time(xs[:, lead] - lengths[lead] / 2, x_m)
                if t_exit is not None:
                    pets.append(max(t_m - t_exit, 0.0))
            if behind:
                follow = max(behind, key=lambda o: xs[k, o])
                t_leave = _crossing_time(xs[:, m] - lengths[m] / 2, x_m)
                t_arrive = _crossing_time(xs[:, follow] + lengths[follow] / 2, x_m)
                if t_leave is not None and t_arrive is not None:
                    pets.append(max(t_arrive - t_leave, 0.0))
            if pets:
                out.append(float(min(pets)))
    return out


def summarise(episodes: list[dict]) -> dict:
    rewards = [e["reward"] for e in episodes]
    pet_code = [p for e in episodes for p in e["pet_code"]]
    pet = [p for e in episodes for p in e["pet"]]
    return {
        "episodes": len(episodes),
        "reward_mean": float(np.mean(rewards)), "reward_std": float(np.std(rewards)),
        "collision_rate_code": float(np.mean([e["collision_rate_code"] for e in episodes])),
        "crash_episodes": float(np.mean([e["crashed"] for e in episodes])),
        "speed": float(np.mean([e["speed"] for e in episodes])),
        "intervention_rate": float(np.mean([e["intervention_rate"] for e in episodes])),
        "pet_code_mean": float(np.mean(pet_code)) if pet_code else None,
        "pet_mean_s": float(np.mean(pet)) if pet else None,
        "pet_median_s": float(np.median(pet)) if pet else None,
        "pet_samples": len(pet),
        "pet_code": pet_code, "pet": pet,
    }


def macro_tms(env, policy: Policy, seed: int = 0, steps: int = MACRO_STEPS) -> np.ndarray:
    """Time-mean speed [m/s] per coil and decision ``(len(COILS), steps)`` (cumulative mean, as coded)."""
    from highway_env.vehicle.behavior import IDMVehicle

    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    result = None
    samples = [[] for _ in COILS]
    tms = np.zeros((len(COILS), steps))
    episode = 0
    for k in range(steps):
        actions = policy.act(env, obs, info, result)
        obs, _, terminated, truncated, info = env.step(actions)
        result = getattr(env, "last_result", None)
        base = env.unwrapped
        road = base.road
        for c, coil in enumerate(COILS):
            samples[c] += [float(v.speed) for v in road.vehicles if abs(v.position[0] - coil) < COIL_HALF_WIDTH]
            tms[c, k] = np.mean(samples[c]) if samples[c] else 0.0
        if terminated or truncated:
            episode += 1
            obs, info = env.reset(seed=seed + episode)
            result = None
            continue
        cavs = {id(v) for v in base.controlled_vehicles}
        road.vehicles = [v for v in road.vehicles if id(v) in cavs or v.position[0] <= ROAD_END]
        if rng.random() < SPAWN_PROB:
            on_ramp = rng.random() < 0.5
            lane_index = ("j", "k", 0) if on_ramp else ("a", "b", 0)
            x = (5.0 if on_ramp else 10.0) + rng.normal(0.0, 1.0)
            speed = 26.0 + rng.normal(0.0, 1.5)
            lane = road.network.get_lane(lane_index)
            pos = lane.position(x, 0.0)
            if all(np.linalg.norm(v.position - pos) >= SPAWN_GAP for v in road.vehicles):
                road.vehicles.append(IDMVehicle(road, pos, heading=lane.heading_at(x), speed=speed))
    return tms


def _plots(out: Path, results: dict, tms: np.ndarray | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, key, label in ((axes[0], "pet", "PET [s] (post-encroachment time at merges)"),
                           (axes[1], "pet_code", "released code's 'PET' [decisions]")):
        data = [results[n][key] or [np.nan] for n in names]
        ax.boxplot(data, tick_labels=names, showfliers=False)
        ax.set_ylabel(label)
        ax.tick_params(axis="x", rotation=20)
    fig.tight_layout()
    fig.savefig(out / "pet_box.png", dpi=100)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 4))
    if tms is not None:
        steps = np.arange(MACRO_DISCARD, tms.shape[1])
        cs = ax.contourf(steps, COILS, tms[:, MACRO_DISCARD:], levels=np.arange(12, 30, 2), extend="both")
        fig.colorbar(cs, ax=ax, label="TMS [m/s] (cumulative mean)")
    ax.set_xlabel("decision")
    ax.set_ylabel("coil position x [m]")
    fig.tight_layout()
    fig.savefig(out / "tms_contour.png", dpi=100)
    plt.close(fig)


def _table(results: dict) -> str:
    def f(x, fmt="{:.3f}"):
        return "-" if x is None else fmt.format(x)

    lines = ["| condition | episodes | eval reward | collision rate (code) | crash episodes | mean CAV speed [m/s] "
             "| PET code [decisions] | PET mean [s] (n) | intervention rate |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['episodes']} | {r['reward_mean']:.2f} ± {r['reward_std']:.2f} | "
                     f"{r['collision_rate_code']:.4f} | {r['crash_episodes']:.3f} | {r['speed']:.2f} | "
                     f"{f(r['pet_code_mean'], '{:.2f}')} | {f(r['pet_mean_s'], '{:.2f}')} ({r['pet_samples']}) | "
                     f"{r['intervention_rate']:.4f} |")
    return "\n".join(lines) + "\n"


def _source(run: str | Path):
    """(run folder or policy folder, its TrainConfig, the actor's weights, where eval/ goes) for a run folder
    (its last checkpoint) or a shipped policy (a name from ``python -m trainers.policy list``, or its folder:
    the table goes to ``runs/eval/<name>/``)."""
    from trainers.config import TrainConfig

    path = Path(run)
    if (path / "config.json").is_file():
        state = load_checkpoint(path)
        return path, load_run_config(path).resolved(), state["learner"]["actor"], path / "eval"
    from shieldpis.policy import read

    try:
        name, weights, meta = read(run)
    except ValueError:
        raise ValueError(f"run: {run} is neither a run folder (config.json) nor a shipped policy") from None
    cfg = TrainConfig(algo=meta["algo"], mode=meta["mode"], traffic=meta["traffic"], seed=meta["seed"],
                      shield=meta["shield"], intents=meta["intents"], agent_id=meta["agent_id"],
                      hidden=list(meta["hidden"]), safety_distance=float(meta.get("safety_distance", 0.0)))
    weights = {k: torch.from_numpy(v) for k, v in weights.items()}
    return path, cfg.resolved(), weights, Path("runs") / "eval" / name


def evaluate(run: str | Path, episodes: int = 30, macro: bool = True, macro_steps: int = MACRO_STEPS) -> dict:
    """Evaluate ``run`` (its last checkpoint); writes ``RUN/eval/`` and returns the summaries by condition."""
    if macro and macro_steps < MACRO_DISCARD + 2:
        raise ValueError(f"macro_steps: must be at least {MACRO_DISCARD + 2}, got {macro_steps}")
    torch.set_num_threads(1)
    run, cfg, actor_state, out = _source(run)
    spec = dataclasses.replace(env_spec(cfg), sim="reference")
    actor = Actor(spec.obs_dim, spec.hidden)
    actor.load_state_dict(actor_state)
    actor.eval()
    shield = cfg.shield if cfg.shield not in ("off", "none") else "sem"
    seeds = [20 * i for i in range(episodes)]
    results, tms = {}, None
    for shield_name in (shield, "off"):
        cond_spec = dataclasses.replace(spec, shield=shield_name,
                                        shield_config=spec.shield_config if shield_name == cfg.shield else {})
        env = make_env(cond_spec, 0)
        for deterministic in (True, False):
            name = f"{'shield ' + shield_name if shield_name != 'off' else 'no shield'}, " \
                   f"{'deterministic' if deterministic else 'stochastic'}"
            eps = [run_episode(env, Policy(actor, cond_spec, deterministic, s), s) for s in seeds]
            results[name] = summarise(eps)
        if macro and shield_name != "off":
            macro_env = make_env(dataclasses.replace(cond_spec, duration=macro_steps), 0)
            tms = macro_tms(macro_env, Policy(actor, cond_spec, True, 0), steps=macro_steps)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps({"run": str(run), "seeds": seeds, "results": results,
                                                  "tms": None if tms is None else tms.tolist(),
                                                  "coils": COILS}, indent=1))
    (out / "results.md").write_text(_table(results))
    _plots(out, results, tms)
    return results


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def main(argv: list[str] | None = None) -> int:
    p = _Parser(prog="python -m trainers.evaluate", description="Evaluate a run on the reference env.")
    p.add_argument("run", help="run folder (config.json and checkpoints/) or a shipped policy's name")
    p.add_argument("--episodes", type=int, default=30, help="test episodes (seeds 0, 20, 40, ...)")
    p.add_argument("--no-macro", action="store_true", help="skip the virtual-coil macro analysis")
    p.add_argument("--macro-steps", type=int, default=MACRO_STEPS, help="decisions of the macro run (from 57)")
    args = p.parse_args(argv)
    try:
        if args.episodes < 1:
            raise ValueError(f"episodes: must be a positive integer, got {args.episodes}")
        results = evaluate(args.run, args.episodes, macro=not args.no_macro, macro_steps=args.macro_steps)
    except ValueError as err:
        sys.stderr.write(f"evaluate: error: {err}\n")
        return 2
    sys.stdout.write(_table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
