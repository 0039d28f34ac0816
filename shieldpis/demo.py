"""The main job of ``make demo``: a shipped policy on the paper scenario with and without each shield.

    shieldpis demo --out demo/                    # the shipped hard-mode MAPPO-PIS policy (seed 0)*
    shieldpis demo --policy random                # uniformly random available actions instead

(*) or, until that one is shipped, the first of :data:`DEFAULT_POLICIES` that is (the easy-mode one), the
table's title naming it; random actions when none is.

Every row plays the same seeded episodes (episode ``k`` is ``reset(seed=seed + k)``) of the reference env
(highway-env) with the row's shield in :class:`~shieldpis.wrappers.ShieldWrapper`; the ``none`` row runs the
``none`` shield, which changes nothing and certifies nothing but shares the IGM's intents, which a MAPPO-PIS
policy observes. A shipped policy is deterministic (its most probable available action); the random policy
picks uniformly among each CAV's available actions (its own action mask) from a generator seeded with the
batch seed. The rows run on as many processes as there are cores (at most 2, ``--workers``).

With ``--out DIR`` the demo also writes ``DIR/episode.gif`` (one episode rendered with highway-env's own
renderer, the CAVs' shared intents drawn as lines, a CAV whose action the shield replaced in orange) and
``DIR/compare.png`` (the table as bar charts), and ``DIR/table.txt``.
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

    def choose(obs, info):
        return tuple(int(rng.choice(np.flatnonzero(m))) for m in info["action_mask"])

    return _play_batch(env, choose, mode, traffic, episodes, seed, shield, progress)


def _play_batch(env, choose, mode: str, traffic: str, episodes: int, seed: int, shield: str,
                progress: bool) -> BatchResult:
    """Episode ``k`` = ``env.reset(seed=seed + k)``, actions from ``choose(obs, info)``; the row's counts."""
    decisions = crashed_episodes = interventions = uncertified = 0
    speeds: list[float] = []
    bar = _progress(episodes, f"{mode}/{traffic} {shield}", progress)
    start = time.perf_counter()
    for k in range(episodes):
        obs, info = env.reset(seed=seed + k)
        crashed = False
        while True:
            obs, _, terminated, truncated, info = env.step(choose(obs, info))
            decisions += 1
            if shield != "none" and "shield" in info:
                interventions += any(info["shield"]["intervened"])
                uncertified += not info["shield"]["all_certified"]
            speeds.extend(float(v) for v in info["agents_speeds"])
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


DEFAULT_POLICY = "t1-mappo-pis-hard-s0"  # the shipped hard-mode MAPPO-PIS policy, seed 0
# what the demo plays when no policy is named: the first of these that is shipped (the grid trains the hard
# policy from the easy one), else random actions
DEFAULT_POLICIES = (DEFAULT_POLICY, "t1-mappo-pis-easy-s0")


def default_policy() -> str:
    """The first shipped policy of :data:`DEFAULT_POLICIES`, else ``random``."""
    from shieldpis.policy import available

    shipped = set(available())
    return next((name for name in DEFAULT_POLICIES if name in shipped), "random")
REPLACED_COLOUR = (255, 140, 0)  # a CAV whose action the shield replaced, in the GIF
INTENT_COLOUR = (40, 40, 200)


def _make_env(mode: str, traffic: str, shield: str, render: bool = False):
    import gymnasium as gym

    import shieldpis  # noqa: F401  (registers the env)
    from shieldpis.wrappers import ShieldWrapper

    config = {"mode": mode, "traffic": traffic}
    if render:  # the road from x = 115 m to 485 m (ramp end, merge lane, obstacle) in one strip
        config.update({"screen_width": 1100, "screen_height": 160, "scaling": 3.0, "centering_position": [0.5, 0.5]})
    env = gym.make("shieldpis/Merge-v0", config=config, render_mode="rgb_array" if render else None)
    return ShieldWrapper(env, shield)


def run_policy_batch(policy_name: str, mode: str = "hard", traffic: str = "homogeneous", episodes: int = 3,
                     seed: int = 0, shield: str = "none", progress: bool = False) -> BatchResult:
    """``episodes`` seeded episodes of the reference env played by the shipped policy ``policy_name``."""
    from shieldpis.policy import load

    policy = load(policy_name)
    return _play_batch(_make_env(mode, traffic, shield), policy, mode, traffic, episodes, seed, shield, progress)


def _row(job: tuple) -> BatchResult:
    policy, mode, traffic, episodes, seed, shield, progress = job
    if policy == "random":
        return run_random_batch(mode, traffic, episodes, seed, progress, shield)
    return run_policy_batch(policy, mode, traffic, episodes, seed, shield, progress)


def run_rows(jobs: list[tuple], workers: int) -> list[BatchResult]:
    """The rows, on ``workers`` processes (in order; 1: in this process)."""
    if workers <= 1 or len(jobs) <= 1:
        return [_row(j) for j in jobs]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        return list(pool.map(_row, [j[:-1] + (False,) for j in jobs]))


def record_episode(policy_name: str, path, mode: str = "hard", traffic: str = "homogeneous", seed: int = 0,
                   shield: str = "sem", max_decisions: int = 100, fps: int = 5) -> dict:
    """Play one episode and write it as an animated GIF at ``path``: highway-env's rendering of every decision,
    each CAV's shared intent (its final trajectory of the shield's correction) drawn from its position, CAVs
    whose action the shield replaced in orange. Returns the episode's counts."""
    import os

    from PIL import Image, ImageDraw

    from shieldpis.policy import load

    os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")  # SDL's offscreen start otherwise warns that none is set

    policy = load(policy_name) if policy_name != "random" else None
    rng = np.random.default_rng(seed)
    env = _make_env(mode, traffic, shield, render=True)
    base = env.unwrapped
    obs, info = env.reset(seed=seed)
    frames, replaced_total, crashed = [], 0, False
    centre = type("Centre", (), {"position": np.array([300.0, 5.0])})()  # a fixed view
    for _ in range(max_decisions):
        if policy is not None:
            action = policy(obs, info)
        else:
            action = tuple(int(rng.choice(np.flatnonzero(m))) for m in info["action_mask"])
        obs, _, terminated, truncated, info = env.step(action)
        sh = info["shield"]
        replaced = [p != e for p, e in zip(sh["proposed"], sh["executed"])]
        replaced_total += sum(replaced)
        for v, r in zip(base.controlled_vehicles, replaced):
            v.color = REPLACED_COLOUR if (r and not v.crashed) else None
        base.render()
        base.viewer.observer_vehicle = centre
        img = Image.fromarray(base.render())
        draw = ImageDraw.Draw(img)
        surface = base.viewer.sim_surface
        result = env.last_result
        if result is not None:
            traj = result.trajectories
            for k in range(len(base.controlled_vehicles)):
                rows = traj.states[traj.ids.index(f"cav{k}")]
                pts = [surface.pos2pix(float(x), float(y)) for x, y in rows[:, :2]]
                draw.line(pts, fill=INTENT_COLOUR, width=2)
        draw.text((6, 4), f"{policy_name} | shield {shield} | seed {seed} | decision {len(frames) + 1}", fill=(0, 0, 0))
        frames.append(img.convert("P", palette=Image.ADAPTIVE, colors=64))
        crashed = crashed or bool(info["crashed"])
        if terminated or truncated:
            break
    env.close()
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0, optimize=True)
    return {"decisions": len(frames), "replaced_actions": replaced_total, "crashed": crashed}


def plot_rows(results: list[BatchResult], path, title: str) -> None:
    """The table as bar charts: crash episodes, mean CAV speed, interventions and uncertified per row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = list(dict.fromkeys(r.label for r in results))
    shields = list(dict.fromkeys(r.shield for r in results))
    panels = (("collision rate (crash episodes)", lambda r: r.collision_rate),
              ("mean CAV speed [m/s]", lambda r: r.mean_cav_speed),
              ("intervention rate (decisions)", lambda r: r.interventions / max(r.decisions, 1)),
              ("uncertified rate (decisions)", lambda r: r.uncertified / max(r.decisions, 1)))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6))
    width = 0.8 / len(shields)
    for ax, (name, value) in zip(axes, panels):
        for j, sh in enumerate(shields):
            ys = [next((value(r) for r in results if r.label == sc and r.shield == sh), np.nan) for sc in scenarios]
            ax.bar(np.arange(len(scenarios)) + (j - (len(shields) - 1) / 2) * width, ys, width, label=sh)
        ax.set_xticks(np.arange(len(scenarios)), [s.split("/")[1] for s in scenarios])
        ax.set_title(name, fontsize=10)
    axes[0].legend(title="shield", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(mode: str = "hard", traffic: tuple[str, ...] = ("homogeneous", "heterogeneous"), episodes: int = 3,
         seed: int = 0, progress: bool = True, shields: tuple[str, ...] = ("none", "sem", "fcl", "qp"),
         policy: str = DEFAULT_POLICY, out=None, workers: int | None = None) -> str:
    """Play the rows, print-ready table; with ``out``, also the GIF, the plot and the table in that folder."""
    import os
    from pathlib import Path

    trained_on = ""
    if policy != "random":
        from shieldpis.policy import read

        meta = read(policy)[2]  # a ValueError naming the policy before anything runs
        trained_on = f"{meta['algo']} trained on {meta['mode']}/{meta['traffic']}, "
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
    workers = workers if workers is not None else min(2, os.cpu_count() or 1)
    jobs = [(policy, mode, t, episodes, seed, sh, progress) for t in traffic for sh in shields]
    results = run_rows(jobs, workers)
    who = "random available CAV actions" if policy == "random" else \
        f"shipped policy {policy} ({trained_on}deterministic)"
    title = (f"shieldpis demo: paper-merge road, {mode} mode, {episodes} episodes per row "
             f"(seeds {seed}-{seed + episodes - 1}), {who}; collision rate = fraction of episodes with a CAV "
             "crash; interventions / uncertified = fraction of decisions")
    text = title + "\n" + format_table(results, "random" if policy == "random" else "trained")
    if out is not None:
        shown = "sem" if "sem" in shields else shields[-1]
        ep = record_episode(policy, out / "episode.gif", mode, traffic[0], seed, shown)
        plot_rows(results, out / "compare.png", f"{mode} mode, {who}")
        text += (f"\nwrote {out / 'episode.gif'} ({traffic[0]}, seed {seed}, shield {shown}: {ep['decisions']} "
                 f"decisions, {ep['replaced_actions']} actions replaced, {'a crash' if ep['crashed'] else 'no crash'})"
                 f", {out / 'compare.png'}, {out / 'table.txt'}")
        (out / "table.txt").write_text(title + "\n" + format_table(results, "random" if policy == "random"
                                                                     else "trained") + "\n")
    return text
