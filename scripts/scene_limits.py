"""Decision time of every built-in shield on scenes at the declared size limits (``shieldpis.scene``:
``MAX_VEHICLES``, ``MAX_CAVS``), the numbers docs/guarantees.md quotes.

The scenes are made to be one interaction cluster, the costly case (cost grows with the cluster, not the road):
every vehicle queued on a straight road, 7 m apart (2 m gaps between 5 m boxes), at 25 m/s behind a stopped
leader, the CAVs proposing FASTER, so that every CAV conflicts and the shields search, repair and solve.
``--layout`` picks where the CAVs are in the queue (front, back, spread) and on one or two lanes. Wall and
CPU time per decision are printed (CPU time: of this process, less sensitive to other load on the machine).

    python scripts/scene_limits.py [--cavs N] [--vehicles N] [--repeats 3] [--shield sem ...]
"""

from __future__ import annotations

import argparse
import json
import time

from shieldpis import Scene, make_shield
from shieldpis.scene import MAX_CAVS, MAX_VEHICLES

ROAD = {"lanes": [{"from": "a", "to": "b", "id": k, "start": [0.0, 4.0 * k], "end": [100000.0, 4.0 * k]}
                  for k in range(2)]}
GAP = 7.0  # [m] centre to centre along a lane


def queue_scene(n_cavs: int, n_vehicles: int, layout: str) -> Scene:
    """``n_vehicles`` queued behind a stopped leader (index 0, at the front), ``n_cavs`` of them CAVs."""
    where, lanes = layout.split("-")
    n_lanes = 2 if lanes == "two" else 1
    if where == "front":
        cav = set(range(n_cavs))
    elif where == "back":
        cav = set(range(n_vehicles - n_cavs, n_vehicles))
    else:  # spread evenly through the queue
        cav = {round(k * (n_vehicles - 1) / max(n_cavs - 1, 1)) for k in range(n_cavs)}
    vehicles = []
    for i in range(n_vehicles):
        lane = i % n_lanes
        x = 10.0 + GAP * ((n_vehicles - 1 - i) // n_lanes)
        vehicles.append({"id": f"v{i}", "kind": "cav" if i in cav else "hv", "x": x, "y": 4.0 * lane,
                         "heading": 0.0, "speed": 0.0 if i < n_lanes else 25.0, "lane": ["a", "b", lane]})
    return Scene.from_dict({"schema": "shieldpis.scene/1", "road": ROAD, "vehicles": vehicles,
                            "actions": {f"v{i}": 3 for i in cav}})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cavs", type=int, default=MAX_CAVS, help=f"CAVs (default: the limit, {MAX_CAVS})")
    parser.add_argument("--vehicles", type=int, default=MAX_VEHICLES,
                        help=f"vehicles in all (default: the limit, {MAX_VEHICLES})")
    parser.add_argument("--repeats", type=int, default=3, help="decisions timed per shield and layout")
    parser.add_argument("--shield", action="append", help="shields (default: sem fcl qp)")
    parser.add_argument("--layout", action="append",
                        help="front-one, back-one, spread-one, front-two, ... (default: all six)")
    parser.add_argument("--json", action="store_true", help="one JSON object")
    args = parser.parse_args()
    rows = []
    for layout in args.layout or [f"{w}-{n}" for w in ("front", "back", "spread") for n in ("one", "two")]:
        scene = queue_scene(args.cavs, args.vehicles, layout)
        for name in args.shield or ("sem", "fcl", "qp"):
            shield = make_shield(name)
            times, cpu = [], []
            for _ in range(args.repeats):
                start, start_cpu = time.perf_counter(), time.process_time()
                result = shield.correct(scene, scene.actions)
                times.append(time.perf_counter() - start)
                cpu.append(time.process_time() - start_cpu)
            rows.append({"layout": layout, "shield": name, "cavs": scene.n_cavs, "vehicles": scene.n_vehicles,
                         "max_s": max(times), "min_s": min(times), "max_cpu_s": max(cpu), "certified_cavs":
                         sum(c.certified for c in result.certificates.values())})
            if not args.json:
                r = rows[-1]
                print(f"{layout:<11} {name:<4} {r['cavs']:>3} CAVs {r['vehicles']:>4} vehicles: decision "
                      f"max {r['max_s']:.2f} s, min {r['min_s']:.2f} s, CPU max {r['max_cpu_s']:.2f} s "
                      f"({r['certified_cavs']} certified)", flush=True)
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
