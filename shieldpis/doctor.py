"""``shieldpis doctor``: what this installation runs, and whether its models are exact.

The models equal highway-env bit for bit only where they round as highway-env does. The numpy models do by
construction (numpy's own functions, and ``np.dot`` itself for highway-env's dot products); the compiled
kernel does where two things borrowed from numpy at load time hold (``shieldpis.models._ckernel``): numpy's
float64 arctan / arcsin / tan / power inner loops, read off the ufunc objects and checked to reproduce
numpy (with sin and cos being the C library's), and the rounding of numpy's ``np.dot`` of short vectors (its
BLAS's, fused multiply-adds or not), which the kernel is set to. Another numpy, BLAS or CPU can break either;
the kernel then rounds as the C library within an ulp or so, and ties (coincident boxes, exact touching)
can resolve differently from highway-env.

:func:`exact_math` says whether exact math holds for the kernel in use, and why (or why not): the load-time
checks, then a run-time self-check, an 8-decision joint roll-out of a fixed scene (sine lane, all HV
styles, lane changes, overlapping rotated boxes with impacts, the merge-end obstacle) on both kernels,
compared bit for bit, and against highway-env's own vehicles where highway-env is installed.
:func:`report` gives the lines ``shieldpis doctor`` prints: versions, the kernel in use and why, the checks.
"""

from __future__ import annotations

import functools
import os
import platform
from importlib import metadata

import numpy as np

# distributions reported, as their package registries name them (torch only where it is installed)
PACKAGES = ("numpy", "highway-env", "gymnasium", "python-fcl", "osqp", "cvxpy", "hypothesis", "torch")
CHECK_DECISIONS = 8  # [-] decisions of the self-check roll-out (3 frames each)


def versions() -> dict[str, str | None]:
    """Installed version of python and of each of :data:`PACKAGES` (None: not installed)."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def blas() -> str:
    """The BLAS numpy was built with (its ``np.dot`` runs there), as numpy's build configuration names it."""
    try:
        info = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
    except Exception:  # numpy builds without the dict form, or without a BLAS entry
        return "unknown"
    config = str(info.get("openblas configuration", "")).split()
    dynamic = " (DYNAMIC_ARCH: its kernels are chosen for the CPU at run time)" if "DYNAMIC_ARCH" in config else ""
    return f"{info.get('name', 'unknown')} {info.get('version', '')}{dynamic}"


_PRESENT = object()


def kernel_in_use(kernel_env=_PRESENT) -> tuple[str, str]:
    """("compiled" or "numpy", why): what a ``Simulator()`` runs under the present ``SHIELDPIS_KERNEL``, or
    under ``kernel_env`` as its value (None: unset); "none" where ``c`` is asked for and not built."""
    from shieldpis.models import _ckernel

    choice = (os.environ.get("SHIELDPIS_KERNEL") if kernel_env is _PRESENT else kernel_env) or "auto"
    if choice == "numpy":
        return "numpy", "SHIELDPIS_KERNEL=numpy asks for the numpy models"
    if _ckernel.available():
        from shieldpis.models import _kernel

        how = "SHIELDPIS_KERNEL=c asks for it" if choice == "c" else "the default (auto) takes it when it is built"
        return "compiled", f"{_kernel.__file__}, ABI {_ckernel.ABI_VERSION}: {how}"
    if choice == "c":
        return "none", f"SHIELDPIS_KERNEL=c, but the compiled kernel is not available ({_ckernel._LOAD_ERROR})"
    return "numpy", f"the compiled kernel is not available ({_ckernel._LOAD_ERROR}); the numpy models run"


def check_scene():
    """The self-check's scene and its per-decision CAV actions ``(CHECK_DECISIONS, 3)``."""
    from shieldpis.scene import Scene

    def vehicle(vid, kind, x, y, lane, speed, heading=0.0, **extra):
        return {"id": vid, "kind": kind, "x": x, "y": y, "heading": heading, "speed": speed, "lane": lane, **extra}

    vehicles = [
        vehicle("cav0", "cav", 250.0, 9.5, ["k", "b", 0], 25.0, -0.05),
        # a speed whose square the C library's pow rounds an ulp above speed * speed, off the lane centre
        vehicle("hv0", "hv", 240.0, 0.3, ["a", "b", 0], 25.705298014924548, style="aggressive",
                lane_change_timer=0.0),
        vehicle("hv1", "hv", 330.0, 0.0, ["b", "c", 0], 20.0, style="timid"),
        vehicle("hv2", "hv", 262.0, 0.4, ["a", "b", 0], 22.0, 0.05, style="normal"),
        vehicle("cav1", "cav", 260.5, 0.0, ["a", "b", 0], 24.0, -0.02),
        vehicle("cav2", "cav", 405.0, 4.0, ["b", "c", 1], 15.0, length=4.536),
        vehicle("hv3", "hv", 220.0, 10.5, ["j", "k", 0], 18.0, style="normal", lane_change_timer=0.0),
    ]
    scene = Scene.from_dict({"schema": "shieldpis.scene/1", "road": "paper-merge", "vehicles": vehicles})
    actions = np.array([[0, 1, 3], [0, 4, 1], [3, 0, 4], [1, 2, 1], [4, 3, 3], [0, 1, 1], [2, 0, 4], [3, 1, 1]])
    return scene, actions[:CHECK_DECISIONS]


def _rollout(kernel: str):
    from shieldpis.models import Simulator, TrafficState
    from shieldpis.predict import joint_rollout_state

    scene, actions = check_scene()
    schedule = np.full((1, CHECK_DECISIONS, scene.n_vehicles), -1, dtype=np.int64)
    schedule[0][:, scene.cav_indices] = actions
    sim = Simulator(scene.road, scene.cav_target_speeds, kernel=kernel)
    states, crashed, lanes, targets, _ = joint_rollout_state(sim, TrafficState.from_scene(scene), schedule)
    return states[0], crashed[0], lanes[0], targets[0]


def _same(a, b) -> bool:
    """Equal bit for bit: every array of two roll-outs (states, crashed, lane, target lane)."""
    return all(np.asarray(x).shape == np.asarray(y).shape and np.asarray(x).tobytes() == np.asarray(y).tobytes()
               for x, y in zip(a, b))


def _highway_env_rollout():
    from shieldpis.envs.adapters import rollout_highway_env

    scene, actions = check_scene()
    ref = rollout_highway_env(scene, actions, CHECK_DECISIONS)
    return ref.states, ref.crashed, ref.lane, ref.target_lane


def checks(kernel_env=_PRESENT) -> list[tuple[str, bool, str]]:
    """(name, passed, what it found) of each check that applies to the kernel in use (see
    :func:`kernel_in_use` for ``kernel_env``)."""
    from shieldpis.models import _ckernel

    kernel, why = kernel_in_use(kernel_env)
    out = []
    if kernel == "none":
        return [("kernel", False, why)]
    if kernel == "compiled":
        out.append(("numpy loops and dot", bool(_ckernel.EXACT_MATH), _ckernel.EXACT_MATH_REASON))
        same = _same(_rollout("c"), _rollout("numpy"))
        out.append(("self-check, both kernels", same,
                    f"the compiled and numpy kernels' {CHECK_DECISIONS}-decision roll-out of the check scene is "
                    + ("bit-identical" if same else "not bit-identical")))
    try:
        import highway_env  # noqa: F401
    except ImportError:
        out.append(("self-check, highway-env", True, "highway-env is not installed: not compared"))
        return out
    same = _same(_rollout("c" if kernel == "compiled" else "numpy"), _highway_env_rollout())
    out.append(("self-check, highway-env", same,
                f"the {kernel} kernel's roll-out of the check scene and highway-env's own vehicles' are "
                + ("bit-identical" if same else "not bit-identical")))
    return out


@functools.lru_cache(maxsize=4)
def _exact(kernel_env: str | None) -> tuple[tuple, bool, str]:
    kernel, _ = kernel_in_use(kernel_env)
    found = tuple(checks(kernel_env))
    failed = [f"{name}: {what}" for name, passed, what in found if not passed]
    if failed:
        return found, False, "; ".join(failed)
    return found, True, f"the {kernel} kernel rounds as numpy and highway-env"


def exact_math() -> tuple[bool, str]:
    """(holds, reason): whether the kernel in use gives highway-env's roll-outs bit for bit, as far as the
    load-time checks and the self-check roll-outs show; the reason names the failures, or what holds.
    Computed once per ``SHIELDPIS_KERNEL`` value."""
    return _exact(os.environ.get("SHIELDPIS_KERNEL"))[1:]


def report() -> tuple[list[str], bool]:
    """(the lines ``shieldpis doctor`` prints, whether exact math holds)."""
    import shieldpis

    lines = [f"shieldpis {shieldpis.__version__}"]
    for name, version in versions().items():
        if name == "torch" and version is None:
            continue
        lines.append(f"{name + ':':13s}{version or 'not installed'}")
    lines.append(f"{'blas:':13s}{blas()}")
    kernel, why = kernel_in_use()
    lines.append(f"kernel: {kernel} ({why})")
    found, exact, reason = _exact(os.environ.get("SHIELDPIS_KERNEL"))
    for name, passed, what in found:
        lines.append(f"{'ok  ' if passed else 'FAIL'} {name}: {what}")
    lines.append(f"exact math: {'yes' if exact else 'no'}: {reason}")
    return lines, exact


def main() -> int:
    """Print :func:`report`; 0 when exact math holds, 1 when it does not."""
    lines, exact = report()
    print("\n".join(lines))
    return 0 if exact else 1


__all__ = ["check_scene", "checks", "exact_math", "kernel_in_use", "main", "report", "versions"]
