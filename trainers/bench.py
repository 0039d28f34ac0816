"""End-to-end training throughput of MAPPO-PIS with the SEM (rollouts + updates), backends side by side.

    python -m trainers.bench                      # default: 3 updates per configuration, easy mode
    python -m trainers.bench --updates 5 --fast-envs 128

Each configuration trains a fresh run (seed 0, easy mode, MAPPO-PIS, shield sem, intents on) for
``--updates`` updates and reports env steps per second over the updates after the first (the first includes
start-up: Ray actors, caches). Configurations: the reference env in-process, the fast simulator
in-process, and each on Ray with ``--ray-workers`` workers. The printed ratio is against the first line.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time

from trainers.config import TrainConfig
from trainers.train import Trainer


def measure(label: str, updates: int, **overrides) -> float:
    """Env steps per second of updates 2..``updates`` of a fresh MAPPO-PIS + SEM run."""
    with tempfile.TemporaryDirectory() as out:
        cfg = TrainConfig(algo="mappo-pis", shield="sem", mode="easy", seed=0, out=out, progress=False,
                          checkpoint_every=10 ** 6, **overrides)
        per_update = cfg.n_envs * cfg.n_steps
        cfg.steps = per_update * updates
        trainer = Trainer(cfg)
        stamps = []
        try:
            t0 = time.perf_counter()
            hist = trainer.run()
            stamps = [h["fps"] for h in hist]
        finally:
            trainer.close()
        wall = time.perf_counter() - t0
    later = stamps[1:] or stamps
    fps = per_update * len(later) / sum(per_update / f for f in later)
    print(f"{label:40s} {fps:8.1f} env steps/s  (batch {per_update}, {updates} updates, {wall:.1f} s wall)",
          flush=True)
    return fps


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trainers.bench", description=__doc__.splitlines()[0])
    p.add_argument("--updates", type=int, default=3)
    p.add_argument("--ref-envs", type=int, default=8, help="envs of the reference-env configurations")
    p.add_argument("--fast-envs", type=int, default=64, help="scenes of the fast-simulator configurations")
    p.add_argument("--n-steps", type=int, default=125, help="decisions per env per update")
    p.add_argument("--ray-workers", type=int, default=2)
    p.add_argument("--only", choices=["ref", "fast", "all"], default="all")
    args = p.parse_args(argv)
    if args.updates < 2:
        sys.stderr.write("bench: error: updates: must be at least 2\n")
        return 2
    rows = []
    if args.only in ("ref", "all"):
        rows.append(measure("reference env, local", args.updates, n_envs=args.ref_envs, n_steps=args.n_steps))
        rows.append(measure(f"reference env, Ray x{args.ray_workers}", args.updates, n_envs=args.ref_envs,
                            n_steps=args.n_steps, ray=True, ray_workers=args.ray_workers))
    if args.only in ("fast", "all"):
        rows.append(measure("fast sim, local", args.updates, n_envs=args.fast_envs, n_steps=args.n_steps,
                            sim="fast"))
        rows.append(measure(f"fast sim, Ray x{args.ray_workers}", args.updates, n_envs=args.fast_envs,
                            n_steps=args.n_steps, sim="fast", ray=True, ray_workers=args.ray_workers))
    print("ratios to the first line: " + ", ".join(f"{r / rows[0]:.2f}" for r in rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
