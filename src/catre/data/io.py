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
