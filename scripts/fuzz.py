"""Hostile input against the ``shieldpis`` command and the Python API, for a set time (``make fuzz``).

    python scripts/fuzz.py [--seconds 600] [--timeout 60] [--json]

Hypothesis generates the inputs: scene and result files that are valid ones mutated (a value replaced by a
huge, tiny, non-finite, wrongly typed or deeply nested one, a key dropped or added, vehicles duplicated or
multiplied past the size limits), raw bytes (binary, truncated JSON, UTF-16 / UTF-32 / Latin-1 / BOM
encodings, deep nesting, integers of thousands of digits), paths that are not regular files (FIFOs, folders,
character devices), hostile command-line options (``--config``, ``--shield``, ``--plot``, ``--kernel``,
``--plugin``) and ``SHIELDPIS_KERNEL`` values. Each input goes to the CLI in-process (``shieldpis.cli.main``:
``validate``, ``certify``, ``verify``, ``compare``, ``scene``) or to the API (``Scene.from_json``,
``Scene.from_dict``, ``make_shield(...).correct``, ``verify``).

Every outcome is classified:

- ``refused``: exit 2 and exactly one line on stderr, ``shieldpis: error: <field>: ...``, nothing on stdout
  (API: a ``ValueError`` / ``SceneError`` of one line);
- ``accepted``: exit 0 (API: a value returned), or ``verify``'s exit 1 with its JSON list of violations;
- ``bad-message``: exit 2 with anything but one such line, or output on stdout with it;
- ``internal-error``: the CLI's exit 1 ``internal error`` (an exception the code did not expect);
- ``traceback``: an exception out of ``main`` or out of the API other than the documented ``ValueError``;
- ``crash``: the worker process died by a signal (a segfault in native code);
- ``hang``: one input ran past ``--timeout`` seconds (the worker is killed and restarted).

The inputs run in a worker process that the parent watches (crash and hang detection); the parent restarts
it, with a fresh seed, after each crash or hang, and prints the counts at the end. Inputs whose outcome is
not ``refused`` or ``accepted`` are saved under the printed folder. Exit status 1 when any was found.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GOOD = ("refused", "accepted")
EDGES = {  # the ends of each field's accepted range (shieldpis.scene._RANGES) and a few points inside
    "x": [-1e6, 1e6, 0.0, 419.0, 420.0, 5e-324], "y": [-1e6, 1e6, 4.0, 10.5, -5e-324],
    "heading": [-1e3, 1e3, math.pi, -math.pi / 2, 1e-300], "speed": [-50.0, 50.0, 0.0, 40.0, -40.0, 1e-300],
    "length": [50.0, 1e-300, 5e-324, 0.1], "width": [50.0, 1e-300, 5e-324, 0.1],
    "lane_change_timer": [0.0, 1e3, 1e-300], "delta": [20.0, 1e-300, 5e-324, 0.5],
    "target_speed": [-50.0, 50.0, 0.0], "impact": [[100.0, -100.0], [1e-300, 0.0], [-100.0, 100.0]],
    "crashed": [True],
}
BAD = ("bad-message", "internal-error", "traceback", "crash", "hang")
KINDS = GOOD + BAD

# ---------------------------------------------------------------------------------------- strategies


def _strategies():
    from hypothesis import strategies as st

    from shieldpis.testing import scene_dicts

    hostile_numbers = st.one_of(
        st.sampled_from([1e160, -1e160, 1e308, -1e308, 5e-324, float("nan"), float("inf"), -float("inf"), 0.0,
                         -0.0, 10**30, 10**31, -10**40, 2**63, 2**64 + 1, 1e6 + 1, 1e7, 1e15, 1e154, 1e155]),
        st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**50, 10**50),
    )
    junk = st.one_of(st.none(), st.booleans(), st.text(max_size=8), hostile_numbers,
                     st.lists(st.integers(), max_size=3), st.dictionaries(st.text(max_size=3), st.integers(),
                                                                          max_size=2),
                     st.just("\n\x1b[31m\u2028"),
                     st.builds(lambda: [[[[[[[[[[]]]]]]]]]]))  # a fresh list each time: mutations edit in place

    @st.composite
    def mutated(draw, base):
        """``base`` (a JSON-like value) with a few leaves replaced, keys dropped or added."""
        data = json.loads(json.dumps(base))
        for _ in range(draw(st.integers(1, 3))):
            path = []
            node = data
            while isinstance(node, (dict, list)) and node and draw(st.integers(0, 3)) > 0:
                key = draw(st.sampled_from(sorted(node) if isinstance(node, dict) else range(len(node))))
                path.append((node, key))
                node = node[key]
            if not path:
                continue
            parent, key = path[-1]
            action = draw(st.sampled_from(["replace", "replace", "replace", "drop", "add", "nest"]))
            if action == "replace":
                parent[key] = draw(junk)
            elif action == "drop" and isinstance(parent, dict):
                del parent[key]
            elif action == "add" and isinstance(parent, dict):
                parent[draw(st.text(max_size=5))] = draw(junk)
            elif action == "nest":
                depth = draw(st.sampled_from([10, 500, 990, 5000]))
                value = parent[key]
                for _ in range(depth):
                    value = [value]
                parent[key] = value
        return data

    def dump(value) -> bytes:
        # json.dumps writes NaN / Infinity (as JSON files from other tools do); a too-deep value fails to
        # dump and is written as nested brackets instead
        try:
            return json.dumps(value, allow_nan=True).encode()
        except (ValueError, RecursionError):
            return b"[" * 5000 + b"]" * 5000

    valid_scene = scene_dicts(min_cavs=1, max_cavs=3, max_hvs=3)

    @st.composite
    def scene_bytes(draw):
        kind = draw(st.sampled_from(["valid", "valid", "edge", "edge", "edge", "mutated", "mutated", "mutated",
                                     "bytes", "encoding", "truncated", "deep", "huge-int", "size", "number-text"]))
        d = draw(valid_scene)
        if kind == "valid":
            return kind, dump(d)
        if kind == "edge":  # values at the ends of the accepted ranges: valid scenes that reach the shields
            for _ in range(draw(st.integers(1, 4))):
                veh = d["vehicles"][draw(st.integers(0, len(d["vehicles"]) - 1))]
                key, values = draw(st.sampled_from(sorted(EDGES.items())))
                if key in ("lane_change_timer", "delta") and veh["kind"] == "cav":
                    continue
                veh[key] = draw(st.sampled_from(values))
            if draw(st.booleans()):  # everyone at one place: overlapping boxes
                for veh in d["vehicles"]:
                    veh["x"], veh["y"] = d["vehicles"][0]["x"], d["vehicles"][0]["y"]
            return kind, dump(d)
        if kind == "mutated":
            return kind, dump(draw(mutated(d)))
        if kind == "bytes":
            return kind, draw(st.binary(max_size=200))
        if kind == "encoding":
            text = json.dumps(d, ensure_ascii=False).replace('"cav0"', '"cav\u00e90"')
            enc = draw(st.sampled_from(["utf-16", "utf-16-le", "utf-16-be", "utf-32", "latin-1", "cp1252",
                                        "utf-8-sig", "utf-8"]))
            try:
                return kind, text.encode(enc)
            except UnicodeEncodeError:
                return kind, text.encode("utf-8")
        if kind == "truncated":
            raw = dump(d)
            return kind, raw[: draw(st.integers(0, len(raw)))]
        if kind == "deep":
            n = draw(st.sampled_from([100, 1000, 3000, 100000]))
            return kind, draw(st.sampled_from([b"[", b'{"a":'])) * n + b"1" + b"]" * n
        if kind == "huge-int":
            veh = draw(st.sampled_from(range(len(d["vehicles"]))))
            d["vehicles"][veh][draw(st.sampled_from(["x", "speed", "heading", "length"]))] = 12345
            return kind, dump(d).replace(b"12345", b"9" * draw(st.integers(31, 6000)), 1)
        if kind == "size":
            n = draw(st.sampled_from([16, 17, 33, 128, 129, 500, 5000]))  # at and past MAX_CAVS, MAX_VEHICLES
            first = dict(d["vehicles"][0])
            d["vehicles"] = [dict(first, id=f"{first['id']}-{k}", x=float(first["x"]) + 7.0 * k) for k in range(n)]
            d["actions"] = {}
            return kind, dump(d)
        # number-text: a number written in a way json reads but the fields do not expect
        text = draw(st.sampled_from(["1e400", "-1e400", "NaN", "Infinity", "1" + "0" * 400, "0." + "0" * 400 + "1",
                                     "1e-400", "-0", "1E+999999999"]))
        veh = draw(st.sampled_from(range(len(d["vehicles"]))))
        d["vehicles"][veh]["x"] = 12345
        return kind, dump(d).replace(b"12345", text.encode(), 1)

    hostile_text = st.one_of(st.text(max_size=20), st.sampled_from(
        ["", "-", "--", "\x00", "a\x00b", "\n", "../../..", "/dev/null", "/dev/zero", "/", ".", "x" * 5000,
         "plot", "plot.json", "plot.txt", "plot.png", "p/", "nope/plot.png", "bogus", "SEM", "sem ", " sem"]))
    config = st.one_of(
        st.sampled_from(['{"horizon": 1e999}', '{"horizon": 10000000}', '{"horizon": -1}', '{"horizon": 8.0}',
                         '{"safety_distance": NaN}', '{"safety_distance": 1e308}', '{"nope": 1}', "[]", "1",
                         '{"horizon": ' + "9" * 5000 + "}", "[" * 5000, '{"prediction_model": "x"}',
                         '{"intent_model": null}', '{"horizon": true}', "{}", '{"a_min": -1e9}',
                         '{"safety_distance": 0.5}', '{"horizon": 2}']),
        hostile_text,
        st.dictionaries(st.sampled_from(["horizon", "safety_distance", "intent_model", "prediction_model",
                                         "continuous", "a_min", "a_max", "seed", "fallback"]),
                        junk, max_size=3).map(lambda c: json.dumps(c, allow_nan=True)))
    kernel_env = st.one_of(st.none(), st.none(), st.none(), st.sampled_from(["auto", "c", "numpy", "bogus", "",
                                                                             "C", "numpy\n"]))
    shield = st.one_of(st.sampled_from(["sem", "fcl", "qp", "none"]), hostile_text)

    @st.composite
    def case(draw):
        target = draw(st.sampled_from(["validate", "certify", "certify", "verify", "verify", "verify", "api-scene",
                                       "api-shield", "api-verify", "options", "compare", "scene-out"]))
        c = {"target": target, "kernel_env": draw(kernel_env)}
        c["scene_kind"], c["scene"] = draw(scene_bytes())
        c["scene_path"] = draw(st.sampled_from(["file"] * 12 + ["fifo", "folder", "/dev/null", "/dev/zero",
                                                                "missing", "nul-name"]))
        if target in ("certify", "api-shield", "options"):
            c["shield"] = draw(shield) if target == "options" else draw(st.sampled_from(["sem", "fcl", "qp", "none"]))
            c["config"] = draw(config) if target == "options" else draw(st.sampled_from(["{}", "{}", '{"horizon": 2}']))
        if target in ("verify", "api-verify"):
            c["result_mutation"] = draw(st.sampled_from(["none", "mutated", "mutated", "mutated", "coordinate",
                                                         "bytes", "deep", "array", "encoding"]))
            c["result_seed"] = draw(st.integers(0, 2**32 - 1))
            c["kernel"] = draw(st.sampled_from([None, None, "sat", "fcl"]))
        if target == "compare":
            c["plot"] = draw(hostile_text)
            c["shield"] = draw(st.one_of(st.just("none"), hostile_text))
        if target == "scene-out":
            c["output"] = draw(hostile_text)
        if target == "options":
            c["plugin"] = draw(st.one_of(st.none(), st.none(), hostile_text.filter(_harmless), st.sampled_from(
                ["os", "sys", "nosuch_module_x", "os.path", "1abc", "a..b", "shieldpis.shields.sem"])))
        return c

    return case(), mutated, dump


def _harmless(name: str) -> bool:
    """Not a standard module whose import does something outside the process (opens a browser, a window)."""
    return name.split(".")[0] not in {"antigravity", "this", "turtle", "tkinter", "idlelib", "webbrowser",
                                      "turtledemo", "__hello__", "__phello__"}


# ---------------------------------------------------------------------------------------- running one case


def _write_path(c: dict, data: bytes, folder: Path, name: str) -> str:
    how = c["scene_path"] if name == "scene" else "file"
    path = folder / f"{name}.json"
    if how == "file":
        path.write_bytes(data)
    elif how == "fifo":
        os.mkfifo(path)
    elif how == "folder":
        path.mkdir()
    elif how == "missing":
        pass
    elif how == "nul-name":
        return str(path) + "\x00x"
    else:
        return how  # /dev/null, /dev/zero
    return str(path)


def _result_bytes(c: dict, scene_data: bytes, mutated, dump, data) -> bytes:
    """A result for the case's scene when it is valid (certified by sem), mutated as the case says
    (``data``: Hypothesis's interactive draws, for the mutation of a result known only now)."""
    import random

    from shieldpis import Scene, make_shield

    rng = random.Random(c["result_seed"])
    try:
        scene = Scene.from_json(scene_data.decode("utf-8", "replace")) if scene_data.lstrip().startswith(b"{") \
            else None
    except ValueError:
        scene = None
    base = make_shield("sem").correct(scene, scene.actions).to_dict() if scene is not None else {
        "schema": "shieldpis.result/1", "trajectories": {}, "agents": {}, "dt": 1 / 15}
    how = c["result_mutation"]
    if how == "none":
        return dump(base)
    if how == "mutated":
        return dump(data.draw(mutated(base)))
    if how == "coordinate":
        trajs = base.get("trajectories") or {"x": [[0, 0, 0, 0]]}
        vid = rng.choice(sorted(trajs))
        k = rng.randrange(len(trajs[vid]))
        trajs[vid][k][rng.randrange(3)] = rng.choice([1e160, -1e200, 1e154, 1e155, 1e7 + 1, 1e300, 1e20])
        return dump(base)
    if how == "bytes":
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
    if how == "deep":
        return b"[" * 50000 + b"]" * 50000
    if how == "array":
        return dump([base])
    return json.dumps(base).encode(rng.choice(["utf-16", "utf-32", "latin-1", "utf-8-sig"]))


def run_cli(argv: list[str], env: dict) -> tuple[str, str]:
    """(kind, detail) of ``shieldpis.cli.main(argv)`` in-process."""
    from shieldpis.cli import main

    out, err = io.StringIO(), io.StringIO()
    saved = {k: os.environ.get(k) for k in env}
    try:
        for k, v in env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(argv)
            except SystemExit as exit_:  # argparse: --help, usage errors
                rc = exit_.code if isinstance(exit_.code, int) else 1
    except BaseException as exc:  # noqa: BLE001 - anything out of main is what this looks for
        return "traceback", f"{type(exc).__name__}: {exc}"[:300]
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    o, e = out.getvalue(), err.getvalue()
    if rc == 0:
        return "accepted", ""
    if rc == 1 and argv and argv[0] == "verify" and "internal error" not in e and o.startswith('{"violations"'):
        return "accepted", "violations"
    if rc == 1 and "internal error" in e:
        return "internal-error", e.strip()[:300]
    if rc == 2:
        lines = e.splitlines()
        if len(lines) == 1 and lines[0].startswith("shieldpis") and ": error: " in lines[0] and not o:
            return "refused", ""
        return "bad-message", repr(e[:300])
    return "bad-message", f"exit {rc}: {e.strip()[:300]}"


def run_api(fn, refusal_ok: bool = True) -> tuple[str, str]:
    try:
        fn()
    except ValueError as err:
        if not refusal_ok:
            return "traceback", f"{type(err).__name__}: {err}"[:300]
        text = str(err)
        return ("refused", "") if text and "\n" not in text else ("bad-message", repr(text[:300]))
    except BaseException as exc:  # noqa: BLE001
        return "traceback", f"{type(exc).__name__}: {exc}"[:300]
    return "accepted", ""


def run_case(c: dict, folder: Path, mutated, dump, data) -> tuple[str, str]:
    from shieldpis import Scene, make_shield

    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    scene = _write_path(c, c["scene"], folder, "scene")
    env = {"SHIELDPIS_KERNEL": c["kernel_env"]}
    t = c["target"]
    if t == "validate":
        return run_cli(["validate", scene], env)
    if t in ("certify", "options"):
        argv = ["certify", "--shield", c["shield"], "--config", c["config"], scene]
        if c.get("plugin") is not None:
            argv = ["--plugin", c["plugin"], *argv]
        return run_cli(argv, env)
    if t in ("verify", "api-verify"):
        result = folder / "result.json"
        try:
            result.write_bytes(_result_bytes(c, c["scene"], mutated, dump, data))
        except Exception as exc:  # noqa: BLE001 - the sem shield failed on a scene Scene.from_json accepted
            return "traceback", f"sem on an accepted scene: {type(exc).__name__}: {exc}"[:300]
        if t == "verify":
            argv = ["verify", scene, str(result)] + (["--kernel", c["kernel"]] if c["kernel"] else [])
            return run_cli(argv, env)

        def api():
            from shieldpis._validate import read_json
            from shieldpis.verify import verify

            verify(Scene.from_json(scene), read_json(str(result), "result"), kernel=c["kernel"])

        return run_api(api)
    if t == "api-scene":
        return run_api(lambda: Scene.from_json(scene))
    if t == "api-shield":  # a valid scene and config must give a result: any exception of correct() is a defect
        try:
            s, shield = Scene.from_json(scene), make_shield(c["shield"], **json.loads(c["config"]))
        except ValueError as err:
            return ("refused", "") if "\n" not in str(err) else ("bad-message", repr(str(err)[:300]))
        return run_api(lambda: shield.correct(s, s.actions), refusal_ok=False)
    if t == "compare":
        plot = c["plot"] if not c["plot"].startswith("plot") else str(folder / c["plot"])
        return run_cli(["compare", "--episodes", "1", "--no-progress", "--shield", c["shield"], "--plot", plot], env)
    out = c["output"] if not c["output"].startswith("plot") else str(folder / c["output"])
    return run_cli(["scene", "-o", out], env)


# ---------------------------------------------------------------------------------------- worker and parent


def worker(seconds: float, status_path: Path, seed: int, workdir: Path) -> None:
    """Run cases until ``seconds`` pass; after each, the counts and the case about to run go to
    ``status_path`` (the parent reads the case back when this process dies or stops answering)."""
    import warnings

    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hseed
    from hypothesis import strategies as st

    warnings.simplefilter("ignore")
    strategy, mutated, dump = _strategies()
    deadline = time.monotonic() + seconds
    counts: dict[str, dict[str, int]] = {}  # target -> kind -> inputs
    failures: list[dict] = []
    harness: list[str] = []  # errors of the fuzzer itself (its strategies), reported apart from the findings

    def save(current):
        tmp = status_path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"counts": counts, "failures": failures, "current": current,
                                   "harness": harness}, default=repr))
        os.replace(tmp, status_path)

    save(None)
    batch = 0
    while time.monotonic() < deadline:
        @hseed(seed * 100003 + batch)
        @settings(max_examples=50, database=None, deadline=None, phases=[Phase.generate],
                  suppress_health_check=list(HealthCheck))
        @given(strategy, st.data())
        def one(c, data):
            if time.monotonic() >= deadline:
                return
            save(_describe(c))
            try:
                kind, detail = run_case(c, workdir / "case", mutated, dump, data)
            except Exception as exc:  # noqa: BLE001 - counted, and the run goes on
                kind, detail = "traceback", f"{type(exc).__name__}: {exc}"[:300]
            row = counts.setdefault(c["target"], {})
            row[kind] = row.get(kind, 0) + 1
            if kind in BAD:
                failures.append({"kind": kind, "detail": detail, "case": _describe(c)})
            save(None)

        try:
            one()
        except Exception as exc:  # noqa: BLE001 - a failure of this script's own strategies, not of an input
            harness.append(f"{type(exc).__name__}: {exc}"[:300])
            save(None)
        batch += 1


def _describe(c: dict) -> dict:
    d = dict(c)
    d["scene"] = c["scene"][:2000].decode("latin-1")
    d["scene_bytes"] = len(c["scene"])
    return d


def parent(seconds: float, timeout: float, as_json: bool, seed: int | None = None) -> int:
    start = time.monotonic()
    workdir = Path(tempfile.mkdtemp(prefix="shieldpis-fuzz-"))
    totals = {k: 0 for k in KINDS}
    by_target: dict[str, dict[str, int]] = {}
    harness: list[str] = []
    failures: list[dict] = []
    seed = int.from_bytes(os.urandom(4), "little") if seed is None else seed
    restarts = 0
    while time.monotonic() - start < seconds - 1:
        left = seconds - (time.monotonic() - start)
        status = workdir / f"status-{restarts}.json"
        log = workdir / f"stderr-{restarts}.txt"  # a file, not a pipe: a full pipe would stall the worker
        with open(log, "wb") as log_file:
            proc = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--worker", "--seconds", str(left),
                                     "--status", str(status), "--seed", str(seed + restarts), "--workdir",
                                     str(workdir)],
                                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log_file,
                                    start_new_session=True, cwd=workdir)  # relative output paths land there
        last_change, last_text = time.monotonic(), None
        outcome = None
        while True:
            try:
                proc.wait(timeout=0.5)
                break
            except subprocess.TimeoutExpired:
                pass
            text = status.read_text() if status.exists() else None
            if text != last_text:
                last_text, last_change = text, time.monotonic()
            elif time.monotonic() - last_change > timeout:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                outcome = "hang"
                break
        stderr = log.read_text(errors="replace")
        state = json.loads(status.read_text()) if status.exists() else {"counts": {}, "failures": [],
                                                                          "current": None}
        for target, row in state["counts"].items():
            for k, n in row.items():
                totals[k] += n
                by_target.setdefault(target, {k: 0 for k in KINDS})[k] += n
        failures += state["failures"]
        harness += state.get("harness", [])
        if outcome is None and proc.returncode != 0:
            outcome = "crash" if proc.returncode < 0 else ("crash" if state["current"] is not None else None)
            if outcome is None:  # the worker itself failed (e.g. an import error): not an input's fault
                print(f"fuzz: the worker failed: {stderr.strip()[-2000:]}", file=sys.stderr)
                return 3
        if outcome is not None:
            totals[outcome] += 1
            target = (state["current"] or {}).get("target", "?")
            by_target.setdefault(target, {k: 0 for k in KINDS})[outcome] += 1
            failures.append({"kind": outcome, "detail": f"exit {proc.returncode}; {stderr.strip()[-300:]}",
                             "case": state["current"]})
        restarts += 1
    elapsed = time.monotonic() - start
    tried = sum(totals.values())
    saved = workdir / "failures.json"
    saved.write_text(json.dumps(failures, indent=1, default=repr))
    if as_json:
        print(json.dumps({"seconds": round(elapsed, 1), "inputs": tried, "outcomes": totals,
                          "by_target": by_target, "worker_runs": restarts, "harness_errors": harness,
                          "failures": str(saved) if failures else None}))
    else:
        print(f"shieldpis fuzz: {tried} hostile inputs in {elapsed:.0f} s ({restarts} worker run(s))")
        print(f"  {'target':<11}" + "".join(f"{k:>15}" for k in KINDS))
        for target in sorted(by_target):
            print(f"  {target:<11}" + "".join(f"{by_target[target][k]:>15}" for k in KINDS))
        print(f"  {'all':<11}" + "".join(f"{totals[k]:>15}" for k in KINDS))
        if harness:
            print(f"errors of the fuzzer's own strategies (not findings): {len(harness)}; first: {harness[0]}")
        if failures:
            print(f"failing inputs: {saved}")
            for f in failures[:10]:
                print(f"  {f['kind']}: {f['detail']}")
    if not failures:
        shutil.rmtree(workdir, ignore_errors=True)
    return 1 if any(totals[k] for k in BAD) else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=600.0, help="how long to run (default: 600 s)")
    parser.add_argument("--timeout", type=float, default=60.0,
                        help="an input running longer than this counts as a hang (default: 60 s)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--status", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=None, help="first worker's seed (default: random)")
    parser.add_argument("--workdir", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.seconds, args.status, args.seed, args.workdir)
        return 0
    if not (args.seconds > 0 and math.isfinite(args.seconds)):
        parser.error("--seconds must be a positive number")
    return parent(args.seconds, args.timeout, args.json, args.seed)


if __name__ == "__main__":
    sys.exit(main())
