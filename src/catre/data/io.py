"""Small file readers shared by the dataset, prior and shape loaders."""

from __future__ import annotations

import io
import json
import logging
import math
import os
import pickle
import pickletools
import re
import secrets
import socket
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

_log = logging.getLogger(__name__)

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


def load_json(path: str | os.PathLike[str], what: str = "JSON file") -> Any:
    """Parse the JSON file ``path``.

    Raises:
        FileNotFoundError: ``"{what} not found: {path}"``; ValueError: naming the file, when it
        is not valid UTF-8 JSON, is nested too deeply to parse, or holds a number Python cannot
        read (an integer of thousands of digits). Numbers beyond float range (``1e400``) read
        as inf: the readers refuse them where they check their values.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what} not found: {p}")
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p} is not valid JSON: {exc}") from exc
    except RecursionError:
        raise ValueError(f"{p} is not valid JSON: nested too deeply to parse") from None
    except ValueError as exc:  # e.g. an integer beyond Python's digit limit
        raise ValueError(f"{p} is not valid JSON: {exc}") from None
    except OSError as exc:
        raise ValueError(f"{what} {p} cannot be read: {exc.strerror or exc}") from exc


def natural_key(s: str) -> list[Any]:
    """Sort key that orders ``scene_2`` before ``scene_10``."""
    return [int(x) if x.isdigit() else x for x in re.split(r"(\d+)", s)]


def _open_temp(p: Path) -> tuple[int, Path]:
    """A new file next to ``p`` with a name no other thread or process uses (``O_EXCL``), mode
    0o666 less the umask, as ``open`` would give ``p`` itself."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(16):
        tmp = p.with_name(f".{p.name[:180]}.{os.getpid()}.{secrets.token_hex(6)}.tmp")
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name next to {p}")


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename, so a
    reader (or a killed run) never sees a half-written file. Creates the parent folders. The
    temporary name is unique (threads and processes writing one folder never share one) and is
    removed on any failure.

    Raises:
        ValueError: ``path`` is an existing directory, or cannot be written (naming it).
    """
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{p} is a directory; a file path is needed")
    tmp: Path | None = None
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = _open_temp(p)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, p)
        tmp = None
    except OSError as exc:
        raise ValueError(f"cannot write {p}: {exc.strerror or exc}") from exc
    finally:
        if tmp is not None:  # any failure, KeyboardInterrupt included
            tmp.unlink(missing_ok=True)
    return p


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """:func:`atomic_write_bytes` of UTF-8 ``text``."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def check_output_path(
    out: str | os.PathLike[str],
    inputs: dict[str, str | os.PathLike[str] | None],
    what: str = "--out",
) -> Path:
    """Refuse an output path that is, lies inside or contains one of ``inputs``; one rule for
    every command that writes (with or without ``--overwrite``: no command writes into or over
    what it reads).

    Args:
        out: the output file or directory.
        inputs: the inputs by the name to report (an argument, e.g. ``"--data"``); None skipped.
        what: the output's name in the message.

    Returns:
        ``Path(out)``.

    Raises:
        ValueError: ``out`` is, lies inside or contains an input (naming both).
    """
    o = Path(out).resolve()
    for name, path in inputs.items():
        if path is None:
            continue
        i = Path(path).resolve()
        if o == i:
            how = "is"
        elif i in o.parents:
            how = "lies inside"
        elif o in i.parents:
            how = "contains"
        else:
            continue
        raise ValueError(
            f"{what} {out} {how} the input {name} {path}: a command never writes into or over its "
            "inputs; choose another output path"
        )
    return Path(out)


#: The lock file :func:`claim_output` keeps in an output folder while a run writes there.
LOCK_NAME = ".catre.lock"


def _pid_alive(pid: int) -> bool | None:
    """True / False: process ``pid`` of this machine runs / does not; None: cannot tell."""
    if os.name == "nt":  # os.kill there terminates the process: never used to probe one
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    except (OSError, OverflowError):
        return None
    return True


def _read_lock(lock: Path) -> dict[str, Any] | None:
    """The holder a lock file records (``pid``, ``host``, ``token``); None when it records none
    (its holder is still writing it, or it is not one of ours)."""
    try:
        d = json.loads(lock.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    ok = isinstance(d, dict) and isinstance(d.get("pid"), int) and not isinstance(d.get("pid"), bool)
    return d if ok else None


def _take_stale(lock: Path, holder: dict[str, Any]) -> bool:
    """Move the stale lock of ``holder`` aside (one rename: of runs that found it stale at once,
    one wins) -> whether this run removed it. A lock another run took in between is put back."""
    aside = lock.with_name(f"{lock.name}.{os.getpid()}.{secrets.token_hex(6)}.stale")
    try:
        os.rename(lock, aside)
    except FileNotFoundError:
        return False  # another run moved it first
    try:
        if _read_lock(aside) != holder:  # a fresh lock taken since we read the stale one: its own
            try:
                os.link(aside, lock)
            except OSError:
                pass  # a third run holds the folder now
            return False
        return True
    finally:
        aside.unlink(missing_ok=True)


def _lock_once(lock: Path, base: Path, me: dict[str, Any], out_p: Path, what: str) -> bool:
    """One try at the lock -> whether it is held now (False: try again, the lock changed under
    us). Raises the refusal of :func:`claim_output`."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    try:
        base.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock, flags, 0o644)
    except FileNotFoundError:
        return False  # the folder was removed between mkdir and open
    except FileExistsError:
        if base.exists() and not base.is_dir():
            raise ValueError(f"{what} {base} is a file; a directory is needed") from None
        holder = _read_lock(lock)
        # a PID means something on its own machine only: another host's lock is never taken over
        alive = _pid_alive(holder["pid"]) if holder is not None and holder.get("host") == me["host"] else None
        if alive is False and holder is not None:
            if _take_stale(lock, holder):
                _log.warning("note: %s %s: took over the lock %s of PID %s, which is no longer running",
                             what, out_p, lock, holder["pid"])  # fmt: skip
            return False  # taken over (by us or by another run): try again, against what is there now
        if holder is None and not lock.exists():
            return False  # released while we looked
        who = "" if holder is None else f" (PID {holder['pid']} on {holder.get('host') or '?'})"
        hint = "" if alive else f"; if no such run is still writing, delete {lock}"
        raise ValueError(
            f"{what} {out_p} is in use by another catre run{who}: lock file {lock} exists; wait for that "
            f"run to finish or choose another {what}{hint}"
        ) from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(json.dumps(me) + "\n")
    except BaseException:  # an interrupted claim leaves no lock that records no one
        lock.unlink(missing_ok=True)
        raise
    return True


def _remove_empty(folders: list[Path]) -> None:
    """Remove the folders (deepest first) a run created and left empty."""
    for d in folders:
        try:
            d.rmdir()  # fails unless empty: never removes what another run put there
        except OSError:
            return


@contextmanager
def claim_output(out: str | os.PathLike[str], *, folder: bool = True, what: str = "--out") -> Iterator[Path]:
    """Hold an output for one run: a lock file made with ``O_CREAT | O_EXCL`` (one atomic step, so
    of two runs started at once exactly one gets it) that records this process's PID.

    Take it before checking or writing anything in the output; a second run into the same output
    is refused while it is held, instead of both passing their checks and mixing their files. A
    lock whose process is gone (same machine, PID not running) is taken over, with a logged note.
    The lock is removed when the block ends, by an error or ``KeyboardInterrupt`` too; folders
    this call created are removed as well if the run left them empty (a refused run leaves none).

    Args:
        out: the output folder (``folder=True``: created, the lock :data:`LOCK_NAME` lies in it),
            or an output file (``folder=False``: the lock ``.{name}.catre.lock`` lies next to it,
            its parent folder created).
        folder: whether ``out`` is a folder or a file.
        what: the output's name in messages (an argument, e.g. ``"--out"``).

    Yields:
        ``Path(out)``.

    Raises:
        ValueError: naming ``out`` and the lock file: another run holds it (its PID given), a lock
            whose holder cannot be told (another machine, an unreadable lock, Windows), or the
            lock cannot be made (a read-only folder, a file where a folder is needed).
    """
    out_p = Path(out)
    base = out_p if folder else out_p.parent
    lock = base / LOCK_NAME if folder else base / f".{out_p.name[:180]}.catre.lock"
    me = {"pid": os.getpid(), "host": socket.gethostname(), "token": secrets.token_hex(8)}
    created = []  # deepest first
    for d in (base, *base.parents):
        if d.exists():
            break
        created.append(d)
    try:
        for _ in range(16):  # a stale lock taken over, a lock released while read: try again
            if _lock_once(lock, base, me, out_p, what):
                break
        else:
            raise ValueError(f"{what} {out_p}: cannot take the lock {lock}: it keeps changing")
    except OSError as exc:
        _remove_empty(created)
        raise ValueError(f"{what} {out_p}: cannot make the lock file {lock}: {exc.strerror or exc}") from exc
    except BaseException:
        _remove_empty(created)
        raise
    try:
        yield out_p
    finally:  # any end, KeyboardInterrupt included; never another run's lock
        if _read_lock(lock) == me:
            lock.unlink(missing_ok=True)
        _remove_empty(created)
