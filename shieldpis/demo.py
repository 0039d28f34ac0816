"""The main job of ``make demo``: the paper scenario with and without a shield, as a table.

Each CAV picks, at every decision, a uniformly random action among those available to it (its own action
mask), from a generator seeded with the batch seed; episode ``k`` is ``reset(seed=seed + k)``. Every row
runs the same seeds, with the env wrapped in the row's shield (``none``: unwrapped).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np


@dataclass
class BatchResult:
    label: str
    episodes: int
    decisions: int
    crashed_episodes: int
    mean_cav_speed: float  # [m/s] over every CAV at every decision
    seconds: float  # env.reset + env.step wall time
    shield: str = "none"
    interventions: int = 0  # decisions where the shield changed some action
    uncertified: int = 0  # decisions where some CAV was not certified

    @property
    def collision_rate(self) -> float:
        """Fraction of episodes in which a CAV crashed."""
        return self.crashed_episodes / max(self.episodes, 1)

    @property
    def steps_per_second(self) -> float:
        return self.decisions / self.seconds if self.seconds > 0 else float("nan")


def _progress(total: int, desc: str, enabled: bool):
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm comes with the `train` extra; without it, no bar
        tqdm = None
    if tqdm is None or not enabled or not sys.stderr.isatty():
        return None
    return tqdm(total=total, desc=desc, unit="ep", leave=False, file=sys.stderr)


def run_random_batch(mode: str = "hard", traffic: str = "homogeneous", episodes: int = 20, seed: int = 0,
                     progress: bool = True, shield: str = "none") -> BatchResult:
    """Run ``episodes`` seeded episodes of ``shieldpis/Merge-v0`` with random available CAV actions."""
    import gymnasium as gym

    import shieldpis  # noqa: F401  (registers the env)
    from shieldpis.wrappers import ShieldWrapper

    env = gym.make("shieldpis/Merge-v0", config={"mode": mode, "traffic": traffic})
    if shield != "none":
        env = ShieldWrapper(env, shield)
    rng = np.random.default_rng(seed)
    decisions = crashed_episodes = interventions = uncertified = 0
    speeds: list[float] = []
    bar = _progress(episodes, f"{mode}/{traffic} {shield}", progress)
    start = time.perf_counter()
    for k in range(episodes):
        _, info = env.reset(seed=seed + k)
        crashed = False
        while True:
            masks = info["action_mask"]
            action = tuple(int(rng.choice(np.flatnonzero(m))) for m in masks)
            _, _, terminated, truncated, info = env.step(action)
            decisions += 1
            if "shield" in info:
                interventions += any(info["shield"]["intervened"])
                uncertified += not info["shield"]["all_certified"]
            speeds.extend(float(s) for s in info["agents_speeds"])
            crashed = crashed or any(info["agents_crashed"])
            if terminated or truncated:
                break
        crashed_episodes += crashed
        if bar is not None:
            bar.update(1)
    seconds = time.perf_counter() - start
    if bar is not None:
        bar.close()
    env.close()
    return BatchResult(f"{mode}/{traffic}", episodes, decisions, crashed_episodes,
                       float(np.mean(speeds)) if speeds else float("nan"), seconds, shield, interventions, uncertified)


def format_table(results: list[BatchResult], policy: str = "random") -> str:
    header = f"{'scenario':<20} {'policy':<7} {'shield':<7} {'episodes':>8} {'decisions':>9} " \
             f"{'collision rate':>14} {'mean CAV speed [m/s]':>20} {'interventions':>13} {'uncertified':>11} " \
             f"{'steps/s':>8}"
    lines = [header, "-" * len(header)]
    def share(r: BatchResult, n: int) -> str:
        return f"{n / max(r.decisions, 1):.3f}" if r.shield != "none" else "-"

    for r in results:
        lines.append(f"{r.label:<20} {policy:<7} {r.shield:<7} {r.episodes:>8d} {r.decisions:>9d} "
                     f"{r.collision_rate:>14.3f} {r.mean_cav_speed:>20.2f} {share(r, r.interventions):>13} "
                     f"{share(r, r.uncertified):>11} {r.steps_per_second:>8.1f}")
    return "\n".join(lines)


def main(mode: str = "hard", traffic: tuple[str, ...] = ("homogeneous", "heterogeneous"), episodes: int = 20,
         seed: int = 0, progress: bool = True, shields: tuple[str, ...] = ("none", "sem")) -> str:
    results = [run_random_batch(mode, t, episodes, seed, progress, shield) for t in traffic for shield in shields]
    title = (f"shieldpis demo: paper-merge road, {mode} mode, {episodes} episodes per row "
             f"(seeds {seed}-{seed + episodes - 1}), random available CAV actions; collision rate = fraction of "
             "episodes with a CAV crash; interventions / uncertified = fraction of decisions")
    return title + "\n" + format_table(results)
