"""Hostile data files (issue #29): the readers refuse them cleanly, never crash, never allocate
beyond the file, never touch the input.

- Pickles assembled opcode by opcode from the restricted unpickler's allowed globals (forged
  object / structured / subarray dtypes, forged dtype states, size and memo blow-ups) are loaded
  in a subprocess through five entry points, so a segfault fails the test instead of pytest.
- Bad values in label / results pickles, init JSONs, BOP scenes and CSVs, intrinsics files:
  ``ValueError`` naming the file (and key), the file byte-identical afterwards.
- Atomic writes: unique temporary names under threads and processes, nothing left on failure.
- A hypothesis fuzz over the readers: mutated valid files give a clean refusal or a read, with
  a traced peak allocation below :data:`ALLOC_BOUND`.
"""

from __future__ import annotations

import copy
import json
import math
import os
import pickle
import re
import resource
import struct
import subprocess
import sys
import tempfile
import threading
import tracemalloc
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pycocotools import mask as mask_utils

from _reader_helpers import make_bop, make_nocs_frame, seeded_rotation
from catre.data.formats.bop import load_models_info, read_bop_frame, read_bop_gt, read_bop_scene
from catre.data.formats.bop_results import read_bop_results, read_bop_targets
from catre.data.formats.nocs import default_intrinsics, read_frame, read_label
from catre.data.formats.results import (
    MAX_RLE_PIXELS,
    decode_rle,
    encode_rle,
    read_init_json,
    read_results_pkl,
)
from catre.data.inits.sources import read_inits
from catre.data.io import atomic_write_bytes, atomic_write_text
from catre.data.pickles import load_pickle

#: Stated bound on the traced peak allocation of one read of a fuzzed file (all files are < 1 MB):
#: an RLE mask of up to MAX_RLE_PIXELS decoded once as uint8 and once as bool, or a pickle's
#: allocation budget (16 times the file plus 32 MiB), with room to spare.
ALLOC_BOUND = 3 * MAX_RLE_PIXELS + (48 << 20)


# ----------------------------------------------------------------------------- a pickle assembler
def _s(x: str) -> bytes:  # BINUNICODE
    b = x.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def _b(x: bytes) -> bytes:  # BINBYTES
    return b"B" + struct.pack("<I", len(x)) + x


def _i(v: int) -> bytes:  # BININT
    return b"J" + struct.pack("<i", v)


def _g(module: str, name: str) -> bytes:  # GLOBAL
    return b"c" + f"{module}\n{name}\n".encode()


_NONE, _TRUE, _FALSE = b"N", b"\x88", b"\x89"


def _tup(*items: bytes) -> bytes:
    return b"(" + b"".join(items) + b"t"


def _call(fn: bytes, *args: bytes) -> bytes:
    return fn + _tup(*args) + b"R"


def _build(obj: bytes, state: bytes) -> bytes:
    return obj + state + b"b"


def _pk(body: bytes) -> bytes:
    return b"\x80\x03" + body + b"."


def _in_dict(key: str, value: bytes) -> bytes:
    return b"}" + _s(key) + value + b"s"


def _dtype(
    code: str = "f8",
    endian: str = "<",
    elsize: int = -1,
    flags: int = 0,
    sub: bytes = _NONE,
    names: bytes = _NONE,
    fields: bytes = _NONE,
    version: int = 3,
    extra: bytes = b"",
) -> bytes:
    """numpy.dtype(code, False, True) with the state numpy's __reduce__ gives, fields forgeable."""
    state = _tup(_i(version), _s(endian), sub, names, fields, _i(elsize), _i(-1), _i(flags), extra)
    return _build(_call(_g("numpy", "dtype"), _s(code), _FALSE, _TRUE), state)


def _reconstruct() -> bytes:
    return _call(_g("numpy.core.multiarray", "_reconstruct"), _g("numpy", "ndarray"), _tup(_i(0)), _b(b"b"))


def _array(shape: tuple[int, ...], dtype: bytes, data: bytes, raw_op: bool = False) -> bytes:
    """An ndarray the way numpy pickles one at protocol 2-4 (``data`` raw bytes, or opcodes)."""
    payload = data if raw_op else _b(data)
    return _build(_reconstruct(), _tup(_i(1), _tup(*map(_i, shape)), dtype, _FALSE, payload))


F16 = struct.pack("<2d", 1.5, 2.5)
_FB = ("numpy._core.numeric", "_frombuffer")
_SCALAR = ("numpy.core.multiarray", "scalar")


def _many(n: int, item: bytes) -> bytes:
    return b"(" + item * n + b"t"


#: name -> the bytes of a hostile data pickle; each must be refused with a ValueError.
ATTACKS: dict[str, bytes] = {
    # forged dtypes: numpy's own unpickler builds an object array over file bytes (SIGSEGV)
    "object_dtype_forged_flags": _pk(
        _in_dict("pred_RTs", _array((2,), _dtype("O8", "|", flags=0), b"A" * 16))
    ),
    "object_dtype_true_flags": _pk(
        _in_dict("pred_RTs", _array((2,), _dtype("O8", "|", flags=63), b"A" * 16))
    ),
    "float_dtype_object_flags": _pk(_in_dict("x", _array((2,), _dtype("f8", flags=63), F16))),
    "float_dtype_forged_itemsize": _pk(_in_dict("x", _array((2,), _dtype("f8", elsize=4096), F16))),
    "unicode_dtype_forged_itemsize": _pk(
        _in_dict("x", _array((2,), _dtype("U1", elsize=3, flags=8), b"A" * 6))
    ),
    "structured_dtype": _pk(
        _in_dict(
            "x",
            _array(
                (2,),
                _dtype(
                    "V8",
                    "|",
                    elsize=8,
                    names=_tup(_s("a")),
                    fields=b"}" + _s("a") + _tup(_dtype("f8"), _i(0)) + b"s",
                ),
                F16,
            ),
        )
    ),
    "subarray_dtype": _pk(
        _in_dict("x", _array((1,), _dtype("V16", "|", elsize=16, sub=_tup(_dtype("f8"), _tup(_i(2)))), F16))
    ),
    "structured_type_code": _pk(_in_dict("x", _array((1,), _dtype("f8,i4"), b"A" * 12))),
    "structured_list_code": _pk(
        _in_dict("x", _call(_g("numpy", "dtype"), b"](" + _s("a") + _s("f8") + b"ta", _FALSE, _TRUE))
    ),
    "datetime_dtype": _pk(_in_dict("x", _array((2,), _dtype("M8", version=4, extra=_NONE), F16))),
    "void_dtype": _pk(_in_dict("x", _array((2,), _dtype("V8", "|", elsize=8), F16))),
    "dtype_second_state": _pk(
        _in_dict(
            "x",
            _array(
                (2,),
                _build(_dtype("f8"), _tup(_i(3), _s("|"), _NONE, _NONE, _NONE, _i(-1), _i(-1), _i(63))),
                F16,
            ),
        )
    ),
    "bare_dtype_value": _pk(_in_dict("x", _dtype("f8"))),
    # array states that do not match their bytes
    "array_size_mismatch": _pk(_in_dict("x", _array((100000,), _dtype("f8"), F16))),
    "array_negative_shape": _pk(_in_dict("x", _array((-2,), _dtype("f8"), F16))),
    "array_list_data": _pk(
        _in_dict("x", _array((2,), _dtype("f8"), b"](" + _i(1) + _i(2) + b"e", raw_op=True))
    ),
    "array_without_state": _pk(_in_dict("x", _reconstruct())),
    "array_second_state": _pk(
        _in_dict(
            "x",
            _build(_array((2,), _dtype("f8"), F16), _tup(_i(1), _tup(_i(2)), _dtype("f8"), _FALSE, _b(F16))),
        )
    ),
    "ndarray_called_directly": _pk(_in_dict("x", _call(_g("numpy", "ndarray"), _tup(_i(10**9)), _s("b")))),
    "frombuffer_object_dtype": _pk(
        _in_dict("x", _call(_g(*_FB), _b(b"A" * 16), _dtype("O8", "|"), _tup(_i(2)), _s("C")))
    ),
    "frombuffer_size_mismatch": _pk(
        _in_dict("x", _call(_g(*_FB), _b(F16), _dtype("f8"), _tup(_i(1000)), _s("C")))
    ),
    "frombuffer_bad_order": _pk(_in_dict("x", _call(_g(*_FB), _b(F16), _dtype("f8"), _tup(_i(2)), _s("K")))),
    "scalar_object_dtype": _pk(_in_dict("x", _call(_g(*_SCALAR), _dtype("O8", "|", flags=0), _b(b"A" * 8)))),
    "scalar_wrong_length": _pk(_in_dict("x", _call(_g(*_SCALAR), _dtype("f8"), _b(b"AAA")))),
    # allocation requests: each would ask for GBs from a few bytes
    "bytearray_global_2gb": _pk(_call(_g("builtins", "bytearray"), _i(2**31 - 1))),
    "bytearray8_opcode_3gb": b"\x80\x05\x96" + struct.pack("<Q", 3 * 10**9) + b"AAAA.",
    "binbytes8_opcode_3gb": b"\x80\x04\x8e" + struct.pack("<Q", 3 * 10**9) + b"AAAA.",
    "memo_index_2g": b"\x80\x02Nr" + struct.pack("<I", 2**31) + b".",
    "memo_index_text": b"Np99999999999\n.",
    "bytes_of_a_size": _pk(_call(_g("builtins", "bytes"), _i(10**9))),
    "set_amplification": b"\x80\x02("
    + b"".join(_i(i) for i in range(20000))
    + b"lq\x00"
    + _many(2000, _g("builtins", "set") + b"h\x00\x85R")
    + b".",
    "array_copy_amplification": b"\x80\x03"
    + _b(b"\x00" * (1 << 20))
    + b"q\x00"
    + _many(60, _build(_reconstruct(), _tup(_i(1), _tup(_i(1 << 17)), _dtype("f8"), _FALSE, b"h\x00")))
    + b".",
    "encode_amplification": b"\x80\x03"
    + _s("a" * (1 << 20))
    + b"q\x00"
    + _many(60, _call(_g("_codecs", "encode"), b"h\x00", _s("latin1")))
    + b".",
    # other misuse of the allowed globals
    "codecs_other_encoding": _pk(_call(_g("_codecs", "encode"), _s("abc"), _s("rot13"))),
    "ordered_dict_with_state": _pk(
        _build(_call(_g("collections", "OrderedDict")), b"}" + _s("a") + _i(1) + b"s")
    ),
    "global_with_state": _pk(_build(_g("numpy", "ndarray"), b"}")),
    "complex_of_a_list": _pk(_call(_g("builtins", "complex"), b"]")),
    "slice_global": _pk(_call(_g("builtins", "slice"), _i(1))),
    # structure
    "self_cycle": b"\x80\x02]q\x00h\x00a.",
    "nested_1000_deep": b"\x80\x02" + b"]" * 1000 + b"a" * 999 + b".",
    "unknown_opcode": b"\x80\x03\xff.",
    "no_stop_opcode": _pk(_in_dict("x", _i(1)))[:-1],
    "truncated_length": b"\x80\x03" + b"X" + struct.pack("<I", 1000) + b"abc",
}

#: Entry points that read data pickles (label pickles, results pickles, inits, synth --models).
_PROBE = r"""
import json, sys
from catre.data.pickles import load_pickle
from catre.data.formats.nocs import read_label
from catre.data.formats.results import read_results_pkl
from catre.data.inits.sources import read_inits
from catre.data.sim.shapes import load_point_models
entries = {"load_pickle": load_pickle, "read_label": read_label, "read_results_pkl": read_results_pkl,
           "read_inits": read_inits, "load_point_models": load_point_models}
for line in sys.stdin:
    name, path = line.rstrip("\n").split("\t")
    for entry, fn in entries.items():
        print(json.dumps({"case": name, "entry": entry, "started": True}), flush=True)
        try:
            fn(path)
            out = {"type": None, "msg": ""}
        except BaseException as exc:
            out = {"type": type(exc).__name__, "msg": str(exc)[:3000]}
        print(json.dumps({"case": name, "entry": entry, **out}), flush=True)
"""


def _limit_memory() -> None:
    # a regression allocating GBs fails with MemoryError in the child instead of swapping
    resource.setrlimit(resource.RLIMIT_AS, (6 << 30, 6 << 30))


@pytest.fixture(scope="module")
def attack_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[tuple[str, str], dict], dict, str]:
    """Every attack through every entry point, in one subprocess: ``(results, files, stderr)``."""
    d = tmp_path_factory.mktemp("attacks")
    files = {}
    for name, data in ATTACKS.items():
        files[name] = d / f"{name}.pkl"
        files[name].write_bytes(data)
    lines = "".join(f"{name}\t{p}\n" for name, p in files.items())
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE],
        input=lines,
        capture_output=True,
        text=True,
        timeout=600,
        preexec_fn=_limit_memory,
    )
    results: dict[tuple[str, str], dict] = {}
    for line in proc.stdout.splitlines():
        rec = json.loads(line)
        results[(rec["case"], rec["entry"])] = rec
    tail = f"exit status {proc.returncode}; stderr: {proc.stderr[-1500:]}"
    return results, files, tail


_ENTRIES = ("load_pickle", "read_label", "read_results_pkl", "read_inits", "load_point_models")


@pytest.mark.parametrize("name", list(ATTACKS))
def test_hostile_pickle_is_refused_by_every_entry_point(attack_runs, name: str) -> None:
    results, files, tail = attack_runs
    path = files[name]
    for entry in _ENTRIES:
        rec = results.get((name, entry))
        assert rec is not None and not rec.get("started"), f"{entry} crashed on {name} ({tail})"
        assert rec["type"] == "ValueError", f"{entry}: {rec}"
        assert str(path) in rec["msg"], f"{entry} does not name the file: {rec['msg']}"
        assert "cannot be unpickled" in rec["msg"]
    assert path.read_bytes() == ATTACKS[name]


def test_refusals_name_the_key_and_the_reason(attack_runs) -> None:
    results, _, _ = attack_runs
    msg = results[("object_dtype_forged_flags", "read_results_pkl")]["msg"]
    assert re.search(r"at \['pred_RTs'\]: dtype '\|O' \(object\) is refused", msg), msg
    assert "structured / void" in results[("structured_dtype", "load_pickle")]["msg"]
    assert "(forged)" in results[("float_dtype_forged_itemsize", "load_pickle")]["msg"]
    assert "forbidden global builtins.bytearray" in results[("bytearray_global_2gb", "load_pickle")]["msg"]
    assert "asks for 3000000000 bytes" in results[("bytearray8_opcode_3gb", "load_pickle")]["msg"]
    assert "far more than the file holds" in results[("set_amplification", "load_pickle")]["msg"]


@pytest.mark.parametrize("name", ["set_amplification", "array_copy_amplification", "encode_amplification"])
def test_amplification_stays_within_the_budget(tmp_path: Path, name: str) -> None:
    """A file naming one list / byte string many times is refused before the load allocates
    more than its budget (16 times the file plus 32 MiB); numpy allocations are traced too."""
    p = tmp_path / f"{name}.pkl"
    p.write_bytes(ATTACKS[name])
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match="far more than the file holds"):
            load_pickle(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2 * (16 * len(ATTACKS[name]) + (32 << 20))


def test_the_forged_object_array_is_real(tmp_path: Path) -> None:
    """Control: plain ``pickle.loads`` of the same bytes builds an object array over file bytes
    (reading or freeing it dereferences them, so the child exits at once)."""
    code = (
        "import os, pickle, sys; a = pickle.loads(sys.stdin.buffer.read()); "
        "print(a['pred_RTs'].dtype, flush=True); os._exit(0)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        input=ATTACKS["object_dtype_forged_flags"],
        capture_output=True,
        timeout=60,
    )
    assert proc.stdout.decode().strip() == "object"


def test_assembled_arrays_load_as_numpy_writes_them(tmp_path: Path) -> None:
    """The assembler is right: the same opcodes with honest dtypes give the arrays back."""
    p = tmp_path / "ok.pkl"
    body = _in_dict("x", _array((2,), _dtype("f8"), F16))
    body += (
        _s("s") + _array((2,), _dtype("U2", elsize=8, flags=8), "abc".encode("utf-32-le") + b"\0" * 4) + b"s"
    )
    body += _s("f") + _call(_g(*_FB), _b(F16), _dtype("f8", ">"), _tup(_i(2)), _s("C")) + b"s"
    body += _s("k") + _call(_g(*_SCALAR), _dtype("i4"), _b(struct.pack("<i", 7))) + b"s"
    p.write_bytes(_pk(body))
    out = load_pickle(p)
    assert out["x"].tolist() == [1.5, 2.5] and out["x"].dtype == np.float64
    assert out["s"].tolist() == ["ab", "c"] and out["s"].dtype == np.dtype("<U2")
    assert out["f"].dtype == np.dtype(">f8") and out["k"] == 7 and isinstance(out["k"], np.int32)


def test_python2_pickles_and_every_protocol_still_load(tmp_path: Path) -> None:
    raw = F16  # holds byte 0xf8: a Python-2 str that is not ASCII (read again as latin-1)

    def ss(b: bytes) -> bytes:  # SHORT_BINSTRING, a Python-2 str
        return b"U" + bytes([len(b)]) + b

    py2 = (
        b"\x80\x02}q\x00" + ss(b"pts") + b"cnumpy.core.multiarray\n_reconstruct\nq\x01cnumpy\nndarray\nq\x02"
        b"K\x00\x85"
        + ss(b"b")
        + b"\x87R(K\x01K\x02\x85cnumpy\ndtype\n"
        + ss(b"f8")
        + b"K\x00K\x01\x87R(K\x03"
        + ss(b"<")
        + b"NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb\x89T"
        + struct.pack("<i", 16)
        + raw
        + b"tbs."
    )
    (tmp_path / "py2.pkl").write_bytes(py2)
    assert load_pickle(tmp_path / "py2.pkl")["pts"].tolist() == [1.5, 2.5]
    x = np.ones(3)
    obj = {
        "f": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
        "u": np.array(["ab", "c"]),
        "b": np.array([True]),
        "c": np.array([1 + 2j]),
        "be": np.arange(3, dtype=">i4"),
        "e": np.zeros((0, 4, 4)),
        "sc": np.float32(1.5),
        "st": np.str_("hé"),
        "set": {1, 2},
        "fs": frozenset([3]),
        "cx": 1 + 2j,
        "shared": [x, x],
        "by": b"",
    }
    for protocol in range(6):
        p = tmp_path / f"p{protocol}.pkl"
        p.write_bytes(pickle.dumps(obj, protocol=protocol))
        out = load_pickle(p)
        for k, v in obj.items():
            if isinstance(v, np.ndarray):
                assert out[k].dtype == v.dtype and np.array_equal(out[k], v), (protocol, k)
                assert out[k].flags.f_contiguous == v.flags.f_contiguous
            elif k != "shared":
                assert out[k] == v and type(out[k]) is type(v), (protocol, k)
        assert out["shared"][0] is out["shared"][1]  # a shared array stays one array


def test_shipped_nocs_pickles_load(tmp_path: Path) -> None:
    shared = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "nocs"
    files = sorted(shared.glob("*.pkl"))
    if not files:
        pytest.skip("no NOCS / SPD pickles under ../shared/data/nocs")
    for f in files:
        out = load_pickle(f)
        assert isinstance(out, dict) and out


# ----------------------------------------------------------------------------- bad values in files
def _label(**change: Any) -> dict:
    base = dict(
        instance_ids=[1, 2],
        class_ids=[1, 6],
        rotations=np.stack([np.eye(3)] * 2),
        translations=np.zeros((2, 3)),
        scales=[0.1, 0.2],
        size=np.ones((2, 3)),
        bboxes=np.array([[1, 2, 30, 40], [5, 6, 70, 80]], np.int32),
        model_list=["a", "b"],
    )
    base.update(change)
    return base


def _rt(seed: int, scale: float = 0.2) -> np.ndarray:
    RT = np.eye(4)
    RT[:3, :3] = scale * seeded_rotation(seed)
    RT[:3, 3] = [0.0, 0.0, 0.8]
    return RT


def _result(**change: Any) -> dict:
    base = {
        "image_path": "data/real/test/scene_1/0000",
        "gt_class_ids": np.array([6], np.int32),
        "gt_bboxes": np.array([[10, 10, 50, 50]], np.int32),
        "gt_RTs": _rt(0)[None],
        "gt_scales": np.array([[0.5, 0.4, 0.5]]),
        "gt_handle_visibility": np.array([1]),
        "pred_class_ids": np.array([6, 1], np.int32),
        "pred_bboxes": np.array([[10, 10, 50, 50], [5, 5, 20, 20]], np.int32),
        "pred_scores": np.array([0.9, 0.8], np.float32),
        "pred_RTs": np.stack([_rt(1), _rt(2)]),
        "pred_scales": np.array([[0.5, 0.4, 0.5], [0.3, 0.9, 0.3]]),
    }
    base.update(change)
    return base


_MASK = np.zeros((6, 5), bool)
_MASK[1:4, 2:5] = True


def _entry(**change: Any) -> dict:
    base = {
        "obj_id": 6,
        "pose_est": np.concatenate([seeded_rotation(0), [[0.0], [0.0], [0.5]]], 1).tolist(),
        "scale_est": [0.1, 0.1, 0.1],
        "bbox_est": [1, 2, 3, 4],
        "score": 0.9,
        "mug_handle": 0,
        "segmentation": encode_rle(_MASK),
    }
    base.update(change)
    return base


def _init_json(**change: Any) -> str:
    return json.dumps({"scene_1/0000": [_entry(), _entry(**change)]})


@dataclass
class FileCase:
    """One bad file: ``write(dir) -> path`` makes it, ``read(path)`` must raise ``error``
    whose message names the path and matches ``match``."""

    write: Callable[[Path], Path]
    read: Callable[[Path], Any]
    match: str
    error: type[Exception] = ValueError


def _pickled(name: str, obj: Any) -> Callable[[Path], Path]:
    def write(d: Path) -> Path:
        (d / name).write_bytes(pickle.dumps(obj))
        return d / name

    return write


def _text(name: str, text: str | bytes) -> Callable[[Path], Path]:
    def write(d: Path) -> Path:
        data = text.encode() if isinstance(text, str) else text
        (d / name).write_bytes(data)
        return d / name

    return write


def _frame_label(**change: Any) -> Callable[[Path], Path]:
    def write(d: Path) -> Path:
        make_nocs_frame(d / "real_test", label_overrides=change)
        return d / "real_test" / "scene_1" / "0000_label.pkl"

    return write


def _read_frame(p: Path) -> Any:
    return read_frame(p.parents[1], "scene_1/0000")


def _bop_file(name: str, edit: Callable[[Any], Any] | None = None, text: str | None = None) -> Callable:
    """A tiny BOP set with one of its JSON files edited (``name`` relative to the scene dir)."""

    def write(d: Path) -> Path:
        sd, _, _ = make_bop(d)
        p = (sd / name).resolve()
        if text is not None:
            p.write_text(text)
        elif edit is not None:
            p.write_text(json.dumps(edit(json.loads(p.read_text()))))
        return p

    return write


def _inf_gt(d: Path) -> Path:
    # JSON 1e400 is written as text: json.dumps would write Infinity
    sd, _, _ = make_bop(d)
    p = sd / "scene_gt.json"
    p.write_text(p.read_text().replace('"obj_id": 1', '"obj_id": 1e400', 1))
    return p


def _inf_box(d: Path) -> Path:
    sd, _, _ = make_bop(d)
    p = sd / "scene_gt_info.json"
    p.write_text(p.read_text().replace("[60, 40, 30, 20]", "[1e400, 40, 30, 20]"))
    return p


def _scene(p: Path) -> Any:
    return read_bop_scene(p.parent)


def _scene_dir(p: Path) -> Path:
    return p.parent if p.parent.name != "models" else p.parents[1] / "test" / "000002"


def _gt(p: Path) -> Any:
    return read_bop_gt(read_bop_scene(_scene_dir(p)), 0)


def _bop_frame(p: Path) -> Any:
    sd = _scene_dir(p)
    return read_bop_frame(sd, 0, load_models_info(sd.parents[1] / "models" / "models_info.json"))


def _set_gt(key: str, value: Any, g: int = 0) -> Callable[[Any], Any]:
    def edit(d: Any) -> Any:
        d["0"][g][key] = value
        return d

    return edit


def _intrinsics(text: str) -> Callable[[Path], Path]:
    def write(d: Path) -> Path:
        root = d / "somewhere"
        root.mkdir()
        (root / "intrinsics.json").write_text(text)
        return root / "intrinsics.json"

    return write


_CSV_HEAD = "scene_id,im_id,obj_id,score,R,t,time\n"
_R = "1 0 0 0 1 0 0 0 1"
_DEEP = "[" * 100_000 + "]" * 100_000
_NAN_BOX = np.array([[np.nan, 2, 30, 40], [5, 6, 70, 80]])
_HUGE_RLE = {"size": [40000, 40000], "counts": "0"}

CASES: dict[str, FileCase] = {
    # NOCS label pickles: every value from the file is checked before an int() / float() sees it
    "label_bboxes_nan": FileCase(
        _pickled("0_label.pkl", _label(bboxes=_NAN_BOX)), read_label, r"bboxes must hold whole numbers"
    ),
    "label_bboxes_nan_read_frame": FileCase(
        _frame_label(bboxes=_NAN_BOX), _read_frame, r"bboxes must hold whole"
    ),
    "label_bboxes_inf": FileCase(
        _pickled("0_label.pkl", _label(bboxes=np.full((2, 4), np.inf))),
        read_label,
        r"bboxes must hold whole numbers",
    ),
    "label_bboxes_fraction": FileCase(
        _pickled("0_label.pkl", _label(bboxes=np.full((2, 4), 1.5))),
        read_label,
        r"bboxes must hold whole numbers",
    ),
    "label_rotations_complex": FileCase(
        _pickled("0_label.pkl", _label(rotations=np.ones((2, 3, 3), complex))),
        read_label,
        r"rotations must hold real numbers",
    ),
    "label_translations_strings": FileCase(
        _pickled("0_label.pkl", _label(translations=[["1", "2", "3"]] * 2)),
        read_label,
        r"translations must hold real numbers",
    ),
    "label_scales_bools": FileCase(
        _pickled("0_label.pkl", _label(scales=[True, True])), read_label, r"scales must hold real numbers"
    ),
    "label_size_objects": FileCase(
        _pickled("0_label.pkl", _label(size=[[None] * 3] * 2)), read_label, r"size must hold real numbers"
    ),
    "label_model_list_string": FileCase(
        _pickled("0_label.pkl", _label(model_list="ab")),
        read_label,
        r"model_list must be a list of model names",
    ),
    "label_class_ids_inf": FileCase(
        _pickled("0_label.pkl", _label(class_ids=[np.inf, 1])),
        read_label,
        r"class_ids must hold whole numbers",
    ),
    "label_instance_ids_nan": FileCase(
        _pickled("0_label.pkl", _label(instance_ids=[np.nan, 1])),
        read_label,
        r"instance_ids must hold whole numbers",
    ),
    "label_mixed_key_types": FileCase(_pickled("0_label.pkl", {1: 2, "a": 3}), read_label, r"lacks the keys"),
    "label_ragged_rotations": FileCase(
        _pickled("0_label.pkl", _label(rotations=[np.eye(3), np.eye(2)])),
        read_label,
        r"rotations must be a numeric array",
    ),
    "label_a_list": FileCase(_pickled("0_label.pkl", [1, 2]), read_label, r"holds a list, expected a dict"),
    # results pickles
    "results_score_nan": FileCase(
        _pickled("results_x.pkl", _result(pred_scores=np.array([np.nan, 0.8]))),
        read_results_pkl,
        r"pred entry 0: pred_scores is nan",
    ),
    "results_bbox_nan": FileCase(
        _pickled("results_x.pkl", _result(pred_bboxes=np.array([[1.0, 2, np.nan, 4]] * 2))),
        read_results_pkl,
        r"pred entry 0: pred_bboxes .* NaN",
    ),
    "results_handle_2": FileCase(
        _pickled("results_x.pkl", _result(gt_handle_visibility=np.array([2]))),
        read_results_pkl,
        r"gt_handle_visibility must be 0 / 1",
    ),
    "results_class_fraction": FileCase(
        _pickled("results_x.pkl", _result(pred_class_ids=np.array([6.5, 1]))),
        read_results_pkl,
        r"pred_class_ids must be a whole number",
    ),
    "results_RTs_strings": FileCase(
        _pickled("results_x.pkl", _result(pred_RTs=np.full((2, 4, 4), "1"))),
        read_results_pkl,
        r"pred_RTs must hold real numbers",
    ),
    "results_RTs_ragged": FileCase(
        _pickled("results_x.pkl", _result(pred_RTs=[np.eye(4), np.eye(3)])),
        read_results_pkl,
        r"pred_RTs is not an array",
    ),
    "results_class_ids_scalar": FileCase(
        _pickled("results_x.pkl", _result(pred_class_ids=np.int32(6))),
        read_results_pkl,
        r"pred_class_ids has shape \(\)",
    ),
    "results_scores_complex": FileCase(
        _pickled("results_x.pkl", _result(pred_scores=np.ones(2, complex))),
        read_results_pkl,
        r"pred_scores must hold real numbers",
    ),
    "inits_pred_masks_strings": FileCase(
        _pickled("results_x.pkl", _result(pred_masks=np.full((4, 4, 2), "x"))),
        read_inits,
        r"pred_masks must hold 0 / 1",
    ),
    "inits_pred_inst_ids_ragged": FileCase(
        _pickled("results_x.pkl", _result(pred_inst_ids=[[1], [2, 3]])),
        read_inits,
        r"pred_inst_ids is not an array",
    ),
    "inits_pred_inst_ids_fraction": FileCase(
        _pickled("results_x.pkl", _result(pred_inst_ids=[1.5, 2])),
        read_inits,
        r"pred_inst_ids\[0\] must be a whole number",
    ),
    "inits_rle_40000_square": FileCase(
        _pickled("results_x.pkl", _result(pred_masks_rle=[_HUGE_RLE, None])),
        read_inits,
        r"pred_masks_rle\[0\]: size \[40000, 40000\] has .* more than",
    ),
    # init JSON
    "json_nested_100000_deep": FileCase(_text("init.json", _DEEP), read_init_json, r"nested too deeply"),
    "json_integer_of_5000_digits": FileCase(
        _text("init.json", _init_json().replace('"obj_id": 6', '"obj_id": ' + "7" * 5000, 1)),
        read_init_json,
        r"is not valid JSON",
    ),
    "json_obj_id_1e400": FileCase(
        _text("init.json", _init_json().replace('"obj_id": 6', '"obj_id": 1e400')),
        read_init_json,
        r"entry 0: obj_id must be a whole number, got inf",
    ),
    "json_obj_id_string": FileCase(
        _text("init.json", _init_json(obj_id="6")), read_init_json, r"entry 1: obj_id must be a whole number"
    ),
    "json_obj_id_true": FileCase(
        _text("init.json", _init_json(obj_id=True)), read_init_json, r"entry 1: obj_id must be a whole number"
    ),
    "json_obj_id_fraction": FileCase(
        _text("init.json", _init_json(obj_id=2.5)), read_init_json, r"entry 1: obj_id must be a whole number"
    ),
    "json_inst_id_1e400": FileCase(
        _text("init.json", _init_json(inst_id=1).replace('"inst_id": 1', '"inst_id": 1e400')),
        read_inits,
        r"entry 1 inst_id must be a whole number",
    ),
    "json_inst_id_string": FileCase(
        _text("init.json", _init_json(inst_id="3")), read_inits, r"entry 1 inst_id must be a whole number"
    ),
    "json_mug_handle_no": FileCase(
        _text("init.json", _init_json(mug_handle="no")), read_init_json, r"entry 1: mug_handle must be 0 / 1"
    ),
    "json_bbox_not_a_list": FileCase(
        _text("init.json", _init_json(bbox_est=5)),
        read_init_json,
        r"entry 1: bbox_est must be 4 finite numbers",
    ),
    "json_bbox_nan": FileCase(
        _text("init.json", _init_json(bbox_est=[1, 2, math.nan, 4])),
        read_init_json,
        r"entry 1: bbox_est must be 4 finite numbers",
    ),
    "json_score_bool": FileCase(
        _text("init.json", _init_json(score=True)), read_init_json, r"entry 1: score must be a finite number"
    ),
    "json_pose_strings": FileCase(
        _text("init.json", _init_json(pose_est=[["1"] * 4] * 3)),
        read_init_json,
        r"entry 1: pose_est must hold real numbers",
    ),
    "json_scale_bools": FileCase(
        _text("init.json", _init_json(scale_est=[True] * 3)),
        read_init_json,
        r"entry 1: scale_est must hold real numbers",
    ),
    "json_rle_40000_square": FileCase(
        _text("init.json", _init_json(segmentation=_HUGE_RLE)),
        read_init_json,
        r"entry 1 segmentation: size \[40000, 40000\] has 1600000000 pixels",
    ),
    "json_rle_size_inf": FileCase(
        _text(
            "init.json",
            _init_json(segmentation={"size": [1, 2], "counts": [2]}).replace("[1, 2]", "[1e400, 2]"),
        ),
        read_init_json,
        r"segmentation: size must be a whole number, got inf",
    ),
    "json_rle_size_zero": FileCase(
        _text("init.json", _init_json(segmentation={"size": [0, 5], "counts": []})),
        read_init_json,
        r"segmentation: size must be \[H, W\] with H, W >= 1",
    ),
    "json_rle_counts_too_short": FileCase(
        _text("init.json", _init_json(segmentation={"size": [3, 3], "counts": "0"})),
        read_init_json,
        r"compressed counts sum to 0, not H\*W = 9",
    ),
    "json_rle_counts_negative": FileCase(
        _text("init.json", _init_json(segmentation={"size": [3, 3], "counts": [10, -1]})),
        read_init_json,
        r"counts must be run lengths between 0 and H\*W",
    ),
    "json_rle_counts_bad_chars": FileCase(
        _text("init.json", _init_json(segmentation={"size": [3, 3], "counts": "zz~"})),
        read_init_json,
        r"not a compressed RLE character",
    ),
    "json_rle_counts_fractions": FileCase(
        _text("init.json", _init_json(segmentation={"size": [3, 3], "counts": [4.5, 4.5]})),
        read_init_json,
        r"counts must hold whole numbers",
    ),
    "json_not_utf8": FileCase(_text("init.json", b'{"a": "\xff\xfe"}'), read_init_json, r"is not valid JSON"),
    # BOP scenes
    "bop_scene_gt_nested_deep": FileCase(
        _bop_file("scene_gt.json", text=_DEEP), _scene, r"nested too deeply"
    ),
    "bop_obj_id_1e400": FileCase(_inf_gt, _gt, r"gt 0 obj_id must be a whole number, got inf"),
    "bop_obj_id_1e400_frame": FileCase(_inf_gt, _bop_frame, r"gt 0 obj_id must be a whole number, got inf"),
    "bop_obj_id_string": FileCase(
        _bop_file("scene_gt.json", _set_gt("obj_id", "1")), _gt, r"gt 0 obj_id must be"
    ),
    "bop_gt_not_a_list": FileCase(
        _bop_file("scene_gt.json", lambda d: {"0": 5}), _scene, r"image 0 must map to a list of objects"
    ),
    "bop_camera_not_an_object": FileCase(
        _bop_file("scene_camera.json", lambda d: {"0": [1, 2]}), _scene, r"image 0 must map to an object"
    ),
    "bop_bbox_visib_inf": FileCase(_inf_box, _bop_frame, r"gt 0 bbox_visib: contains NaN or inf"),
    "bop_bbox_visib_fraction": FileCase(
        _bop_file("scene_gt_info.json", lambda d: (d["0"][0].update(bbox_visib=[1.5, 2, 3, 4]), d)[1]),
        _bop_frame,
        r"bbox_visib: expected 4 whole numbers",
    ),
    "bop_visib_fract_string": FileCase(
        _bop_file("scene_gt_info.json", lambda d: (d["0"][0].update(visib_fract="high"), d)[1]),
        _gt,
        r"visib_fract: expected 1 numbers",
    ),
    "bop_depth_scale_string": FileCase(
        _bop_file("scene_camera.json", lambda d: (d["0"].update(depth_scale="0.1"), d)[1]),
        _bop_frame,
        r"depth_scale: expected 1 numbers",
    ),
    "bop_cam_K_bools": FileCase(
        _bop_file("scene_camera.json", lambda d: (d["0"].update(cam_K=[True] * 9), d)[1]),
        _bop_frame,
        r"cam_K: expected 9 numbers",
    ),
    "bop_models_info_symmetries_int": FileCase(
        _bop_file("../../models/models_info.json", lambda d: (d["1"].update(symmetries_discrete=5), d)[1]),
        load_models_info,
        r"symmetries_discrete must be a list",
    ),
    "bop_key_not_an_id": FileCase(
        _bop_file("scene_camera.json", lambda d: {"1_0": d["0"], **d}), _scene, r"keys must be integer ids"
    ),
    "bop_targets_nested_deep": FileCase(_text("targets.json", _DEEP), read_bop_targets, r"nested too deeply"),
    # BOP19 CSVs
    "csv_id_exponent": FileCase(
        _text("r.csv", _CSV_HEAD + f"1e3,1,1,0.5,{_R},0 0 500,-1\n"),
        read_bop_results,
        r"line 2: scene_id must be an integer",
    ),
    "csv_id_30_digits": FileCase(
        _text("r.csv", _CSV_HEAD + f"{10**30},1,1,0.5,{_R},0 0 500,-1\n"),
        read_bop_results,
        r"line 2: scene_id must be an integer",
    ),
    "csv_id_arabic_digit": FileCase(
        _text("r.csv", _CSV_HEAD + f"1,\u0663,1,0.5,{_R},0 0 500,-1\n"),
        read_bop_results,
        r"line 2: im_id must be an integer",
    ),
    "csv_t_1e400": FileCase(
        _text("r.csv", _CSV_HEAD + f"1,1,1,0.5,{_R},0 0 1e400,-1\n"),
        read_bop_results,
        r"line 2: t contains NaN or inf",
    ),
    "csv_not_utf8": FileCase(
        _text("r.csv", _CSV_HEAD.encode() + b"\xff\xfe\n"), read_bop_results, r"is not a text file"
    ),
    # intrinsics.json
    "intrinsics_width_1e400": FileCase(
        _intrinsics('{"fx": 1, "fy": 1, "cx": 1, "cy": 1, "width": 1e400}'),
        lambda p: default_intrinsics(p.parent),
        r"width must be a whole number",
    ),
    "intrinsics_a_list": FileCase(
        _intrinsics("[1, 2, 3]"), lambda p: default_intrinsics(p.parent), r"expected a json object"
    ),
    "intrinsics_nested_deep": FileCase(
        _intrinsics(_DEEP), lambda p: default_intrinsics(p.parent), r"nested too deeply"
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_bad_file_is_refused_naming_it(tmp_path: Path, name: str) -> None:
    case = CASES[name]
    path = case.write(tmp_path)
    before = path.read_bytes()
    with pytest.raises(Exception) as info:
        case.read(path)
    assert type(info.value) is case.error, f"{type(info.value).__name__}: {info.value}"
    msg = str(info.value)
    assert str(path.resolve()) in msg or str(path) in msg, f"the message does not name {path}: {msg}"
    assert re.search(case.match, msg), msg
    assert path.read_bytes() == before


def test_good_files_of_the_cases_read(tmp_path: Path) -> None:
    """The bases the cases start from are valid: each refusal is the one change's doing."""
    (tmp_path / "l.pkl").write_bytes(pickle.dumps(_label()))
    assert read_label(tmp_path / "l.pkl")["bboxes"].dtype == np.int32  # kept
    (tmp_path / "results_x.pkl").write_bytes(pickle.dumps(_result(pred_inst_ids=[1, 2])))
    r = read_results_pkl(tmp_path / "results_x.pkl")
    assert len(r.gt) == 1 and len(r.pred) == 2 and r.pred[0].score == pytest.approx(0.9)
    assert len(read_inits(tmp_path / "results_x.pkl")[0].objects) == 2
    (tmp_path / "i.json").write_text(_init_json(mug_handle=True))
    (a, b) = read_init_json(tmp_path / "i.json")["scene_1/0000"]
    assert np.array_equal(a.mask, _MASK) and b.handle_visible and not a.handle_visible
    (tmp_path / "r.csv").write_text(_CSV_HEAD + f"1,1,1,0.5,{_R},0 0 500,-1\n")
    assert len(read_bop_results(tmp_path / "r.csv")) == 1
    sd, _, _ = make_bop(tmp_path / "bop")
    assert len(_bop_frame(sd / "scene_gt.json").objects) == 1 and len(_gt(sd / "scene_gt.json")) == 2


def test_a_40000_square_rle_is_refused_before_any_pixel(tmp_path: Path) -> None:
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match="more than the"):
            decode_rle(_HUGE_RLE, "x")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20
    with pytest.raises(ValueError, match=r"size is \[6, 5\] but the image is \[480, 640\]"):
        decode_rle(encode_rle(_MASK), "x", shape=(480, 640))


@settings(max_examples=150, deadline=None, derandomize=True, database=None)
@given(st.integers(1, 40), st.integers(1, 40), st.floats(0, 1), st.integers(0, 2**32 - 1))
def test_rle_runs_agree_with_pycocotools(h: int, w: int, fill: float, seed: int) -> None:
    """The run check reads compressed counts as pycocotools does: every encoding decodes back."""
    m = np.random.default_rng(seed).random((h, w)) < fill
    rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
    assert np.array_equal(decode_rle({"size": [h, w], "counts": rle["counts"].decode()}), m)
    assert np.array_equal(decode_rle(encode_rle(m, compressed=False)), m)


# ----------------------------------------------------------------------------- atomic writes
def _leftovers(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.name.endswith(".tmp"))


def test_atomic_writes_from_threads_never_collide(tmp_path: Path) -> None:
    errors: list[BaseException] = []

    def work(k: int) -> None:
        try:
            for j in range(25):
                atomic_write_text(tmp_path / "shared.txt", f"{k} {j}\n" * 100)
                atomic_write_bytes(tmp_path / f"own_{k}.bin", bytes([k]) * 1000)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert _leftovers(tmp_path) == []
    lines = (tmp_path / "shared.txt").read_text().splitlines()
    assert len(lines) == 100 and len(set(lines)) == 1  # one whole write, never a mix
    assert all((tmp_path / f"own_{k}.bin").read_bytes() == bytes([k]) * 1000 for k in range(8))


def test_atomic_writes_from_processes_never_collide(tmp_path: Path) -> None:
    code = (
        "import sys; from catre.data.io import atomic_write_text as w\n"
        "for j in range(40): w(sys.argv[1] + '/shared.txt', sys.argv[2] * 5000)\n"
    )
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path), c]) for c in "ab"]
    assert [p.wait(timeout=300) for p in procs] == [0, 0]
    assert _leftovers(tmp_path) == []
    assert (tmp_path / "shared.txt").read_text() in ("a" * 5000, "b" * 5000)


def test_atomic_write_mode_follows_the_umask(tmp_path: Path) -> None:
    old = os.umask(0o027)
    try:
        p = atomic_write_text(tmp_path / "m.txt", "x")
    finally:
        os.umask(old)
    assert p.stat().st_mode & 0o777 == 0o640


def _fail(exc: BaseException) -> Callable[..., Any]:
    def replace(*args: Any) -> None:
        raise exc

    return replace


@pytest.mark.parametrize("exc", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_a_failed_atomic_write_leaves_nothing(tmp_path: Path, monkeypatch, exc: BaseException) -> None:
    (tmp_path / "keep.txt").write_text("old")
    monkeypatch.setattr(os, "replace", _fail(exc))
    with pytest.raises(ValueError if isinstance(exc, OSError) else KeyboardInterrupt) as info:
        atomic_write_text(tmp_path / "keep.txt", "new")
    if isinstance(exc, OSError):
        assert "keep.txt" in str(info.value) and "No space left" in str(info.value)
    assert _leftovers(tmp_path) == [] and (tmp_path / "keep.txt").read_text() == "old"


def test_atomic_write_into_a_file_as_folder_is_refused(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match=r"cannot write .*f/out\.txt"):
        atomic_write_text(tmp_path / "f" / "out.txt", "y")
    with pytest.raises(ValueError, match="is a directory"):
        atomic_write_text(tmp_path, "y")
    assert _leftovers(tmp_path) == [] and (tmp_path / "f").read_text() == "x"


# ----------------------------------------------------------------------------- the fuzz
_NP_ODD = [
    np.array(["a", "b"]),
    np.ones((2, 2), complex),
    np.ones(3, bool),
    np.zeros((0,)),
    np.full((2, 3, 3), np.nan),
    np.arange(7, dtype=">f4"),
    np.float16(1.0),
    np.str_("x"),
    np.zeros((2, 4), np.int8),
    np.ones((1, 1, 1, 1)),
    np.int64(2**62),
    np.full((2, 4), np.inf),
    (1, 2),
    {1, 2},
    b"\x00\xff",
]
_ODD = [
    math.nan,
    math.inf,
    -math.inf,
    2**70,
    -(2**63) - 1,
    -1,
    0,
    0.5,
    1e300,
    "",
    "x",
    "1",
    None,
    True,
    False,
    [],
    {},
    [[1, 2], [3]],
    [1, 2, 3],
    {"a": 1},
    [math.nan] * 4,
    [40000, 40000],
    [[0.0] * 4] * 3,
]


def _nodes(obj: Any, path: tuple = ()) -> list[tuple]:
    out = [path]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _nodes(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _nodes(v, (*path, i))
    return out


def _get(obj: Any, path: tuple) -> Any:
    for k in path:
        obj = obj[k]
    return obj


def _sized(node: Any) -> bool:
    return isinstance(node, list | np.ndarray) and np.ndim(node) > 0 and len(node) > 0


@st.composite
def _mutated(draw: Callable, base: Any, odd: list) -> Any:
    """``base`` with 0-3 of: a node replaced by an odd value, dropped, shortened or grown."""
    obj = copy.deepcopy(base)
    for _ in range(draw(st.integers(0, 3))):
        path = draw(st.sampled_from(_nodes(obj)))
        how = draw(st.sampled_from(("replace", "replace", "drop", "shrink", "grow")))
        if not path:
            if how == "replace":
                obj = copy.deepcopy(draw(st.sampled_from(odd)))
            continue
        parent, key = _get(obj, path[:-1]), path[-1]
        node = parent[key]
        if how == "replace":
            parent[key] = copy.deepcopy(draw(st.sampled_from(odd)))
        elif how == "drop":
            del parent[key]
        elif how == "shrink" and _sized(node):
            parent[key] = node[1:]
        elif how == "grow" and _sized(node):
            parent[key] = (
                np.concatenate([node, node[:1]]) if isinstance(node, np.ndarray) else [*node, node[0]]
            )
    return obj


@st.composite
def _damaged(draw: Callable, data: bytes) -> bytes:
    """``data`` kept, truncated, with bytes flipped or inserted, or replaced by random bytes."""
    how = draw(st.sampled_from(("keep", "keep", "keep", "truncate", "flip", "insert", "random")))
    if how == "truncate" and data:
        return data[: draw(st.integers(0, len(data) - 1))]
    if how == "flip" and data:
        b = bytearray(data)
        for _ in range(draw(st.integers(1, 5))):
            b[draw(st.integers(0, len(b) - 1))] = draw(st.integers(0, 255))
        return bytes(b)
    if how == "insert":
        at = draw(st.integers(0, len(data)))
        return data[:at] + draw(st.binary(min_size=1, max_size=16)) + data[at:]
    if how == "random":
        return draw(st.binary(max_size=300))
    return data


def _read_cleanly(read: Callable[[], Any], names: str) -> None:
    """``read()`` returns, or raises ValueError / FileNotFoundError naming ``names``; its traced
    peak allocation stays below :data:`ALLOC_BOUND`."""
    tracemalloc.start()
    try:
        read()
    except (ValueError, FileNotFoundError) as exc:
        assert names in str(exc), f"the message does not name {names}: {exc}"
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak < ALLOC_BOUND, f"peak allocation {peak} bytes"


_FUZZ = settings(
    max_examples=100,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)


@dataclass
class FuzzSet:
    """Valid files the fuzz starts from: a NOCS frame and a BOP scene, with their bases."""

    root: Path
    label: dict
    bop_scene: Path
    bop_texts: dict[str, str]


@pytest.fixture(scope="module")
def fuzz_set() -> Any:
    with tempfile.TemporaryDirectory(prefix="fuzz_") as d:
        root = Path(d)
        make_nocs_frame(root / "real_test")
        sd, _, _ = make_bop(root / "bop")
        label = pickle.loads((root / "real_test" / "scene_1" / "0000_label.pkl").read_bytes())
        names = ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")
        yield FuzzSet(root, label, sd, {n: (sd / n).read_text() for n in names})


@_FUZZ
@given(data=st.data())
def test_fuzz_label_pickles(fuzz_set: FuzzSet, data: st.DataObject) -> None:
    frame = fuzz_set.root / "real_test"
    p = frame / "scene_1" / "0000_label.pkl"
    obj = data.draw(_mutated(fuzz_set.label, _ODD + _NP_ODD))
    p.write_bytes(data.draw(_damaged(pickle.dumps(obj, protocol=data.draw(st.integers(2, 5))))))
    reader = data.draw(st.sampled_from((read_label, lambda q: read_frame(frame, "scene_1/0000"))))
    _read_cleanly(lambda: reader(p), str(p))


@_FUZZ
@given(data=st.data())
def test_fuzz_results_pickles(fuzz_set: FuzzSet, data: st.DataObject) -> None:
    p = fuzz_set.root / "results_scene_1_0000.pkl"
    base = _result(pred_inst_ids=[1, 2], pred_masks_rle=[encode_rle(_MASK), None])
    obj = data.draw(_mutated(base, _ODD + _NP_ODD))
    p.write_bytes(data.draw(_damaged(pickle.dumps(obj, protocol=data.draw(st.integers(2, 5))))))
    reader = data.draw(st.sampled_from((read_results_pkl, read_inits)))
    _read_cleanly(lambda: reader(p), str(p))


def _json_text(draw: Callable, obj: Any) -> bytes:
    text = json.dumps(obj)
    if draw(st.booleans()):  # numbers JSON can hold but json.dumps never writes
        odd = draw(st.sampled_from(("1e400", "-1e400", "7" * 5000, "[" * 3000 + "]" * 3000, "1.5e-400")))
        spots = [m.start() for m in re.finditer(r"(?<![\w.])\d+(\.\d+)?", text)]
        if spots:
            at = draw(st.sampled_from(spots))
            m = re.compile(r"\d+(\.\d+)?").match(text, at)
            text = text[:at] + odd + text[m.end() :]  # type: ignore[union-attr]
    return draw(_damaged(text.encode()))


@_FUZZ
@given(data=st.data())
def test_fuzz_init_json(fuzz_set: FuzzSet, data: st.DataObject) -> None:
    p = fuzz_set.root / "init.json"
    base = {"scene_1/0000": [_entry(), _entry(inst_id=3, segmentation=encode_rle(_MASK, compressed=False))]}
    p.write_bytes(_json_text(data.draw, data.draw(_mutated(base, _ODD))))
    reader = data.draw(st.sampled_from((read_init_json, read_inits)))
    _read_cleanly(lambda: reader(p), str(p))


_CSV_ODD = ["nan", "inf", "1e400", "-1", "", "x", "1e3", "\u0663", "9" * 30, "0.5 0.5", "1,2", "-0", " 3 "]


@_FUZZ
@given(data=st.data())
def test_fuzz_bop_csv(fuzz_set: FuzzSet, data: st.DataObject) -> None:
    p = fuzz_set.root / "res.csv"
    rows = [
        [str(s), str(i), str(o), "0.5", _R, "10 -5 600", "0.25"]
        for s, i, o in ((1, 1, 1), (1, 1, 2), (2, 3, 1))
    ]
    for _ in range(data.draw(st.integers(0, 3))):
        r = data.draw(st.integers(0, len(rows) - 1))
        how = data.draw(st.sampled_from(("field", "field", "drop", "add", "dup")))
        c = data.draw(st.integers(0, len(rows[r]) - 1))
        if how == "field":
            rows[r][c] = data.draw(st.sampled_from(_CSV_ODD))
        elif how == "drop":
            del rows[r][c]
        elif how == "add":
            rows[r].insert(c, data.draw(st.sampled_from(_CSV_ODD)))
        else:
            rows.append(list(rows[r]))
    text = _CSV_HEAD + "".join(",".join(r) + "\n" for r in rows)
    p.write_bytes(data.draw(_damaged(text.encode())))
    _read_cleanly(lambda: read_bop_results(p), str(p))


@_FUZZ
@given(data=st.data())
def test_fuzz_bop_scene_json(fuzz_set: FuzzSet, data: st.DataObject) -> None:
    sd, bases = fuzz_set.bop_scene, fuzz_set.bop_texts
    for n, text in bases.items():
        (sd / n).write_text(text)
    name = data.draw(st.sampled_from(sorted(bases)))
    (sd / name).write_bytes(_json_text(data.draw, data.draw(_mutated(json.loads(bases[name]), _ODD))))
    infos = load_models_info(sd.parents[1] / "models" / "models_info.json")

    def read() -> None:
        sc = read_bop_scene(sd)
        for im in sc.im_ids:
            read_bop_gt(sc, im)
            read_bop_frame(sc, im, infos)

    _read_cleanly(read, str(sd))
