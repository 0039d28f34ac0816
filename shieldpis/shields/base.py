"""The pluggable shield API: the ``Shield`` protocol, results with certificates, and the registry.

A shield is anything with ``correct(scene, actions) -> ShieldResult``. ``make_shield(name, **config)`` builds
a registered one; ``register_shield(name)`` registers a class (config keyword arguments must be checked by
its constructor, each error naming the key).

The soundness property that a certificate states, for a certified CAV i, at every sample k of
the horizon of the final joint trajectories: i's box, inflated by the shield's safety distance, overlaps no
other vehicle's box and no obstacle (SAT separation > safety distance + TOUCH_TOL, 1e-9 m, so that no
rounding of either kernel can turn a certified gap into contact), and i is never crashed under the
simulator's own collision rule (highway-env anticipates contact one step ahead). ``certified`` for the
scene holds only when every CAV is certified. :func:`certify_trajectories` computes exactly that from a set
of trajectories; every shield's final certificate comes from it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from shieldpis.geometry.sat import TOUCH_TOL, boxes_from_states, separation
from shieldpis.predict import Trajectories
from shieldpis.scene import Scene

RESULT_SCHEMA = "shieldpis.result/1"


@dataclass(frozen=True)
class Certificate:
    """One CAV's certificate. ``min_margin``: the smallest SAT separation [m] to any other box over the
    horizon, minus the safety distance (> 0 when certified); ``first_conflict``: (sample, other id) of the
    first sample where the margin is not positive or the CAV is crashed, else None; ``fallback``: the
    fallback applied when no available action was conflict-free (None otherwise); ``reason``: why the
    CAV is uncertified, in words."""

    certified: bool
    min_margin: float
    first_conflict: tuple[int, str] | None = None
    fallback: str | None = None
    reason: str | None = None

    def to_dict(self) -> dict:
        d = {"certified": self.certified, "min_margin": _finite_or_none(self.min_margin),
             "first_conflict": None if self.first_conflict is None else
             {"sample": self.first_conflict[0], "other": self.first_conflict[1]},
             "fallback": self.fallback}
        if self.reason:
            d["reason"] = self.reason
        return d


@dataclass(frozen=True)
class ShieldResult:
    """What a shield returns. ``actions``: the final action of every CAV; ``proposed``: what was proposed;
    ``accelerations``: optional per-sample CAV acceleration overrides (``proposed_accelerations``: those
    proposed with the actions, for shields that take them; ``acceleration_bounds``: the (lo, hi) limits
    [m/s2] every override keeps, as the shield declares them); ``trajectories``: every vehicle in
    the final joint roll-out (the CAVs' final intents, the HVs' predictions); ``intervened``: CAVs whose
    action was changed; ``certificates`` per CAV; ``timing_ms``: the time ``correct`` took."""

    shield: str
    actions: dict[str, int]
    proposed: dict[str, int]
    trajectories: Trajectories
    certificates: dict[str, Certificate]
    obstacles: np.ndarray  # (O, 5)
    prediction_model: str
    intent_model: str
    horizon: int
    safety_distance: float
    timing_ms: float
    accelerations: dict[str, list[float]] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    proposed_accelerations: dict[str, list[float]] | None = None
    acceleration_bounds: tuple[float, float] | None = None  # [m/s2] the override limits the shield declares

    @property
    def certified(self) -> bool:
        """Every CAV certified (vacuously true without CAVs)."""
        return all(c.certified for c in self.certificates.values())

    @property
    def intervened(self) -> list[str]:
        acc, before = self.accelerations or {}, self.proposed_accelerations or {}
        return [cid for cid in self.actions if self.actions[cid] != self.proposed[cid]
                or acc.get(cid) != before.get(cid)]

    @property
    def certificate(self) -> dict[str, Certificate]:
        return self.certificates

    def action_tuple(self, order: list[str] | tuple[str, ...]) -> tuple[int, ...]:
        return tuple(int(self.actions[cid]) for cid in order)

    def to_dict(self) -> dict:
        """The ``shieldpis.result/1`` JSON object."""
        d = {
            "schema": RESULT_SCHEMA,
            "shield": self.shield,
            "certified": self.certified,
            "actions": {k: int(a) for k, a in self.actions.items()},
            "proposed": {k: int(a) for k, a in self.proposed.items()},
            "intervened": self.intervened,
            "dt": self.trajectories.dt,
            "horizon": self.horizon,
            "prediction_model": self.prediction_model,
            "intent_model": self.intent_model,
            "safety_distance": self.safety_distance,
            "trajectories": self.trajectories.to_dict(),
            "obstacles": [{"x": float(o[0]), "y": float(o[1]), "heading": float(o[2]), "length": float(o[3]),
                           "width": float(o[4])} for o in self.obstacles],
            "agents": {k: c.to_dict() for k, c in self.certificates.items()},
            "timing_ms": self.timing_ms,
        }
        if self.accelerations is not None:
            d["accelerations"] = {k: [float(a) for a in v] for k, v in self.accelerations.items()}
        if self.proposed_accelerations is not None:
            d["proposed_accelerations"] = {k: [float(a) for a in v] for k, v in self.proposed_accelerations.items()}
        if self.acceleration_bounds is not None:
            d["acceleration_bounds"] = [float(a) for a in self.acceleration_bounds]
        return d


@runtime_checkable
class Shield(Protocol):
    """Anything that corrects proposed CAV actions of a scene and says what it certifies. A shield whose
    results carry ``accelerations`` also takes them back, ``correct(scene, actions, accelerations=...)``, as
    proposed profiles (the ``qp`` shield does): that is how a result is proposed again."""

    name: str

    def correct(self, scene: Scene, actions: Mapping[str, int] | None = None) -> ShieldResult: ...


_REGISTRY: dict[str, Callable[..., Shield]] = {}
ENTRY_POINT_GROUP = "shieldpis.shields"  # packaging entry points: name = shield name, object = shield class
_PLUGIN_ERRORS: dict[str, str] = {}  # entry-point name -> why it did not load
_ENTRY_POINTS_LOADED = False


def _qualname(cls) -> str:
    return f"{getattr(cls, '__module__', '?')}.{getattr(cls, '__qualname__', repr(cls))}"


def register_shield(name: str):
    """Class decorator: make ``make_shield(name, **config)`` build this shield (and the CLI's ``--shield
    name``, in a process that imported the class's module: ``shieldpis --plugin module``, or an entry point
    of the ``shieldpis.shields`` group).

    Registering the same class again under the same name changes nothing; so does a class of the same
    module and qualified name, which replaces the old one (a notebook cell run again, ``importlib.reload``).
    A different class under a name already taken is a ``ValueError`` that names both classes."""
    if not isinstance(name, str) or not name or name != name.strip() or not name.isprintable():
        raise ValueError(f"shield name: must be a non-empty printable string without surrounding spaces, "
                         f"got {name!r}")

    def deco(cls):
        old = _REGISTRY.get(name)
        if old is not None and old is not cls and _qualname(old) != _qualname(cls):
            raise ValueError(f"shield {name!r} is already registered to {_qualname(old)}; {_qualname(cls)} "
                             "cannot take the name")
        _REGISTRY[name] = cls
        cls.name = name
        return cls

    return deco


def load_plugin(module: str) -> None:
    """Import ``module`` (e.g. one whose classes call :func:`register_shield`), from the Python path or else
    the current folder (searched last, so that a file there cannot shadow an installed module); any failure
    is a one-line ``ValueError`` starting ``plugin:``. What ``shieldpis --plugin module`` does."""
    import importlib
    import os
    import sys

    if not isinstance(module, str) or not module or not all(part.isidentifier() for part in module.split(".")):
        raise ValueError(f"plugin: {module!r} is not a module name (dotted Python identifiers)")
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.append(os.getcwd())  # a console script's path has its own folder first, not the current one
    try:
        importlib.import_module(module)
    except Exception as err:  # a plugin's own failure, whatever it is, is reported, not raised through
        raise ValueError(f"plugin: importing {module!r} failed: {type(err).__name__}: {err}") from None


def _load_entry_points() -> None:
    """Register the shields of the ``shieldpis.shields`` entry-point group, once per process. An entry point
    ``name = "package.module:Class"`` registers ``Class`` under ``name``; one that names a module registers
    what the module registers when imported. A plugin that fails to load is kept out, and the reason shows
    when its name is asked for (``make_shield``), so that one broken package cannot stop the others."""
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED = True
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            obj = ep.load()
            if isinstance(obj, type):
                register_shield(ep.name)(obj)
            elif ep.name not in _REGISTRY:
                raise ValueError(f"{ep.value} registered no shield named {ep.name!r}")
        except Exception as err:  # noqa: BLE001 - a broken plugin is reported, not raised at import
            _PLUGIN_ERRORS[ep.name] = f"{ep.value}: {type(err).__name__}: {err}"


def registered_shields() -> list[str]:
    _load_builtins()
    return sorted(_REGISTRY)


def make_shield(name: str, **config) -> Shield:
    """A registered shield by name (``none``, ``sem``, ...), configured by keyword arguments."""
    _load_builtins()
    try:
        cls = _REGISTRY[name]
    except (KeyError, TypeError):
        why = f"; its plugin did not load ({_PLUGIN_ERRORS[name]})" if name in _PLUGIN_ERRORS else ""
        raise ValueError(f"shield: unknown shield {name!r} (known: {sorted(_REGISTRY)}){why}") from None
    import inspect

    params = inspect.signature(cls).parameters
    if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        for key in config:
            if key not in params:
                raise ValueError(f"{key}: unknown config key of shield {name!r} (known: {sorted(params)})")
    return cls(**config)


def _load_builtins() -> None:
    """The built-in shields, then the installed plugins (entry points)."""
    import shieldpis.shields.fcl  # noqa: F401  (python-fcl)
    import shieldpis.shields.none  # noqa: F401
    import shieldpis.shields.qp  # noqa: F401  (OSQP, scipy)
    import shieldpis.shields.sem  # noqa: F401

    _load_entry_points()


def _finite_or_none(x: float):
    return float(x) if np.isfinite(x) else None


# ------------------------------------------------------------------------------ the certificate


def pairwise_separation(scene: Scene, traj: Trajectories) -> tuple[np.ndarray, np.ndarray]:
    """SAT separation ``(C, V + O, T + 1)`` of every CAV's box from every vehicle's and obstacle's box at
    every sample (+inf against itself), and the ids of the V + O others (obstacles named ``obstacle<k>``)."""
    cav = scene.cav_indices
    boxes = boxes_from_states(traj.states, scene.length[:, None], scene.width[:, None])  # (V, T+1, 5)
    t = traj.states.shape[1]
    obst = np.broadcast_to(scene.road.obstacle_boxes[:, None, :], (len(scene.road.obstacle_boxes), t, 5))
    others = np.concatenate([boxes, obst], axis=0)  # (V + O, T + 1, 5)
    sep = separation(boxes[cav][:, None], others[None])  # (C, V + O, T + 1)
    sep[np.arange(len(cav)), cav] = np.inf
    ids = list(scene.ids) + [f"obstacle{k}" for k in range(len(scene.road.obstacle_boxes))]
    return sep, np.array(ids, dtype=object)


def certify_trajectories(scene: Scene, traj: Trajectories, safety_distance: float,
                         fallbacks: Mapping[str, str] | None = None, separation=None) -> dict[str, Certificate]:
    """The certificate of every CAV on final trajectories ``traj`` (see the module docstring).

    ``separation``: :func:`pairwise_separation` of exactly these trajectories, when already computed; without
    it, on scenes of more than ``NEAR_MIN_PAIRS`` CAV-box pairs, only the pairs that can come near are computed
    (:mod:`shieldpis.geometry.near`: the same certificates, bit for bit, at a cost linear in the traffic)."""
    fallbacks = fallbacks or {}
    from shieldpis.geometry.near import near_certificates, near_separation, worth_it

    if separation is None and worth_it(scene):
        near = near_separation(scene, traj.states, safety_distance + TOUCH_TOL)
        return near_certificates(scene, traj.crashed, safety_distance, near, fallbacks)
    sep, ids = separation if separation is not None else pairwise_separation(scene, traj)
    margin = sep - safety_distance  # (C, V + O, T + 1)
    out = {}
    for c, i in enumerate(scene.cav_indices):
        cid = scene.ids[i]
        m = margin[c]
        bad = (m <= TOUCH_TOL).any(axis=0) | traj.crashed[i]  # (T + 1,) samples with a conflict
        min_margin = float(m.min()) if m.size else float("inf")
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            other = str(ids[int(np.argmin(m[:, k]))]) if m.shape[0] else ""
            reason = ("crashed under the simulator's collision rule" if traj.crashed[i, k] and m[:, k].min() > TOUCH_TOL
                      else f"box within {safety_distance} m of {other}")
            out[cid] = Certificate(False, min_margin, (k, other), fallbacks.get(cid), reason)
        else:
            out[cid] = Certificate(True, min_margin, None, fallbacks.get(cid))
    return out


class Deadline:
    """A decision's time budget: ``time_budget_ms`` [ms] of wall-clock time from construction (None: no budget).

    A shield asks :meth:`allows` before each piece of work whose cost it can estimate (a batch of candidate
    roll-outs, a QP solve) whether that piece *and* what it must still do afterwards to give an honest answer
    (a final roll-out, the certificate) fit in what is left. When they do not, it stops searching and returns
    what it has: its best certified answer so far, or its fallback with the certificate the final roll-out
    has (:attr:`exhausted` is then set and the result's ``extra["time_budget"]`` says so). The estimates are
    measured in the decision itself (the first joint roll-out), so a decision overruns its budget only when its
    first roll-out and certificate alone do, or a piece takes far longer than the same piece did just before
    (``extra["time_budget"]["late"]`` records every overrun)."""

    def __init__(self, time_budget_ms: float | None) -> None:
        self.time_budget_ms = time_budget_ms
        self.start = time.perf_counter()
        self.exhausted = False

    def allows(self, cost_s: float) -> bool:
        """Whether ``cost_s`` more seconds of work end within the budget (always, without one)."""
        if self.time_budget_ms is None:
            return True
        if (time.perf_counter() - self.start + cost_s) * 1000.0 <= self.time_budget_ms:
            return True
        self.exhausted = True
        return False

    def report(self, timing_ms: float, undecided=()) -> dict:
        """``extra["time_budget"]`` of a result (empty without a budget)."""
        if self.time_budget_ms is None:
            return {}
        return {"time_budget": {"time_budget_ms": self.time_budget_ms, "exhausted": self.exhausted,
                                "undecided": list(undecided), "late": bool(timing_ms > self.time_budget_ms)}}


def check_time_budget(time_budget_ms) -> float | None:
    """``time_budget_ms``: None, or a number of milliseconds in (0, 60000]; ValueError naming the key."""
    if time_budget_ms is None:
        return None
    if isinstance(time_budget_ms, bool) or not isinstance(time_budget_ms, (int, float, np.integer, np.floating)) or \
            not (np.isfinite(time_budget_ms) and 0 < time_budget_ms <= 60_000):
        raise ValueError(f"time_budget_ms: must be None or a number of milliseconds in (0, 60000], "
                         f"got {time_budget_ms!r}")
    return float(time_budget_ms)


class Timer:
    def __enter__(self):
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.ms = 1000 * (time.perf_counter() - self.start)


def base_result(shield: str, scene: Scene, proposed: np.ndarray, final: np.ndarray, traj: Trajectories,
                safety_distance: float, intent_model: str, prediction_model: str, horizon: int, timing_ms: float,
                fallbacks=None, accelerations=None, extra=None, separation=None,
                proposed_accelerations=None) -> ShieldResult:
    ids = scene.cav_ids
    return ShieldResult(
        shield=shield,
        actions={cid: int(a) for cid, a in zip(ids, final)},
        proposed={cid: int(a) for cid, a in zip(ids, proposed)},
        trajectories=traj,
        certificates=certify_trajectories(scene, traj, safety_distance, fallbacks, separation),
        obstacles=scene.road.obstacle_boxes,
        prediction_model=prediction_model,
        intent_model=intent_model,
        horizon=horizon,
        safety_distance=safety_distance,
        timing_ms=timing_ms,
        accelerations=accelerations,
        extra=dict(extra or {}),
        proposed_accelerations=proposed_accelerations,
    )


def check_common_config(horizon, safety_distance, intent_model, prediction_model) -> None:
    """Shared config checks, each error naming the key."""
    from shieldpis.intent import INTENT_MODELS
    from shieldpis.predict import PREDICTION_MODELS

    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or not 1 <= horizon <= 100:
        raise ValueError(f"horizon: must be an integer number of decisions in 1-100, got {horizon!r}")
    if isinstance(safety_distance, bool) or not isinstance(safety_distance, (int, float)) or not (
            np.isfinite(safety_distance) and 0 <= safety_distance <= 50):
        raise ValueError(f"safety_distance: must be a number in [0, 50] m, got {safety_distance!r}")
    if intent_model not in INTENT_MODELS:
        raise ValueError(f"intent_model: must be one of {list(INTENT_MODELS)}, got {intent_model!r}")
    if prediction_model not in PREDICTION_MODELS:
        raise ValueError(f"prediction_model: must be one of {sorted(PREDICTION_MODELS)}, got {prediction_model!r}")


__all__ = ["Certificate", "Deadline", "Shield", "ShieldResult", "certify_trajectories", "load_plugin", "make_shield",
           "register_shield", "registered_shields"]
