"""Drop a shield into policies that know nothing of shields, on highway-env's merge-v0 and our hard mode.

Two policies: a scripted aggressive one (always FASTER, and LANE_LEFT as soon as it is available) and a
random one (uniform over the actions). Each runs with and without ``ShieldWrapper(env, "sem")``; the table
gives the fraction of episodes that end in a crash.

    python examples/dropin_shield.py [--episodes 20]
"""

import argparse
import os

import gymnasium as gym
import highway_env  # noqa: F401  (registers merge-v0)
import numpy as np

import shieldpis
from shieldpis.wrappers import ShieldWrapper

ENVS = {"merge-v0": ("merge-v0", {}), "ours-hard": (shieldpis.ENV_ID, {"mode": "hard"})}


def aggressive(env, rng):
    """FASTER, or LANE_LEFT when the lane change is available, for every controlled vehicle."""
    base = env.unwrapped
    codes = []
    for vehicle in base.controlled_vehicles:
        left = base.road.network.side_lanes(vehicle.lane_index)
        can_merge = any(lane[2] < vehicle.lane_index[2]
                        and base.road.network.get_lane(lane).is_reachable_from(vehicle.position) for lane in left)
        codes.append(0 if can_merge else 3)
    return codes


def random_policy(env, rng):
    return [int(rng.integers(0, 5)) for _ in env.unwrapped.controlled_vehicles]


def crash_fraction(env_name, policy, shielded, episodes, seed=0):
    env_id, config = ENVS[env_name]
    env = gym.make(env_id, config=config)
    if shielded:
        env = ShieldWrapper(env, "sem")
    multi = isinstance(env.action_space, gym.spaces.Tuple)
    rng = np.random.default_rng(seed)
    crashes = 0
    for k in range(episodes):
        env.reset(seed=seed + k)
        for _ in range(100):
            codes = policy(env, rng)
            _, _, terminated, truncated, info = env.step(tuple(codes) if multi else codes[0])
            if terminated or truncated:
                break
        crashes += any(v.crashed for v in env.unwrapped.controlled_vehicles)
    env.close()
    return crashes / episodes


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=int(os.environ.get("SHIELDPIS_EXAMPLE_EPISODES", 20)))
    args = parser.parse_args()
    print(f"fraction of episodes with a crash ({args.episodes} seeded episodes per cell)")
    print(f"{'env':<10} {'policy':<11} {'no shield':>10} {'sem':>10}")
    for env_name in ENVS:
        for name, policy in (("aggressive", aggressive), ("random", random_policy)):
            plain = crash_fraction(env_name, policy, False, args.episodes)
            shielded = crash_fraction(env_name, policy, True, args.episodes)
            print(f"{env_name:<10} {name:<11} {plain:>10.2f} {shielded:>10.2f}")


if __name__ == "__main__":
    main()
