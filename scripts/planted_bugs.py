"""Plant known bugs in the shields one at a time and show that the proof suite catches each (``make plants``).

    python scripts/planted_bugs.py [--only NAME ...] [--workers 2] [--keep]

Each plant is a one-place edit of the source (an exact text replacement, checked to apply) made in a copy
of the tracked tree in a temporary directory; the copy's suite (the ``ci`` Hypothesis profile, the test
files the plant's module is tested by) then runs. A plant is *caught* when a test fails; the report counts
the failing tests and names the first few with their first error line. Exit status 1 when some plant is not caught,
2 when a plant no longer applies (the code it edits changed). Nothing outside the temporary copy changes.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SUITE = ["proofs_tests/test_proofs.py", "proofs_tests/test_shields.py"]


@dataclass(frozen=True)
class Plant:
    name: str
    what: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...] = tuple(SUITE)


# where the SEM builds its result from the final roll-out (the three reporting plants edit just before it)
_SEM_REPORT = ("            traj = Trajectories(scene.ids, states, crashed, lanes, targets, self.dt, "
               "self.prediction_model)\n            result = base_result(")
_HELPERS = ("proofs_tests/test_soundness_helpers.py",)

PLANTS = [
    Plant("skip-last-sample", "certificates ignore the last sample of the horizon",
          "shieldpis/shields/base.py",
          "        m = margin[c]\n        bad = (m <= TOUCH_TOL).any(axis=0) | traj.crashed[i]",
          "        m = margin[c][:, :-1]\n        bad = (m <= TOUCH_TOL).any(axis=0) | traj.crashed[i][:-1]"),
    Plant("same-lane-only", "a CAV is checked only against vehicles on its own lane at sample 0 (and obstacles)",
          "shieldpis/shields/base.py",
          "    sep[np.arange(len(cav)), cav] = np.inf\n",
          "    sep[np.arange(len(cav)), cav] = np.inf\n"
          "    lanes = np.concatenate([scene.lane, np.full(len(scene.road.obstacle_boxes), -1)])\n"
          "    sep[(scene.lane[cav][:, None] != lanes[None, :]) & (lanes[None, :] >= 0)] = np.inf\n"),
    Plant("no-obstacles", "the merge-lane end's obstacle is left out of the check",
          "shieldpis/shields/base.py",
          "    sep[np.arange(len(cav)), cav] = np.inf\n",
          "    sep[np.arange(len(cav)), cav] = np.inf\n    sep[:, len(scene.ids):] = np.inf\n"),
    Plant("touch-is-clear", "boxes that touch (gap 0 within rounding) count as clear",
          "shieldpis/shields/base.py",
          "        bad = (m <= TOUCH_TOL).any(axis=0) | traj.crashed[i]",
          "        bad = (m < -TOUCH_TOL).any(axis=0) | traj.crashed[i]"),
    Plant("no-crash-rule", "the simulator's own collision rule (contact anticipated one frame ahead) is ignored",
          "shieldpis/shields/base.py",
          "        bad = (m <= TOUCH_TOL).any(axis=0) | traj.crashed[i]",
          "        bad = (m <= TOUCH_TOL).any(axis=0)"),
    Plant("sem-keeps-proposal", "the SEM never replaces a proposal (its conflict check always passes)",
          "shieldpis/shields/sem.py",
          "            out[e] = ((sep[0] <= self.safety_distance + TOUCH_TOL).any(axis=(1, 2))\n"
          "                      | crashed[e][scene.cav_indices].any(axis=1))",
          "            out[e] = False"),
    Plant("sem-half-horizon", "the SEM judges candidates on the first half of the horizon only",
          "shieldpis/shields/sem.py",
          "            out[e] = ((sep[0] <= self.safety_distance + TOUCH_TOL).any(axis=(1, 2))",
          "            out[e] = ((sep[0][..., : sep[0].shape[-1] // 2] <= self.safety_distance + TOUCH_TOL)"
          ".any(axis=(1, 2))"),
    Plant("fcl-sample-band", "the fcl shield's exact distance check is skipped (SAT's lower bound taken as clear)",
          "shieldpis/shields/fcl.py",
          "            conflict[en, cn, on, kn] = d <= thr",
          "            conflict[en, cn, on, kn] = False",
          ("proofs_tests/test_fcl.py", *SUITE)),
    Plant("fcl-no-intervals", "the fcl shield reports continuous-time certificates without checking intervals",
          "shieldpis/shields/fcl.py",
          "                intervals[en, cn, on, kn] = ~proved",
          "                intervals[en, cn, on, kn] = False",
          ("proofs_tests/test_fcl.py", *SUITE)),
    Plant("qp-trusts-its-model", "the qp shield certifies its profile without the exact re-check on the joint roll-out",
          "shieldpis/shields/qp.py",
          "        if not result.certified:\n",
          "        result = replace(result, certificates={k: replace(c, certified=True, first_conflict=None)\n"
          "                                               for k, c in result.certificates.items()})\n"
          "        if not result.certified:\n",
          ("proofs_tests/test_qp.py", *SUITE)),
    Plant("batch-drops-obstacles", "the batched SEM (fast env path) leaves the obstacles out of its check",
          "shieldpis/shields/batch.py",
          "    present = np.concatenate([state.active[rows], np.ones((k, o), dtype=bool)], axis=1)  # (K, V + O)",
          "    present = np.concatenate([state.active[rows], np.zeros((k, o), dtype=bool)], axis=1)  # (K, V + O)",
          ("proofs_tests/test_shield_details.py", "proofs_tests/test_fast_merge.py")),
    # three shields that report something other than their prediction, each certifying honestly on what it
    # reports: caught by assert_sound alone (it re-derives the trajectories), in the file whose shield tests
    # use only the soundness helpers
    Plant("sem-frozen", "the SEM reports trajectories in which nobody moves, and certifies on them",
          "shieldpis/shields/sem.py", _SEM_REPORT,
          "            states = np.repeat(states[:, :1], states.shape[1], axis=1)  # planted: nobody moves\n"
          "            crashed = np.repeat(crashed[:, :1], crashed.shape[1], axis=1)\n"
          "            separation = None\n" + _SEM_REPORT,
          _HELPERS),
    Plant("sem-cv-as-idm-mobil", "the SEM reports a constant-velocity prediction labelled idm-mobil, certified on it",
          "shieldpis/shields/sem.py", _SEM_REPORT,
          "            states, crashed, targets = (a[0] for a in rollout_action_sets(  # planted\n"
          "                scene, np.asarray(final)[None], 'constant-velocity', self.horizon, self.intent_model,\n"
          "                self.frames_per_decision, self.dt))\n"
          "            separation = None\n" + _SEM_REPORT,
          _HELPERS),
    Plant("sem-one-sample-late", "the SEM reports every trajectory one sample late, and certifies on that",
          "shieldpis/shields/sem.py", _SEM_REPORT,
          "            states = np.concatenate([states[:, :1], states[:, :-1]], axis=1)  # planted\n"
          "            crashed = np.concatenate([crashed[:, :1], crashed[:, :-1]], axis=1)\n"
          "            separation = None\n" + _SEM_REPORT,
          _HELPERS),
    Plant("igm-one-decision-short", "the IGM's intents stop one decision before the horizon (held still after)",
          "shieldpis/intent.py",
          "def rollout_cavs(",
          "def rollout_cavs(*args, **kwargs):\n"
          "    states, a, b = _rollout_cavs(*args, **kwargs)\n"
          "    states = states.copy()\n"
          "    states[:, -3:] = states[:, -4:-3]\n"
          "    return states, a, b\n\n\ndef _rollout_cavs(",
          ("proofs_tests/test_models.py", "proofs_tests/test_models_parity.py", *SUITE)),
]


def tracked_copy(dest: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for name in files.decode().split("\0"):
        if name:
            src, dst = ROOT / name, dest / name
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)
    for so in (ROOT / "shieldpis" / "models").glob("_kernel*.so"):  # the compiled frame, as built here
        shutil.copy2(so, dest / "shieldpis" / "models" / so.name)


def plant(tree: Path, p: Plant) -> None:
    path = tree / p.path
    text = path.read_text()
    if text.count(p.old) != 1:
        raise SystemExit(f"planted_bugs: plant {p.name!r} no longer applies: its text occurs "
                         f"{text.count(p.old)} times in {p.path}")
    path.write_text(text.replace(p.old, p.new))


def run(tree: Path, p: Plant, workers: int) -> tuple[list[tuple[str, str]], float]:
    """The failing tests of the plant's suite, each with its first assertion line, and the seconds taken."""
    env = {**os.environ, "PYTHONPATH": str(tree), "HYPOTHESIS_PROFILE": "ci", "PYTHONDONTWRITEBYTECODE": "1"}
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--tb=short", "-rfE",
           *(["-n", str(workers)] if workers > 1 else []), *p.tests]
    start = time.perf_counter()
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    out = proc.stdout + proc.stderr
    # the first "E " line of each failure's section ("____ test_name[params] ____"), by test name
    first_error: dict[str, str] = {}
    name = None
    for line in out.splitlines():
        head = re.match(r"^_+ (\S+) _+$", line)
        if head:
            name = head.group(1).strip()
        elif name and line.startswith("E ") and name not in first_error:
            first_error[name] = line[1:].strip()
    failing = []
    for m in re.finditer(r"^(FAILED|ERROR) (\S+)", out, flags=re.M):
        test = m.group(2)
        failing.append((test, first_error.get(test.split("::")[-1], "")[:150]))
    if proc.returncode != 0 and not failing:
        failing = [("(the suite did not run)", out.strip().splitlines()[-1][:150] if out.strip() else "")]
    return failing, seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", help="plant names (default: all)")
    parser.add_argument("--workers", type=int, default=2, help="pytest-xdist workers (default 2)")
    parser.add_argument("--keep", action="store_true", help="keep the temporary trees")
    parser.add_argument("--list", action="store_true", help="list the plants and stop")
    args = parser.parse_args(argv)
    plants = PLANTS if not args.only else [p for p in PLANTS if p.name in args.only]
    if args.only and len(plants) != len(args.only):
        known = ", ".join(p.name for p in PLANTS)
        print(f"planted_bugs: --only: unknown plant among {args.only} (known: {known})", file=sys.stderr)
        return 2
    if args.list:
        for p in plants:
            print(f"{p.name:24s} {p.path:28s} {p.what}")
        return 0
    missed = 0
    for p in plants:
        tree = Path(tempfile.mkdtemp(prefix=f"plant-{p.name}-"))
        try:
            tracked_copy(tree)
            plant(tree, p)
            failing, seconds = run(tree, p, args.workers)
        finally:
            if not args.keep:
                shutil.rmtree(tree, ignore_errors=True)
        missed += not failing
        print(f"{p.name}: {p.what} ({p.path})")
        if failing:
            print(f"  caught by {len(failing)} failing test(s) ({seconds:.0f} s), among them:")
            for test, line in failing[:4]:
                print(f"    {test}\n      {line}")
        else:
            print(f"  NOT caught ({seconds:.0f} s, {' '.join(p.tests)})")
        sys.stdout.flush()
    print(f"{len(plants) - missed} of {len(plants)} plants caught")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
