"""Hostile-input probe for issue #29 ("Hostile inputs, round two"): the counts by class, before and after.

Every case feeds catre one hostile or careless input through its public API or its command line
(``catre.cli.main.main``, exactly what ``python -m catre.cli.main`` runs) and classifies what
happens. The cases are variations on the issue's findings, not copies of the test suite's cases:
other dtypes, keys, files, entry points and arguments.

How to run (from the repository root; 2 to 5 minutes on 2 CPU cores)::

    python scripts/hostile_probe.py --out /tmp/probe_after                        # this tree
    python scripts/hostile_probe.py --src /tmp/before/src --out /tmp/probe_before # another checkout
    python scripts/hostile_probe.py --out /tmp/p --only pickle_   # cases whose id contains a string
    python scripts/hostile_probe.py --list                        # the cases, without running them

``--src DIR`` puts ``DIR`` first on ``sys.path`` before catre is imported (and checks that catre
comes from there). The probe writes ``OUT/probe.json`` (per case: id, issue class, outcome, the
first line of the message, what was checked) and ``OUT/summary.md`` (the counts by issue class x
outcome, and the cases that are not ``ok``).

How a case runs: catre and torch are imported once; each case then runs in a forked child
process (its own process group) in a fresh temporary directory holding copies of the small data
sets it needs (built once per run with ``catre synth`` / ``catre perturb`` / ``catre track``),
with ``RLIMIT_AS`` (``--mem-gb``, default 4) set around the call and a wall-clock timeout. Every
file of the directory is hashed before and after the call.

Outcomes:

- ``ok``: a clean refusal (CLI: exit status != 0, no traceback; API: ``ValueError``) whose message
  holds the words the case names (the argument or the file), or a result that the case's check
  finds right.
- ``crash``: the child died of a signal (segfault, abort, killed).
- ``traceback``: the command line printed a Python traceback.
- ``silent``: success with a wrong or unchecked result (the case says what is checked).
- ``unclear``: refused, but the message does not hold the case's words (API: or an exception other
  than ``ValueError``).
- ``blowup``: the memory limit was hit (``MemoryError``, failed allocations) or the timeout passed.
- ``lost``: an input changed or was deleted, a payload marker or a temporary file was left, or a
  refused run left (partial) output.
- ``refused``: one bad object or frame made the whole run refuse, where the right result is the
  other objects refined and the bad one named (issue class "one bad object takes others down").
- ``n/a``: the case's entry point (command, option, model config) does not exist in this version.
- ``error``: the probe itself failed on the case (its set-up or check raised); none should be.
"""

from __future__ import annotations

import argparse
import faulthandler
import hashlib
import json
import os
import pickle
import pickletools
import re
import resource
import shutil
import signal
import struct
import sys
import tempfile
import threading
import time
import traceback
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")  # a shared machine: one core per case
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np

CLASSES: dict[str, str] = {
    "memory": "memory safety / allowlisted pickles",
    "resource": "resource blow-ups",
    "overwrite": "writing over inputs",
    "silent_api": "silent wrong results (API)",
    "silent_files": "silent wrong results (files)",
    "traceback": "tracebacks",
    "unclear": "unclear errors",
    "one_bad": "one bad object takes others down",
    "first_use": "first-use edges",
}
OUTCOMES = ("ok", "crash", "traceback", "silent", "unclear", "blowup", "lost", "refused", "n/a", "error")
MARKER = "PAYLOAD_RAN"
SMALL = ["--random-weights", "--config", "catre_256"]
MEMORY_SIGNS = (
    "MemoryError",
    "Unable to allocate",
    "can't allocate memory",
    "Cannot allocate memory",
    "std::bad_alloc",
    "out of memory",
)


# ============================================================================ cases
@dataclass
class Run:
    """What one call did: exit status and output (CLI), or the value / exception (API)."""

    rc: int = 0
    out: str = ""
    err: str = ""
    value: Any = None
    exc: BaseException | None = None


class Ctx:
    """The case directory: ``c["name"]`` is the path (str) of ``name`` inside it."""

    def __init__(self, d: Path, io: Path) -> None:
        self.d, self.io = d, io

    def __getitem__(self, name: str) -> str:
        return str(self.d / name)

    def p(self, name: str) -> Path:
        return self.d / name

    def argv(self, template: str) -> list[str]:
        """A command line from a template: each token ``@name`` becomes ``self["name"]``."""
        return [self[t[1:]] if t.startswith("@") else t for t in template.split()]


#: A check of a successful call: None if the result is right, else why not (outcome ``silent``),
#: or ``(outcome, why)`` for another outcome (``unclear``: the output does not say what it should).
Check = Callable[["Ctx", Run], "str | tuple[str, str] | None"]


@dataclass
class Case:
    id: str
    cls: str
    kind: str  # "cli": act is an argv template; "api": act returns a value; "run": act returns a Run
    act: Any
    words: tuple[str, ...] = ()  # each must be in the refusal message ("a|b": either), any case
    what: str = ""  # what the case feeds and what it checks
    check: Check | None = None  # a successful call; None: success is `silent`
    extra: Check | None = None  # also checked after a refusal (a wrong one makes it `unclear`)
    setup: Callable[[Ctx], Any] | None = None
    uses: tuple[str, ...] = ()  # fixtures copied into the case directory
    needs: tuple[str, ...] = ()  # "refine --method", "config:catre_256"
    auto_needs: bool = True  # a CLI case also needs its command and every --option it passes
    per_object: bool = False  # a refusal of the whole input is `refused`
    may_change: tuple[str, ...] = ()  # inputs (relative paths) the call may rewrite
    keep_new: bool = False  # a refused call may leave new files (an interrupted run keeps frames)
    interrupt: float | None = None  # send SIGINT this many seconds into the call
    timeout: float = 120.0


CASES: list[Case] = []


def _words(words: str | tuple[str, ...]) -> tuple[str, ...]:
    return (words,) if isinstance(words, str) else tuple(words)


def cli(id: str, cls: str, argv: str, words: str | tuple[str, ...] = (), **kw: Any) -> None:
    """A command-line case: ``argv`` a template (``@name``: a path in the case directory)."""
    CASES.append(Case(id, cls, "cli", argv, _words(words), **kw))


def api(id: str, cls: str, *args: Any, fn: Callable[[Ctx], Any] | None = None, **kw: Any) -> None:
    """An API case: ``api(id, cls, fn, words)`` or ``api(id, cls, words, fn=fn)``."""
    if fn is None:
        fn, args = args[0], args[1:]
    CASES.append(Case(id, cls, "api", fn, _words(args[0] if args else ()), **kw))


def run(id: str, cls: str, act: Callable[[Ctx], Run], words: str | tuple[str, ...] = (), **kw: Any) -> None:
    """A case that runs its own commands (``concurrent``) and returns one Run of them."""
    CASES.append(Case(id, cls, "run", act, _words(words), keep_new=True, **kw))


def _catre() -> Any:
    import catre

    return catre


# ---------------------------------------------------------------------------- a pickle assembler
def _s(x: str) -> bytes:  # BINUNICODE
    b = x.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def _b(x: bytes) -> bytes:  # BINBYTES
    return b"B" + struct.pack("<I", len(x)) + x


def _i(v: int) -> bytes:  # BININT
    return b"J" + struct.pack("<i", v)


def _g(module: str, name: str) -> bytes:  # GLOBAL
    return b"c" + f"{module}\n{name}\n".encode()


_N, _T, _F = b"N", b"\x88", b"\x89"


def _tup(*items: bytes) -> bytes:
    return b"(" + b"".join(items) + b"t"


def _call(fn: bytes, *args: bytes) -> bytes:
    return fn + _tup(*args) + b"R"


def _dtype(code: str, endian: str = "|", elsize: int = -1, flags: int = 0, mod: str = "numpy") -> bytes:
    """``numpy.dtype(code, False, True)`` given the state numpy's own pickles carry, with forged
    byte order, item size and flags (63: NPY_ITEM_HASOBJECT and friends)."""
    state = _tup(_i(3), _s(endian), _N, _N, _N, _i(elsize), _i(-1), _i(flags))
    return _call(_g(mod, "dtype"), _s(code), _F, _T) + state + b"b"


def _array(shape: tuple[int, ...], dtype: bytes, data: bytes, mod: str = "numpy.core.multiarray") -> bytes:
    """An ndarray the way numpy pickles one (``_reconstruct`` then BUILD with its state)."""
    base = _call(_g(mod, "_reconstruct"), _g("numpy", "ndarray"), _tup(_i(0)), _b(b"b"))
    return base + _tup(_i(1), _tup(*map(_i, shape)), dtype, _F, _b(data)) + b"b"


def _frombuffer(shape: tuple[int, ...], dtype: bytes, data: bytes) -> bytes:
    return _call(_g("numpy._core.numeric", "_frombuffer"), _b(data), dtype, _tup(*map(_i, shape)), _s("C"))


def _scalar(dtype: bytes, data: bytes) -> bytes:
    return _call(_g("numpy._core.multiarray", "scalar"), dtype, _b(data))


def _frag(value: Any) -> bytes:
    """The opcodes of a plain value, without PROTO and STOP (memo puts it does not use dropped)."""
    return pickletools.optimize(pickle.dumps(value, protocol=2))[2:-1]


def _dict_with(base: dict, key: str, ops: bytes) -> bytes:
    """A protocol-2 pickle of ``base`` whose ``key`` holds the opcodes ``ops``."""
    body = b"".join(_s(k) + (ops if k == key else _frag(v)) for k, v in base.items())
    if key not in base:
        body += _s(key) + ops
    return b"\x80\x02}(" + body + b"u."


OBJ8 = b"A" * 8  # an "object pointer" 0x4141414141414141


class _Payload:
    """Unpickling it runs ``touch MARKER`` (a pickle that runs code)."""

    def __reduce__(self) -> tuple[Any, ...]:
        return (os.system, (f"touch {MARKER}",))


# ---------------------------------------------------------------------------- file helpers
def _load(path: str | Path) -> Any:
    with open(path, "rb") as f:  # the probe's own fixture files (written by catre itself)
        return pickle.load(f)


def _dump(path: str | Path, obj: Any) -> None:
    Path(path).write_bytes(pickle.dumps(obj, protocol=2))


LABEL = "data/scene_1/0000_label.pkl"
RESULT = "inits/results_scene_1_0000.pkl"


def _label(c: Ctx) -> dict:
    return _load(c[LABEL])


def _result(c: Ctx) -> dict:
    return _load(c[RESULT])


def _edit_pickle(rel: str, edit: Callable[[dict], Any]) -> Callable[[Ctx], None]:
    def setup(c: Ctx) -> None:
        obj = _load(c[rel])
        edit(obj)
        _dump(c[rel], obj)

    return setup


def _forge(rel: str, key: str, ops: bytes) -> Callable[[Ctx], None]:
    """Replace the pickle ``rel`` by one whose ``key`` holds the opcodes ``ops``."""

    def setup(c: Ctx) -> None:
        c.p(rel).write_bytes(_dict_with(_load(c[rel]), key, ops))

    return setup


def _write(rel: str, data: bytes | str) -> Callable[[Ctx], None]:
    def setup(c: Ctx) -> None:
        c.p(rel).parent.mkdir(parents=True, exist_ok=True)
        c.p(rel).write_bytes(data.encode() if isinstance(data, str) else data)

    return setup


def _each_value(edit: Callable[[Any], Any]) -> Callable[[dict], None]:
    """An edit of a JSON object that applies ``edit`` to each of its values (in place)."""

    def apply(obj: dict) -> None:
        for v in obj.values():
            edit(v)

    return apply


def _edit_json(rel: str, edit: Callable[[Any], Any]) -> Callable[[Ctx], None]:
    """Edit the JSON file ``rel``: ``edit(obj)`` changes it in place, or returns the new object."""

    def setup(c: Ctx) -> None:
        obj = json.loads(c.p(rel).read_text())
        new = edit(obj)
        c.p(rel).write_text(json.dumps(obj if new is None else new))

    return setup


def _replace_text(rel: str, old: str, new: str, count: int = 1) -> Callable[[Ctx], None]:
    def setup(c: Ctx) -> None:
        text = c.p(rel).read_text()
        assert old in text, f"{old!r} not in {rel}"
        c.p(rel).write_text(text.replace(old, new, count))

    return setup


def _both(*setups: Callable[[Ctx], None]) -> Callable[[Ctx], None]:
    def setup(c: Ctx) -> None:
        for s in setups:
            s(c)

    return setup


def _png(rel: str, mode: str) -> Callable[[Ctx], None]:
    """Replace the image ``rel`` by an 8-bit image of Pillow ``mode`` (L, P, 1, LA) of its size."""

    def setup(c: Ctx) -> None:
        from PIL import Image

        with Image.open(c[rel]) as im:
            w, h = im.size
        arr = (np.arange(w * h).reshape(h, w) % 200 + 20).astype(np.uint8)
        Image.fromarray(arr).convert(mode).save(c[rel])

    return setup


def _png_bomb(path: Path, w: int, h: int, bits: int) -> None:
    """A grayscale PNG of ``w`` x ``h`` zero pixels that is a few hundred kB on disk."""

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    comp, row, parts = zlib.compressobj(9), b"\x00" * (1 + w * bits // 8), []
    for _ in range(h):
        parts.append(comp.compress(row))
    parts.append(comp.flush())
    ihdr = struct.pack(">IIBBBBB", w, h, bits, 0, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"".join(parts)) + chunk(b"IEND", b"")
    )


def _deep_json(n: int = 100_000) -> str:
    return "[" * n + "]" * n


def _init_entries(c: Ctx, rel: str = "init.json") -> dict:
    return json.loads(c.p(rel).read_text())


def _first_frame(obj: dict) -> list:
    return obj[next(iter(obj))]


def _edit_entry(i: int, rel: str = "init.json", **change: Any) -> Callable[[Ctx], None]:
    def edit(obj: dict) -> None:
        _first_frame(obj)[i].update(change)

    return _edit_json(rel, edit)


def _reflect(pose: list) -> list:
    m = np.asarray(pose, float)
    m[:3, 0] *= -1  # det(R) = -1: a reflection, not a rotation
    return m.tolist()


# ---------------------------------------------------------------------------- result checks
def _out_results(c: Ctx, out: str = "out") -> dict[str, dict]:
    return {p.name: _load(p) for p in sorted(c.p(out).glob("results_*.pkl"))}


def _per_object(out: str = "out", frame: str = "results_scene_1_0000.pkl", n: int = 2) -> Callable:
    """The frame is written, the good object(s) refined, the bad one flagged (or left out)."""

    def check(c: Ctx, r: Run) -> str | None:
        p = c.p(out) / frame
        if not p.is_file():
            return f"exit 0 but {out}/{frame} was not written (the frame was skipped)"
        ok = np.asarray(_load(p).get("refine_ok", []), bool)
        if not ok.any():
            return f"no object of {frame} refined (refine_ok {ok.tolist()})"
        if len(ok) == n and ok.all():
            return f"the bad object was refined as if valid (refine_ok {ok.tolist()})"
        return None

    return check


def _tracked_first(out: str = "o", frame: str = "results_scene_1_0000.pkl") -> Callable:
    """A tracking run: the frame is written and the good entry's object tracked from it, the bad
    entry named in ``tracking_metrics.json`` (tracking results have no ``refine_ok``)."""

    def check(c: Ctx, r: Run) -> str | None:
        p = c.p(out) / frame
        if not p.is_file():
            return f"exit 0 but {out}/{frame} was not written"
        if not len(_load(p).get("track_inst_ids", [])):
            return f"no object of {frame} tracked"
        metrics = json.loads((c.p(out) / "tracking_metrics.json").read_text())
        if not metrics.get("init_entries_no_pose"):
            return "the bad entry is not reported in tracking_metrics.json"
        return None

    return check


def _says(*words: str, where: str = "outerr") -> Callable[[Ctx, Run], str | None]:
    """Success is right only when the output names ``words`` ("a|b": either)."""

    def check(c: Ctx, r: Run) -> str | None:
        text = {"out": r.out, "err": r.err}.get(where, r.out + r.err).lower()
        missing = [w for w in words if not any(a.lower() in text for a in w.split("|"))]
        return f"exit 0, and the output does not say {missing}: {_last(r.out)}" if missing else None

    return check


def _never(why: str) -> Callable[[Ctx, Run], str | None]:
    return lambda c, r: why


def _pose_ok(c: Ctx, r: Run) -> str | None:
    """A refined pose that is a finite rotation, translation and positive size."""
    out = r.value
    R, t, s = (np.asarray(getattr(out, k), float) for k in "Rts")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and np.all(np.isfinite(s)) and np.all(s > 0)):
        return "the result holds NaN / inf or a non-positive size"
    if abs(np.linalg.det(R.reshape(-1, 3, 3)[0]) - 1) > 1e-3:
        return "the result's R is not a rotation"
    return None


def _last(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    return lines[-1].strip() if lines else ""


# ---------------------------------------------------------------------------- API inputs
_rng = np.random.default_rng(3)
P = _rng.normal(size=(400, 3)) * 0.03 + [0.02, -0.01, 0.7]
_a = 0.3
R0 = np.array([[np.cos(_a), -np.sin(_a), 0.0], [np.sin(_a), np.cos(_a), 0.0], [0.0, 0.0, 1.0]])
T0, S0 = np.array([0.02, -0.01, 0.7]), np.array([0.12, 0.1, 0.12])
H, W = 60, 80
K0 = np.array([[70.0, 0, 40], [0, 70, 30], [0, 0, 1]])
DEPTH = np.full((H, W), 700, np.uint16)
LABELS = np.zeros((H, W), np.int32)
LABELS[15:45, 20:60] = 1
MODEL = np.random.default_rng(4).uniform(-0.05, 0.05, size=(300, 3))  # instance model points, m
_REF: dict[str, Any] = {}


def ref(config: str = "catre_256") -> Any:
    """A randomly initialised refiner (the input checks are probed, not the network)."""
    if config not in _REF:
        import torch

        import catre

        torch.manual_seed(0)
        _REF[config] = catre.Refiner(config)
    return _REF[config]


def refine(**kw: Any) -> Any:
    args: dict[str, Any] = dict(points=P, prior="mug", R=R0, t=T0, s=S0, iters=1)
    args.update(kw)
    return ref().refine(**args)


def refine_frame(**kw: Any) -> Any:
    args: dict[str, Any] = dict(
        depth=DEPTH,
        K=K0,
        masks=LABELS,
        categories=["mug"],
        R=R0[None],
        t=T0[None],
        s=S0[None],
        instance_ids=[1],
        iters=1,
    )
    args.update(kw)
    return ref().refine_frame(**args)


def step(frame: Any = 0, **kw: Any) -> Any:
    import catre

    args: dict[str, Any] = dict(
        depth=DEPTH, K=K0, masks={1: LABELS == 1}, categories={1: "mug"}, inits={1: (R0, T0, S0)}
    )
    args.update(kw)
    return catre.Tracker(ref(), motion="none").step(frame, **args)


def refiner(**kw: Any) -> Any:
    import catre

    return catre.Refiner("catre_256", **kw)


def torch_tensor(x: Any, dtype: str) -> Any:
    import torch

    return torch.tensor(np.asarray(x)).to(getattr(torch, dtype))


def instance_refine(**kw: Any) -> Any:
    args: dict[str, Any] = dict(points=P, prior=MODEL, R=R0, t=T0, iters=1)
    args.update(kw)
    return ref("catre_instance_256").refine(**args)


def _frame_not_claimed(c: Ctx, r: Run) -> str | None:
    ok = np.asarray(getattr(r.value, "ok", [True]), bool)
    return "the object is reported refined (ok True)" if ok.any() else None


def _option_is(name: str, value: Any) -> Callable[[Ctx, Run], str | None]:
    def check(c: Ctx, r: Run) -> str | None:
        got = getattr(r.value.options, name)
        return None if got == value else f"accepted; options.{name} = {got!r}"

    return check


# ---------------------------------------------------------------------------- more checks and edits
def _scores_finite(c: Ctx, r: Run) -> str | None:
    res = _out_results(c)
    bad = [n for n, d in res.items() if not np.all(np.isfinite(np.asarray(d["pred_scores"], float)))]
    return "nothing written" if not res else (f"non-finite pred_scores copied to {bad}" if bad else None)


def _csv_to_metres(c: Ctx) -> None:
    lines = c.p("bop_init.csv").read_text().splitlines()
    rows = [ln.split(",") for ln in lines[1:]]
    for f in rows:
        f[5] = " ".join(str(float(v) / 1000) for v in f[5].split())
    c.p("bop_init.csv").write_text("\n".join([lines[0], *(",".join(f) for f in rows)]) + "\n")


def _csv_drop_time(c: Ctx) -> None:
    lines = c.p("bop_init.csv").read_text().splitlines()
    c.p("bop_init.csv").write_text("\n".join(",".join(ln.split(",")[:6]) for ln in lines) + "\n")


def _csv_reflect_row(c: Ctx) -> None:
    """The second estimate's R of the BOP CSV made a reflection."""
    lines = c.p("bop_init.csv").read_text().splitlines()
    f = lines[2].split(",")
    R = np.array([float(v) for v in f[4].split()]).reshape(3, 3)
    R[:, 0] *= -1
    f[4] = " ".join(repr(float(v)) for v in R.ravel())
    lines[2] = ",".join(f)
    c.p("bop_init.csv").write_text("\n".join(lines) + "\n")


def _csv_rows(c: Ctx, r: Run) -> str | None:
    p = c.p("o/results.csv")
    if not p.is_file():
        return "exit 0 but no results.csv"
    return None if len(p.read_text().splitlines()) >= 2 else "results.csv holds no estimate"


def _truncate(rel: str) -> Callable[[Ctx], None]:
    def setup(c: Ctx) -> None:
        data = c.p(rel).read_bytes()
        c.p(rel).write_bytes(data[: len(data) // 2])

    return setup


def _models_pkl(c: Ctx) -> None:
    """A valid ``--models`` point-cloud pickle: one mug of 1024 points in a unit box."""
    pts = np.random.default_rng(5).uniform(-0.5, 0.5, size=(1024, 3)).astype(np.float32)
    _dump(c["pts.pkl"], {"mug_probe": pts})


def _same_as_bool_mask(c: Ctx, r: Run) -> str | None:
    """The result of the mask stack is the result of the object's own bool mask."""
    want = refine_frame(masks=(LABELS == 1)[None], instance_ids=None)
    same = all(np.allclose(getattr(r.value, k), getattr(want, k)) for k in "Rts")
    return None if same else "the 255 background was taken for part of the object"


def _reflect_entry(i: int, rel: str) -> Callable[[Ctx], None]:
    """Entry ``i`` of the first frame of the init JSON ``rel``: its pose made a reflection."""

    def setup(c: Ctx) -> None:
        _edit_entry(i, rel, pose_est=_reflect(_first_frame(_init_entries(c, rel))[i]["pose_est"]))(c)

    return setup


def _reflect_pred(i: int) -> Callable[[dict], None]:
    def edit(d: dict) -> None:
        d["pred_RTs"][i, :3, 0] *= -1

    return edit


def _scaled_pose(obj: dict) -> None:
    for e in _first_frame(obj):
        m = np.asarray(e["pose_est"], float)
        m[:3, :3] *= np.asarray(e["scale_est"], float).max()  # the sRT convention of NOCS RTs
        e["pose_est"] = m.tolist()


def _resume_other_method(c: Ctx) -> None:
    assert _main(c.argv("refine --data @data --init @inits --out @out --method none --no-progress")) == 0


def _set(key: str, index: Any, value: Any) -> Callable[[dict], None]:
    def edit(d: dict) -> None:
        arr = np.array(d[key], dtype=np.float64)
        arr[index] = value
        d[key] = arr

    return edit


def _five_frames(c: Ctx, r: Run) -> str | None:
    n = len(list(c.p("out").glob("results_*.pkl")))
    if n != 5:
        return f"{n} of the 5 good frames written"
    return None if "scene_2/0001" in r.out + r.err else "the broken frame scene_2/0001 is not named"


def _tracked_key(good: Any) -> Check:
    def check(c: Ctx, r: Run) -> str | None:
        upd = r.value
        if good not in upd:
            return f"no update for object {good}"
        return None

    return check


def _names_failed_object(c: Ctx, r: Run) -> str | tuple[str, str] | None:
    if "scene_1/0000" not in r.out + r.err:
        return "unclear", f"the object not refined is not named by its frame: {_last(r.out)}"
    return None


def _no_nan_speed(c: Ctx, r: Run) -> str | tuple[str, str] | None:
    line = next((ln for ln in r.out.splitlines() if ln.startswith("speed")), "")
    return ("unclear", f"prints {line.strip()!r}") if "nan" in line else None


def _speed_line(bad: tuple[str, ...]) -> Check:
    def check(c: Ctx, r: Run) -> str | tuple[str, str] | None:
        line = next((ln for ln in r.out.splitlines() if ln.startswith("speed")), "")
        wrong = [b for b in bad if b in line]
        return ("unclear", f"the speed line says {wrong}: {line.strip()}") if wrong or not line else None

    return check


def _top_help(c: Ctx, r: Run) -> str | tuple[str, str] | None:
    line = next((ln for ln in r.out.splitlines() if ln.strip().startswith("baseline")), None)
    if line is None or "refine --method" in line or "removed" in line:
        return None
    return "unclear", f"`catre --help` lists baseline as a command of its own: {line.strip()}"


def _parsers() -> list[tuple[str, argparse.ArgumentParser]]:
    from catre.cli.main import build_parser

    out, todo = [], [("catre", build_parser())]
    while todo:
        name, p = todo.pop()
        out.append((name, p))
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                todo += [(f"{name} {k}", v) for k, v in a.choices.items()]
    return sorted(out)


def _no_description(c: Ctx) -> list[str]:
    return [n for n, p in _parsers() if n != "catre" and p.add_help and not (p.description or "").strip()]


def _no_option_help(c: Ctx) -> list[str]:
    return [
        f"{n} {a.option_strings[-1]}"
        for n, p in _parsers()
        for a in p._actions
        if a.option_strings and a.help is None
    ]


def _empty_list(c: Ctx, r: Run) -> str | tuple[str, str] | None:
    return ("unclear", f"without: {', '.join(r.value)}") if r.value else None


def concurrent(*templates: str, trials: int = 3) -> Callable[[Ctx], Run]:
    """Run the commands at the same time (forked children) into ``@shared``: one Run of them all."""

    def once(c: Ctx) -> Run:
        pids = []
        for k, t in enumerate(templates):
            argv = c.argv(t)
            pid = os.fork()
            if pid == 0:
                _redirect(c.io / f"conc{k}")
                os._exit(_main(argv))
            pids.append(pid)
        codes = [os.waitstatus_to_exitcode(os.waitpid(p, 0)[1]) for p in pids]
        outs = [(c.io / f"conc{k}.out").read_text() for k in range(len(templates))]
        errs = [(c.io / f"conc{k}.err").read_text() for k in range(len(templates))]
        rc = next((x for x in codes if x != 0), 0)
        return Run(rc=rc, out="\n".join(outs), err="\n".join(errs), value=codes)

    def act(c: Ctx) -> Run:
        """Three tries (a race may go either way): the first where every command exited 0, else the last."""
        for _ in range(trials):
            shutil.rmtree(c.p("shared"), ignore_errors=True)
            r = once(c)
            if r.rc == 0:
                break
        return r

    return act


# ============================================================================ the case table
# fmt: off
# CLI cases are argv templates: a token "@name" is the path of ``name`` in the case directory.
D, I, J = ("data",), ("data", "inits"), ("data", "init.json")  # the one-frame NOCS set, its inits
NET, SEQ, BOP = ("net.pt",), ("seq",), ("bop", "bop_init.csv")
SM = "--random-weights --config catre_256"
REF = "refine --data @data --init @inits --out @out --no-progress"
REFJ = "refine --data @data --init @init.json --out @out --no-progress"
REFM = "refine --data @multi --init @multi_inits --out @out --no-progress"
PERT = "perturb --data @data --profile spd --out @p --no-progress"
TRK = "track --data @seq --out @o --no-progress"
BOPR = "refine --format bop --data @bop/test --models @bop/models --init @bop_init.csv --out @o --no-progress"
BOPE = "eval bop @bop_init.csv --data @bop/test --models @bop/models --add --no-ar --no-progress"
SYN = "synth --out @s --scenes 1 --no-progress"
LABEL, RESULT = "data/scene_1/0000_label.pkl", "inits/results_scene_1_0000.pkl"
GT = "bop/test/000001/scene_gt.json"
R1 = "results_scene_1_0000"
# Object arrays over the file's bytes (0x4141... "pointers"): numpy's own unpickler refuses raw bytes for
# an object dtype whose flags hold NPY_LIST_PICKLE (0x02); each case forges the flags another way.
def _obj(shape: tuple[int, ...], flags: int, mod: str = "numpy.core.multiarray") -> bytes:
    return _array(shape, _dtype("O8", flags=flags), OBJ8 * int(np.prod(shape)), mod)


def _obj_scalar(flags: int) -> bytes:
    return _scalar(_dtype("O8", flags=flags), OBJ8)


_OBJ_ROT = _obj((2, 3, 3), 0x3D)  # every flag but NPY_LIST_PICKLE
_BIG = 6 * 10**9  # bytes: beyond the probe's memory limit
_BIG_INT = b"\x8a\x05" + _BIG.to_bytes(5, "little")  # LONG1 6e9
_HUGE_RLE = {"size": [40000, 40000], "counts": "0"}
_WIDE_RLES = [{"size": [200000, 20000], "counts": "0"}] * 2

# ---------------------------------------------------------------------------- memory safety
cli("pickle_label_rotations_object_dtype", "memory", f"{REF} {SM}", "0000_label.pkl", uses=I,
    what="label pickle: rotations an object array (dtype flags 0x3d, no NPY_LIST_PICKLE), via catre refine",
    setup=_forge(LABEL, "rotations", _OBJ_ROT))
cli("pickle_label_bboxes_numpy2_module", "memory", f"{REF} {SM}", "0000_label.pkl", uses=I,
    what="label pickle: bboxes an object array built by numpy._core.multiarray._reconstruct",
    setup=_forge(LABEL, "bboxes", _obj((2, 4), 0x01, "numpy._core.multiarray")))
cli("pickle_label_frombuffer_object", "memory", f"{REF} {SM}", "0000_label.pkl", uses=I,
    what="label pickle: translations from numpy _frombuffer with a forged object dtype",
    setup=_forge(LABEL, "translations", _frombuffer((2, 3), _dtype("O8", flags=0x10), OBJ8 * 6)))
cli("pickle_label_int_dtype_object_flags", "memory", f"{REF} {SM}", "0000_label.pkl", uses=I,
    what="label pickle: class_ids an int64 array whose dtype state claims the object flags",
    setup=_forge(LABEL, "class_ids", _array((2,), _dtype("i8", "<", flags=63), OBJ8 * 2)))
cli("pickle_label_unicode_itemsize", "memory", f"{REF} {SM}", "0000_label.pkl", uses=I,
    what="label pickle: model_list a U1 array whose state claims 4096-byte items (reads past the buffer)",
    setup=_forge(LABEL, "model_list", _array((2,), _dtype("U1", "<", elsize=4096, flags=8), b"A" * 8)))
cli("pickle_label_float_itemsize_1", "memory", f"{REF} {SM}", "0000_label.pkl", uses=I,
    what="label pickle: scales a float64 array whose state claims 1-byte items",
    setup=_forge(LABEL, "scales", _array((2,), _dtype("f8", "<", elsize=1), b"\x00" * 16)))
cli("pickle_perturb_label_object", "memory", PERT, "0000_label.pkl", uses=D,
    what="label pickle with a forged object array, via catre perturb",
    setup=_forge(LABEL, "rotations", _obj((2, 3, 3), 0x01)))
cli("pickle_eval_dir_pred_scales", "memory", "eval nocs @inits", R1, uses=I,
    what="results pickle: pred_scales a forged object array, via catre eval nocs DIR",
    setup=_forge(RESULT, "pred_scales", _obj((2, 3), 0x05)))
cli("pickle_eval_file_gt_RTs_float_flags", "memory", f"eval nocs @{RESULT}", R1, uses=I,
    what="results pickle: gt_RTs float64 with the object flags, via catre eval nocs FILE",
    setup=_forge(RESULT, "gt_RTs", _array((2, 4, 4), _dtype("f8", "<", flags=63), OBJ8 * 32)))
cli("pickle_eval_scalar_object", "memory", "eval nocs @inits", R1, uses=I,
    what="results pickle: image_path a numpy scalar of a forged object dtype, via catre eval nocs",
    setup=_forge(RESULT, "image_path", _obj_scalar(0x01)))
cli("pickle_eval_compare_object", "memory", "eval nocs @inits --compare @other --labels A B", R1, uses=I,
    what="the --compare results set of catre eval nocs holds a forged object array",
    setup=_both(lambda c: shutil.copytree(c["inits"], c["other"]),
                _forge(f"other/{R1}.pkl", "pred_RTs", _obj((2, 4, 4), 0x09))))
cli("pickle_refine_init_dir_pred_RTs", "memory", f"{REF} {SM}", R1, uses=I,
    what="init results pickle: pred_RTs a forged object array, via catre refine --init DIR",
    setup=_forge(RESULT, "pred_RTs", _obj((2, 4, 4), 0x11)))
cli("pickle_refine_init_file_scores_scalar", "memory", f"{REF} {SM}".replace("@inits", f"@{RESULT}"), R1,
    uses=I, what="init results pickle given as a file: pred_scores a forged object scalar",
    setup=_forge(RESULT, "pred_scores", _obj_scalar(0x3D)))
cli("pickle_refine_init_masks_rle_object", "memory", f"{REF} {SM}", R1, uses=I,
    what="init results pickle: pred_masks_rle an object array (forged flags) instead of a list of dicts",
    setup=_forge(RESULT, "pred_masks_rle", _obj((2,), 0x01)))
cli("pickle_synth_models_object", "memory", f"{SYN} --models @mug_pts.pkl", "mug_pts.pkl",
    what="catre synth --models: a point-cloud pickle whose array is a forged object array",
    setup=_write("mug_pts.pkl", _dict_with({}, "mug_x", _obj((4, 3), 0x09))))
cli("pickle_synth_abs_scale_object", "memory", f"{SYN} --models @pts.pkl --abs-scale @scale.pkl",
    "scale.pkl", what="catre synth --abs-scale: the name -> size pickle holds a forged object scalar",
    setup=_both(_models_pkl, _write("scale.pkl", _dict_with({}, "mug_probe", _obj_scalar(0x01)))))
cli("pickle_refine_priors_object", "memory", f"{REF} {SM} --priors @pri.pkl", "pri.pkl", uses=I,
    what="catre refine --priors: a pickled dict whose mug prior is a forged object array",
    setup=_write("pri.pkl", _dict_with({}, "mug", _obj((64, 3), 0x05))))
cli("pickle_track_init_object", "memory", f"{TRK} --init @seq_inits {SM}", R1, uses=("seq", "seq_inits"),
    what="catre track --init DIR: a results pickle with a forged object array",
    setup=_forge(f"seq_inits/{R1}.pkl", "pred_RTs", _obj((2, 4, 4), 0x01)))
cli("pickle_eval_tracking_object", "memory", "eval tracking @trk", "results_scene_1_0001", uses=("trk",),
    what="catre eval tracking: one frame's results pickle holds a forged object array",
    setup=_forge("trk/results_scene_1_0001.pkl", "gt_RTs", _obj((2, 4, 4), 0x3D)))
cli("payload_label_refine", "memory", f"{REF} {SM}", "0000_label.pkl", uses=I,
    what="label pickle that runs `touch` when unpickled, via catre refine (the marker must not appear)",
    setup=_edit_pickle(LABEL, lambda d: d.update(size=_Payload())))
cli("payload_abs_scale", "memory", f"{SYN} --models @pts.pkl --abs-scale @evil.pkl", "evil.pkl",
    what="catre synth --abs-scale: a pickle that runs code",
    setup=_both(_models_pkl, _write("evil.pkl", pickle.dumps(_Payload()))))
cli("payload_priors_pkl", "memory", f"{REF} {SM} --priors @evil.pkl", "evil.pkl", uses=I,
    what="catre refine --priors: a pickle that runs code",
    setup=_write("evil.pkl", pickle.dumps({"mug": _Payload()})))
cli("payload_priors_npy", "memory", f"{REF} {SM} --priors @evil.npy", "evil.npy", uses=I,
    what="catre refine --priors: an .npy object array (a pickle inside) that runs code",
    setup=lambda c: np.save(c["evil.npy"], np.array([_Payload(), 1], dtype=object), allow_pickle=True))
cli("payload_priors_npz", "memory", f"{REF} {SM} --priors @evil.npz", "evil.npz", uses=I,
    what="catre refine --priors: an .npz whose mug entry is an object array that runs code",
    setup=lambda c: np.savez(c["evil.npz"], mug=np.array([_Payload(), 1], dtype=object)))


def _torch_payload(c: Ctx) -> None:
    import torch

    obj = torch.load(c["net.pt"], weights_only=True)
    obj["extra"] = _Payload()
    torch.save(obj, c["evil.pt"])


cli("payload_ckpt_export", "memory", "export --ckpt @evil.pt --out @e.pt2", "evil.pt", uses=NET,
    what="catre export --ckpt: a checkpoint that runs code when unpickled", setup=_torch_payload)
cli("payload_ckpt_refine", "memory", f"{REF} --ckpt @evil.pt", "evil.pt", uses=(*I, *NET),
    what="catre refine --ckpt: a checkpoint that runs code", setup=_torch_payload)
api("payload_ckpt_api", "memory", lambda c: _catre().Refiner.from_checkpoint(c["evil.pt"]), "evil.pt",
    uses=NET, what="Refiner.from_checkpoint of a checkpoint that runs code", setup=_torch_payload)

# ---------------------------------------------------------------------------- resource blow-ups
cli("alloc_label_bytearray_6gb", "resource", f"{REF} {SM}", "0000_label.pkl", uses=I,
    what="label pickle: a builtins.bytearray(6e9) call (a few bytes asking 6 GB), via catre refine",
    setup=_forge(LABEL, "rotations", _call(_g("builtins", "bytearray"), _BIG_INT)))
cli("alloc_results_bytearray_py2_name", "resource", "eval nocs @inits", R1, uses=I,
    what="results pickle: __builtin__.bytearray(6e9) (the Python-2 module name), via catre eval nocs",
    setup=_forge(RESULT, "pred_scores", _call(_g("__builtin__", "bytearray"), _BIG_INT)))
cli("alloc_results_bytes_6gb", "resource", "eval nocs @inits", R1, uses=I,
    what="results pickle: builtins.bytes(6e9), via catre eval nocs",
    setup=_forge(RESULT, "pred_scores", _call(_g("builtins", "bytes"), _BIG_INT)))
cli("alloc_bytearray8_synth_models", "resource", f"{SYN} --models @mug_pts.pkl", "mug_pts.pkl",
    what="catre synth --models: a BYTEARRAY8 opcode asking 6 GB (a 16-byte file)",
    setup=_write("mug_pts.pkl", b"\x80\x05\x96" + struct.pack("<Q", _BIG) + b"AAAA."))
cli("alloc_unicode8_priors", "resource", f"{REF} {SM} --priors @pri.pkl", "pri.pkl", uses=I,
    what="catre refine --priors: a BINUNICODE8 opcode asking 6 GB",
    setup=_write("pri.pkl", b"\x80\x04\x8d" + struct.pack("<Q", _BIG) + b"AAAA."))
cli("alloc_memo_index_perturb", "resource", PERT, "0000_label.pkl", uses=D,
    what="label pickle: a LONG_BINPUT memo index of 2^31 (the C unpickler grows its memo), via catre perturb",
    setup=_write(LABEL, b"\x80\x02Nr" + struct.pack("<I", 2**31 - 1) + b"."))
_FROZENSETS = (b"\x80\x02(" + b"".join(_i(k) for k in range(20000)) + b"lq\x00("
               + (_g("builtins", "frozenset") + b"h\x00\x85R") * 6000 + b"t.")
cli("alloc_frozenset_amplification", "resource", f"{REF} {SM}", "0000_label.pkl", uses=I,
    what="label pickle: one 20000-int list made into 6000 frozensets (a 160 kB file asking GBs)",
    setup=_write(LABEL, _FROZENSETS))
_ODICTS = (b"\x80\x02(" + b"".join(_tup(_i(k), _i(k)) for k in range(20000)) + b"lq\x00("
           + (_g("collections", "OrderedDict") + b"h\x00\x85R") * 4000 + b"t.")
cli("alloc_ordereddict_amplification", "resource", "eval nocs @inits", R1, uses=I,
    what="results pickle: one 20000-pair list made into 4000 OrderedDicts, via catre eval nocs",
    setup=_write(RESULT, _ODICTS))
cli("alloc_pickle_nested_100000", "resource", "eval nocs @inits", R1, uses=I,
    what="results pickle: lists nested 100000 deep, via catre eval nocs",
    setup=_write(RESULT, b"\x80\x02" + b"]" * 100000 + b"a" * 99999 + b"."))
cli("rle_init_json_refine", "resource", f"{REFJ} {SM}", "init.json", uses=J,
    what="init JSON: one segmentation RLE of 40000 x 40000, via catre refine",
    setup=_edit_entry(1, segmentation=_HUGE_RLE))
cli("rle_results_pickle_refine", "resource", f"{REF} {SM}", R1, uses=I,
    what="init results pickle: pred_masks_rle of 200000 x 20000, via catre refine",
    setup=_edit_pickle(RESULT, lambda d: d.update(pred_masks_rle=_WIDE_RLES)))
cli("rle_init_json_track", "resource", f"{TRK} --init @seq_init.json {SM}", "seq_init.json",
    uses=("seq", "seq_init.json"), what="catre track --init JSON with a 40000 x 40000 RLE",
    setup=_edit_entry(0, "seq_init.json", segmentation=_HUGE_RLE))
cli("png_bomb_depth_refine", "resource", f"{REF} {SM}", "0000_depth.png", uses=(*I, "depth_bomb.png"),
    what="a 16000 x 16000 16-bit depth PNG (512 MB decoded, 0.5 MB on disk) in a NOCS frame (catre refine)",
    setup=lambda c: shutil.copy(c["depth_bomb.png"], c["data/scene_1/0000_depth.png"]))
cli("png_bomb_mask_perturb", "resource", PERT, "0000_mask.png", uses=(*D, "mask_bomb.png"),
    what="a 16000 x 16000 mask PNG in a NOCS frame, via catre perturb",
    setup=lambda c: shutil.copy(c["mask_bomb.png"], c["data/scene_1/0000_mask.png"]))
_PLY = "ply\nformat binary_little_endian 1.0\nelement vertex 2000000000\nproperty float x\nproperty float y\n"
cli("ply_header_2e9_vertices", "resource", f"{BOPR} --random-weights --config catre_instance_256",
    "obj_000011.ply", uses=BOP, needs=("config:catre_instance_256",),
    what="BOP model PLY whose header declares 2e9 vertices (and holds none), via catre refine --format bop",
    setup=_write("bop/models/obj_000011.ply", _PLY + "property float z\nend_header\n"))
cli("cli_draws_1e9", "resource", f"{REF} {SM} --draws 1000000000", "draws", uses=I, timeout=60,
    what="catre refine --draws 1000000000")
api("api_iters_1e9", "resource", lambda c: refine(iters=10**9), "iters", timeout=30,
    what="Refiner.refine(iters=10**9): runs until the timeout unless refused")

# ---------------------------------------------------------------------------- writing over inputs
cli("export_onnx_existing_no_overwrite", "overwrite", "export --ckpt @net.pt --out @keep.onnx --format onnx",
    "--overwrite", uses=NET, what="catre export --format onnx onto an existing file without --overwrite",
    setup=_write("keep.onnx", b"keep me"))
cli("export_through_symlink_to_ckpt", "overwrite", "export --ckpt @net.pt --out @link.pt2 --overwrite",
    "link.pt2|net.pt", uses=NET, check=lambda c, r: None,
    what="catre export --overwrite onto a symlink to its own --ckpt: net.pt must stay as it was",
    setup=lambda c: os.symlink("net.pt", c["link.pt2"]))
cli("refine_out_is_init_dir", "overwrite", f"{REF} --method none --overwrite".replace("@out", "@inits"),
    "init",
    uses=I, what="catre refine --out = its --init directory, with --overwrite")
cli("refine_out_is_data_dir", "overwrite", f"{REF} --method none".replace("@out", "@data"), "data", uses=I,
    what="catre refine --out = its --data directory (results written into the data set)")
cli("perturb_out_is_data_dir", "overwrite", PERT.replace("@p", "@data"), "data", uses=D,
    what="catre perturb --out = its --data directory")
cli("perturb_json_over_meta", "overwrite",
    PERT.replace("@p", "@data/scene_1/0000_meta.txt") + " --format json",
    "0000_meta.txt", uses=D, what="catre perturb --format json --out one of its input files (no --overwrite)")
cli("eval_json_over_results", "overwrite", f"eval nocs @inits --json @{RESULT}", R1, uses=I,
    what="catre eval nocs --json onto one of the results pickles it reads")
cli("eval_markdown_over_results", "overwrite", f"eval nocs @inits --markdown @{RESULT}", R1, uses=I,
    what="catre eval nocs --markdown onto one of its input pickles")
cli("eval_tracking_json_over_results", "overwrite", "eval tracking @trk --json @trk/results_scene_1_0000.pkl",
    R1, uses=("trk",), what="catre eval tracking --json onto one of the results pickles it reads")
cli("refine_bop_over_init_csv", "overwrite",
    BOPR.replace("@bop_init.csv", "@x/results.csv").replace("@o", "@x") + " --overwrite --method none",
    "init",
    uses=BOP, what="catre refine --format bop --out DIR whose results.csv is its --init CSV, --overwrite",
    setup=lambda c: (c.p("x").mkdir(), shutil.copy(c["bop_init.csv"], c["x/results.csv"])))
cli("eval_bop_json_over_csv", "overwrite", f"{BOPE} --json @bop_init.csv", "bop_init.csv|json", uses=BOP,
    what="catre eval bop --json onto its results CSV")
cli("track_out_is_data_dir", "overwrite", f"{TRK} {SM}".replace("@o", "@seq"), "data|seq", uses=SEQ,
    what="catre track --out = its --data directory")
cli("perturb_existing_out_no_overwrite", "overwrite", PERT.replace("spd", "nocs").replace("@p", "@inits"),
    "--overwrite", uses=I, what="catre perturb --out holding another profile's results, no --overwrite")
cli("refine_existing_out_method_none", "overwrite", f"{REF} --method none".replace("@out", "@done"),
    "--overwrite|--resume", uses=I, what="catre refine --method none into an --out that holds results",
    setup=lambda c: shutil.copytree(c["inits"], c["done"]))

# ---------------------------------------------------------------------------- silent wrong results, API
api("api_R_complex_tensor", "silent_api", lambda c: refine(R=torch_tensor(R0, "complex64")), "R",
    what="Refiner.refine: R a complex64 torch tensor")
api("api_prior_bool", "silent_api", lambda c: refine(prior=np.ones((256, 3), bool)), "prior",
    what="Refiner.refine: prior a bool array")
api("api_points_uint16_mm", "silent_api", lambda c: refine(points=(P * 1000).astype(np.uint16)), "points",
    what="Refiner.refine: points uint16 millimetres, t and s in metres")
api("api_mask_stack_255_background", "silent_api", "masks", check=_same_as_bool_mask,
    fn=lambda c: refine_frame(masks=np.where(LABELS == 1, 1, 255).astype(np.uint8)[None], instance_ids=None),
    what="refine_frame: a (1, H, W) uint8 mask stack, object 1 and background 255 (nonzero everywhere)")
api("api_tracker_depth_uint8", "silent_api", lambda c: step(depth=np.full((H, W), 200, np.uint8)), "depth",
    what="Tracker.step: uint8 depth")
api("api_frame_depth_float_mm", "silent_api", lambda c: refine_frame(depth=DEPTH.astype(np.float32)), "depth",
    what="refine_frame: float depth in millimetres (float is metres: 700 m away); right: not claimed refined",
    check=_frame_not_claimed)
api("api_instance_model_3_distinct", "silent_api", "prior", needs=("config:catre_instance_256",),
    fn=lambda c: instance_refine(prior=np.repeat([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0.1]], 100, 0)),
    what="instance level: a 300-point model of 3 distinct points")
api("api_remove_plane_no", "silent_api", lambda c: refiner(remove_plane="no"), "remove_plane",
    what="Refiner(remove_plane='no')", check=_option_is("remove_plane", False))
api("api_fit_gate_string_false", "silent_api", lambda c: refiner(fit_gate="False"), "fit_gate",
    what="Refiner(fit_gate='False')", check=_option_is("fit_gate", False))
api("api_compile_no", "silent_api", lambda c: refiner(compile="no"), "compile",
    what="Refiner(compile='no')", check=_option_is("compile", False))
api("api_from_pretrained_blank", "silent_api", lambda c: _catre().Refiner.from_pretrained(" "),
    "pretrained|name", what="Refiner.from_pretrained(' ')", check=_never("' ' loaded a model"))
api("api_from_pretrained_false", "silent_api", lambda c: _catre().Refiner.from_pretrained(False),
    "pretrained|name", what="Refiner.from_pretrained(False)", check=_never("False loaded the default model"))
api("api_tracker_frame_bool", "silent_api", lambda c: step(True), "frame", what="Tracker.step(True, ...)")
api("api_tracker_frame_nan", "silent_api", lambda c: step(float("nan")), "frame",
    what="Tracker.step(nan, ...)")
api("api_chunk_size_bool", "silent_api", lambda c: refiner(chunk_size=True), "chunk_size",
    what="Refiner(chunk_size=True)", check=_never("chunk_size=True accepted"))
api("api_draws_fraction", "silent_api", lambda c: refiner(draws=2.5), "draws", what="Refiner(draws=2.5)")
api("api_s_one_value", "silent_api", lambda c: refine(s=np.array([0.1])), "s",
    what="Refiner.refine: s with one value instead of three")
api("api_points_transposed", "silent_api", lambda c: refine(points=P[:3].T.copy()), "points",
    what="Refiner.refine: points (3, N) transposed with N = 3", check=_never("a (3, 3) cloud accepted"))
api("api_prior_unnormalised", "silent_api", lambda c: refine(prior=MODEL[:256] * 100), "prior",
    what="Refiner.refine: a prior 10 units wide (not normalised to a unit box)")
api("api_points_list_one_short", "silent_api", "points",
    fn=lambda c: refine(points=[P, P[:2]], R=np.stack([R0] * 2), t=np.stack([T0] * 2), s=np.stack([S0] * 2)),
    what="Refiner.refine: a list of two clouds, the second of 2 points")
api("api_prior_list_unknown", "silent_api", "chair", what="Refiner.refine: prior ['mug', 'chair']",
    fn=lambda c: refine(points=np.stack([P] * 2), prior=["mug", "chair"], R=np.stack([R0] * 2),
                        t=np.stack([T0] * 2), s=np.stack([S0] * 2)))
api("api_frame_K_of_another_image", "silent_api", "K|depth|size",
    fn=lambda c: refine_frame(K=__import__("catre.data.camera", fromlist=["REAL275"]).REAL275),
    what="refine_frame: K an Intrinsics of 640 x 480 with an 80 x 60 depth",
    check=_never("the K of another image size accepted"))
api("api_tracker_motion_typo", "silent_api", lambda c: _catre().Tracker(ref(), motion="cam"), "motion",
    what="Tracker(motion='cam')")
api("api_tracker_mask_wrong_shape", "silent_api", lambda c: step(masks={1: np.ones((10, 10), bool)}), "mask",
    what="Tracker.step: a mask of another size than the depth")

# ---------------------------------------------------------------------------- silent wrong results, files
cli("label_class_ids_fraction_perturb", "silent_files", PERT, "class_ids", uses=D,
    what="label pickle: class_ids [5.6, 2.0], via catre perturb",
    setup=_edit_pickle(LABEL, lambda d: d.update(class_ids=np.array([5.6, 2.0]))))
cli("label_class_id_9_refine", "silent_files", f"{REF} {SM}", "class_id", uses=I,
    what="label pickle: class id 9 (no such category), via catre refine",
    setup=_edit_pickle(LABEL, lambda d: d.update(class_ids=[9, d["class_ids"][1]])))
cli("init_json_mug_handle_2", "silent_files", f"{REFJ} {SM}", "mug_handle", uses=J,
    what="init JSON: mug_handle 2, via catre refine", setup=_edit_entry(1, mug_handle=2))
cli("init_json_mug_handle_yes_track", "silent_files", f"{TRK} --init @seq_init.json {SM}", "mug_handle",
    uses=("seq", "seq_init.json"), what="catre track --init JSON: mug_handle 'yes'",
    setup=_edit_entry(0, "seq_init.json", mug_handle="yes"))
cli("results_scores_inf_method_none", "silent_files", f"{REF} --method none", "pred_scores", uses=I,
    what="init results pickle: pred_scores [inf, 0.8], via catre refine --method none; right: finite scores",
    setup=_edit_pickle(RESULT, lambda d: d.update(pred_scores=np.array([np.inf, 0.8], np.float32))),
    check=_scores_finite)
cli("results_scores_neg_inf_eval", "silent_files", "eval nocs @inits", "pred_scores", uses=I,
    what="results pickle: pred_scores [-inf, 0.8], via catre eval nocs",
    setup=_edit_pickle(RESULT, lambda d: d.update(pred_scores=np.array([-np.inf, 0.8], np.float32))),
    check=_never("evaluated with an -inf score"))
cli("bop_csv_metres_eval", "silent_files", BOPE, ("bop_init.csv", "metres|millimetres"), uses=BOP,
    what="catre eval bop of a BOP19 CSV whose t is in metres", setup=_csv_to_metres,
    check=_never("scored a CSV in metres"))
cli("eval_compare_disjoint_frames", "silent_files", "eval nocs @inits --compare @multi_inits --labels A B",
    "frame|compare", uses=("inits", "multi_inits"), check=_says("frame"),
    what="catre eval nocs --compare a results set of other frames (none in common); success must say so",
    setup=lambda c: [p.unlink() for p in c.p("multi_inits").glob("results_scene_1_*.pkl")])
cli("eval_compare_other_ground_truth", "silent_files", "eval nocs @inits --compare @multi_inits --labels A B",
    "gt|ground truth|frame", uses=("inits", "multi_inits"), check=_says("gt|ground truth"),
    what="catre eval nocs --compare: one frame id in both sets, different ground truth (another data set)",
    setup=lambda c: [p.unlink() for p in c.p("multi_inits").glob("*.pkl") if p.name != f"{R1}.pkl"])
cli("eval_tracking_last_frame_missing", "silent_files", "eval tracking @trk",
    "0003|missing|partial|incomplete",
    uses=("trk",), check=_says("0003|missing|partial|incomplete|killed"),
    what="catre eval tracking of a track folder whose last frame file is gone; success must say so",
    setup=lambda c: c.p("trk/results_scene_1_0003.pkl").unlink())
cli("eval_tracking_middle_frame_missing", "silent_files", "eval tracking @trk", "0001|missing|gap|partial",
    uses=("trk",), check=_says("0001|missing|gap|partial"),
    what="catre eval tracking of a track folder missing a frame in the middle; success must say so",
    setup=lambda c: c.p("trk/results_scene_1_0001.pkl").unlink())
_SYNTH1 = "synth --out @data --scenes 1 --frames 1 --min-objects 2 --max-objects 2 --no-progress"
cli("synth_rewrite_other_seed", "silent_files", f"{_SYNTH1} --seed 6", "seed|--overwrite|exists|another",
    uses=D,
    what="catre synth into a finished synth folder with another --seed")
cli("synth_rewrite_other_camera", "silent_files", f"{_SYNTH1} --seed 5 --camera camera25",
    "camera|--overwrite|exists|another", uses=D,
    what="catre synth into a finished synth folder, another --camera")
cli("init_json_pose_scaled", "silent_files", f"{REFJ} {SM}", "pose_est|rotation", uses=J,
    what="init JSON: every pose_est holds s * R (the NOCS sRT convention) instead of R",
    setup=_edit_json("init.json", _scaled_pose), check=_says("pose_est|rotation"))
cli("results_pred_RTs_mm", "silent_files", f"{REF} {SM}", "millimetre|pred_RTs", uses=I,
    what="init results pickle: pred_RTs translations in millimetres; success must say so",
    check=_says("millimetre"),
    setup=_edit_pickle(RESULT, lambda d: d["pred_RTs"][:, :3, 3].__imul__(1000)))
cli("results_pred_scales_mm", "silent_files", f"{REF} --method none", "millimetre|pred_scales|size", uses=I,
    what="init results pickle: pred_scales in millimetres, via catre refine --method none",
    setup=_edit_pickle(RESULT, lambda d: d.update(pred_scales=d["pred_scales"] * 1000)),
    check=_says("millimetre|pred_scales|size"))
cli("init_json_frame_ids_unmatched", "silent_files", f"{REFJ} {SM}", "init.json|frame", uses=J,
    what="init JSON keyed 'scene_1_0000' (no frame of the data set matches)",
    setup=_edit_json("init.json", lambda o: {k.replace("/", "_"): v for k, v in o.items()}))
cli("init_json_extra_frame", "silent_files", f"{REFJ} {SM}", "scene_9", uses=J, check=_says("scene_9"),
    what="init JSON with an entry for a frame the data set lacks; success must name it",
    setup=_edit_json("init.json", lambda o: o.update({"scene_9/0000": _first_frame(o)})))
cli("perturb_split_unknown_frame", "silent_files", f"{PERT} --split @split.txt", "scene_7", uses=D,
    what="catre perturb --split listing a frame that does not exist; success must name it",
    setup=_write("split.txt", "scene_1/0000\nscene_7/0000\n"), check=_says("scene_7"))
cli("refine_resume_after_other_method", "silent_files", f"{REF} {SM} --resume", "--resume|method", uses=I,
    what="catre refine --resume into an --out written by --method none (the methods mixed)",
    setup=_resume_other_method, check=_never("the --method none results were kept as CATRE results"))
cli("bop_csv_obj_id_without_model", "silent_files", f"{BOPR} --method none", "obj_id|77", uses=BOP,
    what="BOP CSV rows of obj_id 77, which models_info.json lacks (--method none); success must name it",
    setup=_replace_text("bop_init.csv", ",11,", ",77,"), check=_says("77"))
cli("results_pred_class_0_eval", "silent_files", "eval nocs @inits", "class", uses=I,
    what="results pickle: pred_class_ids 0 (background), via catre eval nocs",
    setup=_edit_pickle(RESULT, lambda d: d.update(pred_class_ids=np.zeros_like(d["pred_class_ids"]))),
    check=_never("class-0 predictions evaluated"))

# ---------------------------------------------------------------------------- tracebacks
cli("init_json_obj_id_1e400_cli", "traceback", f"{REFJ} {SM}", "obj_id", uses=J,
    what="init JSON: obj_id 1e400, via catre refine",
    setup=_replace_text("init.json", '"obj_id": ', '"obj_id": 1e400, "x": '))
_INST = "--random-weights --config catre_instance_256"
cli("bop_gt_obj_id_1e400_refine", "traceback", f"{BOPR} --method none", "obj_id", uses=BOP,
    what="BOP scene_gt.json: obj_id 1e400, via catre refine --format bop",
    setup=_replace_text(GT, '"obj_id": 1', '"obj_id": 1e400, "x": 1'))
cli("bop_gt_obj_id_1e400_perturb", "traceback",
    "perturb --data @bop/test --format bop --profile posecnn --models @bop/models --out @p.csv --no-progress",
    "obj_id", uses=("bop",), what="BOP scene_gt.json: obj_id 1e400, via catre perturb --format bop",
    setup=_replace_text(GT, '"obj_id": 1', '"obj_id": 1e400, "x": 1'))
cli("init_json_deep_cli", "traceback", f"{REFJ} {SM}", "init.json", uses=J,
    what="init JSON nested 100000 deep, via catre refine", setup=_write("init.json", _deep_json()))
cli("intrinsics_json_deep_refine", "traceback", f"{REF} {SM}", "intrinsics", uses=I,
    what="the data set's intrinsics.json nested 100000 deep, via catre refine",
    setup=_write("data/intrinsics.json", _deep_json()))
_BOPA = BOPE.replace("--add --no-ar", "--errors mssd mspd")
cli("bop_targets_deep_eval", "traceback", f"{_BOPA} --targets @t.json", "t.json", uses=BOP,
    what="catre eval bop --targets: a JSON nested 100000 deep", setup=_write("t.json", _deep_json()))
cli("bop_camera_deep_refine", "traceback", f"{BOPR} --method none", "scene_camera", uses=BOP,
    what="BOP scene_camera.json nested 100000 deep, via catre refine --format bop",
    setup=_write("bop/test/000001/scene_camera.json", _deep_json()))
cli("export_into_proc", "traceback", "export --ckpt @net.pt --out /proc/catre_probe/s.pt2",
    "/proc/catre_probe",
    uses=NET, what="catre export --out under /proc (not writable, even for root)")
cli("export_onnx_into_proc", "traceback", "export --ckpt @net.pt --out /proc/catre_probe.onnx",
    "/proc/catre_probe", uses=NET, what="catre export --out an .onnx file in /proc")
cli("eval_json_into_proc", "traceback", "eval nocs @inits --json /proc/catre_probe.json", "/proc/catre_probe",
    uses=I, what="catre eval nocs --json into /proc")
cli("ckpt_config_1e12_refine", "traceback", f"{REF} --ckpt @big.pt", "big.pt", uses=(*I, "big.pt"),
    what="catre refine --ckpt whose config asks n_obs 10^12")
cli("ckpt_config_1e12_bench", "traceback", "bench --ckpt @big.pt --batches 0 --no-train --json @b.json",
    "big.pt", uses=("big.pt",),
    what="catre bench --ckpt whose config asks n_obs 10^12 (--batches 0: no timing)")
api("ckpt_config_1e12_api", "traceback", lambda c: _catre().Refiner.from_checkpoint(c["big.pt"]), "big.pt",
    uses=("big.pt",), what="Refiner.from_checkpoint of a checkpoint whose config asks n_obs 10^12")
for _name, _ov, _w in (("train_override_not_a_section", "optim.lr.x=1", "optim.lr"),
                       ("train_override_section_scalar", "model=3", "model"),
                       ("train_override_undefined_alias", "optim.lr=*nope", "optim.lr"),
                       ("train_override_empty_key", "=3", "=3")):
    cli(_name, "traceback", f"train synth_cpu {_ov} --out @tr --max-minutes 0.05", _w, timeout=60,
        what=f"catre train synth_cpu {_ov!r}")
cli("ctrl_c_refine_real_signal", "traceback", f"{REFM} --random-weights", "interrupted", interrupt=1.5,
    keep_new=True, uses=("multi", "multi_inits"), check=_never("finished before the interrupt"),
    what="a real SIGINT 1.5 s into catre refine of 6 frames: a message, no traceback")
cli("ctrl_c_synth", "traceback", "synth --out @s --scenes 30 --no-progress", "interrupted", interrupt=3.0,
    keep_new=True, check=_never("finished before the interrupt"),
    what="a real SIGINT 3 s into catre synth of 30 scenes")
cli("ctrl_c_track", "traceback", "track --data @seq_long --out @o --no-progress --random-weights",
    "interrupted", interrupt=1.5, keep_new=True, uses=("seq_long",),
    check=_never("finished before the interrupt"), what="a real SIGINT 1.5 s into catre track of 40 frames")
cli("bop_models_info_diameter_text", "traceback", f"{BOPR} {_INST}", "diameter", uses=BOP,
    needs=("config:catre_instance_256",),
    what="BOP models_info.json: diameter 'big', via catre refine --format bop",
    setup=_edit_json("bop/models/models_info.json", _each_value(lambda v: v.update(diameter="big"))))
cli("bop_gt_cam_R_8_numbers", "traceback", f"{BOPR} --method none", "cam_R_m2c", uses=BOP,
    what="BOP scene_gt.json: cam_R_m2c of 8 numbers, via catre refine --format bop",
    setup=_edit_json(GT, _each_value(lambda im: [g.update(cam_R_m2c=g["cam_R_m2c"][:8]) for g in im])))
cli("meta_txt_garbage_line", "traceback", f"{REF} {SM}", "meta", uses=I,
    what="NOCS meta.txt with a line 'x y'",
    setup=_write("data/scene_1/0000_meta.txt", "x y\n"))
cli("mask_png_missing", "traceback", f"{REF} {SM}", "mask", uses=I, what="a NOCS frame without its mask PNG",
    setup=lambda c: c.p("data/scene_1/0000_mask.png").unlink())
cli("intrinsics_fx_negative", "traceback", f"{REF} {SM}", "fx|intrinsics", uses=I,
    what="intrinsics.json with fx -600",
    setup=_edit_json("data/intrinsics.json", lambda d: d.update(fx=-600.0)))
cli("label_without_rotations", "traceback", f"{REF} {SM}", "rotations", uses=I,
    what="label pickle without its rotations key", setup=_edit_pickle(LABEL, lambda d: d.pop("rotations")))
cli("results_pred_RTs_3x4", "traceback", f"{REF} {SM}", "pred_RTs", uses=I,
    what="init results pickle: pred_RTs of shape (2, 3, 4)",
    setup=_edit_pickle(RESULT, lambda d: d.update(pred_RTs=d["pred_RTs"][:, :3])))
cli("synth_models_garbage_obj", "traceback", f"{SYN} --models @junk.obj --model-category mug", "junk.obj",
    what="catre synth --models a text file that is not a mesh", setup=_write("junk.obj", "not a mesh\n" * 10))
cli("synth_models_category_chair", "traceback",
    f"{SYN} --models @bop/models/obj_000011.ply --model-category chair",
    "chair", uses=("bop",), what="catre synth --models a mesh with --model-category chair")
cli("eval_plot_dir_is_file", "traceback", "eval nocs @inits --plot-dir @afile", "plot|afile", uses=I,
    what="catre eval nocs --plot-dir onto a file", setup=_write("afile", "x"))
cli("results_pickle_a_tuple", "traceback", f"eval nocs @{RESULT}", R1, uses=I,
    what="a results pickle holding a tuple, via catre eval nocs FILE",
    setup=lambda c: _dump(c[RESULT], (1, 2)))
cli("init_json_a_list", "traceback", f"{REFJ} {SM}", "init.json", uses=J, what="init JSON holding a list",
    setup=_write("init.json", "[1, 2, 3]"))
cli("bop_csv_missing_column", "traceback", f"{BOPR} --method none", "bop_init.csv", uses=BOP,
    what="BOP19 CSV without its time column, via catre refine --format bop", setup=_csv_drop_time)
cli("depth_png_truncated", "traceback", f"{REF} {SM}", "depth", uses=I, what="a NOCS depth PNG cut in half",
    setup=_truncate("data/scene_1/0000_depth.png"))

# ---------------------------------------------------------------------------- unclear errors
api("api_t_bf16", "unclear", lambda c: refine(t=torch_tensor(T0, "bfloat16")), "t", check=_pose_ok,
    what="Refiner.refine: t a bf16 tensor (a right result is fine too)")
api("api_s_bf16", "unclear", lambda c: refine(s=torch_tensor(S0, "bfloat16")), "s", check=_pose_ok,
    what="Refiner.refine: s a bf16 tensor (a right result is fine too)")
api("api_prior_bf16", "unclear", lambda c: refine(prior=torch_tensor(MODEL[:256] * 8, "bfloat16")), "prior",
    check=_pose_ok, what="Refiner.refine: prior a bf16 tensor (a right result is fine too)")
api("api_R_ragged", "unclear", lambda c: refine(R=[[1.0, 0, 0], [0, 1.0], [0, 0, 1.0]]), "R",
    what="Refiner.refine: R a ragged nested list")
api("api_s_ragged", "unclear", lambda c: refine(s=[0.1, [0.1, 0.1]]), "s", what="Refiner.refine: s ragged")
api("api_iters_bool", "unclear", lambda c: refine(iters=True), "iters", what="Refiner.refine(iters=True)",
    check=_never("iters=True ran"))
api("api_iters_complex", "unclear", lambda c: refine(iters=4 + 0j), "iters",
    what="Refiner.refine(iters=4+0j)")
api("api_instance_ids_none", "unclear", lambda c: refine_frame(instance_ids=[None]), "instance_ids",
    what="refine_frame(instance_ids=[None])")
api("api_instance_ids_bare_int", "unclear", lambda c: refine_frame(instance_ids=1), "instance_ids",
    what="refine_frame(instance_ids=1) (not a sequence)")
for _v, _n in ((-3, "negative"), (2.5, "fraction"), (None, "none")):
    api(f"api_object_seeds_{_n}", "unclear", lambda c, v=_v: refine_frame(object_seeds=[v]), "object_seeds",
        what=f"refine_frame(object_seeds=[{_v!r}])")
api("api_chunk_size_fraction", "unclear", lambda c: refiner(chunk_size=8.5), "chunk_size",
    what="Refiner(chunk_size=8.5)")
api("api_chunk_size_negative", "unclear", lambda c: refiner(chunk_size=-4), "chunk_size",
    what="Refiner(chunk_size=-4)")
api("api_seed_fraction", "unclear", lambda c: refiner(seed=1.5), "seed", what="Refiner(seed=1.5)")
api("api_seed_string", "unclear", lambda c: refiner(seed="0"), "seed", what="Refiner(seed='0')")
api("api_instance_models_4_for_2", "unclear", "prior", needs=("config:catre_instance_256",),
    fn=lambda c: instance_refine(points=np.stack([P] * 2), prior=np.stack([MODEL] * 4), R=np.stack([R0] * 2),
                                 t=np.stack([T0] * 2)), what="instance level: 4 models for 2 poses")
for _mode in ("L", "P", "1"):
    cli(f"depth_png_mode_{_mode}", "unclear", f"{REF} {SM}", "0000_depth.png", uses=I,
        what=f"a NOCS depth PNG of Pillow mode {_mode!r} (8 bits, not a depth map), via catre refine",
        setup=_png("data/scene_1/0000_depth.png", _mode), check=_never("an 8-bit image was read as depth"))
cli("label_bboxes_inverted", "unclear", f"{REF} {SM}", "bboxes", uses=I,
    what="label pickle: bboxes with y1 > y2",
    setup=_edit_pickle(LABEL, lambda d: d.update(bboxes=d["bboxes"][:, [2, 3, 0, 1]])),
    check=_says("bboxes"))
run("two_synth_one_folder", "unclear", concurrent("synth --out @shared --scenes 1 --seed 1 --no-progress",
    "synth --out @shared --scenes 1 --seed 2 --no-progress"), "shared|in use|lock|another|already",
    needs=("synth",), check=_never("both exited 0 (one folder, two seeds)"),
    what="two catre synth of different seeds into one folder at once: one must refuse, naming it")
run("two_refine_one_out", "unclear", concurrent(f"{REF} --method none".replace("@out", "@shared"),
    f"{REF} --method icp".replace("@out", "@shared")), "shared|in use|lock|another|already|exists", uses=I,
    needs=("refine --method",), check=_never("both exited 0 (one --out, two methods)"),
    what="catre refine --method none and --method icp into one --out at once")
run("two_perturb_one_out", "unclear", concurrent(PERT.replace("@p", "@shared"),
    PERT.replace("@p", "@shared").replace("spd", "nocs")), "shared|in use|lock|another|already|exists",
    uses=D,
    needs=("perturb",), check=_never("both exited 0 (one --out, two profiles)"),
    what="catre perturb spd and nocs into one --out at once")
for _name, _extra, _w in (
    ("early_exit_nan", "--early-exit nan 0.1", "early"),
    ("draws_zero", "--draws 0", "draws"),
    ("rot_iters_negative", "--rot-iters camera=-1", "rot-iters|rot_iters"),
    ("rot_iters_unknown_category", "--rot-iters chair=2", "chair"),
    ("seed_negative_refine", "--seed -1", "seed"),
    ("vis_negative", "--vis -1", "vis"),
    ("icp_max_iter_zero", "--method icp --icp-max-iter 0", "max-iter|max_iter"),
    ("icp_max_distance_nan", "--method icp --icp-max-distance nan", "max-distance|max_distance"),
):
    model = "" if "icp" in _extra else SM
    cli(f"cli_{_name}", "unclear", f"{REF} {model} {_extra}", _w, uses=I, what=f"catre refine {_extra}")
cli("cli_track_min_points_negative", "unclear", f"{TRK} {SM} --min-points -5", "min-points|min_points",
    uses=SEQ,
    what="catre track --min-points -5")
cli("cli_track_max_step_nan", "unclear", f"{TRK} {SM} --max-step nan", "max-step|max_step", uses=SEQ,
    what="catre track --max-step nan")
cli("cli_perturb_multiplier_nan", "unclear", f"{PERT} --multiplier nan", "multiplier", uses=D,
    what="catre perturb --multiplier nan")
cli("cli_perturb_seed_negative", "unclear", f"{PERT} --seed -1", "seed", uses=D,
    what="catre perturb --seed -1")
cli("cli_synth_fps_zero", "unclear", f"{SYN} --frames 2 --sequence --fps 0", "fps",
    what="catre synth --fps 0")
cli("cli_synth_frames_zero", "unclear", f"{SYN} --frames 0", "frames", what="catre synth --frames 0")
cli("cli_synth_seed_negative", "unclear", f"{SYN} --seed -1", "seed", what="catre synth --seed -1")
cli("cli_synth_model_prob_1_5", "unclear", f"{SYN} --models @pts.pkl --model-prob 1.5",
    "model-prob|model_prob",
    setup=_models_pkl, what="catre synth --model-prob 1.5")
cli("cli_demo_scene_negative", "unclear", f"demo --scene -1 --out @d.png {SM}", "scene",
    what="catre demo --scene -1")
cli("cli_demo_seed_negative", "unclear", f"demo --seed -5 --out @d.png {SM}", "seed",
    what="catre demo --seed -5")
cli("cli_bench_device_cuda", "unclear", f"bench {SM} --device cuda --batches 1 --no-train --json @b.json",
    "cuda",
    what="catre bench --device cuda on a machine without CUDA")

# ---------------------------------------------------------------------------- one bad object
_PO = dict(check=_per_object(), per_object=True)
cli("one_reflection_init_json_icp", "one_bad", f"{REFJ} --method icp", uses=J, **_PO,
    what="init JSON: the second entry's pose a reflection, via catre refine --method icp",
    setup=_reflect_entry(1, "init.json"))
cli("one_reflection_results_pickle", "one_bad", f"{REF}", uses=I, **_PO,
    what="init results pickle: pred_RTs[1] a reflection, via catre refine --init DIR",
    setup=_edit_pickle(RESULT, _reflect_pred(1)))
cli("one_nan_t_results_pickle", "one_bad", f"{REF} --method icp", uses=I, **_PO,
    what="init results pickle: pred_RTs[0] translation NaN, via catre refine --method icp",
    setup=_edit_pickle(RESULT, _set("pred_RTs", (0, 0, 3), np.nan)))
cli("one_nan_scale_results_pickle", "one_bad", f"{REF}", uses=I, **_PO,
    what="init results pickle: pred_scales[1] NaN, via catre refine",
    setup=_edit_pickle(RESULT, _set("pred_scales", (1, 1), np.nan)))
cli("one_12m_size_init_json", "one_bad", f"{REFJ} --method icp", uses=J, **_PO,
    what="init JSON: one entry's scale_est 12 m, via catre refine --method icp",
    setup=_edit_entry(0, scale_est=[12.0, 12.0, 12.0]))
cli("one_zero_size_results_pickle", "one_bad", f"{REF}", uses=I, **_PO,
    what="init results pickle: pred_scales[1] all zero, via catre refine",
    setup=_edit_pickle(RESULT, _set("pred_scales", (1,), 0.0)))
cli("one_inf_t_init_json", "one_bad", f"{REFJ}", uses=J, **_PO,
    what="init JSON: one pose_est translation 1e400 (inf), via catre refine",
    setup=_both(_edit_entry(1, pose_est=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, "INF"]]),
                _replace_text("init.json", '"INF"', "1e400")))
cli("one_reflection_track_init", "one_bad", f"{TRK} --init @seq_init.json",
    uses=("seq", "seq_init.json"),
    what="catre track --init JSON: frame 0's second entry a reflection (the first must still be tracked)",
    setup=_reflect_entry(1, "seq_init.json"),
    check=_tracked_first("o"), per_object=True)
cli("one_reflection_bop_csv", "one_bad", f"{BOPR} --method icp", uses=BOP, setup=_csv_reflect_row,
    check=_csv_rows, per_object=True,
    what="BOP19 CSV: one row's R a reflection, via catre refine --format bop --method icp")
cli("one_broken_label_among_six_frames", "one_bad", f"{REFM} --method none", uses=("multi", "multi_inits"),
    what="6 frames, one label pickle truncated: the other 5 written and the broken one named",
    setup=_write("multi/scene_2/0001_label.pkl", b"\x80\x02}q"), check=_five_frames, per_object=True)
api("one_nan_init_tracker", "one_bad", "2|inits", check=_tracked_key(1),
    fn=lambda c: step(masks={1: LABELS == 1, 2: LABELS == 1}, categories={1: "mug", 2: "mug"},
                      inits={1: (R0, T0, S0), 2: (R0, T0 * np.nan, S0)}),
    what="Tracker.step: object 2's init NaN; a refusal naming it, or object 1 tracked and 2 not")

# ---------------------------------------------------------------------------- first use
cli("perturb_refusal_names_overwrite", "first_use", PERT.replace("@p", "@inits"), "--overwrite", uses=I,
    what="catre perturb into its own earlier output: the refusal says --overwrite")
cli("perturb_bop_without_models", "first_use",
    "perturb --data @bop/test --format bop --profile posecnn --out @p.csv --no-progress", "--models",
    uses=("bop",),
    what="catre perturb --format bop without --models")
cli("refine_names_unrefined_object", "first_use", f"{REFJ} {SM}", uses=J, check=_names_failed_object,
    what="init JSON: one entry's mask empty: the end-of-run report names that object's frame",
    setup=_edit_entry(1, segmentation={"size": [480, 640], "counts": [480 * 640]}))
cli("refine_all_broken_speed_line", "first_use", f"{REF} {SM}", "0000_label.pkl|broken", uses=I,
    what="every frame broken (label pickle empty): refused naming it, and no 'nan objects/s' speed line",
    setup=_write(LABEL, b""), check=_never("exit 0 with nothing refined"), extra=_no_nan_speed)
cli("icp_plane_speed_line", "first_use", f"{REF} --method icp --icp-method plane", uses=I,
    what="catre refine --method icp --icp-method plane: the speed line describes no network",
    check=_speed_line(("iterations", "fp32", "bf16")))
cli("track_speed_line_none", "first_use", f"{TRK} {SM}", uses=SEQ, check=_speed_line(("None",)),
    what="catre track: the speed line prints no Python None")
cli("help_baseline_vs_refine_method", "first_use", "--help", check=_top_help, auto_needs=False,
    what="catre --help: baseline absent, or pointing to catre refine --method")
cli("baseline_none_points_to_refine", "first_use", "baseline none --init @inits --out @b", "refine --method",
    uses=I, check=_says("refine --method"), auto_needs=False,
    what="catre baseline none: refused with a pointer to catre refine --method (or it says so)")
api("every_command_has_a_description", "first_use", _no_description, check=_empty_list,
    what="every sub-command's --help has a description")
api("every_option_has_help", "first_use", _no_option_help, check=_empty_list,
    what="every option of every command has help text")
cli("eval_without_protocol", "first_use", "eval", "nocs", check=_says("nocs"),
    what="catre eval without a protocol: lists nocs / bop / tracking")
cli("eval_labels_without_compare", "first_use", "eval nocs @inits --labels A B", "--compare", uses=I,
    check=_says("--compare"), what="catre eval nocs --labels without --compare: refused, or a note")
cli("refine_resume_and_overwrite", "first_use", f"{REF} --method none --resume --overwrite",
    ("--resume", "--overwrite"), uses=I, check=_never("both accepted"),
    what="catre refine --resume --overwrite")
cli("synth_moving_without_sequence", "first_use", f"{SYN} --moving-objects", "--sequence",
    check=_never("--moving-objects ignored"), what="catre synth --moving-objects without --sequence")
cli("synth_model_category_without_models", "first_use", f"{SYN} --model-category mug", "--models",
    check=_never("--model-category ignored"), what="catre synth --model-category without --models")
cli("track_paper_gate_init", "first_use", f"{TRK} {SM} --preset paper --gate-init", "gate", uses=SEQ,
    check=_never("--gate-init accepted without a fit gate"), what="catre track --preset paper --gate-init")
# fmt: on


# ============================================================================ running a case
def _redirect(prefix: Path) -> None:
    for fd, suffix in ((1, ".out"), (2, ".err")):
        f = os.open(f"{prefix}{suffix}", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(f, fd)
        os.close(f)


def _main(argv: list[str]) -> int:
    """``python -m catre.cli.main ARGV`` in this process: an escaping exception prints a traceback."""
    from catre.cli.main import main

    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if exc.code is not None and not isinstance(exc.code, int):
            print(exc.code, file=sys.stderr)
    except BaseException:
        traceback.print_exc()
        rc = 1
    sys.stdout.flush()
    sys.stderr.flush()
    return int(rc or 0)


def _snapshot(d: Path) -> dict[str, str]:
    out = {}
    for root, _, files in os.walk(d):
        for n in files:
            p = Path(root) / n
            try:
                out[str(p.relative_to(d))] = hashlib.sha256(p.read_bytes()).hexdigest()
            except OSError:
                out[str(p.relative_to(d))] = "unreadable"
    return out


def _message(err: str, out: str, words: tuple[str, ...]) -> tuple[str, str]:
    """``(text, line)`` of a refusal: the text its words are looked for in, and the line to show.

    The ``catre CMD: error:`` line (with what follows it) when there is one; else the whole
    output (a run refused by its exit status, e.g. every frame skipped as broken)."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    at = next(
        (k for k in range(len(lines) - 1, -1, -1) if ": error:" in lines[k] or "interrupted" in lines[k]),
        None,
    )
    if at is not None:
        text = "\n".join(lines[at:])
        return text, text
    every = [ln.strip() for ln in (err + "\n" + out).splitlines() if ln.strip()]
    keys = ("error", "skipped", "refused", "cannot", "must")
    show = next((ln for ln in every if words and _names(words, ln)), None)
    show = show or next(
        (ln for ln in every if any(k in ln.lower() for k in keys)), every[-1] if every else ""
    )
    return "\n".join(every), show


def _exception_line(err: str) -> str:
    """The ``Type: message`` line that ends the last traceback of ``err``."""
    exc = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Interrupt|Exit|Warning)\b")
    lines = [ln for ln in err.splitlines() if exc.match(ln)]
    return lines[-1] if lines else _last(err)


def _names(words: tuple[str, ...], msg: str) -> bool:
    """Whether ``msg`` holds every word ("a|b": either); in any case, but a word of one or two
    letters ("R", "t", "K") only as a word of its own and in its case."""

    def has(a: str) -> bool:
        if len(a) <= 2:
            return re.search(rf"(?<![\w-]){re.escape(a)}(?!\w)", msg) is not None
        return a.lower() in msg.lower()

    return all(any(has(a) for a in w.split("|")) for w in words)


def _judge(case: Case, c: Ctx, r: Run) -> tuple[str, str]:
    """The outcome of a call that returned (a crash or a timeout is the parent's to see)."""
    if case.kind in ("cli", "run"):
        text = r.err + r.out
        if any(s in text for s in MEMORY_SIGNS):
            line = next(ln for ln in text.splitlines()[::-1] if any(s in ln for s in MEMORY_SIGNS))
            return "blowup", line.strip()
        if "Traceback (most recent call last)" in r.err:
            return "traceback", _exception_line(r.err)
        refused = r.rc != 0
        text, msg = _message(r.err, r.out, case.words)
    else:
        refused = r.exc is not None
        text = msg = f"{type(r.exc).__name__}: {r.exc}" if refused else repr(r.value)[:200]
        if isinstance(r.exc, MemoryError) or (refused and any(s in msg for s in MEMORY_SIGNS)):
            return "blowup", msg
        if refused and not isinstance(r.exc, ValueError):
            return "unclear", msg
    if refused:
        outcome = "refused" if case.per_object else ("ok" if _names(case.words, text) else "unclear")
    elif case.check is None:
        outcome, msg = "silent", f"accepted: {_last(r.out) or msg}"
    else:
        wrong = case.check(c, r)
        if wrong is None:
            outcome, msg = "ok", _last(r.out) or msg
        else:
            outcome, msg = wrong if isinstance(wrong, tuple) else ("silent", wrong)
    if outcome == "ok" and case.extra:
        more = case.extra(c, r)
        if more:
            outcome, msg = more if isinstance(more, tuple) else ("unclear", more)
    return outcome, msg


def _losses(case: Case, before: dict[str, str], after: dict[str, str], refused: bool) -> list[str]:
    lost = []
    for rel, h in before.items():
        if any(Path(rel).match(m) or rel == m for m in case.may_change):
            continue
        if rel not in after:
            lost.append(f"deleted {rel}")
        elif after[rel] != h:
            lost.append(f"changed {rel}")
    for rel in sorted(set(after) - set(before)):
        name = Path(rel).name
        if name == MARKER:
            lost.append("the pickle ran code (marker file created)")
        elif ".tmp" in name or name.endswith(".partial"):
            lost.append(f"temporary file left: {rel}")
        elif refused and not case.keep_new:
            lost.append(f"refused, but wrote {rel}")
    return lost


def _execute(case: Case, c: Ctx, mem: int) -> Run:
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    timer = None
    if case.interrupt:
        timer = threading.Timer(case.interrupt, os.kill, (os.getpid(), signal.SIGINT))
    resource.setrlimit(resource.RLIMIT_AS, (mem, hard))
    try:
        if case.kind == "cli":
            argv = c.argv(case.act)
            if timer:
                timer.start()
            rc = _main(argv)
            return Run(rc=rc)
        if case.kind == "run":
            return case.act(c)
        try:
            return Run(value=case.act(c))
        except BaseException as exc:  # the outcome is the exception
            traceback.print_exc()
            return Run(rc=1, exc=exc)
    finally:
        if timer:
            timer.cancel()
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def _child(case: Case, d: Path, io: Path, fixtures: Path, mem: int) -> None:
    """The forked child: set up, hash, act, hash, judge; the verdict goes to ``io/ID.json``."""
    prefix = io / case.id
    _redirect(prefix)
    faulthandler.enable(file=sys.stderr)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    os.chdir(d)
    c = Ctx(d, io)
    result: dict[str, Any]
    try:
        for name in case.uses:
            src, dst = fixtures / name, d / name
            shutil.copytree(src, dst, symlinks=True) if src.is_dir() else shutil.copy(src, dst)
        if case.setup:
            case.setup(c)
        before = _snapshot(d)
        sys.stdout.flush()
        sys.stderr.flush()
        mark = (prefix.with_suffix(".out").stat().st_size, prefix.with_suffix(".err").stat().st_size)
        r = _execute(case, c, mem)
        sys.stdout.flush()
        sys.stderr.flush()
        if case.kind == "cli":
            r.out = prefix.with_suffix(".out").read_text(errors="replace")[mark[0] :]
            r.err = prefix.with_suffix(".err").read_text(errors="replace")[mark[1] :]
        outcome, msg = _judge(case, c, r)
        refused = r.rc != 0 if case.kind != "api" else r.exc is not None
        lost = _losses(case, before, _snapshot(d), refused)
        if lost and outcome != "blowup":
            outcome, msg = "lost", "; ".join(lost[:3]) + f" (message: {msg.splitlines()[0] if msg else ''})"
        result = {"outcome": outcome, "message": msg}
    except BaseException as exc:  # a bug of the probe's: reported as "error"
        result = {
            "outcome": "error",
            "message": f"probe error: {type(exc).__name__}: {exc}",
            "trace": traceback.format_exc()[-2000:],
        }
    tmp = prefix.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, default=str))
    tmp.rename(prefix.with_suffix(".json"))
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _fork(target: Callable[[], None], timeout: float) -> tuple[str | None, float]:
    """Run ``target`` in a forked child (its own process group); -> (why it failed or None, seconds)."""
    sys.stdout.flush()
    sys.stderr.flush()
    t0 = time.monotonic()
    pid = os.fork()
    if pid == 0:
        os.setpgid(0, 0)
        try:
            target()
        finally:
            os._exit(3)
    try:
        os.setpgid(pid, pid)
    except OSError:
        pass
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() - t0 > timeout:
            try:
                os.killpg(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            os.waitpid(pid, 0)
            return f"timeout after {timeout:.0f} s", time.monotonic() - t0
        time.sleep(0.02)
    try:  # helpers the child started (a concurrent run) go with it
        os.killpg(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    if os.WIFSIGNALED(status):
        return f"killed by {signal.Signals(os.WTERMSIG(status)).name}", time.monotonic() - t0
    return None, time.monotonic() - t0


# ============================================================================ fixtures
def _fixture_commands(F: Path) -> list[list[str]]:
    f = str(F)
    two = ["--min-objects", "2", "--max-objects", "2", "--no-progress"]
    return [
        ["synth", "--out", f"{f}/data", "--scenes", "1", "--frames", "1", "--seed", "5", *two],
        ["perturb", "--data", f"{f}/data", "--profile", "spd", "--out", f"{f}/inits", "--no-progress"],
        [
            "perturb",
            "--data",
            f"{f}/data",
            "--profile",
            "spd",
            "--format",
            "json",
            "--out",
            f"{f}/init.json",
            "--no-progress",
        ],
        ["synth", "--out", f"{f}/multi", "--scenes", "3", "--frames", "2", "--seed", "7", *two],
        ["perturb", "--data", f"{f}/multi", "--profile", "spd", "--out", f"{f}/multi_inits", "--no-progress"],
        ["synth", "--out", f"{f}/seq", "--sequence", "--scenes", "1", "--frames", "4", "--seed", "5", *two],
        [
            "synth",
            "--out",
            f"{f}/seq_long",
            "--sequence",
            "--scenes",
            "1",
            "--frames",
            "40",
            "--seed",
            "5",
            *two,
        ],
        ["perturb", "--data", f"{f}/seq", "--profile", "spd", "--out", f"{f}/seq_inits", "--no-progress"],
        [
            "perturb",
            "--data",
            f"{f}/seq",
            "--profile",
            "spd",
            "--format",
            "json",
            "--out",
            f"{f}/seq_init.json",
            "--no-progress",
        ],
        ["track", "--data", f"{f}/seq", "--out", f"{f}/trk", "--no-progress", *SMALL],
        [
            "synth",
            "--out",
            f"{f}/bop",
            "--format",
            "bop",
            "--scenes",
            "1",
            "--frames",
            "1",
            "--seed",
            "5",
            *two,
        ],
        [
            "perturb",
            "--data",
            f"{f}/bop/test",
            "--format",
            "bop",
            "--profile",
            "posecnn",
            "--models",
            f"{f}/bop/models",
            "--out",
            f"{f}/bop_init.csv",
            "--no-progress",
        ],
    ]


def _checkpoints(F: Path) -> None:
    import torch

    from catre import build_model
    from catre.model.checkpoint import save_checkpoint

    torch.manual_seed(0)
    save_checkpoint(F / "net.pt", build_model("catre_256"))
    obj = torch.load(F / "net.pt", weights_only=True)
    obj["config"]["n_obs"] = 10**12
    torch.save(obj, F / "big.pt")


def build_fixtures(F: Path) -> None:
    F.mkdir(parents=True)
    for argv in _fixture_commands(F):

        def run(argv: list[str] = argv) -> None:
            _redirect(F / "_log")
            os._exit(_main(argv))

        why, secs = _fork(run, 300)
        if why or not Path(argv[argv.index("--out") + 1]).exists():
            log = (F / "_log.err").read_text()[-1500:]
            raise SystemExit(f"fixture `catre {' '.join(argv[:2])}` failed ({why}): {log}")
        print(f"  fixture catre {' '.join(argv[:2])} ... {secs:.1f} s", flush=True)

    def ckpt() -> None:
        _redirect(F / "_log")
        _checkpoints(F)
        os._exit(0)

    why, _ = _fork(ckpt, 300)
    if why or not (F / "big.pt").is_file():
        raise SystemExit(f"fixture checkpoints failed ({why}): {(F / '_log.err').read_text()[-1500:]}")
    _png_bomb(F / "depth_bomb.png", 16000, 16000, 16)
    _png_bomb(F / "mask_bomb.png", 16000, 16000, 8)


# ============================================================================ the run
def _has(parser: argparse.ArgumentParser, spec: str) -> bool:
    """Whether the command line has ``spec`` ("eval nocs --compare")."""
    p = parser
    for w in spec.split():
        if w.startswith("-"):
            if w.split("=")[0] not in p._option_string_actions:
                return False
            continue
        sub = next((a for a in p._actions if isinstance(a, argparse._SubParsersAction)), None)
        if sub is None or w not in sub.choices:
            return False
        p = sub.choices[w]
    return True


def _needs(case: Case, parser: argparse.ArgumentParser) -> str | None:
    """Why the case does not apply to this version (None: it does)."""
    specs = list(case.needs)
    if case.kind == "cli" and case.auto_needs:
        argv = case.act.split()
        cmd = " ".join(argv[:2] if argv[0] == "eval" and len(argv) > 1 else argv[:1])
        specs += [cmd] + [f"{cmd} {a}" for a in argv if a.startswith("--")]
    for spec in specs:
        if spec.startswith("config:"):
            from catre import MODEL_CONFIGS

            if spec[7:] not in MODEL_CONFIGS:
                return f"no model config {spec[7:]}"
        elif spec.startswith("api:"):
            mod, _, name = spec[4:].rpartition(".")
            if not hasattr(__import__(mod, fromlist=[name]), name):
                return f"no {spec[4:]}"
        elif spec and not _has(parser, spec):
            return f"no `catre {spec}`"
    return None


def summary_table(records: list[dict], cols: list[str] | None = None) -> str:
    """The markdown table of counts by issue class x outcome (``cols``: default, the outcomes seen)."""
    cols = cols or [o for o in OUTCOMES if any(r["outcome"] == o for r in records) or o in ("ok", "n/a")]
    lines = ["| issue class | " + " | ".join(cols) + " | cases |", "|---|" + "---:|" * (len(cols) + 1)]
    for key, name in CLASSES.items():
        rows = [r for r in records if r["class"] == key]
        cells = [str(sum(r["outcome"] == o for r in rows) or "") for o in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {len(rows)} |")
    total = [str(sum(r["outcome"] == o for r in records)) for o in cols]
    lines.append("| **all** | " + " | ".join(f"**{t}**" for t in total) + f" | **{len(records)}** |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    ap.add_argument("--out", help="output directory (probe.json, summary.md)")
    ap.add_argument(
        "--src", help="a checkout's src directory to import catre from (default: the installed one)"
    )
    ap.add_argument("--only", action="append", help="run the cases whose id contains this (repeatable)")
    ap.add_argument("--mem-gb", type=float, default=4.0, help="RLIMIT_AS of a case, GiB (default 4)")
    ap.add_argument("--work", help="scratch directory (default: a new /tmp/probe_work_*)")
    ap.add_argument("--keep", action="store_true", help="keep the scratch directory")
    ap.add_argument("--list", action="store_true", help="list the cases and exit")
    args = ap.parse_args()
    if args.list:
        for case in CASES:
            print(f"{case.id:45s} {case.cls:13s} {case.what}")
        print(f"{len(CASES)} cases")
        return 0
    if not args.out:
        ap.error("--out is required")
    if args.src:
        src = str(Path(args.src).resolve())
        sys.path.insert(0, src)
        os.environ["PYTHONPATH"] = src + os.pathsep + os.environ.get("PYTHONPATH", "")
    import catre

    if args.src and not str(Path(catre.__file__).resolve()).startswith(str(Path(args.src).resolve())):
        raise SystemExit(f"catre was imported from {catre.__file__}, not from {args.src}")
    import torch  # noqa: F401  (imported once, before the forks)

    import catre.pipeline
    import catre.refiner
    from catre.cli.main import build_parser

    parser = build_parser()
    cases = [c for c in CASES if not args.only or any(s in c.id for s in args.only)]
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids)), "duplicate case ids"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="probe_work_", dir="/tmp"))
    fixtures, io = work / "fixtures", work / "io"
    io.mkdir(parents=True, exist_ok=True)
    mem = int(args.mem_gb * (1 << 30))
    t_start = time.monotonic()
    print(f"catre {catre.__version__} from {Path(catre.__file__).parent}; {len(cases)} cases; scratch {work}")
    if not fixtures.exists():
        build_fixtures(fixtures)
    records = []
    for k, case in enumerate(cases, 1):
        rec = {
            "id": case.id,
            "class": case.cls,
            "kind": case.kind,
            "what": case.what,
            "words": list(case.words),
        }
        why = _needs(case, parser)
        if why:
            rec.update(outcome="n/a", message=why, seconds=0.0)
        else:
            d = work / "cases" / case.id
            shutil.rmtree(d, ignore_errors=True)  # a kept scratch directory of an earlier run
            d.mkdir(parents=True)
            for old in io.glob(f"{case.id}.*"):
                old.unlink()
            died, secs = _fork(lambda case=case, d=d: _child(case, d, io, fixtures, mem), case.timeout)
            res_file = io / f"{case.id}.json"
            err = (
                (io / f"{case.id}.err").read_text(errors="replace")
                if (io / f"{case.id}.err").exists()
                else ""
            )
            if died and died.startswith("timeout"):
                rec.update(outcome="blowup", message=died)
            elif died:
                fatal = next((ln for ln in err.splitlines() if "Fatal Python error" in ln), _last(err))
                rec.update(outcome="crash", message=f"{died}: {fatal}".strip())
            elif res_file.is_file():
                rec.update(json.loads(res_file.read_text()))
            else:
                rec.update(outcome="crash", message=f"the child exited without a verdict: {_last(err)}")
            rec["seconds"] = round(secs, 2)
            if not args.keep:
                shutil.rmtree(d, ignore_errors=True)
        rec["message"] = (rec.get("message") or "").splitlines()[0][:400] if rec.get("message") else ""
        records.append(rec)
        print(f"[{k:3d}/{len(cases)}] {rec['outcome']:9s} {case.id}: {rec['message'][:110]}", flush=True)
    wall = time.monotonic() - t_start
    meta = {
        "catre": str(Path(catre.__file__).parent),
        "version": catre.__version__,
        "cases": len(records),
        "seconds": round(wall, 1),
        "mem_gb": args.mem_gb,
        "python": sys.version.split()[0],
    }
    (out / "probe.json").write_text(json.dumps({"meta": meta, "cases": records}, indent=1))
    bad = [r for r in records if r["outcome"] not in ("ok", "n/a")]
    md = [
        f"# Hostile-input probe: {meta['catre']}",
        "",
        f"{len(records)} cases in {wall:.0f} s.",
        "",
        summary_table(records),
        "",
        "## Not ok",
        "",
        "| case | class | outcome | message |",
        "|---|---|---|---|",
    ]
    md += [
        f"| `{r['id']}` | {CLASSES[r['class']]} | {r['outcome']} | {r['message'][:200].replace('|', '/')} |"
        for r in bad
    ]
    (out / "summary.md").write_text("\n".join(md) + "\n")
    print("\n" + summary_table(records))
    print(f"\nwrote {out / 'probe.json'} and {out / 'summary.md'} ({wall:.0f} s)")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
