"""Two builds of shieldpis stepped in one process, alternately, on the same actions: the ratio of their
shielded env-step times, and a check that they give the same observations, rewards and terminations.

    python scripts/ab_builds.py BASE [NEW] [--scenes 256] [--steps 150] [--shield sem] [--seed 0]

BASE and NEW are source trees holding a ``shieldpis`` package with its kernel built (NEW: this checkout), e.g.
``git worktree add /tmp/base <commit> && (cd /tmp/base && python setup.py build_ext --inplace)``. Each
package is copied into a temporary folder under its own name (its imports renamed), so both live in one
process. Steps alternate between the two envs (which goes first alternates too), so the machine's drift
reaches both alike; hard mode, seeded random actions, resets included, the process pinned to one CPU.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _step_options import add_step_options, parse_step_options

_IMPORT_NAME = re.compile(r"\bshieldpis\b(?=[^/])")  # the package's name, not the env ids ("shieldpis/...")


def _copy_as(tree: Path, name: str, into: Path) -> None:
    source = tree / "shieldpis"
    if not (source / "__init__.py").is_file():
        raise SystemExit(f"{tree}: no shieldpis package there")
    if not list((source / "models").glob("_kernel*.so")):
        raise SystemExit(f"{tree}: the kernel is not built there (python setup.py build_ext --inplace)")
    target = into / name
    shutil.copytree(source, target, ignore=shutil.ignore_patterns("__pycache__"))
    for path in target.rglob("*.py"):
        path.write_text(_IMPORT_NAME.sub(name, path.read_text()))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("base", type=Path, help="source tree of the base build")
    parser.add_argument("new", type=Path, nargs="?", default=Path(__file__).resolve().parents[1],
                        help="source tree of the new build (default: this checkout)")
    add_step_options(parser, steps=150, warmup=20)
    args = parse_step_options(parser, argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    folder = Path(tempfile.mkdtemp(prefix="shieldpis-ab-"))
    try:
        envs = []
        for name, tree in (("shieldpis_base", args.base), ("shieldpis_new", args.new)):
            _copy_as(tree.resolve(), name, folder)
        sys.path.insert(0, str(folder))
        for name in ("shieldpis_base", "shieldpis_new"):
            package = importlib.import_module(name)
            fast_merge = importlib.import_module(name + ".envs.fast_merge")
            shield = None if args.shield == "none" else package.make_shield(args.shield, seed=args.seed)
            env = fast_merge.FastMergeEnv(args.scenes, config={"mode": "hard"}, shield=shield)
            env.reset(seed=args.seed)
            envs.append(env)
        rng = np.random.default_rng(args.seed)
        spent = np.zeros((2, args.steps))
        for k in range(args.warmup + args.steps):
            actions = rng.integers(0, 5, size=(args.scenes, envs[0].max_cavs))
            outs = [None, None]
            for j in ((0, 1) if k % 2 else (1, 0)):
                start = time.perf_counter()
                outs[j] = envs[j].step(actions)
                if k >= args.warmup:
                    spent[j, k - args.warmup] = time.perf_counter() - start
            for a, b in zip(outs[0][:4], outs[1][:4]):  # observations, rewards, terminated, truncated
                if not np.array_equal(a, b):
                    raise SystemExit(f"step {k}: the two builds differ")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    base, new = spent.sum(axis=1)
    print(f"ab_builds: E = {args.scenes}, shield {args.shield}, {args.steps} steps each after {args.warmup}, "
          "one core, alternating")
    print(f"base {base / args.steps * 1e3:.2f} ms/step, new {new / args.steps * 1e3:.2f} ms/step; "
          f"base / new = {base / new:.3f} (median per step {np.median(spent[0] / spent[1]):.3f}); outputs equal")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
