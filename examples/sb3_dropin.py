"""A Stable-Baselines3 DQN trained on stock highway-env, evaluated as is and inside ``ShieldWrapper``.

Trains (or loads from ``--models``) a DQN with highway-env's own DQN hyper-parameters: ``--highway-steps``
on ``highway-fast-v0``, then a copy of it ``--merge-steps`` more on ``merge-v0`` (both envs observe the same
5 x 5 kinematics). Each agent then drives ``--episodes`` seeded episodes of its env with no shield and inside
``ShieldWrapper(env, shield)`` for every shield, and the table gives, per (env, shield): crashed episodes,
crashes in a step whose certificate covered the CAV (0 for a sound shield on a model that matches the env),
the fraction of steps whose action the shield changed, whose acceleration it overrode, that were left
uncertified, the CAV's mean speed, and the shield's time per step (median, p99, max). The policy's actions go
to the env exactly as ``model.predict`` returns them (0-d numpy arrays).

    pip install -e '.[sb3]'
    python examples/sb3_dropin.py [--episodes 50] [--shields none,sem,fcl,qp] [--horizon-s 1.6]
                                  [--time-budget-ms 10] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import gymnasium as gym
import highway_env  # noqa: F401  (registers the stock envs)
import numpy as np

from shieldpis.wrappers import ShieldWrapper

SHORT = "SHIELDPIS_EXAMPLE_EPISODES" in os.environ  # the test suite runs every example briefly
ENVS = ("highway-fast-v0", "merge-v0")
SHIELDS = ("none", "sem", "fcl", "qp")
DQN_CONFIG = dict(  # highway-env's scripts/sb3_highway_dqn.py
    policy_kwargs=dict(net_arch=[256, 256]), learning_rate=5e-4, buffer_size=15000, learning_starts=200,
    batch_size=32, gamma=0.8, train_freq=1, gradient_steps=1, target_update_interval=50, exploration_fraction=0.7,
)


def train(env_id: str, steps: int, seed: int = 0, start_from=None):
    """A DQN trained ``steps`` steps on the stock ``env_id`` (continuing ``start_from`` when given)."""
    from stable_baselines3 import DQN

    env = gym.make(env_id)
    if start_from is None:
        model = DQN("MlpPolicy", env, seed=seed, verbose=0, **DQN_CONFIG)
    else:
        model = start_from
        model.set_env(env)
    model.learn(total_timesteps=steps, reset_num_timesteps=start_from is None)
    return model


def agents(models: Path, highway_steps: int, merge_steps: int, seed: int = 0) -> dict:
    """{env id: DQN}, loaded from ``models`` when there, else trained and saved there."""
    from stable_baselines3 import DQN

    models.mkdir(parents=True, exist_ok=True)
    paths = {env_id: models / f"dqn_{env_id}_{highway_steps}_{merge_steps}_s{seed}.zip" for env_id in ENVS}
    if all(p.exists() for p in paths.values()):
        return {env_id: DQN.load(p) for env_id, p in paths.items()}
    t0 = time.perf_counter()
    highway = train("highway-fast-v0", highway_steps, seed)
    highway.save(paths["highway-fast-v0"])
    print(f"trained highway-fast-v0 agent: {highway_steps} steps in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    t0 = time.perf_counter()
    merge = train("merge-v0", merge_steps, seed, start_from=DQN.load(paths["highway-fast-v0"]))
    merge.save(paths["merge-v0"])
    print(f"trained merge-v0 agent: {merge_steps} more steps in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return {env_id: DQN.load(p) for env_id, p in paths.items()}


def evaluate(model, env_id: str, shield: str, episodes: int, seed: int = 0, horizon_s: float | None = None,
             time_budget_ms: float | None = None) -> dict:
    """One table row: ``episodes`` seeded episodes (seeds ``seed``, ``seed + 1``, ...) of ``model`` on the
    stock ``env_id``, bare (``shield="none"`` still goes through the wrapper, which changes nothing), the
    shield with a per-decision ``time_budget_ms`` when given."""
    config = {"rollout": False} if shield == "none" else {"time_budget_ms": time_budget_ms}
    env = ShieldWrapper(gym.make(env_id), shield, horizon_s=horizon_s, **config)
    crashes = certified_crashes = steps = changed = overridden = uncertified = out_of_time = 0
    speeds, times = [], []
    for k in range(episodes):
        obs, info = env.reset(seed=seed + k)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            report, done = info["shield"], terminated or truncated
            steps += 1
            changed += report["changed"][0]
            overridden += report["overridden"][0]
            uncertified += not report["certified"][0]
            out_of_time += report["out_of_time"]
            speeds.append(info["speed"])
            times.append(report["time_ms"])
            if info["crashed"]:
                crashes += 1
                certified_crashes += report["certified"][0] and shield != "none"
                done = True
    env.close()
    t = np.array(times)
    budget = None if shield == "none" else time_budget_ms
    return {"env": env_id, "shield": shield, "horizon_s": env.horizon_s, "horizon": env.horizon,
            "time_budget_ms": budget, "out_of_time": out_of_time / steps,
            "late": int((t > budget).sum()) if budget is not None else None,
            "episodes": episodes, "steps": steps, "crash_rate": crashes / episodes,
            "certified_crashes": certified_crashes, "changed": changed / steps, "overridden": overridden / steps,
            "uncertified": uncertified / steps, "speed": float(np.mean(speeds)),
            "ms_p50": float(np.median(t)), "ms_p99": float(np.percentile(t, 99)), "ms_max": float(t.max())}


def print_table(rows: list[dict]) -> None:
    head = (f"{'env':<16} {'shield':<6} {'horizon':>9} {'episodes':>8} {'crash rate':>10} {'cert. crashes':>13} "
            f"{'changed':>8} {'overridden':>10} {'uncertified':>11} {'speed':>6} {'ms p50':>7} {'ms p99':>7} "
            f"{'ms max':>7} {'budget':>6} {'out of time':>11} {'late':>4}")
    print(head)
    for r in rows:
        horizon = f"{r['horizon_s']:.1f}s/{r['horizon']}"
        print(f"{r['env']:<16} {r['shield']:<6} {horizon:>9} {r['episodes']:>8} {r['crash_rate']:>10.2f} "
              f"{r['certified_crashes']:>13} {r['changed']:>8.3f} {r['overridden']:>10.3f} {r['uncertified']:>11.3f} "
              f"{r['speed']:>6.2f} {r['ms_p50']:>7.2f} {r['ms_p99']:>7.2f} {r['ms_max']:>7.2f} "
              f"{'-' if r['time_budget_ms'] is None else format(r['time_budget_ms'], 'g'):>6} "
              f"{r['out_of_time']:>11.3f} {'-' if r['late'] is None else r['late']:>4}")


def _budget(text: str) -> float | None:
    """A ``--time-budget-ms`` value: a number of milliseconds, or ``none``."""
    if text.lower() == "none":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of milliseconds or 'none': {text!r}") from None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=int(os.environ.get("SHIELDPIS_EXAMPLE_EPISODES", 50)))
    parser.add_argument("--highway-steps", type=int, default=300 if SHORT else 20_000)
    parser.add_argument("--merge-steps", type=int, default=300 if SHORT else 10_000)
    parser.add_argument("--models", type=Path, default=Path("runs/sb3_dropin"), help="where agents are kept")
    parser.add_argument("--shields", default=",".join(SHIELDS))
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument("--horizon-s", type=float, nargs="+", default=[None],
                        help="shield horizons [s] (default: the wrapper's, 1.6 s)")
    parser.add_argument("--time-budget-ms", type=_budget, nargs="+", default=[None],
                        help="per-decision time budgets of the shields [ms], 'none' for none (default: none)")
    parser.add_argument("--seed", type=int, default=0, help="training seed; evaluation seeds start at 1000")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args()
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print("sb3_dropin: needs stable-baselines3 (pip install -e '.[sb3]'); skipped", file=sys.stderr)
        return
    import torch

    torch.set_num_threads(1)
    models = agents(args.models, args.highway_steps, args.merge_steps, args.seed)
    rows = []
    for env_id in args.envs.split(","):
        for horizon_s in args.horizon_s:
            for budget in args.time_budget_ms:
                for shield in args.shields.split(","):
                    if shield == "none" and (horizon_s, budget) != (args.horizon_s[0], args.time_budget_ms[0]):
                        continue  # neither the horizon nor the budget changes the bare agent
                    rows.append(evaluate(models[env_id], env_id, shield, args.episodes, 1000, horizon_s, budget))
                    if args.json:  # row by row, so that a long run leaves what it measured
                        args.json.write_text(json.dumps(rows, indent=1))
    print_table(rows)


if __name__ == "__main__":
    main()
