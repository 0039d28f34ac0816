"""Closed loop in highway-env under the bounded model: zero crashes on certified steps, counted.

    python scripts/bounded_closed_loop.py --shield sem --decisions 100000      # resumable, one JSON per shield

Episodes of the reference env (hard, heterogeneous HVs) inside ShieldWrapper(SHIELD, prediction_model=
"bounded") with the default bounds; at every decision each HV's acceleration is overridden in highway-env by
a behaviour within the bounds (constant, bang-bang, piecewise or adversarial, drawn per decision; steering
and MOBIL stay highway-env's); the CAVs take random available actions. Counts CAV decisions, certified ones,
crashes, and crashes of CAVs certified at that decision, into results/robust/closed_loop_SHIELD.json after
every chunk of episodes, so an interrupted run goes on from there.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shield", default="sem")
    p.add_argument("--decisions", type=int, default=100_000, help="CAV decisions to reach")
    p.add_argument("--chunk", type=int, default=5, help="episodes per saved chunk")
    p.add_argument("--out", default=str(ROOT / "results" / "robust"))
    args = p.parse_args(argv)
    from shieldpis.adversary import closed_loop_highway_env

    path = Path(args.out) / f"closed_loop_{args.shield}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    total = json.loads(path.read_text()) if path.is_file() else {
        "shield": args.shield, "episodes": 0, "decisions": 0, "certified": 0, "certified_crashes": 0, "crashes": 0,
        "seconds": 0.0,
        "setup": "hard mode, heterogeneous HVs, default HVBounds, random CAV actions, seeds from 100000"}
    while total["decisions"] < args.decisions:
        t0 = time.perf_counter()
        counts = closed_loop_highway_env(args.shield, args.chunk, seed=100_000 + total["episodes"])
        for k in ("decisions", "certified", "certified_crashes", "crashes"):
            total[k] += counts[k]
        total["episodes"] += args.chunk
        total["seconds"] += time.perf_counter() - t0
        path.write_text(json.dumps(total, indent=1))
        print(json.dumps(total), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
