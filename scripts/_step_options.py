"""The options the step-timing scripts (ab_builds.py, sem_step_profile.py) share: scenes, steps, warm-up,
shield and seed of a hard-mode run with seeded random actions."""

from __future__ import annotations

import argparse


def add_step_options(parser: argparse.ArgumentParser, steps: int, warmup: int) -> None:
    """--scenes, --steps, --warmup, --shield and --seed, with these defaults for the timed and warm-up steps."""
    parser.add_argument("--scenes", type=int, default=256, help="E, scenes per step (default: 256)")
    parser.add_argument("--steps", type=int, default=steps, help=f"timed steps (default: {steps})")
    parser.add_argument("--warmup", type=int, default=warmup, help=f"steps before timing (default: {warmup})")
    parser.add_argument("--shield", default="sem", help="shield name, or none (default: sem)")
    parser.add_argument("--seed", type=int, default=0)


def parse_step_options(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """The parsed options, the step counts checked (a usage error otherwise)."""
    args = parser.parse_args(argv)
    if args.scenes < 1 or args.steps < 1 or args.warmup < 0:
        parser.error("--scenes and --steps must be >= 1, --warmup >= 0")
    return args
