"""Input checking shared by the scene and road parsers: every error names the offending field.

All errors are :class:`SceneError`, a ``ValueError`` whose message starts with the field path
(``vehicles[2].length: ...``), so that the CLI can print it as one line.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


class SceneError(ValueError):
    """Bad scene or road input. ``field`` is the path of the offending field, e.g. ``vehicles[2].lane``."""

    def __init__(self, field: str, problem: str) -> None:
        self.field = one_line(field)
        self.problem = one_line(problem)
        super().__init__(f"{self.field}: {self.problem}")


def one_line(text: str) -> str:
    """``text`` with every character that is not printable (newlines, tabs, escape codes, line separators,
    all of which a scene's keys and ids may hold) written as its Python escape, so that an error is one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def number(value: Any, field: str, *, lo: float | None = None, hi: float | None = None,
           positive: bool = False) -> float:
    """A finite real number (bools refused), optionally within ``[lo, hi]`` or ``> 0``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(field, f"must be a number, got {_show(value)}")
    try:
        x = float(value)
    except OverflowError:
        raise SceneError(field, f"must be a finite number, got {_show(value)}") from None
    if not math.isfinite(x):
        raise SceneError(field, f"must be a finite number, got {_show(value)}")
    if positive and not x > 0:
        raise SceneError(field, f"must be positive, got {_show(value)}")
    if lo is not None and x < lo or hi is not None and x > hi:
        raise SceneError(field, f"must be within [{lo}, {hi}], got {_show(value)}")
    return x


def integer(value: Any, field: str, *, lo: int | None = None, hi: int | None = None) -> int:
    """An integer (bools and floats refused), optionally within ``[lo, hi]``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise SceneError(field, f"must be an integer, got {_show(value)}")
    if lo is not None and value < lo or hi is not None and value > hi:
        raise SceneError(field, f"must be within {lo}-{hi}, got {_show(value)}")
    return int(value)


def boolean(value: Any, field: str) -> bool:
    if not isinstance(value, bool):
        raise SceneError(field, f"must be true or false, got {_show(value)}")
    return value


def string(value: Any, field: str, *, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(value, str) or not value:
        raise SceneError(field, f"must be a non-empty string, got {_show(value)}")
    if choices is not None and value not in choices:
        raise SceneError(field, f"must be one of {list(choices)}, got {_show(value)}")
    return value


def mapping(value: Any, field: str) -> Mapping:
    if not isinstance(value, Mapping):
        raise SceneError(field, f"must be an object, got {_show(value)}")
    return value


def sequence(value: Any, field: str, *, length: int | None = None) -> list:
    if not isinstance(value, (list, tuple)):
        raise SceneError(field, f"must be a list, got {_show(value)}")
    if length is not None and len(value) != length:
        raise SceneError(field, f"must have {length} elements, got {len(value)}")
    return list(value)


def required(data: Mapping, key: str, field: str) -> Any:
    if key not in data:
        raise SceneError(f"{field}.{key}" if field else key, "missing required field")
    return data[key]


def known_keys(data: Mapping, allowed: set[str], field: str) -> None:
    for key in data:
        if key not in allowed:
            where = f"{field}.{key}" if field else str(key)
            raise SceneError(where, f"unknown field (allowed: {sorted(allowed)})")


def lane_key(value: Any, field: str) -> tuple[str, str, int]:
    """A highway-env lane index ``[from, to, id]``."""
    items = sequence(value, field, length=3)
    _from = string(items[0], f"{field}[0]")
    _to = string(items[1], f"{field}[1]")
    _id = integer(items[2], f"{field}[2]", lo=0)
    return (_from, _to, _id)


# ------------------------------------------------------------------------------------------- roads

_LANE_KEYS = {"from", "to", "id", "type", "start", "end", "width", "forbidden", "speed_limit", "line_types",
              "amplitude", "pulsation", "phase"}
_OBSTACLE_KEYS = {"x", "y", "heading", "length", "width"}
COORD_LIMIT = 1e6  # [m] largest coordinate accepted in a file


def point(value: Any, field: str) -> tuple[float, float]:
    items = sequence(value, field, length=2)
    return (number(items[0], f"{field}[0]", lo=-COORD_LIMIT, hi=COORD_LIMIT),
            number(items[1], f"{field}[1]", lo=-COORD_LIMIT, hi=COORD_LIMIT))


def parse_road(data: Any, field: str = "road"):
    """A road from a preset name or ``{"lanes": [...], "obstacles": [...]}``."""
    from shieldpis.road import LANE_WIDTH, PRESETS, Lane, Obstacle, Road, as_preset

    if isinstance(data, str):
        if data not in PRESETS:
            raise SceneError(field, f"unknown road preset {data!r} (known: {sorted(PRESETS)})")
        return PRESETS[data]()
    data = mapping(data, field)
    known_keys(data, {"lanes", "obstacles"}, field)
    raw_lanes = sequence(required(data, "lanes", field), f"{field}.lanes")
    if not raw_lanes:
        raise SceneError(f"{field}.lanes", "a road needs at least one lane")
    lanes, seen = [], set()
    for i, raw in enumerate(raw_lanes):
        f = f"{field}.lanes[{i}]"
        raw = mapping(raw, f)
        known_keys(raw, _LANE_KEYS, f)
        key = (string(required(raw, "from", f), f"{f}.from"), string(required(raw, "to", f), f"{f}.to"),
               integer(required(raw, "id", f), f"{f}.id", lo=0))
        if key in seen:
            raise SceneError(f, f"duplicate lane index {list(key)}")
        seen.add(key)
        kind = string(raw.get("type", "straight"), f"{f}.type", choices=("straight", "sine"))
        start, end = point(required(raw, "start", f), f"{f}.start"), point(required(raw, "end", f), f"{f}.end")
        if start == end:
            raise SceneError(f"{f}.end", "a lane must have a positive length (start == end)")
        types = sequence(raw.get("line_types", [1, 1]), f"{f}.line_types", length=2)
        extra = {}
        if kind == "sine":
            extra = {name: number(required(raw, name, f), f"{f}.{name}", lo=-COORD_LIMIT, hi=COORD_LIMIT)
                     for name in ("amplitude", "pulsation", "phase")}
        else:
            for name in ("amplitude", "pulsation", "phase"):
                if name in raw:
                    raise SceneError(f"{f}.{name}", "only a sine lane has this field")
        lanes.append(Lane(
            key=key, start=start, end=end, kind=kind,
            width=number(raw.get("width", LANE_WIDTH), f"{f}.width", positive=True, hi=100.0),
            forbidden=boolean(raw.get("forbidden", False), f"{f}.forbidden"),
            speed_limit=number(raw.get("speed_limit", 20.0), f"{f}.speed_limit", lo=0.0, hi=1000.0),
            line_types=tuple(integer(t, f"{f}.line_types[{j}]", lo=0, hi=3) for j, t in enumerate(types)),
            **extra,
        ))
    obstacles = []
    for i, raw in enumerate(sequence(data.get("obstacles", []), f"{field}.obstacles")):
        f = f"{field}.obstacles[{i}]"
        raw = mapping(raw, f)
        known_keys(raw, _OBSTACLE_KEYS, f)
        obstacles.append(Obstacle(
            x=number(required(raw, "x", f), f"{f}.x", lo=-COORD_LIMIT, hi=COORD_LIMIT),
            y=number(required(raw, "y", f), f"{f}.y", lo=-COORD_LIMIT, hi=COORD_LIMIT),
            heading=number(raw.get("heading", 0.0), f"{f}.heading", lo=-1e3, hi=1e3),
            length=number(raw.get("length", 2.0), f"{f}.length", positive=True, hi=1e3),
            width=number(raw.get("width", 2.0), f"{f}.width", positive=True, hi=1e3),
        ))
    return as_preset(Road.from_lanes(lanes, obstacles))  # an inline copy of a preset is that preset
