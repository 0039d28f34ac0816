"""The paper's experiment grid as one manifest of runs: Tables 1 and 2, the curriculum and the ablations.

    python -m trainers.reproduce                          # every run not done yet, in manifest order
    python -m trainers.reproduce --status                 # the grid: done / running / left, estimated time
    python -m trainers.reproduce --only 't1-mappo-pis-*'  # some runs (fnmatch patterns, comma-separated)
    python -m trainers.reproduce --list                   # the manifest with each run's command line
    python -m trainers.reproduce --steps 4000 --root /tmp/grid --test-episodes 2   # a smoke test of the grid

The protocol (the paper's Experimental Setups): 2,000,000 env steps per run, seeds 0, 1000 and 2024; an
evaluation of the deterministic policy on 3 fixed seeded episodes every 200 training episodes (the curves,
``curve.jsonl``; on the fast simulator, which reproduces the reference env's episodes); hard mode by
curriculum from the easy run of the same algorithm, traffic and seed; one hard MAPPO-PIS run from scratch
(seed 0); the final test on 30 seeded episodes of the reference env (highway-env), ``trainers.evaluate``.

A run's life: ``RUNS/<name>/`` (gitignored) holds its checkpoints while it trains; an interrupted run resumes
from its last checkpoint. When it has trained and been tested, its results go to ``RESULTS/<name>/``
(``config.json``, ``curve.jsonl``, ``metrics.jsonl``, ``eval.json``, ``run.json`` with the wall times, and for
the parents of curriculum runs ``learner.pt``, the networks, normaliser and optimiser states that a hard run
starts from) and its final actor to ``policies/<name>/`` (``trainers.policy``); ``--commit`` commits them as
each run finishes. A run whose ``RESULTS/<name>/run.json`` exists is done and skipped, so the grid builds up
piecewise over interrupted sessions from what is committed.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

SEEDS = (0, 1000, 2024)
STEPS = 2_000_000  # [env steps] per run
EVAL_EVERY = 200  # [training episodes] between periodic evaluations
EVAL_EPISODES = 3  # per periodic evaluation
TEST_EPISODES = 30  # final test on the reference env
ROOT = Path(__file__).resolve().parents[1]
# the training settings of every run: the fast simulator, one core
COMMON = {"sim": "fast", "n_envs": 64, "n_steps": 125, "torch_threads": 1}
# rough wall time per 1M env steps [s] on one core, by (algo, mode), until measured runs replace it
_DEFAULT_S_PER_M = {"easy": 330.0, "hard": 700.0}


@dataclass(frozen=True)
class Run:
    """One run of the grid: a ``trainers.train`` config plus where it stands in the paper's tables."""

    name: str
    group: str  # "table1" | "table2" | "ablation" | "curriculum"
    algo: str
    mode: str
    traffic: str
    seed: int
    init_from: str | None = None  # the run this one continues from (curriculum)
    options: dict = field(default_factory=dict)  # further TrainConfig fields (ablations)
    label: str = ""  # the row name in the tables

    def train_args(self, steps: int, out: Path, init_dir: Path | None, overrides: dict | None = None) -> list[str]:
        args = {**COMMON, **(overrides or {}), **self.options, "algo": self.algo, "mode": self.mode,
                "traffic": self.traffic, "seed": self.seed, "steps": steps, "out": str(out), "eval_every": EVAL_EVERY,
                "eval_episodes": EVAL_EPISODES}
        if init_dir is not None:
            args["init_from"] = str(init_dir)
        argv = []
        for k, v in args.items():
            flag = "--" + k.replace("_", "-")
            if isinstance(v, bool):
                argv.append(flag if v else "--no-" + k.replace("_", "-"))
            else:
                argv += [flag, str(v)]
        return argv


def manifest(seeds=SEEDS) -> list[Run]:
    """Every run of the grid, in the order they are trained: seed by seed, each easy run before the hard
    run that continues from it, MAPPO-PIS first."""
    runs = []
    table1 = (("mappo-pis", "MAPPO-PIS"), ("mappo", "MAPPO"), ("maacktr", "MAACKTR"), ("maa2c", "MAA2C"))
    ablations = (("mappo-pis-no-igm", {"intents": False}, "MAPPO-PIS without IGM"),
                 ("mappo-pis-no-sem", {"shield": "off"}, "MAPPO-PIS without SEM"))
    for seed in seeds:
        def pair(group, prefix, algo, traffic, options, label, seed=seed):
            easy = Run(f"{prefix}-easy-s{seed}", group, algo, "easy", traffic, seed, None, options, label)
            hard = Run(f"{prefix}-hard-s{seed}", group, algo, "hard", traffic, seed, easy.name, options, label)
            return [easy, hard]

        for algo, label in table1:
            runs += pair("table1", f"t1-{algo}", algo, "homogeneous", {}, label)
        for algo, label in table1[:2]:
            runs += pair("table2", f"t2-{algo}", algo, "heterogeneous", {}, label)
        for name, options, label in ablations:
            runs += pair("ablation", f"abl-{name}", "mappo-pis", "homogeneous", options, label)
        if seed == 0:
            runs.append(Run("curr-mappo-pis-hard-scratch-s0", "curriculum", "mappo-pis", "hard", "homogeneous", 0,
                            None, {}, "MAPPO-PIS hard, no curriculum"))
    return runs


# the correctors compared inside MAPPO-PIS training (trainers.compare_shields); "sem" is the paper grid's own
# MAPPO-PIS runs, so it is trained once
CORRECTORS = (("none", {"shield": "none"}), ("sem", {}), ("sem-1m", {"shield": "sem", "safety_distance": 1.0}),
              ("fcl", {"shield": "fcl"}), ("qp", {"shield": "qp"}))


def corrector_manifest(seeds=SEEDS) -> list[Run]:
    """MAPPO-PIS trained behind each corrector (easy, then hard by curriculum), 3 seeds; the ``sem`` cells
    are the paper grid's ``t1-mappo-pis-*`` runs."""
    paper = {r.name: r for r in manifest(seeds)}
    runs = []
    for seed in seeds:
        for name, options in CORRECTORS:
            if name == "sem":
                runs += [paper[f"t1-mappo-pis-easy-s{seed}"], paper[f"t1-mappo-pis-hard-s{seed}"]]
                continue
            label = f"MAPPO-PIS behind {name}"
            easy = Run(f"cs-{name}-easy-s{seed}", "correctors", "mappo-pis", "easy", "homogeneous", seed, None,
                       dict(options), label)
            runs += [easy, Run(f"cs-{name}-hard-s{seed}", "correctors", "mappo-pis", "hard", "homogeneous", seed,
                               easy.name, dict(options), label)]
    return runs


GRIDS = {"paper": manifest, "correctors": corrector_manifest}


def all_runs() -> list[Run]:
    """Every run of every grid, once."""
    seen, out = set(), []
    for grid in GRIDS.values():
        for r in grid():
            if r.name not in seen:
                seen.add(r.name)
                out.append(r)
    return out


def corrector_of(run: Run) -> str:
    """The corrector a MAPPO-PIS run was trained behind (``off`` without a shield)."""
    shield = run.options.get("shield", "sem" if run.algo == "mappo-pis" else "off")
    if shield == "sem" and run.options.get("safety_distance"):
        return f"sem-{run.options['safety_distance']:g}m"
    return shield


@dataclass
class Layout:
    """Where a grid lives: checkpoints (``runs``), committed results (``results``) and actors (``policies``)."""

    runs: Path
    results: Path
    policies: Path

    @classmethod
    def at(cls, root: Path | None) -> Layout:
        """The layout under ``root`` (default: the repository): ``runs/reproduce``, ``results/reproduce``,
        ``policies``."""
        root = Path(root) if root is not None else ROOT
        return cls(root / "runs" / "reproduce", root / "results" / "reproduce", root / "policies")


def select(runs: list[Run], only: str | None) -> list[Run]:
    """The runs whose names match one of the comma-separated fnmatch patterns of ``only`` (all for None)."""
    if not only:
        return list(runs)
    patterns = [p.strip() for p in only.split(",") if p.strip()]
    chosen = [r for r in runs if any(fnmatch.fnmatchcase(r.name, p) for p in patterns)]
    if not chosen:
        raise ValueError(f"only: no run matches {only!r} (python -m trainers.reproduce --list shows the names)")
    return chosen


def is_done(layout: Layout, run: Run) -> bool:
    return (layout.results / run.name / "run.json").is_file()


def _running(layout: Layout, run: Run) -> bool:
    lock = layout.runs / run.name / "reproduce.pid"
    if not lock.is_file():
        return False
    try:
        os.kill(int(lock.read_text().strip()), 0)
    except (OSError, ValueError):
        return False
    return True


def _progress(layout: Layout, run: Run) -> int:
    """Env steps of the run's last checkpoint (0 when none)."""
    from trainers.train import read_jsonl

    rows = read_jsonl(layout.runs / run.name / "metrics.jsonl")
    return int(rows[-1]["global_step"]) if rows else 0


def _estimate_s(layout: Layout, runs: list[Run], run: Run, steps: int) -> float:
    """Wall time [s] a run of ``steps`` should take: the mean of the finished runs of its algo and mode per
    env step, else of its mode, else a default."""
    rates = {}
    for r in runs:
        path = layout.results / r.name / "run.json"
        if path.is_file():
            info = json.loads(path.read_text())
            rates.setdefault((r.algo, r.mode), []).append(info["train_s"] / max(1, info["steps"]))
            rates.setdefault(r.mode, []).append(info["train_s"] / max(1, info["steps"]))
    for key in ((run.algo, run.mode), run.mode):
        if key in rates:
            return float(sum(rates[key]) / len(rates[key]) * steps)
    return _DEFAULT_S_PER_M[run.mode] * steps / 1e6


def status(layout: Layout, runs: list[Run], steps: int) -> str:
    """The grid, one line per run, and the totals (runs done, running, left, estimated time left)."""
    lines, left_s = [], 0.0
    counts = {"done": 0, "running": 0, "left": 0}
    for r in runs:
        if is_done(layout, r):
            info = json.loads((layout.results / r.name / "run.json").read_text())
            state = "done"
            detail = f"{info['steps']:>9,d} steps  {info['train_s'] / 60:6.1f} min  test reward " \
                     f"{info['test']['reward_mean']:7.2f}  crash {info['test']['crash_episodes']:.3f}"
        else:
            done_steps = _progress(layout, r)
            state = "running" if _running(layout, r) else "left"
            est = _estimate_s(layout, runs, r, steps) * (1 - done_steps / steps) + 180.0
            left_s += est
            detail = f"{done_steps:>9,d} / {steps:,d} steps  ~{est / 60:5.1f} min left"
        counts[state] += 1
        lines.append(f"{state:8s} {r.name:34s} {detail}")
    lines.append(f"{counts['done']} done, {counts['running']} running, {counts['left']} left of {len(runs)}; "
                 f"estimated {left_s / 3600:.1f} h on one core")
    return "\n".join(lines)


def _train(layout: Layout, run: Run, steps: int, log, overrides: dict | None = None) -> float:
    """Train (or resume) ``run`` in a subprocess; returns the wall time [s] of this call."""
    from trainers.train import checkpoints

    out = layout.runs / run.name
    init_dir = None
    if run.init_from:
        init_dir = layout.results / run.init_from
        if not (init_dir / "learner.pt").is_file():
            raise RuntimeError(f"{run.name}: its curriculum parent {run.init_from} has no learner.pt in "
                               f"{init_dir}; run the parent first")
    if checkpoints(out):
        cfg = json.loads((out / "config.json").read_text())
        if cfg["steps"] >= steps and _progress(layout, run) >= steps:
            return 0.0
        argv = ["--out", str(out), "--resume", "--steps", str(steps), "--no-progress"]
    else:
        argv = run.train_args(steps, out, init_dir, overrides) + ["--no-progress"]
    out.mkdir(parents=True, exist_ok=True)
    (out / "reproduce.pid").write_text(str(os.getpid()))
    t0 = time.perf_counter()
    prior = _wall_s(out)
    with open(out / "train.log", "a") as f:
        proc = subprocess.Popen([sys.executable, "-m", "trainers.train", *argv], stdout=f, stderr=subprocess.STDOUT,
                                cwd=ROOT)
        while proc.poll() is None:  # the time so far, kept every 30 s, so an interrupted run loses none of it
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                _write_wall(out, prior + time.perf_counter() - t0)
    if proc.returncode != 0:
        raise RuntimeError(f"{run.name}: training failed (exit {proc.returncode}); see {out / 'train.log'}")
    return time.perf_counter() - t0


def _wall_s(out: Path) -> float:
    """[s] the training time a run folder has recorded: ``wall.json``'s, or what its TensorBoard event files
    span (one file per training process, named by its start time, last written at its end) where that is
    more (a process ended by an interruption before it could record its time)."""
    recorded = json.loads((out / "wall.json").read_text())["train_s"] if (out / "wall.json").is_file() else 0.0
    spans = 0.0
    for f in (out / "tb").glob("events.out.tfevents.*"):
        try:
            spans += max(0.0, f.stat().st_mtime - int(f.name.split(".")[3]))
        except (IndexError, ValueError, OSError):
            continue
    return max(recorded, spans)


def _write_wall(out: Path, train_s: float) -> None:
    (out / "wall.json").write_text(json.dumps({"train_s": train_s}))


def finish(layout: Layout, run: Run, steps: int, train_s: float, test_episodes: int) -> dict:
    """Test the trained run on the reference env and write its results and its shipped actor."""
    import torch

    from trainers.evaluate import evaluate
    from trainers.policy import export_policy
    from trainers.train import CURVE_FILE, METRICS_FILE, load_checkpoint

    src = layout.runs / run.name
    t0 = time.perf_counter()
    results = evaluate(src, test_episodes, macro=False)
    test_s = time.perf_counter() - t0
    dst = layout.results / run.name
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("config.json", CURVE_FILE, METRICS_FILE):
        if (src / name).is_file():
            shutil.copyfile(src / name, dst / name)
    (dst / "eval.json").write_text((src / "eval" / "results.json").read_text())
    if any(r.init_from == run.name for r in all_runs()):  # a curriculum parent: what its child starts from
        state = load_checkpoint(src)
        torch.save({"learner": state["learner"]}, dst / "learner.pt")
    export_policy(src, layout.policies / run.name, label=run.label, group=run.group)
    cond = _own_condition(run)
    info = {"name": run.name, "group": run.group, "algo": run.algo, "mode": run.mode, "traffic": run.traffic,
            "seed": run.seed, "init_from": run.init_from, "options": run.options, "steps": steps,
            "train_s": train_s, "test_s": test_s, "test_condition": cond,
            "test": {k: v for k, v in results[cond].items() if k not in ("pet", "pet_code")},
            "machine": {"cpus": os.cpu_count(), "torch_threads": COMMON["torch_threads"]}, "code": _code_version()}
    (dst / "run.json").write_text(json.dumps(info, indent=1))
    return info


def _own_condition(run: Run) -> str:
    """The test condition of the tables: the policy as trained (its own shield, or none), deterministic."""
    shield = run.options.get("shield", "sem" if run.algo == "mappo-pis" else "off")
    return "no shield, deterministic" if shield in ("off", "none") else f"shield {shield}, deterministic"


def _code_version() -> str:
    out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def _commit(layout: Layout, run: Run, info: dict) -> None:
    """Commit the run's results and policy (only those paths) in the repository that holds them."""
    repo = layout.policies.parent
    paths = [str(layout.results / run.name), str(layout.policies / run.name)]
    msg = (f"reproduce: {run.name} trained and tested ({info['steps']:,d} steps in {info['train_s'] / 60:.1f} min; "
           f"test reward {info['test']['reward_mean']:.2f}, crash episodes {info['test']['crash_episodes']:.3f}, "
           f"CAV speed {info['test']['speed']:.2f} m/s on {info['test']['episodes']} reference-env episodes)")
    for _attempt in range(20):
        add = subprocess.run(["git", "add", "--", *paths], cwd=repo, capture_output=True, text=True)
        if add.returncode == 0:
            com = subprocess.run(["git", "commit", "-q", "-m", msg, "--", *paths], cwd=repo, capture_output=True,
                                 text=True)
            if com.returncode == 0:
                return
        time.sleep(3)  # another git process holds the index
    sys.stderr.write(f"reproduce: could not commit {run.name}; its results are in {paths}\n")


def reproduce(runs: list[Run], layout: Layout, steps: int, test_episodes: int, commit: bool, log=sys.stdout,
              overrides: dict | None = None) -> None:
    """Train, test and store every run of ``runs`` that is not done, in order (``overrides``: TrainConfig fields
    set for every run, e.g. a smaller batch for a smoke test)."""
    for run in runs:
        if is_done(layout, run):
            continue
        log.write(f"reproduce: {run.name} ({run.algo}, {run.mode}, {run.traffic}, seed {run.seed})\n")
        log.flush()
        out = layout.runs / run.name
        prior = _wall_s(out)
        train_s = max(prior + _train(layout, run, steps, log, overrides), _wall_s(out))
        _write_wall(out, train_s)
        info = finish(layout, run, steps, train_s, test_episodes)
        log.write(f"reproduce: {run.name} done in {train_s / 60:.1f} min, test reward "
                  f"{info['test']['reward_mean']:.2f}, crash episodes {info['test']['crash_episodes']:.3f}\n")
        log.flush()
        if commit:
            _commit(layout, run, info)


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def main(argv: list[str] | None = None) -> int:
    p = _Parser(prog="python -m trainers.reproduce", description=__doc__.split("\n\n")[0])
    p.add_argument("--grid", choices=sorted(GRIDS), default="paper",
                   help="paper: Tables 1-2, curriculum, ablations; correctors: trainers.compare_shields' runs")
    p.add_argument("--only", help="comma-separated fnmatch patterns of run names")
    p.add_argument("--steps", type=int, default=STEPS, help="env steps of every run (scale down for a smoke test)")
    p.add_argument("--test-episodes", type=int, default=TEST_EPISODES, help="final test episodes per run")
    p.add_argument("--root", help="folder of runs/, results/, policies/ (default: the repository's)")
    p.add_argument("--status", action="store_true", help="show the grid's progress and exit")
    p.add_argument("--list", action="store_true", help="list the runs with their training command lines")
    p.add_argument("--commit", action="store_true", help="git-commit each finished run's results")
    p.add_argument("--n-envs", type=int, help=f"envs per run (default {COMMON['n_envs']}; smaller for a smoke test)")
    p.add_argument("--n-steps", type=int, help=f"decisions per env per update (default {COMMON['n_steps']})")
    args = p.parse_args(argv)
    try:
        if args.steps < 1:
            raise ValueError(f"steps: must be a positive integer, got {args.steps}")
        if args.test_episodes < 1:
            raise ValueError(f"test-episodes: must be a positive integer, got {args.test_episodes}")
        overrides = {}
        for name in ("n_envs", "n_steps"):
            value = getattr(args, name)
            if value is not None:
                if value < 1:
                    raise ValueError(f"{name.replace('_', '-')}: must be a positive integer, got {value}")
                overrides[name] = value
        runs = select(GRIDS[args.grid](), args.only)
        layout = Layout.at(args.root)
        if args.list:
            for r in runs:
                init = layout.results / r.init_from if r.init_from else None
                cmd = " ".join(r.train_args(args.steps, layout.runs / r.name, init, overrides))
                print(f"{r.name:34s} {r.group:10s} python -m trainers.train {cmd}")
            return 0
        if args.status:
            print(status(layout, runs, args.steps))
            return 0
        missing = [r for r in runs if r.init_from and r.init_from not in {x.name for x in runs}
                   and not is_done(layout, next(x for x in all_runs() if x.name == r.init_from))]
        if missing:
            raise ValueError(f"only: {missing[0].name} continues from {missing[0].init_from}, which is neither "
                             "done nor selected")
        reproduce(runs, layout, args.steps, args.test_episodes, args.commit, overrides=overrides)
    except ValueError as err:
        sys.stderr.write(f"reproduce: error: {err}\n")
        return 2
    except RuntimeError as err:
        sys.stderr.write(f"reproduce: {err}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write("reproduce: interrupted; the run resumes from its last checkpoint next time\n")
        return 130
    print(status(Layout.at(args.root), runs, args.steps))
    return 0


__all__ = ["Layout", "Run", "manifest", "reproduce", "select", "status"]

if __name__ == "__main__":
    raise SystemExit(main())
