"""Small file readers shared by the dataset, prior and shape loaders."""

from __future__ import annotations

import json
import os
import pickle
import re
from pathlib import Path
from typing import Any


def load_pickle(path: str | os.PathLike[str]) -> Any:
    """Unpickle ``path``; Python-2 pickles (NOCS ``gts``) are retried with ``latin1`` encoding.

    Raises:
        FileNotFoundError: missing file; ValueError: the file is not a readable pickle.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"pickle file not found: {p}")
    try:
        with p.open("rb") as f:
            return pickle.load(f)
    except UnicodeDecodeError:
        try:
            with p.open("rb") as f:
                return pickle.load(f, encoding="latin1")
        except Exception as exc:
            raise ValueError(f"{p} cannot be unpickled: {exc}") from exc
    except Exception as exc:  # pickle raises many types (EOFError, UnpicklingError, ...)
        raise ValueError(f"{p} cannot be unpickled: {type(exc).__name__}: {exc}") from exc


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
