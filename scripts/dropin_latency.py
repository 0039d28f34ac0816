"""Per-decision latency of every shield on stock envs, by CPU time and wall-clock time, with and without a
time budget: the drop-in agents of ``examples/sb3_dropin.py`` (loaded from ``--models``, trained there when
missing) drive seeded episodes inside ``ShieldWrapper``; around every ``shield.correct`` the thread's CPU time
and the wall-clock time are taken.

    python scripts/dropin_latency.py [--episodes 20] [--budgets none,10] [--json results/dropin/latency.json]

Prints one row per (env, shield, budget): decisions, CPU and wall p50 / p99 / max [ms], the decisions that ran
out of budget (``out_of_time``), those that overran it (``late``), crashed episodes and crashes in a certified
step. The first decision of every episode is included (the wrapper's ``reset`` prepares the shield's
workspaces, so it pays no set-up).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gymnasium as gym
import highway_env  # noqa: F401
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

from sb3_dropin import ENVS, agents  # noqa: E402

from shieldpis.wrappers import ShieldWrapper  # noqa: E402


def measure(model, env_id: str, shield: str, budget: float | None, episodes: int, seed: int = 1000) -> dict:
    env = ShieldWrapper(gym.make(env_id), shield, time_budget_ms=budget)
    inner, cpu, wall = env.shield.correct, [], []

    def timed(scene, *args, **kwargs):
        c0, w0 = time.thread_time(), time.perf_counter()
        result = inner(scene, *args, **kwargs)
        cpu.append(1000 * (time.thread_time() - c0))
        wall.append(1000 * (time.perf_counter() - w0))
        return result

    env.shield.correct = timed
    crashes = certified_crashes = out_of_time = 0
    for k in range(episodes):
        obs, info = env.reset(seed=seed + k)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            out_of_time += info["shield"]["out_of_time"]
            if info["crashed"]:
                crashes += 1
                certified_crashes += bool(info["shield"]["certified"][0])
                done = True
    env.close()
    c, w = np.array(cpu), np.array(wall)
    return {"env": env_id, "shield": shield, "time_budget_ms": budget, "episodes": episodes, "decisions": len(c),
            "cpu_p50": float(np.median(c)), "cpu_p99": float(np.percentile(c, 99)), "cpu_max": float(c.max()),
            "wall_p50": float(np.median(w)), "wall_p99": float(np.percentile(w, 99)), "wall_max": float(w.max()),
            "out_of_time": out_of_time, "late": None if budget is None else int((w > budget).sum()),
            "crash_rate": crashes / episodes, "certified_crashes": certified_crashes}


def print_rows(rows: list[dict]) -> None:
    print(f"{'env':<16} {'shield':<6} {'budget':>6} {'decisions':>9} {'cpu p50':>7} {'cpu p99':>7} {'cpu max':>7} "
          f"{'wall p50':>8} {'wall p99':>8} {'wall max':>8} {'out of time':>11} {'late':>4} {'crash':>5} "
          f"{'cert. crash':>11}")
    for r in rows:
        budget = "-" if r["time_budget_ms"] is None else format(r["time_budget_ms"], "g")
        late = "-" if r["late"] is None else r["late"]
        print(f"{r['env']:<16} {r['shield']:<6} {budget:>6} {r['decisions']:>9} {r['cpu_p50']:>7.2f} "
              f"{r['cpu_p99']:>7.2f} {r['cpu_max']:>7.1f} {r['wall_p50']:>8.2f} {r['wall_p99']:>8.2f} "
              f"{r['wall_max']:>8.1f} {r['out_of_time']:>11} {late:>4} {r['crash_rate']:>5.2f} "
              f"{r['certified_crashes']:>11}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument("--shields", default="sem,fcl,qp")
    parser.add_argument("--budgets", default="none,10", help="time budgets [ms], 'none' for no budget")
    parser.add_argument("--models", type=Path, default=Path("runs/sb3_dropin"))
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    models = agents(args.models, 20_000, 10_000, 0)
    budgets = [None if b == "none" else float(b) for b in args.budgets.split(",")]
    rows = []
    for env_id in args.envs.split(","):
        for shield in args.shields.split(","):
            for budget in budgets:
                rows.append(measure(models[env_id], env_id, shield, budget, args.episodes))
                print(f"dropin_latency: {env_id} {shield} budget {budget}: done", file=sys.stderr, flush=True)
                if args.json:
                    args.json.parent.mkdir(parents=True, exist_ok=True)
                    args.json.write_text(json.dumps(rows, indent=1) + "\n")
    print_rows(rows)


if __name__ == "__main__":
    main()
