"""The restricted unpickler: data pickles (NOCS labels and results, shape files) read as plain
arrays and containers, never as code.

A pickle can name any importable callable and run it; the files catre reads (the NOCS release's
``gts``, results pickles from other tools, SPD shape files) only ever need numpy arrays, dtypes
and scalars and plain containers. :func:`load_pickle` checks the opcodes first, then resolves the
few allowed globals to checking stand-ins, so nothing the file names ever runs.
"""

from __future__ import annotations

import io
import math
import os
import pickle
import pickletools
import re
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

#: The only globals a data pickle may name: numpy arrays, dtypes and scalars, and plain
#: containers. Results, labels and shape files hold nothing else; anything more (a ``__reduce__``
#: payload calling ``os.system``, any class) is refused before it can run. Each name resolves to
#: a checking stand-in (:class:`_DataUnpickler`), never to the numpy or builtin object itself.
SAFE_PICKLE_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    {
        *(
            (m, n)
            for m in ("numpy.core.multiarray", "numpy._core.multiarray")
            for n in ("_reconstruct", "scalar")
        ),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("_codecs", "encode"),  # bytes in Python-2 pickles (NOCS, SPD)
        # protocols 0-2 name the builtins by their Python-2 module; empty bytes are bytes()
        *((m, n) for m in ("builtins", "__builtin__") for n in ("set", "frozenset", "complex", "bytes")),
        ("collections", "OrderedDict"),
    }
)
#: dtype kinds a data pickle may hold: bool, integers, floats, complex, bytes and unicode strings.
#: Object, void (structured, subarray), datetime and timedelta dtypes are refused.
PICKLE_ARRAY_KINDS = "biufcSU"
#: Deepest nesting of containers a data pickle may have (NOCS / SPD files have 3 levels).
MAX_PICKLE_DEPTH = 100
#: Largest dtype item (bytes) a data pickle may declare.
MAX_PICKLE_ITEMSIZE = 1 << 24
_MAX_NDIM = 32

# The pickle opcodes' argument sizes (pickletools' descriptors), to walk a file without building it.
_OPCODES = {op.code.encode("latin-1"): op for op in pickletools.opcodes}
_MEMO_PUTS = ("PUT", "BINPUT", "LONG_BINPUT")
_LENGTH_BYTES = {
    pickletools.TAKEN_FROM_ARGUMENT1: (1, False),
    pickletools.TAKEN_FROM_ARGUMENT4: (4, True),
    pickletools.TAKEN_FROM_ARGUMENT4U: (4, False),
    pickletools.TAKEN_FROM_ARGUMENT8U: (8, False),
}


class _Refusal(Exception):
    """Why a data pickle is refused (turned into a ValueError naming the file by load_pickle)."""


class _PathRefusal(_Refusal):
    """A refusal that already names its key path."""


class _OverBudget(_Refusal):
    """A load that would allocate far more than its file holds: stops the load at once."""


def _check_opcodes(data: bytes) -> None:
    """Walk the opcodes of ``data`` without building anything.

    The C unpickler allocates some sizes before it reads them (a ``BYTEARRAY8`` length, a memo
    index): every counted length must lie inside the file and every memo index be one the file
    could have filled, so no allocation exceeds what the file itself holds.
    """
    pos, n_ops, end = 0, 0, len(data)
    while pos < end:
        op = _OPCODES.get(data[pos : pos + 1])
        if op is None:
            raise _Refusal(f"byte {pos}: {data[pos : pos + 1]!r} is not a pickle opcode")
        start, pos, n_ops = pos, pos + 1, n_ops + 1
        arg = op.arg
        if op.name == "STOP":
            return
        if arg is None:
            continue
        if arg.n >= 0:
            value = data[pos : pos + arg.n]
            pos += arg.n
            if op.name in _MEMO_PUTS and int.from_bytes(value, "little") > n_ops:
                raise _Refusal(f"byte {start}: memo index {int.from_bytes(value, 'little')} out of range")
        elif arg.n == pickletools.UP_TO_NEWLINE:
            lines = 2 if op.name in ("GLOBAL", "INST") else 1
            for _ in range(lines):
                nl = data.find(b"\n", pos)
                if nl < 0:
                    raise _Refusal(f"byte {start}: {op.name} has no end of line (truncated file)")
                line, pos = data[pos:nl], nl + 1
            if op.name in _MEMO_PUTS and (not line.strip().isdigit() or int(line) > n_ops):
                raise _Refusal(f"byte {start}: memo index {line[:20]!r} out of range")
        else:
            width, signed = _LENGTH_BYTES[arg.n]
            size = int.from_bytes(data[pos : pos + width], "little", signed=signed)
            pos += width
            if size < 0 or pos + size > end:
                raise _Refusal(
                    f"byte {start}: {op.name} asks for {size} bytes, the file has {max(end - pos, 0)} left"
                )
            pos += size
        if pos > end:
            raise _Refusal(f"byte {start}: {op.name} is truncated")
    raise _Refusal("the file ends without a STOP opcode (truncated)")


def _raw_bytes(data: Any, what: str) -> bytes | bytearray:
    # Python-2 pickles read with latin-1 turn byte strings into str: numpy encodes them back.
    if isinstance(data, str):
        try:
            return data.encode("latin-1")
        except UnicodeEncodeError:
            raise _Refusal(f"{what} is text that is not latin-1 bytes") from None
    if not isinstance(data, bytes | bytearray):
        kind = "a list (an object array)" if isinstance(data, list) else type(data).__name__
        raise _Refusal(f"{what} must be bytes, got {kind}")
    return data


def _whole(v: Any, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _Refusal(f"{what} must be a whole number, got {type(v).__name__}")
    return v


def _shape(shape: Any) -> tuple[int, ...]:
    if not isinstance(shape, tuple) or len(shape) > _MAX_NDIM:
        got = type(shape).__name__
        raise _Refusal(f"array shape must be a tuple of at most {_MAX_NDIM} sizes, got {got}")
    out = tuple(_whole(s, "array shape entry") for s in shape)
    if any(s < 0 for s in out):
        raise _Refusal(f"array shape {out} has a negative size")
    return out


def _check_dtype(dt: np.dtype, where: str = "dtype") -> np.dtype:
    """Raise unless ``dt`` is a plain numeric / bool / string dtype of a sane size."""
    if dt.kind not in PICKLE_ARRAY_KINDS or dt.names is not None or dt.subdtype is not None or dt.hasobject:
        what = {"O": "object", "V": "structured / void"}.get(dt.kind, dt.kind)
        raise _Refusal(
            f"{where} {dt.str!r} ({what}) is refused: a data pickle may hold numeric, bool and "
            "string arrays only"
        )
    if dt.itemsize > MAX_PICKLE_ITEMSIZE:
        limit = MAX_PICKLE_ITEMSIZE
        raise _Refusal(f"{where} {dt.str!r} declares {dt.itemsize}-byte items (at most {limit})")
    return dt


_DTYPE_CODE = re.compile(r"[A-Za-z?]{1,16}\d{0,10}")


class _DtypeState:
    """What ``numpy.dtype`` stands for while unpickling: a dtype checked at construction and at
    ``__setstate__``, never numpy's own (whose ``__setstate__`` takes forged flags and sizes)."""

    __slots__ = ("dtype", "has_state", "refused")
    __hash__ = None  # type: ignore[assignment]  # never a set member or dict key

    def __init__(self, obj: Any) -> None:
        self.dtype: np.dtype | None = None
        self.refused = ""
        self.has_state = False
        try:
            if not isinstance(obj, str) or not _DTYPE_CODE.fullmatch(obj):
                raise _Refusal(f"dtype {str(obj)[:40]!r} is not a plain type code (a structured dtype?)")
            try:
                dt = np.dtype(obj)
            except (TypeError, ValueError) as exc:
                raise _Refusal(f"dtype {obj!r}: {exc}") from None
            self.dtype = _check_dtype(dt)
        except _Refusal as exc:
            self.refused = str(exc)

    def __setstate__(self, state: Any) -> None:
        if self.refused:
            return
        try:
            self.dtype = self._from_state(state)
        except _Refusal as exc:
            self.refused = str(exc)

    def _from_state(self, state: Any) -> np.dtype:
        base = self.dtype
        assert base is not None
        if self.has_state:
            raise _Refusal("a dtype given a second state (forged)")
        self.has_state = True
        if not isinstance(state, tuple) or len(state) not in (8, 9):
            raise _Refusal(f"dtype state is not numpy's (a tuple of 8 or 9), got {type(state).__name__}")
        version, endian, subdescr, names, fields, elsize, _alignment, flags = state[:8]
        if _whole(version, "dtype state version") not in (3, 4):
            raise _Refusal(f"dtype state version {version} is not 3 or 4")
        if endian not in ("<", ">", "|", "="):
            raise _Refusal(f"dtype byte order {str(endian)[:10]!r} is not <, >, | or =")
        if subdescr is not None or names is not None or fields is not None:
            raise _Refusal("a structured or subarray dtype is refused: data pickles hold plain arrays only")
        if len(state) == 9 and state[8] is not None:
            raise _Refusal("dtype metadata is refused (datetime units?)")
        elsize, flags = _whole(elsize, "dtype item size"), _whole(flags, "dtype flags")
        _whole(_alignment, "dtype alignment")
        dt = base
        if base.kind in "SU":
            per_char = 4 if base.kind == "U" else 1
            fits = 0 <= elsize <= MAX_PICKLE_ITEMSIZE and not elsize % per_char
            if not fits or base.itemsize not in (0, elsize):
                raise _Refusal(f"dtype {base.str!r} state has item size {elsize} (forged)")
            dt = np.dtype(f"{base.kind}{elsize // per_char}")
        elif elsize not in (-1, base.itemsize):
            raise _Refusal(f"dtype {base.str!r} state has item size {elsize}, not {base.itemsize} (forged)")
        if flags & ~dt.flags:  # e.g. an object dtype's flags, or flags hiding one
            raise _Refusal(f"dtype {base.str!r} state has flags {flags}, not {dt.flags} (forged)")
        if endian in "<>":
            dt = dt.newbyteorder(endian)
        return _check_dtype(dt)

    def checked(self) -> np.dtype:
        if self.refused:
            raise _Refusal(self.refused)
        assert self.dtype is not None
        return self.dtype


class _ArrayState:
    """What numpy's ``_reconstruct`` returns while unpickling: the array is built, checked, only
    when its state arrives (``BUILD``), from the file's bytes (never from memory it points to)."""

    __slots__ = ("_charge", "array", "refused")
    __hash__ = None  # type: ignore[assignment]

    def __init__(self, charge: Callable[[int, str], None]) -> None:
        self.array: np.ndarray | None = None
        self.refused = ""
        self._charge = charge

    def __setstate__(self, state: Any) -> None:
        if self.refused:
            return
        try:
            if self.array is not None:
                raise _Refusal("an array given a second state (forged)")
            self.array = self._build(state)
        except _OverBudget:
            raise
        except _Refusal as exc:
            self.refused = str(exc)

    def _build(self, state: Any) -> np.ndarray:
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise _Refusal(f"array state is not numpy's (a tuple of 4 or 5), got {type(state).__name__}")
        if len(state) == 5 and _whole(state[0], "array state version") != 1:
            raise _Refusal(f"array state version {state[0]} is not 1")
        shape, dt, fortran, raw = state[-4:]
        shape = _shape(shape)
        dtype = _dtype_of(dt)
        if not isinstance(fortran, bool | int):
            raise _Refusal("array order flag must be a bool")
        data = _raw_bytes(raw, "array data")
        return _array_from(data, dtype, shape, "F" if fortran else "C", copy=True, charge=self._charge)

    def checked(self) -> np.ndarray:
        if self.refused:
            raise _Refusal(self.refused)
        if self.array is None:
            raise _Refusal("an array without its state (no data)")
        return self.array


def _dtype_of(dt: Any) -> np.dtype:
    if not isinstance(dt, _DtypeState):
        raise _Refusal(f"an array's dtype must be a numpy dtype, got {type(dt).__name__}")
    return dt.checked()


def _array_from(
    data: bytes | bytearray,
    dtype: np.dtype,
    shape: tuple[int, ...],
    order: str,
    copy: bool,
    charge: Callable[[int, str], None],
) -> np.ndarray:
    n = math.prod(shape)
    if n * dtype.itemsize != len(data):
        raise _Refusal(
            f"array of shape {shape} and dtype {dtype.str!r} needs {n * dtype.itemsize} bytes, "
            f"the file gives {len(data)}"
        )
    if n == 0:
        return np.empty(shape, dtype, order=order)  # type: ignore[call-overload]
    if dtype.itemsize == 0:
        raise _Refusal(f"dtype {dtype.str!r} has no size")
    a = np.frombuffer(data, dtype=dtype, count=n).reshape(shape, order=order)  # type: ignore[call-overload]
    if copy:
        charge(a.nbytes, "array data")
        a = a.copy(order="K")
    return a


class _Global:
    """One allowed global: a call checks its arguments; a ``BUILD`` on it is refused."""

    __slots__ = ("_fn", "name")
    __hash__ = None  # type: ignore[assignment]

    def __init__(self, name: str, fn: Callable[..., Any]) -> None:
        self._fn, self.name = fn, name

    def __call__(self, *args: Any) -> Any:
        return self._fn(*args)

    def __setstate__(self, state: Any) -> None:
        raise _Refusal(f"{self.name} given a state")


class _PickledOrderedDict(OrderedDict):
    """An ``OrderedDict`` being unpickled: ``BUILD`` (instance attributes) is refused."""

    def __setstate__(self, state: Any) -> None:
        raise _Refusal("an OrderedDict given a state")


class _Refused:
    """A refused value left in place, reported with its key path once the load is done."""

    __slots__ = ("reason",)
    __hash__ = None  # type: ignore[assignment]

    def __init__(self, reason: str) -> None:
        self.reason = reason

    def __setstate__(self, state: Any) -> None:
        pass


_PLAIN = (str, bytes, int, float, complex, bool, type(None))


class _DataUnpickler(pickle.Unpickler):
    """An unpickler that resolves only :data:`SAFE_PICKLE_GLOBALS`, each to a checking stand-in.

    numpy's own ``_reconstruct``, ``dtype`` and ``ndarray`` would let a file forge an array (an
    object dtype whose state says it holds no objects: reading it dereferences file bytes). Here
    dtypes are rebuilt from their type code and checked (:data:`PICKLE_ARRAY_KINDS`, no fields,
    no forged size or flags), arrays from their shape, dtype and bytes, and what a call would
    allocate (an array copy, a set built from a list) is charged against a budget of 16 times the
    file's size plus 32 MiB: a file that names one big list or byte string many times cannot make
    the load allocate far more than it holds. :meth:`clean` then walks the result.
    """

    def __init__(self, data: bytes, encoding: str) -> None:
        super().__init__(io.BytesIO(data), encoding=encoding)
        self._budget = 16 * len(data) + (32 << 20)
        ndarray = _Global("numpy.ndarray", self._no_call("numpy.ndarray"))
        self._ndarray = ndarray
        table: dict[str, Any] = {
            "_reconstruct": _Global("numpy _reconstruct", self._reconstruct),
            "scalar": _Global("numpy scalar", self._scalar),
            "_frombuffer": _Global("numpy _frombuffer", self._frombuffer),
            "ndarray": ndarray,
            "dtype": _Global("numpy.dtype", self._dtype),
            "encode": _Global("_codecs.encode", self._encode),
            "set": _Global("set", self._container(set, 128)),
            "frozenset": _Global("frozenset", self._container(frozenset, 128)),
            "complex": _Global("complex", self._complex),
            "bytes": _Global("bytes", self._bytes),
            "OrderedDict": _Global("OrderedDict", self._container(_PickledOrderedDict, 256)),
        }
        self._table = table
        self._done: dict[int, Any] = {}
        self._open: set[int] = set()

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in SAFE_PICKLE_GLOBALS:
            raise pickle.UnpicklingError(
                f"forbidden global {module}.{name}: a data pickle may hold numpy arrays and plain "
                "containers only (this file would run code when loaded)"
            )
        return self._table[name]

    # ---------------------------------------------------------------- the stand-ins
    def _charge(self, n: int, what: str) -> None:
        self._budget -= n
        if self._budget < 0:
            raise _OverBudget(f"{what} would allocate far more than the file holds (a crafted file?)")

    @staticmethod
    def _no_call(name: str) -> Callable[..., Any]:
        def refuse(*args: Any) -> Any:
            raise _Refusal(f"{name} called directly (only numpy's own array pickles may name it)")

        return refuse

    def _reconstruct(self, subtype: Any, shape: Any = (0,), typecode: Any = b"b") -> Any:
        if subtype is not self._ndarray:
            return _Refused("numpy _reconstruct of something other than an ndarray")
        return _ArrayState(self._charge)

    def _dtype(self, obj: Any, align: Any = False, copy: Any = True) -> _DtypeState:
        return _DtypeState(obj)

    def _scalar(self, dt: Any, data: Any = b"") -> Any:
        try:
            dtype = _dtype_of(dt)
            raw = _raw_bytes(data, "scalar data")
            if len(raw) != dtype.itemsize:
                raise _Refusal(f"scalar of dtype {dtype.str!r} needs {dtype.itemsize} bytes, got {len(raw)}")
            self._charge(len(raw), "a scalar")
            return dtype.type() if dtype.itemsize == 0 else np.frombuffer(raw, dtype=dtype, count=1)[0]
        except _OverBudget:
            raise
        except _Refusal as exc:
            return _Refused(str(exc))

    def _frombuffer(self, buf: Any, dt: Any, shape: Any, order: Any = "C") -> Any:
        try:
            if order not in ("C", "F"):
                raise _Refusal(f"array order {str(order)[:10]!r} is not C or F")
            data = _raw_bytes(buf, "array buffer")
            return _array_from(data, _dtype_of(dt), _shape(shape), order, copy=False, charge=self._charge)
        except _Refusal as exc:
            return _Refused(str(exc))

    def _encode(self, obj: Any, encoding: Any = "utf-8", errors: Any = "strict") -> bytes:
        if not isinstance(obj, str) or str(encoding).lower().replace("-", "") not in ("latin1", "iso88591"):
            raise _Refusal("_codecs.encode is allowed only for latin-1 text (Python-2 bytes)")
        self._charge(len(obj), "_codecs.encode")
        return obj.encode("latin-1")

    def _container(self, kind: type, per_item: int) -> Callable[..., Any]:
        # per_item: about what one entry of the built container costs (hash table, links)
        def build(items: Any = ()) -> Any:
            if not isinstance(items, list | tuple | set | frozenset | str | bytes | dict):
                raise _Refusal(f"{kind.__name__} of a {type(items).__name__}")
            self._charge(per_item * len(items), kind.__name__)
            return kind(items)

        return build

    @staticmethod
    def _bytes(*args: Any) -> bytes:
        if args:
            raise _Refusal("bytes() is allowed only without arguments (empty bytes)")
        return b""

    def _complex(self, real: Any = 0, imag: Any = 0) -> complex:
        ok = (int, float, complex)
        if not isinstance(real, ok) or not isinstance(imag, ok):
            raise _Refusal("complex of something other than numbers")
        return complex(real, imag)

    # ---------------------------------------------------------------- the walk
    def clean(self, x: Any, path: str = "", depth: int = 0) -> Any:
        """``x`` with every stand-in replaced by its checked value; a ``_Refusal`` naming the key
        path for anything else (a refused array, a cycle, nesting beyond :data:`MAX_PICKLE_DEPTH`)."""
        t = type(x)
        if t in _PLAIN:
            return x
        key = id(x)
        if key in self._done:
            return self._done[key]
        where = path or "the top level"
        if len(where) > 120:
            where = "..." + where[-100:]
        try:
            if key in self._open:
                raise _Refusal("a container that holds itself")
            if depth > MAX_PICKLE_DEPTH:
                raise _Refusal(f"nested deeper than {MAX_PICKLE_DEPTH} levels")
            self._open.add(key)
            out = self._clean_one(x, t, path, depth)
        except _PathRefusal:
            raise
        except _Refusal as exc:
            raise _PathRefusal(f"at {where}: {exc}") from None
        finally:
            self._open.discard(key)
        self._done[key] = out
        return out

    def _clean_one(self, x: Any, t: type, path: str, depth: int) -> Any:
        if t is _ArrayState:
            return _check_array(x.checked())
        if t is _Refused:
            raise _Refusal(x.reason)
        if t is _DtypeState and x.refused:
            raise _Refusal(x.refused)
        if t is np.ndarray:
            return _check_array(x)
        if isinstance(x, np.generic):
            _check_dtype(x.dtype, "scalar dtype")
            return x
        if t in (dict, _PickledOrderedDict):
            items = []
            for k, v in x.items():
                sub = f"{path}[{str(k)[:40]!r}]" if isinstance(k, str) else f"{path}[{str(k)[:40]}]"
                items.append((self.clean(k, f"{sub} (its key)", depth + 1), self.clean(v, sub, depth + 1)))
            return dict(items) if t is dict else OrderedDict(items)
        if t in (list, tuple, set, frozenset):
            vals = [self.clean(v, f"{path}[{i}]", depth + 1) for i, v in enumerate(x)]
            return t(vals)
        name = {_DtypeState: "a bare dtype", _Global: "a global", bytearray: "a bytearray"}.get(t)
        raise _Refusal(f"{name or 'a ' + t.__name__ + ' object'} is not data (arrays and containers only)")


def _check_array(a: np.ndarray) -> np.ndarray:
    _check_dtype(a.dtype, "array dtype")
    return a


def load_pickle(path: str | os.PathLike[str]) -> Any:
    """Unpickle the data file ``path`` with a restricted unpickler (:data:`SAFE_PICKLE_GLOBALS`);
    Python-2 pickles (NOCS ``gts``) are retried with ``latin1`` encoding.

    The result holds only numeric / bool / string arrays (:data:`PICKLE_ARRAY_KINDS`), numpy
    scalars of those and plain containers (dict, OrderedDict, list, tuple, set, frozenset, str,
    bytes, numbers, None), nested at most :data:`MAX_PICKLE_DEPTH` deep. Arrays are built from
    the file's bytes after their dtype and size are checked, and what the load allocates is
    bounded by a multiple of the file's size (:class:`_DataUnpickler`).

    Raises:
        FileNotFoundError: missing file; ValueError: the file is not a readable pickle, names a
        global outside the allowed set, or holds anything else (an object, structured or forged
        dtype, a truncated or oversized length, a cycle): the message names the file and, where
        known, the key path; nothing of the file has run.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"pickle file not found: {p}")
    try:
        data = p.read_bytes()
        _check_opcodes(data)
    except OSError as exc:
        raise ValueError(f"{p} cannot be read: {exc.strerror or exc}") from exc
    except _Refusal as exc:
        raise ValueError(f"{p} cannot be unpickled: {exc}") from None
    for encoding in ("ASCII", "latin1"):
        loader = _DataUnpickler(data, encoding)
        try:
            return loader.clean(loader.load())
        except UnicodeDecodeError:
            continue
        except (_Refusal, pickle.UnpicklingError) as exc:
            raise ValueError(f"{p} cannot be unpickled: {exc}") from None
        except Exception as exc:  # pickle raises many types (EOFError, ValueError, ...)
            raise ValueError(f"{p} cannot be unpickled: {type(exc).__name__}: {exc}") from None
    raise ValueError(f"{p} cannot be unpickled: not ASCII or latin-1 text in a Python-2 pickle")
