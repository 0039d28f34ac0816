"""docs/reproduction.md from the grid's committed results: the paper's Tables 1-2 beside ours, the curves.

    python -m trainers.report                 # reads results/reproduce/, writes docs/reproduction.md and docs/img/

Every cell is the mean ± std over the seeds that are done (their count in brackets; "pending" where none
is), of each run's final test (30 seeded reference-env episodes, deterministic policy, the run's own
shield: the SEM for MAPPO-PIS, none for the others and the no-SEM ablation). The collision rate is shown
both as the paper defines it (crashed vehicles summed over decisions / decisions, as its released code
computes it) and as crash episodes / episodes. Curves: the periodic evaluations (3 fixed seeded episodes of
the fast simulator every 200 training episodes), mean over seeds with a ±std band, against env steps; a
hard run's steps continue from its easy parent's.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from trainers.reproduce import Layout, Run, manifest
from trainers.train import read_jsonl

# the paper's values: evaluation reward / collision rate / average speed [m/s]
PAPER = {
    ("table1", "mappo-pis", "easy"): (73.45, 0.00, 25.69), ("table1", "mappo", "easy"): (44.03, 0.00, 25.06),
    ("table1", "maacktr", "easy"): (-2.92, 0.01, 25.59), ("table1", "maa2c", "easy"): (36.27, 0.01, 23.98),
    ("table1", "mappo-pis", "hard"): (33.27, 0.01, 21.61), ("table1", "mappo", "hard"): (-36.58, 0.03, 23.63),
    ("table1", "maacktr", "hard"): (-17.12, 0.02, 18.65), ("table1", "maa2c", "hard"): (0.30, 0.01, 13.75),
    ("table2", "mappo-pis", "easy"): (37.86, 0.01, 24.70), ("table2", "mappo", "easy"): (9.24, 0.02, 24.93),
    ("table2", "mappo-pis", "hard"): (8.17, 0.04, 21.26), ("table2", "mappo", "hard"): (-48.24, 0.09, 23.75),
}
LABELS = {"mappo-pis": "MAPPO-PIS", "mappo": "MAPPO", "maacktr": "MAACKTR", "maa2c": "MAA2C"}


def _done(layout: Layout, run: Run) -> dict | None:
    path = layout.results / run.name / "run.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _cell(values: list[float], fmt: str) -> str:
    if not values:
        return "pending"
    mean = fmt.format(np.mean(values))
    return f"{mean} ± {fmt.format(np.std(values))} ({len(values)})" if len(values) > 1 else f"{mean} (1)"


def _group_rows(layout: Layout, runs: list[Run], group: str) -> list[str]:
    rows = ["| algorithm | mode | paper: reward / collision / speed | reward | collision rate (paper's: steps) "
            "| crash episodes / episodes | CAV speed [m/s] | intervention rate | runs done |",
            "|---|---|---|---|---|---|---|---|---|"]
    keys = list(dict.fromkeys((r.algo, r.mode, r.label) for r in runs if r.group == group))
    for algo, mode, label in sorted(keys, key=lambda k: (k[1] != "easy", list(LABELS).index(k[0])
                                                         if k[0] in LABELS else 9, k[2])):
        cell_runs = [r for r in runs if r.group == group and (r.algo, r.mode, r.label) == (algo, mode, label)]
        infos = [i for i in (_done(layout, r) for r in cell_runs) if i is not None]
        t = [i["test"] for i in infos]
        paper = PAPER.get((group, algo, mode))
        ptxt = f"{paper[0]:.2f} / {paper[1]:.2f} / {paper[2]:.2f}" if paper else "-"
        rows.append(f"| {label} | {mode} | {ptxt} | {_cell([x['reward_mean'] for x in t], '{:.2f}')} | "
                    f"{_cell([x['collision_rate_code'] for x in t], '{:.4f}')} | "
                    f"{_cell([x['crash_episodes'] for x in t], '{:.3f}')} | "
                    f"{_cell([x['speed'] for x in t], '{:.2f}')} | "
                    f"{_cell([x['intervention_rate'] for x in t], '{:.4f}')} | {len(infos)} / {len(cell_runs)} |")
    return rows


def _curve(layout: Layout, run: Run, runs: dict[str, Run]) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
    rows = read_jsonl(layout.results / run.name / "curve.jsonl")
    if not rows:
        return None
    offset = 0
    if run.init_from:
        parent = _done(layout, runs[run.init_from])
        offset = parent["steps"] if parent else 0
    steps = np.array([r["global_step"] for r in rows]) + offset
    return steps, {k: np.array([r[k] for r in rows]) for k in ("reward", "speed", "crash_episodes")}


def _band(ax, curves: list, key: str, label: str) -> None:
    curves = [c for c in curves if c is not None]
    if not curves:
        return
    grid = np.linspace(max(c[0][0] for c in curves), min(c[0][-1] for c in curves), 60)
    if len(grid) < 2 or grid[0] >= grid[-1]:
        grid = curves[0][0]
    ys = np.stack([np.interp(grid, c[0], c[1][key]) for c in curves])
    mean, std = ys.mean(0), ys.std(0)
    line, = ax.plot(grid / 1e6, mean, label=f"{label} ({len(curves)})")
    ax.fill_between(grid / 1e6, mean - std, mean + std, color=line.get_color(), alpha=0.2)


def plot_curves(layout: Layout, runs: list[Run], img: Path) -> list[str]:
    """The curve figures (PNG under ``img``); returns their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    index = {r.name: r for r in runs}
    written = []
    figures = (("table1", "repro-table1.png", "Table 1 (homogeneous HVs)"),
               ("table2", "repro-table2.png", "Table 2 (heterogeneous HVs)"),
               ("ablation", "repro-ablations.png", "Ablations (homogeneous HVs)"))
    for group, name, title in figures:
        fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex="col")
        any_curve = False
        for col, mode in enumerate(("easy", "hard")):
            members = [r for r in runs if r.mode == mode and (r.group == group or (group == "ablation" and
                       r.group == "table1" and r.algo == "mappo-pis"))]
            for label in dict.fromkeys(r.label for r in members):
                curves = [_curve(layout, r, index) for r in members if r.label == label]
                any_curve |= any(c is not None for c in curves)
                for row, key in enumerate(("reward", "speed")):
                    _band(axes[row, col], curves, key, label)
            axes[0, col].set_title(f"{mode} mode")
            axes[1, col].set_xlabel("env steps [M]")
        axes[0, 0].set_ylabel("evaluation reward")
        axes[1, 0].set_ylabel("average CAV speed [m/s]")
        for ax in axes.flat:
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8)
        fig.suptitle(f"{title}: periodic evaluation, mean ± std over seeds (runs done)")
        fig.tight_layout()
        if any_curve:
            fig.savefig(img / name, dpi=90)
            written.append(name)
        plt.close(fig)
    # the curriculum: hard MAPPO-PIS from its easy run vs from scratch (seed 0)
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    pairs = (("t1-mappo-pis-hard-s0", "curriculum (from easy)"), ("curr-mappo-pis-hard-scratch-s0", "from scratch"))
    have = False
    for name, label in pairs:
        c = _curve(layout, index[name], index) if name in index else None
        if c is None:
            continue
        have = True
        steps = c[0] - _done(layout, index[index[name].init_from])["steps"] if index[name].init_from else c[0]
        for ax, key in zip(axes, ("reward", "speed")):
            ax.plot(steps / 1e6, c[1][key], label=label)
    for ax, key in zip(axes, ("evaluation reward", "average CAV speed [m/s]")):
        ax.set_xlabel("hard-mode env steps [M]")
        ax.set_ylabel(key)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle("Curriculum: MAPPO-PIS in hard mode, seed 0")
    fig.tight_layout()
    if have:
        fig.savefig(img / "repro-curriculum.png", dpi=90)
        written.append("repro-curriculum.png")
    plt.close(fig)
    return written


def wall_rows(layout: Layout, runs: list[Run]) -> tuple[list[str], float, int]:
    rows = ["| run | env steps | train [min] | test [min] | test reward | crash episodes |",
            "|---|---|---|---|---|---|"]
    total, n = 0.0, 0
    for r in runs:
        i = _done(layout, r)
        if i is None:
            continue
        total += i["train_s"] + i["test_s"]
        n += 1
        rows.append(f"| {r.name} | {i['steps']:,d} | {i['train_s'] / 60:.1f} | {i['test_s'] / 60:.1f} | "
                    f"{i['test']['reward_mean']:.2f} | {i['test']['crash_episodes']:.3f} |")
    return rows, total, n


def write_report(layout: Layout, doc: Path, img: Path, notes: str = "") -> str:
    runs = manifest()
    img.mkdir(parents=True, exist_ok=True)
    figures = plot_curves(layout, runs, img)
    walls, total, n = wall_rows(layout, runs)
    parts = ["# The paper reproduced: MAPPO-PIS against MAPPO, MAACKTR and MAA2C", "",
             "Generated by `python -m trainers.report` from the grid's committed results (`results/reproduce/`, "
             "`python -m trainers.reproduce`); the protocol is in `trainers/reproduce.py`'s docstring. "
             f"**{n} of {len(runs)} runs are done**; a cell shows the mean ± std over the seeds done (their count "
             "in brackets) and `pending` where none is.", ""]
    if notes:
        parts += [notes, ""]
    parts += ["## Table 1: homogeneous HVs", ""] + _group_rows(layout, runs, "table1") + [""]
    parts += ["## Table 2: heterogeneous HVs", ""] + _group_rows(layout, runs, "table2") + [""]
    parts += ["## Ablations and curriculum", ""] + _group_rows(layout, runs, "ablation") + \
        _group_rows(layout, runs, "curriculum")[2:] + [""]
    if figures:
        parts += ["## Curves", ""] + [f"![{f}](img/{f})" for f in figures] + [""]
    parts += ["## Wall time", "", f"{n} runs done, {total / 3600:.2f} h of one core of this 2-core machine in all "
              "(training and the final test).", ""] + walls + [""]
    text = "\n".join(parts)
    doc.write_text(text)
    return text


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv:
        sys.stderr.write("usage: python -m trainers.report\n")
        return 2
    root = Path(__file__).resolve().parents[1]
    notes_file = root / "docs" / "reproduction-notes.md"
    notes = notes_file.read_text() if notes_file.is_file() else ""
    write_report(Layout.at(None), root / "docs" / "reproduction.md", root / "docs" / "img", notes)
    print(f"wrote {root / 'docs' / 'reproduction.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
