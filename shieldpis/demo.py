"""The main job of ``make demo``: seeded episode batches of the paper scenario, with a table of results.

Each CAV picks, at every decision, a uniformly random action among those available to it (its own action
mask), from a generator seeded with the batch seed; episode ``k`` is ``reset(seed=seed + k)``.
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
                     progress: bool = True) -> BatchResult:
    """Run ``episodes`` seeded episodes of ``shieldpis/Merge-v0`` with random available CAV actions."""
    import gymnasium as gym

    import shieldpis  # noqa: F401  (registers the env)

    env = gym.make("shieldpis/Merge-v0", config={"mode": mode, "traffic": traffic})
    rng = np.random.default_rng(seed)
    decisions = crashed_episodes = 0
    speeds: list[float] = []
    bar = _progress(episodes, f"{mode}/{traffic}", progress)
    start = time.perf_counter()
    for k in range(episodes):
        _, info = env.reset(seed=seed + k)
        crashed = False
        while True:
            masks = info["action_mask"]
            action = tuple(int(rng.choice(np.flatnonzero(m))) for m in masks)
            _, _, terminated, truncated, info = env.step(action)
            decisions += 1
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
                       float(np.mean(speeds)) if speeds else float("nan"), seconds)


def format_table(results: list[BatchResult], policy: str = "random", shield: str = "none") -> str:
    header = f"{'scenario':<24} {'policy':<8} {'shield':<7} {'episodes':>8} {'decisions':>9} " \
             f"{'collision rate':>14} {'mean CAV speed [m/s]':>20} {'steps/s':>8}"
    lines = [header, "-" * len(header)]
    for r in results:
        lines.append(f"{r.label:<24} {policy:<8} {shield:<7} {r.episodes:>8d} {r.decisions:>9d} "
                     f"{r.collision_rate:>14.3f} {r.mean_cav_speed:>20.2f} {r.steps_per_second:>8.1f}")
    return "\n".join(lines)


def main(mode: str = "hard", traffic: tuple[str, ...] = ("homogeneous", "heterogeneous"), episodes: int = 50,
         seed: int = 0, progress: bool = True) -> str:
    results = [run_random_batch(mode, t, episodes, seed, progress) for t in traffic]
    title = (f"shieldpis demo: paper-merge road, {mode} mode, {episodes} episodes per row "
             f"(seeds {seed}-{seed + episodes - 1}), random available CAV actions, no shield")
    return title + "\n" + format_table(results)
