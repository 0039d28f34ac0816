"""The compiled simulation frame (``_kernel.c``), through ctypes: :func:`available` and :func:`run`.

The kernel runs exactly the frames of :meth:`shieldpis.models.Simulator.frame` (the numpy models are the
reference, and ``proofs_tests/test_kernel.py`` checks the two agree), many frames per call. Its arctan,
arcsin, tan and power are numpy's own float64 loops (:data:`EXACT_MATH`), so that it rounds as numpy does
wherever numpy uses its SIMD implementations; the loops are checked against numpy when the kernel loads. Which one a
:class:`~shieldpis.models.Simulator` uses: its ``kernel`` argument, else the ``SHIELDPIS_KERNEL`` environment
variable (``auto``, the default: compiled when it was built; ``c``: compiled or an error; ``numpy``).
"""

from __future__ import annotations

import ctypes
import os
import weakref

import numpy as np

from shieldpis.models.state import STYLE_THETA

ABI_VERSION = 12
KERNELS = ("auto", "c", "numpy")

_F64, _I64, _U8 = np.float64, np.int64, np.uint8
_P = ctypes.c_void_p
_ROAD_FIELDS = (
    [(name, ctypes.c_int64) for name in ("n_lanes", "n_candidates", "n_obstacles", "along_x", "n_grid")]
    + [(name, _P) for name in ("sx", "sy", "dx", "dy", "nx", "ny", "length", "width", "heading", "amplitude",
                                "pulsation", "phase", "slope_scale", "speed_limit", "forbidden", "sine",
                                "command_left", "command_right", "side_left", "side_right", "next_candidates",
                                "road_group", "obstacles", "obstacle_lane", "grid", "theta")]
    + [("dt", ctypes.c_double)]
)
# TrafficState fields in the kernel's StateT order, with their dtypes; ``written`` ones are the kernel's output
STATE_FIELDS = (("x", _F64), ("y", _F64), ("heading", _F64), ("speed", _F64), ("length", _F64), ("width", _F64),
                ("lane", _I64), ("target_lane", _I64), ("target_speed", _F64), ("crashed", _U8), ("timer", _F64),
                ("delta", _F64), ("impact_x", _F64), ("impact_y", _F64), ("is_cav", _U8), ("style", _I64),
                ("active", _U8))
_BY_DTYPE = {dtype: [name for name, d in STATE_FIELDS if d is dtype] for dtype in (_F64, _I64, _U8)}
# the struct's field order, as positions into the blocks' fields in _BY_DTYPE order
WRITTEN = frozenset(("x", "y", "heading", "speed", "lane", "target_lane", "target_speed", "crashed", "timer",
                     "impact_x", "impact_y"))


# the items a run records, in the order of its recorded tuple: (name, trailing shape, dtype); the kernel writes
# the crash flags as bytes 0 / 1, which are numpy bools
RECORD_LAYOUT = (("states", (4,), _F64), ("crashed", (), bool), ("lane", (), _I64), ("target_lane", (), _I64),
                 ("target_speed", (), _F64))
_RECORD_ALL = frozenset(name for name, _, _ in RECORD_LAYOUT)


class _Road(ctypes.Structure):
    _fields_ = _ROAD_FIELDS


class _State(ctypes.Structure):
    _fields_ = [(name, _P) for name, _ in STATE_FIELDS]


class _Near(ctypes.Structure):  # the SEM's tests fused into a run (NearT)
    _fields_ = [("C", ctypes.c_int64), ("cols", _P), ("valid", _P), ("reach_extra", ctypes.c_double),
                ("within_at", ctypes.c_double), ("d", ctypes.c_double), ("tol", ctypes.c_double), ("within", _P),
                ("short_", _P)]


class _Sem(ctypes.Structure):  # the batched SEM's decision loop (SemT)
    _fields_ = ([(name, ctypes.c_int64) for name in ("C", "H", "frames_per_decision", "repeat", "fallback_brake",
                                                     "log_cap")]
                + [(name, ctypes.c_double) for name in ("reach_extra", "within_at", "d", "tol", "margin_cap")]
                + [(name, _P) for name in ("cav_cols", "order", "counts", "cand_order", "valid", "available",
                                           "current", "states", "crashed", "targets", "conflict", "short_", "next",
                                           "rollouts", "snapshots", "fallback", "repaired", "n_repaired")])


_LIB = None
_LOAD_ERROR: str | None = None
EXACT_MATH = False  # numpy's own arctan / arcsin / tan / power loops are in use, numpy's sin / cos are libm's, and
#                    the kernel's dot products round as numpy's np.dot (DOT_FUSED)
EXACT_MATH_REASON = "the compiled kernel is not loaded"  # why EXACT_MATH holds or not, one sentence
DOT_FUSED: bool | None = None  # numpy's np.dot of short vectors fuses its multiply-adds (None: not checked)
_NPY_DOUBLE = 12  # numpy's type number of float64
_LOOP = ctypes.CFUNCTYPE(None, ctypes.POINTER(ctypes.c_char_p), ctypes.POINTER(ctypes.c_ssize_t),
                         ctypes.POINTER(ctypes.c_ssize_t), ctypes.c_void_p)


def _float64_loop(ufunc) -> tuple[int, int | None]:
    """(function, data) of the float64 inner loop of a numpy ufunc, read off its ``PyUFuncObject`` (numpy's
    public ``ufuncobject.h``: after the object header, ``int nin, nout, nargs, identity``, then ``functions``,
    ``data``, ``int ntypes, reserved1``, ``name``, ``types``). The first all-float64 signature is the one
    numpy's type resolution picks."""
    base = id(ufunc)
    head = ctypes.sizeof(ctypes.c_ssize_t) + ctypes.sizeof(ctypes.c_void_p)
    word = ctypes.sizeof(ctypes.c_void_p)
    nargs = ctypes.c_int.from_address(base + head + 8).value
    functions = ctypes.c_void_p.from_address(base + head + 16).value
    data = ctypes.c_void_p.from_address(base + head + 16 + word).value
    ntypes = ctypes.c_int.from_address(base + head + 16 + 2 * word).value
    name = ctypes.c_char_p.from_address(base + head + 24 + 2 * word).value
    types = ctypes.c_void_p.from_address(base + head + 24 + 3 * word).value
    if name != ufunc.__name__.encode() or nargs != ufunc.nargs or ntypes != ufunc.ntypes:
        raise RuntimeError(f"numpy.{ufunc.__name__}: unexpected ufunc layout")
    codes = (ctypes.c_char * (ntypes * nargs)).from_address(types).raw
    for k in range(ntypes):
        if all(c == _NPY_DOUBLE for c in codes[k * nargs:(k + 1) * nargs]):
            loop = ctypes.c_void_p.from_address(functions + k * word).value
            return loop, (ctypes.c_void_p.from_address(data + k * word).value if data else None)
    raise RuntimeError(f"numpy.{ufunc.__name__}: no float64 loop")


def _call_loop(loop: int, data, *inputs: np.ndarray) -> np.ndarray:
    """Run a ufunc inner loop on contiguous float64 arrays, one element per call (as the kernel does)."""
    fn = _LOOP(loop)
    out = np.empty_like(inputs[0])
    arrays = [*inputs, out]
    n = ctypes.c_ssize_t(1)
    steps = (ctypes.c_ssize_t * len(arrays))(*([8] * len(arrays)))
    for i in range(out.size):
        args = (ctypes.c_char_p * len(arrays))(*[a.ctypes.data + 8 * i for a in arrays])
        fn(ctypes.cast(args, ctypes.POINTER(ctypes.c_char_p)), ctypes.byref(n), steps, data)
    return out


def _numpy_math() -> list:
    """numpy's loops for the kernel, each checked to reproduce numpy on sample arguments."""
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-1, 1, 200), rng.uniform(-20, 20, 200), [0.0, -0.0, 1.0, -1.0, 0.5]])
    out = []
    for ufunc, args in ((np.arctan, (x,)), (np.arcsin, (np.clip(x, -1, 1),)), (np.tan, (np.clip(x, -1.5, 1.5),)),
                        (np.power, (np.abs(x), np.full(x.size, 4.0)))):
        loop, data = _float64_loop(ufunc)
        args = tuple(np.ascontiguousarray(a) for a in args)
        if not np.array_equal(_call_loop(loop, data, *args), ufunc(*args), equal_nan=True):
            raise RuntimeError(f"numpy.{ufunc.__name__}: its float64 loop does not reproduce it")
        if ufunc is not np.power:  # the kernel copies zeros instead of passing them to these loops
            zeros = np.array([0.0, -0.0])
            if (_call_loop(loop, data, zeros).tobytes() != zeros.tobytes()
                    or ufunc(zeros).tobytes() != zeros.tobytes()):
                raise RuntimeError(f"numpy.{ufunc.__name__}: does not map +-0 to itself")
        out += [loop, data]
    import math  # the kernel's sin and cos are the C library's: numpy's must be the same functions here

    for ufunc, fn in ((np.sin, math.sin), (np.cos, math.cos)):
        if not np.array_equal(ufunc(x), np.array([fn(value) for value in x])):
            raise RuntimeError(f"numpy.{ufunc.__name__} rounds differently from the C library's")
    return out


def _numpy_dot(lib) -> bool:
    """Sets the kernel's dot products to numpy's rounding and returns whether it is the fused one (see
    :mod:`shieldpis.rounding`): both are tried on sample 2- and 3-vectors (random, so that a third of them
    tell the two apart, and signed zeros); RuntimeError when the kernel reproduces ``np.dot`` in neither."""
    rng = np.random.default_rng(0)
    cases = [(rng.normal(size=n) * rng.choice([1e-3, 1.0, 1e3]), rng.normal(size=n)) for n in (2, 3)
             for _ in range(300)]
    cases += [(np.array(a, dtype=np.float64), np.array(b, dtype=np.float64)) for a, b in (
        ([-0.0, -0.0], [1.0, 1.0]), ([-1.0, 0.0], [0.0, 1.0]), ([0.0, -1.0], [1.0, 0.0]), ([-0.0, 0.0], [0.0, -0.0]),
        ([1.0, -0.0, -0.0], [-0.0, 1.0, 1.0]), ([1 + 2.0**-30, 1 - 2.0**-30], [1 + 2.0**-30, -(1 + 2.0**-29)]))]
    lib.shieldpis_dot.restype = ctypes.c_double
    lib.shieldpis_dot.argtypes = [ctypes.c_int64, _P, _P]
    lib.shieldpis_set_dot.argtypes = [ctypes.c_int64]
    for fused in (True, False):
        lib.shieldpis_set_dot(int(fused))
        ours = (np.float64(lib.shieldpis_dot(a.size, a.ctypes.data, b.ctypes.data)) for a, b in cases)
        if all(mine.tobytes() == np.dot(a, b).tobytes() for mine, (a, b) in zip(ours, cases)):
            return fused
    lib.shieldpis_set_dot(0)
    raise RuntimeError("numpy.dot of 2- and 3-vectors (its BLAS's ddot) rounds neither as plain nor as fused "
                       "multiply-adds")


def _load():
    global _LIB, _LOAD_ERROR
    if _LIB is not None or _LOAD_ERROR is not None:
        return _LIB
    try:
        from shieldpis.models import _kernel

        lib = ctypes.CDLL(_kernel.__file__)
        lib.shieldpis_abi.restype = ctypes.c_int64
        if lib.shieldpis_abi() != ABI_VERSION:
            raise ImportError(f"compiled kernel is ABI {lib.shieldpis_abi()}, this shieldpis needs {ABI_VERSION}: "
                              "rebuild it (pip install -e . or make install)")
        lib.shieldpis_set_math.argtypes = [_P] * 8
        global EXACT_MATH, EXACT_MATH_REASON, DOT_FUSED
        problems = []
        try:  # numpy's own transcendental loops: the kernel then rounds exactly as the numpy models
            lib.shieldpis_set_math(*_numpy_math())
        except (RuntimeError, ValueError, OSError) as exc:  # the C library's, within an ulp or so of numpy's
            lib.shieldpis_set_math(*([None] * 8))
            problems.append(f"numpy's float64 loops cannot be borrowed ({exc}); the kernel uses the C library's")
        try:
            DOT_FUSED = _numpy_dot(lib)
        except (RuntimeError, ValueError, OSError) as exc:
            problems.append(str(exc))
        EXACT_MATH = not problems
        EXACT_MATH_REASON = "; ".join(problems) if problems else (
            "numpy's float64 arctan, arcsin, tan and power loops are borrowed and check equal to numpy, its sin and "
            f"cos are the C library's, and its np.dot rounds {'fused' if DOT_FUSED else 'plain'} as the kernel's")
        lib.shieldpis_near_flags.restype = ctypes.c_int64
        lib.shieldpis_near_flags.argtypes = [ctypes.c_int64] * 5 + [_P] * 7 + [ctypes.c_double] * 4 + [_P, _P]
        lib.shieldpis_margins.restype = None
        lib.shieldpis_margins.argtypes = [ctypes.POINTER(_Road)] + [ctypes.c_int64] * 3 + [_P] * 10 + [
            ctypes.c_double, _P]
        lib.shieldpis_available.restype = None
        lib.shieldpis_available.argtypes = [ctypes.POINTER(_Road)] + [ctypes.c_int64] * 3 + [_P] * 7
        lib.shieldpis_headways.restype = None
        lib.shieldpis_headways.argtypes = [ctypes.POINTER(_Road)] + [ctypes.c_int64] * 3 + [_P] * 5 + [
            ctypes.c_double, _P]
        lib.shieldpis_observe.restype = ctypes.c_int64
        lib.shieldpis_observe.argtypes = [ctypes.POINTER(_Road)] + [ctypes.c_int64] * 3 + [_P] * 7 + [
            ctypes.c_double, _P, _P]
        lib.shieldpis_run.restype = ctypes.c_int64
        lib.shieldpis_run.argtypes = [ctypes.POINTER(_Road), ctypes.POINTER(_State)] + [ctypes.c_int64] * 4 + [
            _P, ctypes.c_int64, _P, _P, _P, _P, _P, _P, ctypes.c_int64, _P, _P, _P, _P]
        lib.shieldpis_sem.restype = ctypes.c_int64
        lib.shieldpis_sem.argtypes = [ctypes.POINTER(_Road), ctypes.POINTER(_State)] + [ctypes.c_int64] * 3 + [
            ctypes.POINTER(_Sem)]
        _LIB = lib
    except (ImportError, OSError, AttributeError) as exc:
        _LOAD_ERROR = str(exc) or type(exc).__name__
        EXACT_MATH_REASON = f"the compiled kernel is not available ({_LOAD_ERROR})"
    return _LIB


def available() -> bool:
    """Whether the compiled kernel is built and loadable."""
    return _load() is not None


def resolve(kernel: str | None) -> str:
    """``"c"`` or ``"numpy"`` for a Simulator's ``kernel`` argument (None: ``SHIELDPIS_KERNEL``, else auto)."""
    choice = kernel if kernel is not None else os.environ.get("SHIELDPIS_KERNEL", "auto")
    if choice not in KERNELS:
        source = "kernel" if kernel is not None else "SHIELDPIS_KERNEL"
        raise ValueError(f"{source}: must be one of {list(KERNELS)}, got {choice!r}")
    if choice == "numpy":
        return "numpy"
    if available():
        return "c"
    if choice == "c":
        raise ValueError(f"kernel: the compiled kernel is not available ({_LOAD_ERROR})")
    return "numpy"


def check_rows(rows, e: int) -> np.ndarray:
    """``rows`` as scene indices into a batch of ``e`` scenes (a 1-d integer array, each in 0 .. e - 1), or a
    ValueError naming the field."""
    rows = np.asarray(rows)
    if rows.ndim != 1 or not (np.issubdtype(rows.dtype, np.integer) or rows.size == 0) or (
            rows.size and (rows.min() < 0 or rows.max() >= e)):
        raise ValueError(f"rows: expected a 1-d array of scene indices in 0 .. {e - 1}")
    return rows.astype(np.intp, copy=False)


def _ptr(arr: np.ndarray) -> int:
    """The address of a (contiguous) array's data; through the buffer protocol where the array is writable and
    not empty (half the cost of ``ndarray.ctypes``)."""
    if arr.flags.writeable and arr.size:
        return ctypes.addressof(ctypes.c_char.from_buffer(arr))
    return arr.ctypes.data


class RoadTables:
    """The kernel's view of one road, obstacles, speed grid and time step (arrays kept alive here)."""

    def __init__(self, road, obstacle_lane: np.ndarray, grid: np.ndarray, dt: float, obstacles: bool = True) -> None:
        self._args = (road, obstacle_lane, grid, dt, obstacles)
        keep = {
            "sx": road._sx, "sy": road._sy, "dx": road._dx, "dy": road._dy, "nx": road._nx, "ny": road._ny,
            "length": road.length, "width": road.width, "heading": road.heading, "amplitude": road.amplitude,
            "pulsation": road.pulsation, "phase": road.phase, "slope_scale": road._slope_scale,
            "speed_limit": road.speed_limit, "obstacles": road.obstacle_boxes, "grid": grid, "theta": STYLE_THETA,
        }
        keep = {k: np.ascontiguousarray(v, dtype=_F64) for k, v in keep.items()}
        keep.update({k: np.ascontiguousarray(v, dtype=_U8) for k, v in (("forbidden", road.forbidden),
                                                                        ("sine", road._sine))})
        keep.update({k: np.ascontiguousarray(getattr(road, k), dtype=_I64)
                     for k in ("command_left", "command_right", "side_left", "side_right", "next_candidates",
                               "road_group")})
        keep["obstacle_lane"] = np.ascontiguousarray(obstacle_lane, dtype=_I64)
        self._keep = keep
        self.n_lanes = road.n_lanes
        self.grid = keep["grid"]
        self.struct = _Road(n_lanes=road.n_lanes, n_candidates=road.next_candidates.shape[1],
                            n_obstacles=len(road.obstacle_boxes) if obstacles else 0, along_x=int(road._along_x),
                            n_grid=len(grid),
                            dt=float(dt), **{k: _ptr(v) for k, v in keep.items()})

    def __reduce__(self):  # pointers do not pickle: rebuild from the road (Ray workers, checkpoints)
        return RoadTables, self._args


def run(tables: RoadTables, state, n_frames: int, frames_per_decision: int = 1, schedule: np.ndarray | None = None,
        accelerations: np.ndarray | None = None, record=False, keep_at: int | None = None,
        rows: np.ndarray | None = None, near: tuple | None = None):
    """``n_frames`` frames of ``state`` (a TrafficState, left intact). ``schedule (E, H, V)``: meta-action codes
    per decision (-1: none), decisions at frames ``k % frames_per_decision == 0``; ``accelerations (E,
    n_frames, V)``: CAV overrides (NaN: none).

    Returns ``(fields, recorded)``: the new state's fields as a dict, and with ``record`` the tuple (states
    ``(E, V, n_frames + 1, 4)``, crashed, lane, target_lane, target_speed ``(E, V, n_frames + 1)``), else
    None; ``record`` may instead be a collection of those names, the others then None. With ``keep_at`` (1 ..
    n_frames), a third item: the fields of the state after that frame. With ``rows``, the run is of the scenes
    ``rows`` of ``state`` (repeats allowed), gathered as the fields are copied. With ``near = (cols, valid,
    reach_extra, within_at, d, tol)`` (cols, valid: (E, C) of the run's scenes; the states must be recorded), a
    last item: :func:`near_flags` of the recorded roll-outs against the road's obstacles, each scene's computed
    as soon as its frames are done."""
    lib = _load()
    e, v = state.shape
    if rows is not None:
        rows = check_rows(rows, e)
        e = len(rows)
    if keep_at is not None and not 1 <= keep_at <= n_frames:
        raise ValueError(f"keep_at: must lie in 1 .. n_frames = {n_frames}, got {keep_at}")
    # the fields, in one block per dtype (one pointer each, the fields at fixed offsets): the kernel copies them
    # (the scenes rows) from the state's own arrays where those are contiguous and of the kernel's dtypes
    blocks = {dtype: np.empty((len(names), e, v), dtype=dtype) for dtype, names in _BY_DTYPE.items()}
    source = _source_struct(state)
    if source is None:
        for dtype, names in _BY_DTYPE.items():
            block = blocks[dtype]
            for k, name in enumerate(names):
                values = getattr(state, name)
                block[k] = values if rows is None else values[rows]
    st = _state_struct(blocks)
    rows_arr = None if rows is None or source is None else np.ascontiguousarray(rows, dtype=_I64)
    kept_blocks, kept_ref = None, None
    if keep_at is not None:  # the kernel writes every written field of every scene there; _fields reads no other
        kept_blocks = {dtype: np.empty_like(block) for dtype, block in blocks.items()}
        kept_st = _state_struct(kept_blocks)
        kept_ref = ctypes.byref(kept_st)
    sched_ptr, horizon = None, 0
    if schedule is not None:
        schedule = np.ascontiguousarray(schedule, dtype=_I64)
        if schedule.ndim != 3 or schedule.shape[0] != e or schedule.shape[2] != v:
            raise ValueError(f"schedule: expected shape (E, H, V) = ({e}, H, {v}), got {schedule.shape}")
        sched_ptr, horizon = _ptr(schedule), schedule.shape[1]
    acc_ptr = None
    if accelerations is not None:
        accelerations = np.ascontiguousarray(accelerations, dtype=_F64)
        if accelerations.shape != (e, n_frames, v):
            raise ValueError(f"accelerations: expected shape ({e}, {n_frames}, {v}), got {accelerations.shape}")
        acc_ptr = _ptr(accelerations)
    recorded = None
    rec = (None,) * 5
    wanted = _RECORD_ALL if record is True else (record or ())
    if wanted:
        t = n_frames + 1
        recorded = tuple(np.empty((e, v, t) + tail, dtype=dtype) if name in wanted else None
                         for name, tail, dtype in RECORD_LAYOUT)
        rec = tuple(None if a is None else _ptr(a) for a in recorded)
    near_ref = flags = None
    if near is not None:
        if recorded is None or recorded[0] is None:
            raise ValueError("near: the run must record the states")
        cols, valid = np.ascontiguousarray(near[0], dtype=_I64), np.ascontiguousarray(near[1], dtype=_U8)
        c = cols.shape[1] if cols.ndim == 2 else -1
        if cols.shape != (e, c) or valid.shape != (e, c) or (cols.size and (cols.min() < 0 or cols.max() >= v)):
            raise ValueError(f"near: cols and valid must be ({e}, C), cols vehicle columns in 0 .. {v - 1}")
        flags = (np.empty((e, c), dtype=_U8), np.empty((e, c), dtype=_U8))
        near_st = _Near(c, _ptr(cols), _ptr(valid), *(float(value) for value in near[2:6]), _ptr(flags[0]),
                        _ptr(flags[1]))
        near_ref = ctypes.byref(near_st)
    code = lib.shieldpis_run(ctypes.byref(tables.struct), ctypes.byref(st), e, v, n_frames, frames_per_decision,
                             sched_ptr, horizon, acc_ptr, *rec, 0 if keep_at is None else keep_at, kept_ref, near_ref,
                             None if source is None else ctypes.byref(source[1]),
                             None if rows_arr is None else _ptr(rows_arr))
    if code == -2:
        raise ValueError("state.lane: lane indices must lie in 0 .. n_lanes - 1")
    if code != 0:
        raise MemoryError("shieldpis kernel: out of memory")
    out = _fields(state if rows is None else None, blocks)  # gathered rows: every field from the blocks
    result = (out, recorded)
    if kept_blocks is not None:  # the fields a frame does not write are the run's
        kept = _fields(None, kept_blocks)
        result += ({name: kept[name] if name in WRITTEN else values for name, values in out.items()},)
    if flags is not None:
        result += ((flags[0].view(bool), flags[1].view(bool)),)
    return result


# the struct's fields as (block, k): field k of the block of that dtype
_STRUCT_SLOTS = [(dtype, _BY_DTYPE[dtype].index(name)) for name, dtype in STATE_FIELDS]
_SOURCES: dict = {}  # id(state) -> (weak reference, its field arrays, their _State) of the states runs start from


def _state_struct(blocks: dict) -> _State:
    """The kernel's view of the fields in ``blocks`` (one block per dtype, the fields at fixed offsets)."""
    bases = {dtype: (_ptr(block), block.strides[0]) for dtype, block in blocks.items()}
    return _State(*[bases[dtype][0] + k * bases[dtype][1] for dtype, k in _STRUCT_SLOTS])


def _source_struct(state):
    """``(arrays, _State)`` of a state's own field arrays for the kernel to copy from, or None where some field is
    not C-contiguous of the kernel's dtype (bool for its uint8 fields). Kept per state object while it lives and
    holds the same arrays, so the many runs that start from one state build it once."""
    key = id(state)
    hit = _SOURCES.get(key)
    arrays = [getattr(state, name) for name, _ in STATE_FIELDS]
    if hit is not None and hit[0]() is state and all(a is b for a, b in zip(arrays, hit[1])):
        return hit[1:]
    for arr, (_, dtype) in zip(arrays, STATE_FIELDS):
        if not (arr.flags.c_contiguous and (arr.dtype == dtype or (dtype is _U8 and arr.dtype == bool))
                and arr.shape == state.shape):
            return None
    struct = _State(*[_ptr(arr) for arr in arrays])
    try:
        ref = weakref.ref(state, _forget_source)  # the entry (and its arrays) goes with the state
    except TypeError:  # an object without weak references: not kept
        return arrays, struct
    if len(_SOURCES) > 16:
        _SOURCES.clear()
    _SOURCES[key] = (ref, arrays, struct)
    return arrays, struct


def _forget_source(ref) -> None:
    for key in [key for key, hit in _SOURCES.items() if hit[0] is ref]:
        del _SOURCES[key]


def _fields(state, blocks: dict) -> dict:
    """The state fields of the kernel's blocks: the written ones from the blocks, the others the very arrays
    of ``state`` (caches keyed on them stay valid), or from the blocks too where ``state`` is None."""
    out = {}
    for dtype, names in _BY_DTYPE.items():
        views = list(blocks[dtype].view(bool) if dtype is _U8 else blocks[dtype])
        for name, view in zip(names, views):
            out[name] = getattr(state, name) if state is not None and name not in WRITTEN else view
    return out


def near_flags(states: np.ndarray, length: np.ndarray, width: np.ndarray, active: np.ndarray, cols: np.ndarray,
               valid: np.ndarray, obstacles: np.ndarray, reach_extra: float, within_at: float, d: float,
               tol: float) -> tuple[np.ndarray, np.ndarray]:
    """The SEM's two tests per roll-out and CAV slot ``(K, C)`` on roll-outs ``states (K, V, T, 4)``, without
    the separation array (``shieldpis.shields.batch._near_separations`` and ``_near_flags``, in C): whether
    some SAT separation from another present object is ``<= within_at``, and whether some has
    ``separation - d <= tol``. Pairs beyond ``R_a + R_b + reach_extra`` at a sample are skipped."""
    lib = _load()
    k, v, t, _ = states.shape
    c = cols.shape[1]
    arrays = [np.ascontiguousarray(states, dtype=_F64), np.ascontiguousarray(length, dtype=_F64),
              np.ascontiguousarray(width, dtype=_F64), np.ascontiguousarray(active, dtype=_U8),
              np.ascontiguousarray(cols, dtype=_I64), np.ascontiguousarray(valid, dtype=_U8),
              np.ascontiguousarray(obstacles, dtype=_F64).reshape(-1, 5)]
    within, short = np.empty((k, c), dtype=_U8), np.empty((k, c), dtype=_U8)
    code = lib.shieldpis_near_flags(k, v, t, c, arrays[6].shape[0], *[_ptr(a) for a in arrays], float(reach_extra),
                                    float(within_at), float(d), float(tol), _ptr(within), _ptr(short))
    if code != 0:
        raise MemoryError("shieldpis kernel: out of memory")
    return within.view(bool), short.view(bool)


def margins(tables: RoadTables, state, rows: np.ndarray, ego: np.ndarray, cands: np.ndarray,
            target_lane: np.ndarray, states: np.ndarray, cap: float, srows: np.ndarray | None = None,
            check: bool = True) -> np.ndarray:
    """``shieldpis.shields.batch._margins`` in C, the neighbour search included: the safety margin ``(K,)`` of
    vehicle ``ego[k]`` of scene ``rows[k]`` of the batch ``state`` taking candidate ``cands[k]``, from its
    roll-out ``states[srows[k]]`` (``states (S, V, T, 4)``; srows None: row k) whose last target lane is
    ``target_lane[k]``. ``check=False`` skips the index checks, for callers whose indices are valid by
    construction (the batched SEM: its own scenes, vehicles and the kernel's recorded lanes)."""
    lib = _load()
    k = len(rows)
    s_all, v, t, _ = states.shape
    lane = np.ascontiguousarray(state.lane, dtype=_I64)
    target_lane = np.ascontiguousarray(target_lane, dtype=_I64)
    rows, ego = np.ascontiguousarray(rows, dtype=_I64), np.ascontiguousarray(ego, dtype=_I64)
    if srows is not None:
        srows = np.ascontiguousarray(srows, dtype=_I64)
    if check:
        if srows is None and s_all != k:
            raise ValueError(f"states: expected {k} roll-outs (one per query), got {s_all}")
        for name, values, top in (("rows", rows, lane.shape[0]), ("ego", ego, v),
                                  ("target_lane", target_lane, tables.n_lanes), ("srows", srows, s_all)):
            if values is not None and (values.shape != (k,) or (k and (values.min() < 0 or values.max() >= top))):
                raise ValueError(f"{name}: expected {k} indices in 0 .. {top - 1}")
        own = lane[rows, ego] if lane.shape[1] == v else None
        if own is None or (k and (own.min() < 0 or own.max() >= tables.n_lanes)):
            raise ValueError("state.lane: the egos' lanes must be lanes of the road")
    arrays = [np.ascontiguousarray(states, dtype=_F64), np.ascontiguousarray(state.x, dtype=_F64),
              np.ascontiguousarray(state.y, dtype=_F64), lane, np.ascontiguousarray(state.active, dtype=_U8), rows,
              ego, np.ascontiguousarray(cands, dtype=_I64), target_lane]
    out = np.empty(k, dtype=_F64)
    lib.shieldpis_margins(ctypes.byref(tables.struct), k, v, t, *[_ptr(a) for a in arrays],
                          None if srows is None else _ptr(srows), float(cap), _ptr(out))
    return out


def sem_loop(tables: RoadTables, state, cav_cols: np.ndarray, valid: np.ndarray, order: np.ndarray,
             available: np.ndarray, cand_order, current: np.ndarray, recorded: tuple, flags: tuple, kept,
             horizon: int, frames_per_decision: int, repeat: bool, fallback_brake: bool, near: tuple,
             margin_cap: float):
    """``shieldpis.shields.batch._sem_batch``'s decision loop in C (``shieldpis_sem``), scene by scene: the
    ranks in priority order ``order (E, C)``, then the repair passes; each candidate roll-out one scene's run.

    Updated in place: ``current (E, C)`` (the actions), ``recorded = (states, crashed, target_lane)`` and
    ``flags = (within, short)`` of the current final roll-outs (as a run with ``near`` records them), and the
    written fields of ``kept`` (the next state, or None). ``near = (reach_extra, within_at, d, tol)``.

    Returns None where the loop cannot run here (a state or an array the kernel does not take as it is, a
    full repair log, a NaN set-point index): the caller then runs its Python loop on fresh roll-outs. Else
    ``(rollouts (E,), snapshots (C, E, C), fallback (E, C) (-1: none, else the fallback's action), repaired:
    per scene the repaired CAV slots in order)``."""
    lib = _load()
    e, v = state.shape
    c = current.shape[1]
    source = _source_struct(state)
    if source is None or c == 0:
        return None
    states, crashed, targets = recorded
    within, short = flags
    inplace = (current, states, crashed, targets, within, short)
    if not all(a.flags.c_contiguous and a.flags.writeable for a in inplace) or current.dtype != _I64 or (
            targets.dtype != _I64 or states.dtype != _F64):
        return None
    next_ptr = next_st = None
    if kept is not None:
        arrays = [getattr(kept, name) for name, _ in STATE_FIELDS]
        for arr, (name, dtype) in zip(arrays, STATE_FIELDS):
            if name in WRITTEN and not (arr.flags.c_contiguous and arr.flags.writeable and arr.shape == (e, v) and (
                    arr.dtype == dtype or (dtype is _U8 and arr.dtype == bool))):
                return None
        next_st = _State(*[_ptr(arr) for arr in arrays])
        next_ptr = ctypes.addressof(next_st)
    t = states.shape[2]
    log_cap = 16 * c
    ins = [np.ascontiguousarray(cav_cols, dtype=_I64), np.ascontiguousarray(order, dtype=_I64),
           np.ascontiguousarray(np.asarray(valid).sum(axis=1), dtype=_I64),
           np.ascontiguousarray(cand_order, dtype=_I64), np.ascontiguousarray(valid).view(_U8),
           np.ascontiguousarray(available).view(_U8)]
    rollouts, snapshots = np.empty(e, dtype=_I64), np.empty((c, e, c), dtype=_I64)
    fallback, repaired, n_repaired = np.empty((e, c), dtype=_I64), np.empty((e, log_cap), dtype=_I64), np.empty(
        e, dtype=_I64)
    q = _Sem(c, int(horizon), int(frames_per_decision), int(bool(repeat)), int(bool(fallback_brake)), log_cap,
             *(float(x) for x in near), float(margin_cap), *[_ptr(a) for a in ins], *[_ptr(a) for a in inplace[:4]],
             _ptr(within), _ptr(short), next_ptr, *[_ptr(a) for a in (rollouts, snapshots, fallback, repaired,
                                                                    n_repaired)])
    code = lib.shieldpis_sem(ctypes.byref(tables.struct), ctypes.byref(source[1]), e, v, t, ctypes.byref(q))
    if code == -1:
        raise MemoryError("shieldpis kernel: out of memory")
    if code != 0:
        return None
    repaired_lists = {int(k): repaired[k, : n_repaired[k]].tolist() for k in np.flatnonzero(n_repaired)}
    return rollouts, snapshots, fallback, repaired_lists


def available_actions(tables: RoadTables, state, cols: np.ndarray, agents: np.ndarray | None = None) -> np.ndarray:
    """``intent.available_actions`` of the vehicles ``cols (E, C)`` of a batch ``state``, as ``(E, C, 5)`` bool
    (``fast_merge.action_masks`` with ``agents (E, C)``: IDLE only where it is False), in C."""
    lib = _load()
    e, v = state.shape
    cols = np.ascontiguousarray(cols, dtype=_I64)
    lane = np.ascontiguousarray(state.lane, dtype=_I64)
    if cols.ndim != 2 or cols.shape[0] != e or (cols.size and (cols.min() < 0 or cols.max() >= v)):
        raise ValueError(f"cols: expected ({e}, C) vehicle columns in 0 .. {v - 1}")
    own = lane[np.arange(e)[:, None], cols]
    if own.size and (own.min() < 0 or own.max() >= tables.n_lanes):
        raise ValueError("state.lane: lane indices must lie in 0 .. n_lanes - 1")
    arrays = [np.ascontiguousarray(state.x, dtype=_F64), np.ascontiguousarray(state.y, dtype=_F64), lane,
              np.ascontiguousarray(state.target_speed, dtype=_F64), cols]
    mask = None if agents is None else np.ascontiguousarray(agents, dtype=_U8)
    if mask is not None and mask.shape != cols.shape:
        raise ValueError(f"agents: expected shape {cols.shape}, got {mask.shape}")
    out = np.empty(cols.shape + (5,), dtype=_U8)
    lib.shieldpis_available(ctypes.byref(tables.struct), e, v, cols.shape[1], *[_ptr(a) for a in arrays],
                            None if mask is None else _ptr(mask), _ptr(out))
    return out.view(bool)


def headways(tables: RoadTables, x: np.ndarray, y: np.ndarray, lane: np.ndarray, active: np.ndarray,
             cols: np.ndarray, default: float) -> np.ndarray:
    """Headway distances ``(E, C)`` of the vehicles ``cols (E, C)`` (``fast_merge.headway_distances``, in C):
    the smallest x gap to an active vehicle ahead on the vehicle's lane or its next lane, at most
    ``default``."""
    lib = _load()
    e, v = x.shape
    arrays = [np.ascontiguousarray(x, dtype=_F64), np.ascontiguousarray(y, dtype=_F64),
              np.ascontiguousarray(lane, dtype=_I64), np.ascontiguousarray(active, dtype=_U8),
              np.ascontiguousarray(cols, dtype=_I64)]
    if arrays[2].size and (arrays[2].min() < 0 or arrays[2].max() >= tables.n_lanes):
        raise ValueError("lane: lane indices must lie in 0 .. n_lanes - 1")
    out = np.empty(arrays[4].shape, dtype=_F64)
    lib.shieldpis_headways(ctypes.byref(tables.struct), e, v, arrays[4].shape[1], *[_ptr(a) for a in arrays],
                           float(default), _ptr(out))
    return out


def observe(tables: RoadTables, state, c: int, agents_mask: np.ndarray, perception: float,
            features_range) -> np.ndarray | None:
    """``fast_merge.observe`` in C: ``(E, C, 5, 5)`` float32, or None where numpy must decide (a distance
    within 1e-9 of the perception distance, which numpy recomputes as highway-env does, or a key that is not
    finite)."""
    lib = _load()
    e, v = state.x.shape
    arrays = [np.ascontiguousarray(getattr(state, name), dtype=dtype) for name, dtype in (
        ("x", _F64), ("y", _F64), ("speed", _F64), ("heading", _F64), ("lane", _I64), ("active", _U8))]
    if arrays[4].size and (arrays[4].min() < 0 or arrays[4].max() >= tables.n_lanes):
        raise ValueError("state.lane: lane indices must lie in 0 .. n_lanes - 1")
    mask = np.ascontiguousarray(agents_mask, dtype=_U8)
    ranges = np.ascontiguousarray(features_range, dtype=_F64).reshape(4, 2)
    obs = np.empty((e, c, 5, 5), dtype=np.float32)
    code = lib.shieldpis_observe(ctypes.byref(tables.struct), e, v, c, *[_ptr(a) for a in arrays], _ptr(mask),
                                 float(perception), _ptr(ranges), _ptr(obs))
    if code < 0:
        raise MemoryError("shieldpis kernel: out of memory")
    return obs if code == 0 else None
