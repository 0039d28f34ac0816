"""``shieldpis compare``: the correctors side by side on the same seeded episodes.

On ``episodes`` seeded episodes of the reference env (hard mode by default, seeds ``seed .. seed +
episodes - 1``, a random policy uniform over each CAV's available actions, the same for every shield:
:func:`shieldpis.bench.run_episodes`), for each of none / sem / fcl / qp (a shield that is not registered is
skipped, with a note):

- **collision rate**: the fraction of episodes in which a CAV crashed; and the released code's "collision
  rate" as it computes it (crashed road vehicles summed over steps / steps, mean over episodes);
- **mean CAV speed** [m/s]: over every CAV at every decision;
- **intervention rate**: the fraction of decisions at which the shield changed some CAV's action or
  overrode its acceleration;
- **mean acceleration deviation** [m/s2]: for every CAV and every simulation frame of every decision,
  |a_exec - a_prop|, where a_exec = (v_{k+1} - v_k) / dt is the CAV's speed change per second over frame k
  of the decision as executed (the shield's final joint roll-out, which is what the env does: the qp
  overrides included, tested in ``proofs_tests/test_qp.py``), and a_prop the same for the joint roll-out of
  the *proposed* actions from the same state (what the proposal would have produced); the mean over all
  those CAV-frames. It is 0 for ``none`` by construction, and shows how hard a shield's corrections are on
  the vehicle: replacing FASTER by SLOWER costs KP_A x (one grid step), about 8 m/s2, at the first frame.
"""

from __future__ import annotations

import json
import os

import numpy as np

SHIELDS = ("none", "sem", "fcl", "qp")


class _Deviation:
    """Accumulates |a_exec - a_prop| over CAV-frames (the module docstring), from the wrapper's last scene
    and result after every step."""

    def __init__(self) -> None:
        self.total, self.count = 0.0, 0

    def __call__(self, env, info) -> None:
        from shieldpis.predict import joint_rollout

        scene, result = env.last_scene, env.last_result
        if scene is None or result is None or not scene.n_cavs:
            return
        frames = env.shield.frames_per_decision if hasattr(env.shield, "frames_per_decision") else 3
        dt = result.trajectories.dt
        cav = scene.cav_indices
        executed = result.trajectories.states[cav, : frames + 1, 3]  # (C, frames + 1) speeds
        if result.trajectories.n_samples > frames and result.actions == result.proposed and not result.accelerations:
            proposed = executed  # nothing was changed: the proposal's roll-out is the executed one
        else:
            proposed = joint_rollout(scene, result.proposed, 1, frames_per_decision=frames, dt=dt).states[cav, :, 3]
        if executed.shape[1] < frames + 1:  # a shield that predicts nothing (none without roll-out)
            return
        dev = np.abs(np.diff(executed, axis=1) - np.diff(proposed, axis=1)) / dt
        self.total += float(dev.sum())
        self.count += dev.size

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else float("nan")


def _row(name: str, episodes: int, seed: int, mode: str, traffic: str, progress: bool, plugins=()) -> dict:
    """One shield's row of the table (runs the episodes); ``plugins``: modules to import first (a worker
    process does not inherit the registrations of the parent)."""
    from shieldpis.bench import run_episodes
    from shieldpis.shields.base import load_plugin

    for module in plugins:
        load_plugin(module)

    deviation = _Deviation()
    r = run_episodes(name, episodes, seed, mode, traffic, progress=progress, on_step=deviation)
    return {"shield": name, "episodes": r["episodes"], "steps": r["steps"],
            "collision_rate": r["crash_episode_fraction"],
            "collision_rate_as_coded": r["collision_rate_as_coded"],
            "mean_cav_speed": r["mean_cav_speed"],
            "intervention_rate": r["intervention_step_fraction"],
            "mean_acceleration_deviation": deviation.mean if deviation.count else None,
            "uncertified_step_fraction": r["uncertified_step_fraction"],
            "certified_step_collisions": r["certified_step_collisions"],
            "shield_median_ms": r["shield_median_ms"]}


def compare(episodes: int = 1000, seed: int = 0, mode: str = "hard", traffic: str = "homogeneous",
            shields=SHIELDS, progress: bool = True, isolate: bool = False, plugins=()) -> dict:
    """Run every registered shield of ``shields`` on the same seeded episodes; returns ``{"episodes", "seed",
    "mode", "traffic", "rows": [per-shield metrics], "skipped": [notes]}`` (metrics: the module docstring
    and :func:`shieldpis.bench.run_episodes`). ``isolate``: each shield in its own process, so that a shield
    whose native code aborts the interpreter is reported as a note instead of ending the comparison;
    ``plugins``: modules each process imports first (``shieldpis compare --plugin``)."""
    from shieldpis.shields import registered_shields

    known = registered_shields()
    rows, skipped = [], []
    for name in shields:
        if name not in known:
            skipped.append(f"{name}: not registered (known: {', '.join(known)}), skipped")
            continue
        if not isolate:
            rows.append(_row(name, episodes, seed, mode, traffic, progress, tuple(plugins)))
            continue
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures.process import BrokenProcessPool

        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            try:
                rows.append(pool.submit(_row, name, episodes, seed, mode, traffic, progress, tuple(plugins)).result())
            except BrokenProcessPool:
                skipped.append(f"{name}: its process ended abnormally (native code aborted); no row")
    return {"episodes": episodes, "seed": seed, "mode": mode, "traffic": traffic, "rows": rows, "skipped": skipped}


def format_compare(report: dict) -> list[str]:
    """The one table of :func:`compare`, as lines."""
    lines = [f"shieldpis compare: {report['episodes']} seeded {report['mode']}-mode episodes ({report['traffic']}, "
             f"seeds {report['seed']}-{report['seed'] + report['episodes'] - 1}), random policy over each CAV's "
             "available actions, the same episodes for every shield",
             f"{'shield':<7} {'steps':>7} {'collision rate':>14} {'(as coded)':>10} {'CAV speed [m/s]':>15} "
             f"{'interventions':>13} {'accel. deviation [m/s2]':>23} {'uncertified':>11} {'shield ms':>9} "
             f"{'certified-step crashes':>22}"]
    for r in report["rows"]:
        lines.append(f"{r['shield']:<7} {r['steps']:>7d} {r['collision_rate']:>14.3f} "
                     f"{r['collision_rate_as_coded']:>10.4f} {r['mean_cav_speed']:>15.2f} "
                     f"{r['intervention_rate']:>13.4f} {_num(r['mean_acceleration_deviation'], 23, 3)} "
                     f"{r['uncertified_step_fraction']:>11.4f} {r['shield_median_ms']:>9.2f} "
                     f"{r['certified_step_collisions']:>22d}")
    lines += [f"note: {note}" for note in report["skipped"]]
    return lines


def _num(x, width: int, digits: int) -> str:
    return f"{'n/a':>{width}}" if x is None else f"{x:>{width}.{digits}f}"


PLOT_FORMATS = ("png", "pdf", "svg")  # what --plot writes, chosen by the file's suffix


def check_plot_path(path: str) -> None:
    """``--plot PATH``, checked before any episode runs: its suffix names one of :data:`PLOT_FORMATS` (a path
    without one, ``--plot plot``, is refused rather than silently written as ``plot.png``; ``.json`` or
    ``.txt`` is refused, not written as a picture under a misleading name), and it is a file that can be
    written (not a folder). Raises ``ValueError`` starting ``plot:``."""
    from shieldpis._validate import SceneError, check_output_path

    try:
        check_output_path(path, "plot")
    except SceneError as err:
        raise ValueError(str(err)) from None
    suffix = os.path.splitext(path)[1].lower().lstrip(".")
    if suffix not in PLOT_FORMATS:
        got = f"suffix .{suffix}" if suffix else "no suffix"
        raise ValueError(f"plot: {path} has {got}; the chart is written as one of "
                         f"{', '.join('.' + f for f in PLOT_FORMATS)}, chosen by the suffix")


def plot_compare(report: dict, path: str) -> None:
    """A bar chart of the four headline metrics per shield, written to ``path`` (matplotlib, Agg), in the
    format its suffix names (:func:`check_plot_path`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [("collision_rate", "collision rate"), ("mean_cav_speed", "mean CAV speed [m/s]"),
               ("intervention_rate", "intervention rate"), ("mean_acceleration_deviation",
                                                            "mean accel. deviation [m/s²]")]
    names = [r["shield"] for r in report["rows"]]
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.2 * len(metrics), 3.2))
    for ax, (key, label) in zip(axes, metrics):
        values = [np.nan if r[key] is None else r[key] for r in report["rows"]]
        ax.bar(names, values, color=["#888888", "#1f77b4", "#2ca02c", "#d62728"][: len(names)])
        ax.set_title(label, fontsize=9)
        ax.tick_params(labelsize=8)
    fig.suptitle(f"{report['episodes']} seeded {report['mode']}-mode episodes, random policy", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120, format=os.path.splitext(path)[1].lower().lstrip(".") or None)
    plt.close(fig)


def to_json(report: dict) -> str:
    return json.dumps(report, allow_nan=False)





def qp_breakdown(n_scenes: int = 50, seed: int = 0) -> str:
    """Where the qp shield's decision time goes, on the ``shieldpis bench shield`` scenes: its decision time,
    one joint roll-out of the proposal on the same scene, roll-outs per decision, the OSQP solve times and
    the SEM fallbacks (``python -c "from shieldpis.compare import qp_breakdown; print(qp_breakdown())"``)."""
    import time

    from shieldpis.bench import _decision_scenes
    from shieldpis.predict import joint_rollout
    from shieldpis.shields import make_shield

    shield = make_shield("qp")
    total, rollout, rollouts, solves, fallbacks, no_qp = [], [], [], [], 0, 0
    for _, scene, proposal, _ in _decision_scenes(n_scenes, seed):
        t = time.perf_counter()
        result = shield.correct(scene, proposal)
        total.append(1000 * (time.perf_counter() - t))
        t = time.perf_counter()
        joint_rollout(scene, proposal)
        rollout.append(1000 * (time.perf_counter() - t))
        these = [s["solve_ms"] for r in result.extra.get("qp", {}).values() for s in r.get("solves", [])]
        solves += these
        no_qp += not these
        rollouts.append(result.extra.get("rollouts", 0))
        fallbacks += result.extra.get("fallback") == "sem"
    solve_txt = (f"median {np.median(solves):.3f} ms, p99 {np.percentile(solves, 99):.3f} ms" if solves else "none")
    return (f"qp decision median {np.median(total):.2f} ms; one joint roll-out median {np.median(rollout):.2f} ms; "
            f"roll-outs per decision median {np.median(rollouts):.0f} (max {max(rollouts)}); OSQP solves: "
            f"{len(solves)}, {solve_txt}; SEM fallbacks {fallbacks}/{n_scenes}; decisions needing no QP "
            f"{no_qp}/{n_scenes}")
__all__ = ["PLOT_FORMATS", "SHIELDS", "check_plot_path", "compare", "format_compare", "plot_compare", "qp_breakdown"]
