"""The ``shieldpis`` command.

    shieldpis demo [--mode hard] [--traffic homogeneous ...] [--shield sem ...] [--episodes 20] [--seed 0]
    shieldpis scene --mode hard --seed 3 -o scene.json
    shieldpis validate scene.json
    shieldpis certify --shield sem scene.json
    shieldpis verify scene.json result.json
    shieldpis bench models | parity
    shieldpis compare [--episodes 1000] [--json] [--plot compare.png]
    shieldpis doctor

Exit status: 0 on success, 2 on bad input (one line on stderr naming the offending field), 1 on an
internal error (one line; set ``SHIELDPIS_DEBUG=1`` for the traceback), and for ``verify`` 1 when it found
violations; 141, silently, when standard output is closed early (``shieldpis ... | head``). Never a
traceback by default. Every input is checked before any work starts: files (regular UTF-8 files only, see
docs/formats.md), options, output paths, ``SHIELDPIS_KERNEL``, and ``--plugin MODULE`` (imported first, so
that the shields it registers can be named).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

MODES = ("easy", "hard")
PLUGIN_HELP = ("import this Python module first (repeatable), e.g. one that registers shields with "
               "shieldpis.register_shield (shields of installed packages' shieldpis.shields entry points need none)")
TRAFFIC = ("homogeneous", "heterogeneous", "released")


class _Parser(argparse.ArgumentParser):
    """argparse, with usage errors as one line and exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see --help)\n")  # one line, always


class BadInput(ValueError):
    """Bad command-line input that is not a scene field."""


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed must be a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"seed must be a non-negative integer, got {text!r}")
    return value


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="shieldpis", description="Formal safety shields for multi-agent driving policies.")
    from shieldpis import __version__

    parser.add_argument("--version", action="version", version=f"shieldpis {__version__}")
    parser.add_argument("--plugin", metavar="MODULE", action="append", default=[], help=PLUGIN_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    demo = sub.add_parser("demo", help="run a seeded episode batch of the paper scenario and print a table")
    demo.add_argument("--mode", choices=MODES, default="hard", help="traffic density (default: hard)")
    demo.add_argument("--traffic", choices=TRAFFIC, action="append",
                      help="HV styles: all normal, random per HV, or the released code's fixed mix; repeat for "
                           "several rows (default: homogeneous and heterogeneous)")
    demo.add_argument("--episodes", type=_positive, default=3, help="episodes per row (default: 3)")
    demo.add_argument("--shield", action="append",
                      help="shields to compare, repeat for several (default: none, sem, fcl, qp)")
    demo.add_argument("--policy", default=None,
                      help="a shipped policy (python -m trainers.policy list) or 'random' (default: the shipped "
                           "hard-mode MAPPO-PIS policy, seed 0; the easy-mode one until it is shipped)")
    demo.add_argument("--out", metavar="DIR", help="also write episode.gif, compare.png and table.txt into DIR")
    demo.add_argument("--workers", type=_positive, default=None, help="processes for the rows (default: up to 2)")
    demo.add_argument("--seed", type=_seed, default=0, help="first episode seed (default: 0)")
    demo.add_argument("--no-progress", action="store_true", help="no progress bar")

    scene = sub.add_parser("scene", help="write the reset scene of the reference env as a scene file")
    scene.add_argument("--mode", choices=MODES, default="easy", help="traffic density (default: easy)")
    scene.add_argument("--traffic", choices=TRAFFIC, default="homogeneous", help="HV styles")
    scene.add_argument("--seed", type=_seed, default=0, help="reset seed (default: 0)")
    scene.add_argument("-o", "--output", metavar="FILE", help="output file (default: standard output)")

    bench = sub.add_parser("bench", help="rerunnable benchmarks: models, parity, shield, episodes, sim, parity-sim")
    bench.add_argument("what", choices=("models", "parity", "shield", "episodes", "sim", "parity-sim", "scale"),
                       help="which benchmark")
    bench.add_argument("--shield", action="append",
                       help="episodes: shields to compare (default: none and sem); sim: the shields, comma-separated, "
                            "timed side by side with their ratios to the first (default: sem); "
                            "parity-sim: compare with this shield on both sides (default: none)")
    bench.add_argument("--json", action="store_true", help="shield / episodes: print one JSON object")
    bench.add_argument("--no-progress", action="store_true", help="no progress bar")
    bench.add_argument("--scenes", type=_positive, default=None,
                       help="models / shield: hard-mode scenes (default: 5 / 50)")
    bench.add_argument("--repeats", type=_positive, default=None,
                       help="models / scale: runs per scene (default: 15 / 1)")
    bench.add_argument("--n", type=_positive, action="append",
                       help="scale: CAVs (and as many HVs) per scene, repeatable (default: 10 30 100 300 1000)")
    bench.add_argument("--max-seconds", type=_positive, default=30,
                       help="scale: a shield slower than this median at some N is not run at larger N (default: 30)")
    bench.add_argument("--episodes", type=_positive, default=100,
                       help="parity / parity-sim: episodes (per mode and traffic mix for parity-sim; default: 100)")
    bench.add_argument("--steps", type=_positive, default=None,
                       help="sim: also long runs of the fast simulator (E = 256, without a shield and with the SEM) "
                            "for this many env-steps")
    bench.add_argument("--seconds", type=_positive, default=3, help="sim: timing per figure [s] (default: 3)")
    bench.add_argument("--seed", type=_seed, default=0, help="first seed (default: 0)")
    bench.add_argument("--prediction", action="append", choices=("idm-mobil", "constant-velocity", "bounded"),
                       help="shield, sim: also time each shield under this HV prediction model, beside idm-mobil")

    certify = sub.add_parser("certify", help="correct a scene's proposed actions with a shield; print the result")
    certify.add_argument("scene", metavar="SCENE.json", help="a shieldpis.scene/1 file")
    certify.add_argument("--shield", default="sem", help="registered shield name (default: sem)")
    certify.add_argument("--config", metavar="JSON", default="{}",
                         help='shield config as a JSON object, e.g. \'{"horizon": 8, "safety_distance": 0.5}\'')
    certify.add_argument("--compact", action="store_true", help="one-line JSON")

    validate = sub.add_parser("validate", help="check a scene file and print a summary")
    validate.add_argument("scene", metavar="SCENE.json", help="a shieldpis.scene/1 file")

    verify = sub.add_parser("verify", help="re-check a result with the other geometry kernel (exit 1 on violations)")
    verify.add_argument("scene", metavar="SCENE.json", help="the shieldpis.scene/1 file the result is about")
    verify.add_argument("result", metavar="RESULT.json", help="a shieldpis.result/1 file (from certify)")
    verify.add_argument("--kernel", choices=("sat", "fcl"), default=None,
                        help="force a kernel (default: the one the result was not certified with)")
    verify.add_argument("--no-rerun", action="store_true", help="do not re-run the prediction of the final actions")

    compare = sub.add_parser("compare", help="none / sem / fcl / qp on the same seeded random-policy episodes: "
                                             "collision rate, CAV speed, interventions, acceleration deviation")
    compare.add_argument("--episodes", type=_positive, default=1000, help="episodes (default: 1000)")
    compare.add_argument("--seed", type=_seed, default=0, help="first episode seed (default: 0)")
    compare.add_argument("--mode", choices=MODES, default="hard", help="traffic density (default: hard)")
    compare.add_argument("--traffic", choices=TRAFFIC, default="homogeneous", help="HV styles (default: homogeneous)")
    compare.add_argument("--shield", action="append", help="shields, repeat for several (default: none sem fcl qp)")
    compare.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    compare.add_argument("--plot", metavar="PATH",
                         help="also write a bar chart (matplotlib) to PATH, a .png, .pdf or .svg file by its suffix; "
                              "checked before any episode runs")
    compare.add_argument("--no-progress", action="store_true", help="no progress bar")
    sub.add_parser("doctor", help="versions, the kernel in use, and whether exact math holds (exit 1 when not)")
    for command in (demo, bench, certify, compare):  # also after the command: shieldpis certify --plugin m ...
        command.add_argument("--plugin", metavar="MODULE", action="append", dest="plugin_here", default=[],
                             help=PLUGIN_HELP)
    return parser


def _cmd_demo(args) -> int:
    from shieldpis.demo import default_policy
    from shieldpis.demo import main as demo_main
    from shieldpis.shields import registered_shields

    traffic = tuple(args.traffic or ("homogeneous", "heterogeneous"))
    shields = tuple(args.shield or ("none", "sem", "fcl", "qp"))
    for name in shields:
        if name not in registered_shields():
            raise BadInput(f"shield: unknown shield {name!r} (known: {registered_shields()})")
    policy = args.policy or default_policy()
    if policy != "random":
        from shieldpis.policy import read

        try:
            read(policy)
        except ValueError as err:
            raise BadInput(f"{err}; or --policy random") from None
    if args.out:  # a writable folder, or one that can be made in a writable folder, before anything runs
        folder = os.path.abspath(args.out)
        if os.path.exists(folder) and not os.path.isdir(folder):
            raise BadInput(f"out: {args.out} exists and is not a folder")
        parent = folder if os.path.isdir(folder) else os.path.dirname(folder)
        if not os.path.isdir(parent) or not os.access(parent, os.W_OK):
            raise BadInput(f"out: cannot write into {args.out}: no writable folder {parent}")
    print(demo_main(args.mode, traffic, args.episodes, args.seed, progress=not args.no_progress, shields=shields,
                    policy=policy, out=args.out, workers=args.workers))
    return 0


def _cmd_scene(args) -> int:
    import gymnasium as gym

    from shieldpis import ENV_ID, Scene
    from shieldpis._validate import check_output_path

    if args.output:
        check_output_path(args.output, "output")  # before the env runs: nothing is written on error
    env = gym.make(ENV_ID, config={"mode": args.mode, "traffic": args.traffic})
    env.reset(seed=args.seed)
    scene = Scene.from_highway_env(env)
    env.close()
    scene = Scene.from_dict({**scene.to_dict(), "meta": {"env": ENV_ID, "mode": args.mode,
                                                         "traffic": args.traffic, "seed": args.seed}})
    if args.output:
        try:
            scene.to_json(args.output)
        except OSError as err:
            raise BadInput(f"output: cannot write {args.output}: {err.strerror or err}") from None
        print(f"wrote {args.output}: {scene.n_cavs} CAVs, {scene.n_vehicles - scene.n_cavs} HVs", file=sys.stderr)
    else:
        print(scene.to_json())
    return 0


def _cmd_validate(args) -> int:
    from shieldpis import Scene

    scene = Scene.from_json(args.scene)
    summary = {
        "valid": True,
        "road": scene.road.name or "inline",
        "cavs": list(scene.cav_ids),
        "hvs": [scene.ids[i] for i in scene.hv_indices],
        "actions": {k: int(a) for k, a in zip(scene.cav_ids, scene.action_array())},
    }
    print(json.dumps(summary))
    return 0


def _cmd_certify(args) -> int:
    from shieldpis import Scene, make_shield

    scene = Scene.from_json(args.scene)
    try:
        config = json.loads(args.config)
    except json.JSONDecodeError:
        raise BadInput("config: not valid JSON") from None
    if not isinstance(config, dict):
        raise BadInput("config: must be a JSON object")
    try:
        shield = make_shield(args.shield, **config)
    except ValueError as err:
        raise BadInput(str(err)) from None
    except TypeError as err:
        raise BadInput(f"config: {err}") from None
    result = shield.correct(scene, scene.actions)
    print(json.dumps(result.to_dict(), indent=None if args.compact else 2, allow_nan=False))
    return 0


def _cmd_bench(args) -> int:
    from shieldpis import bench

    if args.what == "models":
        lines = bench.bench_models(args.scenes or 5, args.repeats or 15, args.seed)
    elif args.what == "scale":
        from shieldpis.shields import registered_shields

        unknown = [name for name in args.shield or () if name not in registered_shields()]
        if unknown:
            raise BadInput(f"shield: unknown shield(s) {unknown} (known: {registered_shields()})")
        figures = bench.bench_scale(tuple(args.n or bench.SCALE_SIZES), args.scenes or 3, args.repeats or 1, args.seed,
                                    tuple(args.shield or bench.SCALE_SHIELDS), args.max_seconds)
        lines = [json.dumps(figures)] if args.json else bench.format_scale(figures)
    elif args.what == "parity":
        lines = bench.bench_parity(args.episodes, args.seed)
    elif args.what == "sim":
        from shieldpis.shields import registered_shields

        shields = [name.strip() for arg in (args.shield or ["sem"]) for name in arg.split(",")]
        if (not shields or "none" in shields or len(set(shields)) != len(shields)
                or any(name not in registered_shields() for name in shields)):
            raise BadInput(f"shield: sim takes registered shields other than none, each once, comma-separated or "
                           f"repeated (known: {[name for name in registered_shields() if name != 'none']}), "
                           f"got {shields}")
        figures = bench.bench_sim(args.seconds, args.seed, args.steps, shield=tuple(shields),
                                  predictions=tuple(args.prediction or ()))
        lines = [json.dumps(figures)] if args.json else bench.format_sim(figures)
    elif args.what == "parity-sim":
        shield = None
        if args.shield:
            from shieldpis.shields import registered_shields

            if len(args.shield) > 1 or args.shield[0] not in registered_shields():
                raise BadInput(f"shield: parity-sim takes one registered shield (known: {registered_shields()}), "
                               f"got {args.shield}")
            shield = args.shield[0]
        reports = bench.bench_parity_sim(args.episodes, args.seed, shield=shield)
        lines = [json.dumps(reports)] if args.json else bench.format_parity_sim(reports)
    elif args.what == "shield":
        figures = bench.bench_shield(args.scenes or 50, args.seed, tuple(args.shield or ("sem", "fcl", "qp")),
                                     ("idm-mobil",) + tuple(p for p in (args.prediction or []) if p != "idm-mobil"))
        lines = [json.dumps(figures)] if args.json else bench.format_shield(figures)
    else:
        from shieldpis.shields import registered_shields

        names = args.shield or ["none", "sem"]
        for name in names:
            if name not in registered_shields():
                raise BadInput(f"shield: unknown shield {name!r} (known: {registered_shields()})")
        results = [bench.run_episodes(name, args.episodes, args.seed, progress=not args.no_progress)
                   for name in names]
        lines = [json.dumps(results)] if args.json else [
            f"shieldpis bench episodes: {args.episodes} seeded hard-mode episodes (seeds {args.seed}-"
            f"{args.seed + args.episodes - 1}), random policy over each CAV's available actions",
            *bench.format_episodes(results)]
    print("\n".join(lines))
    return 0


def _cmd_verify(args) -> int:
    from shieldpis import Scene
    from shieldpis._validate import read_json
    from shieldpis.verify import verify

    scene = Scene.from_json(args.scene)
    result = read_json(args.result, "result")  # a regular UTF-8 file of JSON, or a SceneError naming "result"
    try:
        violations = verify(scene, result, kernel=args.kernel, rerun=not args.no_rerun)
    except ValueError as err:
        raise BadInput(str(err)) from None
    print(json.dumps({"violations": [v.to_dict() for v in violations], "ok": not violations}))
    return 1 if violations else 0


def _cmd_compare(args) -> int:
    from shieldpis import compare

    shields = tuple(args.shield or compare.SHIELDS)
    _check_shields(shields)
    if args.plot:
        try:
            compare.check_plot_path(args.plot)  # before any episode runs
        except ValueError as err:
            raise BadInput(str(err)) from None
    report = compare.compare(args.episodes, args.seed, args.mode, args.traffic, shields, not args.no_progress,
                             isolate=True, plugins=tuple(args.plugin))
    print(compare.to_json(report) if args.json else "\n".join(compare.format_compare(report)), flush=True)
    if args.plot:  # after the table, so that a failure to draw cannot lose it
        compare.plot_compare(report, args.plot)
    return 0


def _cmd_doctor(args) -> int:
    from shieldpis.doctor import main as doctor

    return doctor()


COMMANDS = {"demo": _cmd_demo, "scene": _cmd_scene, "validate": _cmd_validate, "bench": _cmd_bench,
            "certify": _cmd_certify, "verify": _cmd_verify, "compare": _cmd_compare,
            "doctor": _cmd_doctor}


def _check_shields(names) -> None:
    """Every name a registered shield (after the plugins were imported), else BadInput naming ``shield``."""
    from shieldpis.shields import registered_shields

    known = registered_shields()
    for name in names:
        if name not in known:
            raise BadInput(f"shield: unknown shield {name!r} (known: {known})")


def _check_environment() -> None:
    """The environment variables shieldpis reads, checked before any work starts."""
    from shieldpis.models._ckernel import KERNELS

    kernel = os.environ.get("SHIELDPIS_KERNEL")
    if kernel is not None and kernel not in KERNELS:
        raise BadInput(f"SHIELDPIS_KERNEL: must be one of {list(KERNELS)} or unset, got {kernel!r}")


def _load_plugins(modules) -> None:
    from shieldpis.shields.base import load_plugin

    for module in modules:
        try:
            load_plugin(module)
        except ValueError as err:
            raise BadInput(str(err)) from None


def main(argv: list[str] | None = None) -> int:
    """The command line; returns the exit status. A closed standard output (``shieldpis ... | head``) ends
    the command quietly with status 141, as a command killed by SIGPIPE ends."""
    try:
        try:
            return _main(argv)
        finally:  # --help and usage errors leave by SystemExit: their output is flushed here too
            sys.stdout.flush()  # here, so that a broken pipe is met inside the try, not at interpreter exit
    except BrokenPipeError:
        try:  # what is left in the buffer must not be flushed again at exit (Python's documented recipe)
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    from shieldpis import SceneError

    try:
        args.plugin = [*args.plugin, *getattr(args, "plugin_here", [])]
        _check_environment()
        _load_plugins(args.plugin)
        return COMMANDS[args.command](args)
    except BrokenPipeError:
        raise
    except (SceneError, BadInput) as err:  # bad input: one line naming the field
        print(f"shieldpis: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("shieldpis: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # never a traceback, unless asked for
        if os.environ.get("SHIELDPIS_DEBUG"):
            raise
        print(f"shieldpis: internal error: {type(err).__name__}: {_one_line(err)} "
              "(set SHIELDPIS_DEBUG=1 for the traceback)", file=sys.stderr)
        return 1


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
