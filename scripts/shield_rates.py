"""Env-steps/s of the fast env with several shields, side by side, further into the episodes than
``shieldpis bench sim`` times them: E scenes (hard mode, seeded random actions, resets included), each shield's
env warmed up for ``--warmup`` steps, then timed in ``--rounds`` interleaved slices of ``--seconds / --rounds``
each, on one core; prints each shield's env-steps/s and its ratio to the first.

    python scripts/shield_rates.py --shields sem,fcl,qp --seconds 8 --rounds 5 --warmup 1
"""

from __future__ import annotations

import argparse
import json

from shieldpis.bench_sim import _Fast, _one_core, _rates


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shields", default="sem,fcl,qp", help="comma-separated shield names (default: sem,fcl,qp)")
    parser.add_argument("--scenes", type=int, default=256, help="E, scenes per step (default: 256)")
    parser.add_argument("--seconds", type=float, default=8.0, help="timing per shield [s] (default: 8)")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved slices (default: 5)")
    parser.add_argument("--warmup", type=int, default=1, help="steps before timing, per shield (default: 1)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    names = [name.strip() for name in args.shields.split(",") if name.strip()]
    if not names or args.scenes < 1 or args.seconds <= 0 or args.rounds < 1 or args.warmup < 0:
        parser.error("--shields must name a shield; --scenes, --rounds >= 1, --seconds > 0, --warmup >= 0")
    with _one_core():
        runners = {name: _Fast(args.scenes, name, args.seed, "hard") for name in names}
        for runner in runners.values():  # _Fast has taken one step already
            for _ in range(max(args.warmup - 1, 0)):
                runner.advance(0.0)
        rates = _rates(runners, args.seconds, args.rounds)
    out = {"scenes": args.scenes, "seconds": args.seconds, "rounds": args.rounds, "warmup": args.warmup,
           "env_steps_per_s": rates, "ratios": {f"{k}/{names[0]}": rates[k] / rates[names[0]] for k in names[1:]}}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
