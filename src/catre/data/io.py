"""Small file helpers shared by every reader and writer: JSON, atomic writes, output checks and
the output lock (:func:`claim_output`). Data pickles: :mod:`catre.data.pickles`."""

from __future__ import annotations

import json
import logging
import os
import re
import secrets
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

_log = logging.getLogger(__name__)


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
        # a PID can be reused (a container restarted): the way out is always named
        hint = f"; if no such run is still writing, delete {lock}"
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
