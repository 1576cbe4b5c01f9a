"""Small file readers shared by the dataset, prior and shape loaders."""

from __future__ import annotations

import io
import json
import os
import pickle
import re
from pathlib import Path
from typing import Any

#: The only globals a data pickle may name: numpy arrays, dtypes and scalars, and plain
#: containers. Results, labels and shape files hold nothing else; anything more (a ``__reduce__``
#: payload calling ``os.system``, any class) is refused before it can run.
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
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "complex"),
        ("builtins", "slice"),
        ("builtins", "bytearray"),
        ("collections", "OrderedDict"),
    }
)


class _DataUnpickler(pickle.Unpickler):
    """An unpickler that resolves only :data:`SAFE_PICKLE_GLOBALS`."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in SAFE_PICKLE_GLOBALS:
            raise pickle.UnpicklingError(
                f"forbidden global {module}.{name}: a data pickle may hold numpy arrays and plain "
                "containers only (this file would run code when loaded)"
            )
        return super().find_class(module, name)


def load_pickle(path: str | os.PathLike[str]) -> Any:
    """Unpickle the data file ``path`` with a restricted unpickler (:data:`SAFE_PICKLE_GLOBALS`);
    Python-2 pickles (NOCS ``gts``) are retried with ``latin1`` encoding.

    Raises:
        FileNotFoundError: missing file; ValueError: the file is not a readable pickle, or it
        names a global outside the allowed set (the message names the file and the global;
        nothing of the file has run).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"pickle file not found: {p}")
    data = p.read_bytes()
    for encoding in ("ASCII", "latin1"):
        try:
            return _DataUnpickler(io.BytesIO(data), encoding=encoding).load()
        except UnicodeDecodeError:
            continue
        except pickle.UnpicklingError as exc:
            raise ValueError(f"{p} cannot be unpickled: {exc}") from exc
        except Exception as exc:  # pickle raises many types (EOFError, ValueError, ...)
            raise ValueError(f"{p} cannot be unpickled: {type(exc).__name__}: {exc}") from exc
    raise ValueError(f"{p} cannot be unpickled: not ASCII or latin-1 text in a Python-2 pickle")


def load_json(path: str | os.PathLike[str], what: str = "JSON file") -> Any:
    """Parse the JSON file ``path``.

    Raises:
        FileNotFoundError: ``"{what} not found: {path}"``; ValueError: the file is not valid JSON.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what} not found: {p}")
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p} is not valid JSON: {exc}") from exc


def natural_key(s: str) -> list[Any]:
    """Sort key that orders ``scene_2`` before ``scene_10``."""
    return [int(x) if x.isdigit() else x for x in re.split(r"(\d+)", s)]


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename, so a
    reader (or a killed run) never sees a half-written file. Creates the parent folders.

    Raises:
        ValueError: ``path`` is an existing directory, or cannot be written (naming it).
    """
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{p} is a directory; a file path is needed")
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with tmp.open("wb") as f:
            f.write(data)
        os.replace(tmp, p)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ValueError(f"cannot write {p}: {exc.strerror or exc}") from exc
    return p


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """:func:`atomic_write_bytes` of UTF-8 ``text``."""
    return atomic_write_bytes(path, text.encode("utf-8"))
