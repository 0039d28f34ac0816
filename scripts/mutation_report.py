"""The mutation score of the last ``mutmut run`` (``make mutation``), per file, and the surviving mutants.

    python scripts/mutation_report.py [--diffs]

Score = killed / all mutants that were tested. Killed: a test failed, timed out, or the test process crashed
(mutmut's "segfault": a mutant that hands python-fcl no object dies in C; ``make test`` fails on it exactly as
on a failed assertion, so the suite detects it); the crashes are also counted in their own column. A mutant
no selected test runs ("no tests") counts as a survivor: it is a line the suite does not reach. ``--diffs``
prints every survivor's diff (``mutmut show``).
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import subprocess
import sys

KILLED = {"killed", "timeout", "segfault"}  # segfault: the suite's process dies, so the suite fails
NOT_TESTED = {"skipped", "not checked"}


def _mutmut(*args: str) -> str:
    exe = [sys.executable, "-m", "mutmut", *args]
    return subprocess.run(exe, capture_output=True, text=True, check=True).stdout


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--diffs", action="store_true", help="print the diff of every surviving mutant")
    parser.add_argument("--only", help="a JSON list of mutant names to report on (a sample)")
    args = parser.parse_args(argv)
    only = set(json.loads(open(args.only).read())) if args.only else None
    rows = []
    for line in _mutmut("results", "--all", "true").splitlines():
        name, _, status = line.strip().rpartition(": ")
        if name and (only is None or name in only):
            rows.append((name, status))
    if not rows:
        print("no mutation results: run `make mutation` first", file=sys.stderr)
        return 2
    by_module: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for name, status in rows:
        match = re.match(r"^(.*?)\.x[_\u01c1]", name)  # module.x_function__mutmut_N, module.xǁClassǁmethod...
        by_module[match.group(1) if match else name.rsplit(".", 1)[0]][status] += 1
    survivors = [(n, s) for n, s in rows if s not in KILLED | NOT_TESTED]
    print(f"{'module':<32} {'mutants':>8} {'killed':>7} {'crashed':>8} {'survived':>9} {'no tests':>9} "
          f"{'score':>7}")
    total = collections.Counter()
    for module in sorted(by_module):
        c = by_module[module]
        total.update(c)
        tested = sum(c.values()) - sum(c[s] for s in NOT_TESTED)
        killed = sum(c[s] for s in KILLED)
        print(f"{module:<32} {tested:>8} {killed:>7} {c['segfault']:>8} {c['survived']:>9} {c['no tests']:>9} "
              f"{100 * killed / max(tested, 1):>6.1f}%")
    tested = sum(total.values()) - sum(total[s] for s in NOT_TESTED)
    killed = sum(total[s] for s in KILLED)
    p = killed / max(tested, 1)
    band = f" +- {200 * (p * (1 - p) / max(tested, 1)) ** 0.5:.1f} (95%, a sample)" if only is not None else ""
    print(f"{'all':<32} {tested:>8} {killed:>7} {total['segfault']:>8} {total['survived']:>9} "
          f"{total['no tests']:>9} {100 * p:>6.1f}%{band}")
    other = {s: n for s, n in total.items() if s not in KILLED | NOT_TESTED | {"survived", "no tests"}}
    if other:
        print("other outcomes:", other)
    print(f"\nsurvivors ({len(survivors)}):")
    for name, status in survivors:
        print(f"  {name}: {status}")
        if args.diffs:
            print(_mutmut("show", name))
    return 0


if __name__ == "__main__":
    sys.exit(main())
