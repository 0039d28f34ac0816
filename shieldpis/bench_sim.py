"""``shieldpis bench sim`` and ``shieldpis bench parity-sim``: the fast simulator's speed, memory and parity.

``sim`` measures, side by side in one run on one core (the process pinned to one CPU), hard-mode
episodes with seeded random actions (resets included, as training sees them):

- the reference env (``shieldpis/Merge-v0`` on highway-env) and the reference env in ``ShieldWrapper``
  with the SEM: env-steps/s;
- every simulator is timed in interleaved slices (all of them in turn, ten rounds), so that the load of
  the machine changing during the run hits them alike;
- the fast simulator with E = 1, 16, 64, 256 scenes, without and with the SEM (batched): env-steps/s
  (E scene-steps per ``step`` call);
- the memory of the fast simulator per scene: the state arrays, and the process's resident-set growth
  when building and running E = 256;
- with ``steps``: long runs of E = 256 scenes for that many env-steps, without a shield and with the SEM,
  the resident set sampled ten times (after a warm-up), to show that it does not grow;
- with ``shield``: another registered shield in the SEM's place (its name the key of the shielded figures), or
  several (``sem,fcl,qp``), timed side by side, with each one's ratio to the first;
- with ``predictions`` (``--prediction bounded``): each shield under those HV prediction models too, timed
  in the same slices (key ``"sem (bounded)"``), with its ratio to the same shield under ``idm-mobil``
  (``"sem (bounded)/sem"``).
"""

from __future__ import annotations

import contextlib
import os
import time

import numpy as np

SIZES = (1, 16, 64, 256)


def _rss_bytes() -> int:
    """Resident set size of this process [bytes] (Linux /proc; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


@contextlib.contextmanager
def _one_core():
    """Pin this process (all its threads) to one CPU while timing (Linux; elsewhere nothing is pinned)."""
    try:
        old = os.sched_getaffinity(0)
    except AttributeError:  # pragma: no cover
        yield None
        return
    core = min(old)
    os.sched_setaffinity(0, {core})
    try:
        yield core
    finally:
        os.sched_setaffinity(0, old)


class _Reference:
    """The reference env (optionally in ShieldWrapper) stepped with seeded random actions, resets included."""

    def __init__(self, shield: str | None, seed: int, mode: str, config: dict | None = None) -> None:
        import gymnasium as gym

        from shieldpis import ENV_ID, make_shield
        from shieldpis.wrappers import ShieldWrapper

        self.env = gym.make(ENV_ID, config={"mode": mode})
        if shield is not None:
            self.env = ShieldWrapper(self.env, make_shield(shield, seed=seed, **(config or {})))
        self.rng = np.random.default_rng(seed)
        self.env.reset(seed=seed)

    def advance(self, seconds: float) -> tuple[int, float]:
        """Step for about ``seconds``; (env-steps, elapsed seconds)."""
        steps, start = 0, time.perf_counter()
        while True:
            n = len(self.env.unwrapped.controlled_vehicles)
            _, _, terminated, truncated, _ = self.env.step(tuple(int(a) for a in self.rng.integers(0, 5, size=n)))
            steps += 1
            if terminated or truncated:
                self.env.reset()
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                return steps, elapsed


class _Fast:
    """The fast simulator with E scenes (optionally the batched SEM), seeded random actions."""

    def __init__(self, e: int, shield: str | None, seed: int, mode: str, config: dict | None = None) -> None:
        from shieldpis import make_shield
        from shieldpis.envs.fast_merge import FastMergeEnv

        self.e = e
        self.env = FastMergeEnv(e, config={"mode": mode},
                                shield=make_shield(shield, seed=seed, **(config or {})) if shield else None)
        self.env.reset(seed=seed)
        self.rng = np.random.default_rng(seed)
        self.advance(0.0)  # warm-up: caches, first allocations

    def advance(self, seconds: float) -> tuple[int, float]:
        calls, start = 0, time.perf_counter()
        while True:
            self.env.step(self.rng.integers(0, 5, size=(self.e, self.env.max_cavs)))
            calls += 1
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                return self.e * calls, elapsed


def _rates(runners: dict, seconds: float, rounds: int) -> dict:
    """env-steps/s of every runner, timed in ``rounds`` interleaved slices of ``seconds / rounds`` each, so
    that changes in the machine's load hit every runner alike."""
    steps = dict.fromkeys(runners, 0)
    spent = dict.fromkeys(runners, 0.0)
    for _ in range(rounds):
        for key, runner in runners.items():
            n, t = runner.advance(seconds / rounds)
            steps[key] += n
            spent[key] += t
    return {key: steps[key] / spent[key] for key in runners}


def memory_per_env(e: int = 256, seed: int = 0, mode: str = "hard") -> dict:
    """Memory per scene of E scenes [bytes]: the state arrays; what the env holds after 20 steps and the
    peak while stepping (Python allocations, numpy's included, traced by tracemalloc)."""
    import tracemalloc

    from shieldpis.envs.fast_merge import FastMergeEnv

    warm = FastMergeEnv(1, config={"mode": mode})  # imports and module-level caches, outside the trace
    warm.reset(seed=seed)
    warm.step(np.ones((1, warm.max_cavs), dtype=np.int64))
    tracemalloc.start()
    try:
        env = FastMergeEnv(e, config={"mode": mode})
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        for _ in range(20):
            env.step(rng.integers(0, 5, size=(e, env.max_cavs)))
        held, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    state = sum(getattr(env.state, name).nbytes for name in env.state.__dataclass_fields__)
    return {"num_envs": e, "state_bytes_per_env": state / e, "held_bytes_per_env": held / e,
            "peak_bytes_per_env": peak / e}


def long_run(steps: int, e: int = 256, seed: int = 0, mode: str = "hard", shield: str | None = None,
             samples: int = 10) -> dict:
    """Run ``steps`` env-steps of E scenes; the resident set [bytes] at ``samples`` points after a warm-up."""
    from shieldpis import make_shield
    from shieldpis.envs.fast_merge import FastMergeEnv

    env = FastMergeEnv(e, config={"mode": mode}, shield=make_shield(shield, seed=seed) if shield else None)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    calls = max(steps // e, samples)
    warm = max(calls // 20, 5)
    for _ in range(warm):
        env.step(rng.integers(0, 5, size=(e, env.max_cavs)))
    rss, episodes = [], 0
    every = max(calls // samples, 1)
    start = time.perf_counter()
    for k in range(calls):
        _, _, terminated, truncated, _ = env.step(rng.integers(0, 5, size=(e, env.max_cavs)))
        episodes += int((terminated | truncated).sum())
        if (k + 1) % every == 0 or k == calls - 1:
            rss.append(_rss_bytes())
    elapsed = time.perf_counter() - start
    return {"num_envs": e, "env_steps": calls * e, "episodes": episodes, "seconds": elapsed,
            "steps_per_s": calls * e / elapsed, "rss_bytes": rss, "rss_growth_bytes": rss[-1] - rss[0]}


def bench_sim(sizes=SIZES, seconds: float = 3.0, seed: int = 0, mode: str = "hard", steps: int | None = None,
              progress=None, rounds: int = 10, shield="sem", predictions=()) -> dict:
    """The ``shieldpis bench sim`` figures (module docstring): ``seconds`` of timing per simulator, in
    ``rounds`` interleaved slices; the shielded columns with ``shield`` (a registered name, or several: their
    keys in the figures, timed side by side in the same slices). With several shields, ``ratios`` holds each
    one's env-steps/s over the first one's, per number of scenes (``"fcl/sem"``). With ``predictions``, each
    shield under those HV prediction models too (``"sem (bounded)"``), its ratio to the same shield under
    ``idm-mobil`` in ``ratios`` (``"sem (bounded)/sem"``)."""
    say = progress or (lambda text: None)
    shields = (shield,) if isinstance(shield, str) else tuple(shield)
    if not shields or len(set(shields)) != len(shields) or "none" in shields:
        raise ValueError(f"shield: one or more distinct registered shields other than none, got {list(shields)}")
    memory = memory_per_env(max(sizes), seed, mode)
    # label -> (shield name or None, config): no shield, each shield, each shield under each other prediction
    configs = {"none": (None, {}), **{k: (k, {}) for k in shields}}
    for pm in predictions or ():
        if pm != "idm-mobil":
            configs.update({f"{k} ({pm})": (k, {"prediction_model": pm}) for k in shields})
    kinds = tuple(configs)
    with _one_core() as core:
        say("setting up")
        runners = {("reference", k): _Reference(configs[k][0], seed, mode, configs[k][1]) for k in kinds}
        for e in sizes:
            for k in kinds:
                runners[(str(e), k)] = _Fast(e, configs[k][0], seed, mode, configs[k][1])
        say(f"timing {len(runners)} simulators, interleaved")
        rates = _rates(runners, seconds, rounds)
        figures = {"reference": {k: rates[("reference", k)] for k in kinds},
                   "fast": {str(e): {k: rates[(str(e), k)] for k in kinds} for e in sizes}, "core": core}
        figures["speedup"] = {str(e): {k: figures["fast"][str(e)][k] / figures["reference"][k] for k in kinds}
                              for e in sizes}
        pairs = [(k, shields[0]) for k in shields[1:]] + [(k, configs[k][0]) for k in kinds[len(shields) + 1:]]
        if pairs:
            figures["ratios"] = {str(e): {f"{k}/{base}": figures["fast"][str(e)][k] / figures["fast"][str(e)][base]
                                          for k, base in pairs} for e in sizes}
        figures["memory"] = memory
        if steps:
            say(f"long runs, {steps} env-steps, without a shield and with {shields[0]}")
            figures["long_run"] = long_run(steps, max(sizes), seed, mode)
            figures[f"long_run_{shields[0]}"] = long_run(steps, max(sizes), seed, mode, shield=shields[0])
    figures["mode"], figures["seconds_per_measurement"], figures["rounds"] = mode, seconds, rounds
    figures["shield"] = shields[0]
    figures["shields"] = list(kinds[1:])  # the shielded columns
    return figures


def format_sim(figures: dict) -> list[str]:
    ref = figures["reference"]
    shields = figures.get("shields") or [figures.get("shield", "sem")]
    head = f"{'simulator':<28}{'no shield':>12}{'x ref':>8}"
    row_ref = f"{'reference env (highway-env)':<28}{ref['none']:>12.0f}{1:>8.1f}"
    widths = {shield: (max(12, len(shield) + 2), max(11, len(shield) + 8)) for shield in shields}
    for shield in shields:
        label = shield.upper()
        w1, w2 = widths[shield]
        head += f"{label:>{w1}}{'x ref+' + label:>{w2}}"
        row_ref += f"{ref[shield]:>{w1}.1f}{1:>{w2}.1f}"
    ratios = figures.get("ratios")
    if ratios:
        names = list(next(iter(ratios.values())))
        head += "".join(f"{name.upper():>{max(10, len(name) + 2)}}" for name in names)
    lines = [f"shieldpis bench sim: env-steps/s, {figures['mode']} mode, random actions, one core "
             f"({figures['seconds_per_measurement']:.0f} s per figure in {figures['rounds']} interleaved slices)",
             head, row_ref]
    for e, row in figures["fast"].items():
        up = figures["speedup"][e]
        line = f"{'fast, E = ' + e:<28}{row['none']:>12.0f}{up['none']:>8.1f}"
        for shield in shields:
            w1, w2 = widths[shield]
            line += f"{row[shield]:>{w1}.1f}{up[shield]:>{w2}.1f}"
        if ratios:
            line += "".join(f"{value:>{max(10, len(name) + 2)}.3f}" for name, value in ratios[e].items())
        lines.append(line)
    if ratios:
        lines.append(f"{', '.join(name.upper() for name in names)}: env-steps/s of the fast simulator with the "
                     "shield before the slash over that with the one after it, timed in the same slices")
    shield = shields[0]
    label = shield.upper()
    mem = figures["memory"]
    lines.append(f"memory per scene (E = {mem['num_envs']}): state {mem['state_bytes_per_env'] / 1024:.2f} KiB, "
                 f"held by the env {mem['held_bytes_per_env'] / 1024:.1f} KiB, peak while stepping "
                 f"{mem['peak_bytes_per_env'] / 1024:.1f} KiB")
    for key, name in (("long_run", "long run"), (f"long_run_{shield}", f"long run, {label}")):
        run = figures.get(key)
        if run:
            lines.append(f"{name}: {run['env_steps']} env-steps ({run['episodes']} episodes) of E = "
                         f"{run['num_envs']} in {run['seconds']:.0f} s ({run['steps_per_s']:.0f} steps/s); resident "
                         f"set {run['rss_bytes'][0] / 2**20:.1f} -> {run['rss_bytes'][-1] / 2**20:.1f} MiB "
                         f"(growth {run['rss_growth_bytes'] / 2**20:+.2f} MiB; samples "
                         f"{', '.join(f'{b / 2**20:.1f}' for b in run['rss_bytes'])})")
    return lines


def bench_parity_sim(episodes: int = 1000, seed: int = 0, configs=None, steps: int = 100,
                     shield: str | None = None) -> list[dict]:
    """``shieldpis bench parity-sim``: :func:`~shieldpis.bench_parity.run_parity` per (mode, traffic), or
    with ``shield`` :func:`~shieldpis.bench_parity.run_shielded_parity`."""
    from shieldpis.bench_parity import run_parity, run_shielded_parity

    configs = configs or [("easy", "homogeneous"), ("hard", "homogeneous"), ("easy", "heterogeneous"),
                          ("hard", "heterogeneous"), ("easy", "released"), ("hard", "released")]
    if shield is not None:
        return [run_shielded_parity(mode, traffic, episodes, seed, steps, shield).to_dict()
                for mode, traffic in configs]
    return [run_parity(mode, traffic, episodes, seed, steps).to_dict() for mode, traffic in configs]


def format_parity_sim(reports: list[dict]) -> list[str]:
    shield = reports[0].get("shield") if reports else None
    what = f"ShieldWrapper({shield}) on the reference env vs the fast simulator with {shield}, one scene per " \
        f"episode" if shield else "reference env vs fast simulator"
    lines = [f"shieldpis bench parity-sim: {what}, same seeds and random actions, exact ==",
             f"{'mode':<6}{'traffic':<15}{'episodes':>9}{'decisions':>10}{'crashed':>9}{'identical':>10}{'share':>8}"
             + (f"{'changed':>9}" if shield else "")]
    for r in reports:
        lines.append(f"{r['mode']:<6}{r['traffic']:<15}{r['episodes']:>9}{r['decisions']:>10}"
                     f"{r['crashed_episodes']:>9}{r['identical']:>10}{r['identical_fraction']:>8.1%}"
                     + (f"{r['interventions']:>9}" if shield else ""))
        lines += [f"  divergent: {d}" for d in r["divergent"]]
    if shield:
        lines.append("changed: CAV decisions the shield changed (interventions), all episodes")
    return lines


__all__ = ["bench_parity_sim", "bench_sim", "format_parity_sim", "format_sim", "long_run", "memory_per_env"]
