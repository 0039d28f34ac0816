"""Input checking shared by the scene and road parsers: every error names the offending field.

All errors are :class:`SceneError`, a ``ValueError`` whose message starts with the field path
(``vehicles[2].length: ...``), so that the CLI can print it as one line.
"""

from __future__ import annotations

import json
import math
import os
import stat
from collections.abc import Mapping
from typing import Any

import numpy as np

MAX_FILE_BYTES = 32 * 2**20  # [bytes] largest scene or result file read: a scene at the vehicle limit is ~0.1 MB
MAX_INT_DIGITS = 30  # [] an integer of more digits is refused before it is converted (no field needs 1e30)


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
    if isinstance(value, int) and not isinstance(value, bool) and _huge(value):
        return f"an integer of about {_digits(value)} digits"  # repr of a huge int raises (Python's 4300-digit limit)
    try:
        text = repr(value)
    except (ValueError, RecursionError):  # a huge int inside a container, or a container nested too deeply
        text = f"<{type(value).__name__}>"
    return text if len(text) <= 60 else text[:57] + "..."


def _huge(value: int) -> bool:
    """More than :data:`MAX_INT_DIGITS` decimal digits (decided without converting it to a string)."""
    return abs(value) >= 10 ** MAX_INT_DIGITS


def _digits(value: int) -> int:
    """Decimal digits of ``|value|``, without converting it to a string (an estimate within one digit)."""
    if isinstance(value, HugeJSONInteger):
        return value.digits
    return max(1, int(abs(value).bit_length() * 0.30103) + 1)


class HugeJSONInteger(int):
    """What a JSON integer of more than :data:`MAX_INT_DIGITS` digits parses to: an int just past the limit
    (so every field check refuses it, naming its field) that remembers how many digits the text had. Python
    never converts the text itself (its 4300-digit limit, and the time a huge conversion takes)."""

    digits: int

    def __new__(cls, negative: bool, digits: int):
        obj = super().__new__(cls, -(10 ** MAX_INT_DIGITS) if negative else 10 ** MAX_INT_DIGITS)
        obj.digits = digits
        return obj

    def __repr__(self) -> str:
        return f"<an integer of {self.digits} digits>"


def number(value: Any, field: str, *, lo: float | None = None, hi: float | None = None,
           positive: bool = False) -> float:
    """A finite real number (bools refused), optionally within ``[lo, hi]`` or ``> 0``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(field, f"must be a number, got {_show(value)}")
    if isinstance(value, int) and _huge(value):
        raise SceneError(field, f"must be a number of reasonable size, got {_show(value)}")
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
    if _huge(value):
        raise SceneError(field, f"must be an integer of reasonable size, got {_show(value)}")
    if lo is not None and value < lo or hi is not None and value > hi:
        raise SceneError(field, f"must be within {lo}-{hi}, got {_show(value)}")
    return int(value)


def read_json(path: Any, field: str) -> Any:
    """The JSON value in the file at ``path``, or a one-line :class:`SceneError` on ``field`` that says why not.

    Only a regular file is read (a FIFO, a terminal or a device could block forever or never end: it is
    opened without blocking and refused by its type before any byte is read), of at most
    :data:`MAX_FILE_BYTES`. The text must be UTF-8, with or without a byte-order mark; a UTF-16 or UTF-32 file
    (by its byte-order mark), a binary file (NUL bytes) and any other encoding (Latin-1, ...) are refused by
    name. JSON numbers: integers of more than :data:`MAX_INT_DIGITS` digits are never converted: they parse
    to :class:`HugeJSONInteger`, which every field check refuses by the field's name, as it refuses ``NaN``
    and ``Infinity``."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    except OSError as err:
        raise SceneError(field, f"cannot read {path}: {err.strerror or err}") from None
    except (ValueError, TypeError):  # an embedded null byte, or not a path at all
        raise SceneError(field, f"not a file name: {_show(path)}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise SceneError(field, f"{path} is not a regular file ({_file_kind(info.st_mode)})")
        if info.st_size > MAX_FILE_BYTES:
            raise SceneError(field, f"{path} has {info.st_size} bytes; at most {MAX_FILE_BYTES} are read")
        chunks, size = [], 0
        while True:
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                break
            size += len(chunk)
            if size > MAX_FILE_BYTES:  # a file that grew while being read
                raise SceneError(field, f"{path} has more than {MAX_FILE_BYTES} bytes; at most that many are read")
            chunks.append(chunk)
    except OSError as err:
        raise SceneError(field, f"cannot read {path}: {err.strerror or err}") from None
    finally:
        os.close(fd)
    return parse_json(decode(b"".join(chunks), f"{field}", str(path)), field, str(path))


def check_output_path(path: Any, field: str) -> None:
    """A path a command will write to, checked before any work starts: a name (not a folder, not a FIFO or
    device) in an existing, writable folder. Raises :class:`SceneError` on ``field``."""
    if not isinstance(path, str) or not path or "\x00" in path:
        raise SceneError(field, f"not a file name: {_show(path)}")
    if path.endswith(os.sep) or os.path.isdir(path):
        raise SceneError(field, f"{path} is a folder; name a file in it")
    try:
        info = os.stat(path)
    except OSError:
        info = None
    if info is not None and not stat.S_ISREG(info.st_mode):
        raise SceneError(field, f"{path} is not a regular file ({_file_kind(info.st_mode)})")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise SceneError(field, f"cannot write {path}: no folder {folder}")
    if not os.access(folder, os.W_OK) or info is not None and not os.access(path, os.W_OK):
        raise SceneError(field, f"cannot write {path}: permission denied")


def _file_kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a plain file"


_BOMS = ((b"\x00\x00\xfe\xff", "UTF-32 (big-endian)"), (b"\xff\xfe\x00\x00", "UTF-32 (little-endian)"),
         (b"\xfe\xff", "UTF-16 (big-endian)"), (b"\xff\xfe", "UTF-16 (little-endian)"))


def decode(data: bytes, field: str, where: str) -> str:
    """``data`` as UTF-8 text (a leading byte-order mark dropped); other encodings refused by name."""
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    else:
        for bom, name in _BOMS:
            if data.startswith(bom):
                raise SceneError(field, f"{where} is {name} text; save it as UTF-8")
    if b"\x00" in data:  # never in JSON text (a NUL must be escaped in a string): a wide encoding, or binary
        raise SceneError(field, f"{where} is {_wide_encoding(data)}")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise SceneError(field, f"{where} is not UTF-8 text (byte {err.start} is {data[err.start]:#04x}; Latin-1 "
                                "or another 8-bit encoding?); save it as UTF-8") from None


def _wide_encoding(data: bytes) -> str:
    """What a text with NUL bytes and no byte-order mark is, by where its NULs are (ASCII JSON in UTF-16 has
    every other byte NUL; in UTF-32, three in four)."""
    head = data[:64]
    for name, width, keep in (("UTF-32 (big-endian)", 4, 3), ("UTF-32 (little-endian)", 4, 0),
                              ("UTF-16 (big-endian)", 2, 1), ("UTF-16 (little-endian)", 2, 0)):
        if len(head) >= 2 * width and all(b == 0 for i, b in enumerate(head) if i % width != keep):
            return f"{name} text without a byte-order mark; save it as UTF-8"
    return "a binary file, not UTF-8 JSON text"


def _int_of_reasonable_size(text: str) -> int:
    digits = len(text.lstrip("-"))
    if digits > MAX_INT_DIGITS:  # refused by the field it is in (HugeJSONInteger)
        return HugeJSONInteger(text.startswith("-"), digits)
    return int(text)




def parse_json(text: str, field: str, where: str) -> Any:
    """``json.loads(text)``, every failure a one-line :class:`SceneError` on ``field`` (integers: see
    :func:`read_json`)."""
    try:
        return json.loads(text, parse_int=_int_of_reasonable_size)
    except json.JSONDecodeError as err:
        raise SceneError(field, f"invalid JSON in {where} ({err.msg} at line {err.lineno}, column {err.colno})") \
            from None
    except RecursionError:
        raise SceneError(field, f"JSON nested too deeply in {where}") from None
    except ValueError as err:  # anything else json refuses
        raise SceneError(field, f"invalid JSON in {where} ({err})") from None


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


def check_override_values(values, frames: int, where: str) -> np.ndarray:
    """``values`` as ``frames`` finite accelerations [m/s2]; ValueError naming ``where`` otherwise."""
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: must be {frames} numbers (m/s2, one per simulation frame)") from None
    if arr.shape != (frames,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: must be {frames} finite numbers (m/s2, one per simulation frame), "
                         f"got shape {arr.shape}")
    return arr
