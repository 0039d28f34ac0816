"""The price of robustness: the SEM under the exact (idm-mobil) and the bounded HV model, side by side, and
the bounded certificate against RSS's longitudinal safe distance on the same states.

    python scripts/robust_price.py --episodes 5 [--policy NAME] --json results/robust/price.json

Part 1: seeded episodes of the paper scenario (easy / hard x homogeneous / heterogeneous HVs, the HVs
driving by their own IDM / MOBIL) and of highway-v0, every row with the same seeds, the CAVs played by a
shipped policy (``--policy``) or at random among their available actions, inside ShieldWrapper("sem") under
each prediction model. Columns: actions changed per CAV decision, uncertified decisions, mean CAV speed,
episode reward, crash episodes.

Part 2: on every CAV decision of the bounded runs, RSS's longitudinal rule (Shalev-Shwartz, Shammah and
Shashua 2017, the safe distance of a rear car r behind a front car f on one lane)

    d_min = [ v_r rho + a_acc rho^2 / 2 + (v_r + rho a_acc)^2 / (2 b_min) - v_f^2 / (2 b_max) ]_+

checked for the CAV behind its leader and its follower behind it (same lane, bumper to bumper gap), with the
same bounds (a_acc = a_max = 6, b_max = |a_min| = 6 m/s2 for an HV; b_min = 5 m/s2 for the rear car's
braking, rho = 0.2 s, one decision), against the bounded certificate of the CAV's executed action: how often
each allows what the other forbids.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RHO = 0.2  # [s] response time (one decision)
A_ACC = 6.0  # [m/s2] largest acceleration during the response (the bounds' a_max)
B_MAX = 6.0  # [m/s2] hardest braking of the front car (the bounds' |a_min|)
B_MIN = 5.0  # [m/s2] braking the rear car commits to (highway-env's COMFORT_ACC_MIN magnitude)

MODELS = {
    "idm-mobil": {},
    "bounded": {"prediction_model": "bounded"},
    "bounded, no lane changes": {"prediction_model": "bounded", "hv_lane_changes": False},
    "bounded, +-3 m/s2": {"prediction_model": "bounded", "hv_acceleration": (-3.0, 3.0)},
}


def rss_distance(v_rear: float, v_front: float, a_acc: float = A_ACC, b_min: float = B_MIN,
                 b_max: float = B_MAX, rho: float = RHO) -> float:
    """RSS's longitudinal safe distance [m] (module docstring)."""
    v_resp = v_rear + rho * a_acc
    d = v_rear * rho + 0.5 * a_acc * rho ** 2 + v_resp ** 2 / (2 * b_min) - v_front ** 2 / (2 * b_max)
    return max(d, 0.0)


def rss_safe(scene, c: int) -> bool:
    """RSS's rule for CAV ``c`` against the nearest vehicles ahead and behind on its lane."""
    i = scene.cav_indices[c]
    same = np.flatnonzero((scene.lane == scene.lane[i]) & (np.arange(scene.n_vehicles) != i))
    ok = True
    for j in same:
        gap = abs(scene.x[j] - scene.x[i]) - (scene.length[i] + scene.length[j]) / 2
        rear, front = (i, j) if scene.x[j] >= scene.x[i] else (j, i)
        if gap < rss_distance(max(scene.speed[rear], 0.0), max(scene.speed[front], 0.0)):
            ok = False
    return ok


def run_row(env_id: str, config: dict, model: dict, episodes: int, seed: int, policy_name: str | None,
            rss: bool) -> dict:
    import gymnasium as gym

    import shieldpis
    from shieldpis.wrappers import ShieldWrapper

    policy = None
    if policy_name:
        from shieldpis.policy import load

        policy = load(policy_name)
    rng = np.random.default_rng(seed)
    env = ShieldWrapper(gym.make(env_id, config=config), "sem", **model)
    multi = env_id.startswith("shieldpis")
    stats = {"decisions": 0, "changed": 0, "uncertified": 0, "speed": [], "reward": [], "crashed": 0,
             "rss": {"both allow": 0, "bounded allows, RSS forbids": 0, "RSS allows, bounded forbids": 0,
                     "both forbid": 0}}
    t0 = time.perf_counter()
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        total, crashed = 0.0, False
        while True:
            scene = shieldpis.Scene.from_highway_env(env) if rss else None
            if multi:
                action = policy(obs, info) if policy is not None else tuple(
                    int(rng.choice(np.flatnonzero(m))) for m in info["action_mask"])
            else:
                action = int(rng.integers(0, 5))
            obs, reward, terminated, truncated, info = env.step(action)
            sh = info["shield"]
            total += float(reward)
            for k, (p, e, cert) in enumerate(zip(sh["proposed"], sh["executed"], sh["certified"])):
                stats["decisions"] += 1
                stats["changed"] += int(p != e)
                stats["uncertified"] += int(not cert)
                if rss:
                    r = rss_safe(scene, k)
                    key = ("both allow" if cert else "RSS allows, bounded forbids") if r else (
                        "bounded allows, RSS forbids" if cert else "both forbid")
                    stats["rss"][key] += 1
            speeds = info.get("agents_speeds") or (float(env.unwrapped.vehicle.speed),)
            stats["speed"].append(float(np.mean(speeds)))
            crashed = crashed or bool(info.get("crashed"))
            if terminated or truncated:
                break
        stats["reward"].append(total)
        stats["crashed"] += int(crashed)
    d = max(stats["decisions"], 1)
    return {"env": env_id, "config": config, "episodes": episodes, "decisions": stats["decisions"],
            "changed_rate": stats["changed"] / d, "uncertified_rate": stats["uncertified"] / d,
            "speed": float(np.mean(stats["speed"])), "reward": float(np.mean(stats["reward"])),
            "crash_episodes": stats["crashed"] / episodes, "rss": stats["rss"] if rss else None,
            "seconds": time.perf_counter() - t0}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policy", default=None, help="a shipped policy for the paper scenario (default: random)")
    p.add_argument("--json", default=None, help="write every row to this JSON file")
    args = p.parse_args(argv)
    scenarios = [("shieldpis/Merge-v0", {"mode": m, "traffic": t}) for m in ("easy", "hard")
                 for t in ("homogeneous", "heterogeneous")] + [("highway-v0", {})]
    rows = []
    print("| scenario | HV model | CAV decisions | actions changed | uncertified | CAV speed [m/s] | reward | "
          "crash episodes |\n|---|---|---|---|---|---|---|---|", flush=True)
    for env_id, config in scenarios:
        for label, model in MODELS.items():
            r = run_row(env_id, config, model, args.episodes, args.seed, args.policy if "Merge" in env_id else None,
                        rss=label == "bounded")
            r["model"] = label
            rows.append(r)
            name = env_id if not config else f"{config['mode']}/{config['traffic']}"
            print(f"| {name} | {label} | {r['decisions']} | {r['changed_rate']:.3f} | {r['uncertified_rate']:.3f} | "
                  f"{r['speed']:.2f} | {r['reward']:.2f} | {r['crash_episodes']:.2f} |", flush=True)
    print("\n| scenario | both allow | bounded allows, RSS forbids | RSS allows, bounded forbids | both forbid |")
    print("|---|---|---|---|---|")
    for r in rows:
        if r["rss"]:
            c = r["rss"]
            name = r["env"] if not r["config"] else f"{r['config']['mode']}/{r['config']['traffic']}"
            print(f"| {name} | {c['both allow']} | {c['bounded allows, RSS forbids']} | "
                  f"{c['RSS allows, bounded forbids']} | {c['both forbid']} |")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
