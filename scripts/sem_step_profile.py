"""Where a shielded step of the fast simulator goes: the time inside each C routine of the kernel library, and
the rest (Python and numpy), per scene and step, in steady state.

    python scripts/sem_step_profile.py [--scenes 256] [--steps 60] [--warmup 60] [--shield sem] [--seed 0]

Hard mode, seeded random actions, resets included, the process pinned to one CPU (as ``shieldpis bench
sim``). Every call into the library is timed by a thin wrapper (a few hundred calls per step, so the
wrapper's own cost is small). Also prints the frames simulated per scene and step by ``shieldpis_run`` calls
(the env step and the proposals' roll-outs) and the time per frame.
"""

from __future__ import annotations

import argparse
import collections
import os
import time

import numpy as np
from _step_options import add_step_options, parse_step_options


class _Timed:
    """The kernel library, each function call timed into ``spent``; frames counted from ``shieldpis_run``."""

    def __init__(self, lib, spent: collections.Counter) -> None:
        self._lib, self._spent = lib, spent

    def __getattr__(self, name: str):
        fn = getattr(self._lib, name)

        def timed(*args):
            start = time.perf_counter()
            out = fn(*args)
            self._spent[name] += time.perf_counter() - start
            if name == "shieldpis_run":  # (tables, state, E, V, n_frames, ...)
                self._spent["frames"] += args[2] * args[4]
            return out

        return timed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_step_options(parser, steps=60, warmup=60)
    args = parse_step_options(parser, argv)

    from shieldpis import make_shield
    from shieldpis.envs.fast_merge import FastMergeEnv
    from shieldpis.models import _ckernel

    if not _ckernel.available():
        parser.error("the compiled kernel is not built (pip install -e .)")
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    e = args.scenes
    shield = None if args.shield == "none" else make_shield(args.shield, seed=args.seed)
    env = FastMergeEnv(e, config={"mode": "hard"}, shield=shield)
    env.reset(seed=args.seed)
    rng = np.random.default_rng(args.seed)
    for _ in range(args.warmup):
        env.step(rng.integers(0, 5, size=(e, env.max_cavs)))
    spent: collections.Counter = collections.Counter()
    lib = _ckernel._load()
    _ckernel._LIB = _Timed(lib, spent)
    try:
        start = time.perf_counter()
        for _ in range(args.steps):
            env.step(rng.integers(0, 5, size=(e, env.max_cavs)))
        total = time.perf_counter() - start
    finally:
        _ckernel._LIB = lib
    frames = spent.pop("frames")
    per = 1e6 / (args.steps * e)  # seconds -> us per scene and step
    print(f"shielded step profile: E = {e}, shield {args.shield}, {args.steps} steps after {args.warmup}, one core")
    print(f"{'total':28s} {total * per:8.2f} us per scene and step")
    for name, seconds in spent.most_common():
        print(f"  {name:26s} {seconds * per:8.2f}")
    print(f"  {'python and numpy':26s} {(total - sum(spent.values())) * per:8.2f}")
    print(f"frames per scene and step in shieldpis_run {frames / (args.steps * e):.2f}; "
          f"{spent['shieldpis_run'] / max(frames, 1) * 1e6:.3f} us per scene-frame (the candidates' roll-outs run "
          f"inside shieldpis_sem, the SEM's decision loop)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
