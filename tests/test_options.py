"""RefineOptions and its presets: one construction point, frozen, combinations refused in one
place, weight-specific policy only from the registry entry, options recorded in every result."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

import catre
from catre.model.pretrained import REGISTRY, get_entry, load_pretrained, load_weights
from catre.refiner import PRESETS, RefineOptions, get_options, native_bf16


def test_the_presets_and_what_they_switch() -> None:
    assert set(PRESETS) == {"paper", "refine", "fast", "track"}
    paper = PRESETS["paper"]  # the reference: last iteration, one draw, every rotation
    assert (paper.fit_gate, paper.draws, paper.rot_iters, paper.gate_init) == (False, 1, {}, False)
    assert (paper.early_exit, paper.precision) == (None, "fp32")
    refine = PRESETS["refine"]  # dataset refinement: gate, draws, the weights' own hold
    assert (refine.fit_gate, refine.draws, refine.rot_iters, refine.early_exit) == (True, 4, None, None)
    fast, track = PRESETS["fast"], PRESETS["track"]
    assert (fast.fit_gate, fast.draws, fast.rot_iters, fast.gate_init) == (True, 1, {}, False)
    assert fast.early_exit == (3.0, 0.03)
    assert {o.precision for name, o in PRESETS.items() if name != "paper"} == {"auto"}
    assert (track.fit_gate, track.draws, track.gate_init, track.iters) == (True, 1, True, 1)
    for name, o in PRESETS.items():
        assert not (o.recrop or o.remove_plane or o.compile) and o.seed == 0
        assert o.iters == (1 if name == "track" else None)


def test_options_are_frozen_checked_and_refuse_combinations_naming_both() -> None:
    o = PRESETS["fast"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.draws = 8  # type: ignore[misc]
    with pytest.raises(TypeError):
        o.rot_iters["camera"] = 2  # type: ignore[index]
    with pytest.raises(ValueError, match=r"gate_init.*fit_gate"):
        RefineOptions(fit_gate=False, gate_init=True)
    with pytest.raises(ValueError, match="recrop with fit_gate"):
        RefineOptions(recrop=True)
    assert RefineOptions(recrop=True, fit_gate=False).recrop
    for name, bad in (("fit_gate", "no"), ("recrop", 1), ("gate_init", None), ("compile", "yes")):
        with pytest.raises(ValueError, match=name):
            RefineOptions(**{name: bad})
    for name, bad in (("draws", 0), ("draws", 1.5), ("iters", 0), ("chunk_size", "8"), ("seed", -1),
                      ("seed", True), ("precision", "fp16")):  # fmt: skip
        with pytest.raises(ValueError, match=name):
            RefineOptions(**{name: bad})
    with pytest.raises(ValueError, match=r"unknown preset 'quick'.*paper"):
        get_options("quick")
    with pytest.raises(ValueError, match=r"unknown refine option.*'draw'"):
        get_options("paper", draw=2)
    with pytest.raises(ValueError, match="options must be"):
        get_options(3)  # type: ignore[arg-type]
    o = get_options("paper", draws=4, rot_iters={"camera": 1})
    assert (o.fit_gate, o.draws, dict(o.rot_iters)) == (False, 4, {"camera": 1})
    assert pickle.loads(pickle.dumps(o)) == o and dataclasses.replace(o) == o
    assert o.to_dict()["rot_iters"] == {"camera": 1} and isinstance(o.to_dict()["rot_iters"], dict)


def test_draws_and_iters_have_upper_bounds_checked_before_any_allocation() -> None:
    from catre.refiner.options import MAX_DRAWS, MAX_ITERS

    assert (MAX_DRAWS, MAX_ITERS) == (64, 100)
    ok = get_options("refine", draws=MAX_DRAWS, iters=MAX_ITERS, base_trim=0.1)  # the bounds themselves
    assert (ok.draws, ok.iters, ok.base_trim) == (64, 100, 0.1)
    with pytest.raises(ValueError, match=r"^draws must be at most 64, got 65$"):
        RefineOptions(draws=65)
    with pytest.raises(ValueError, match=r"^iters must be at most 100, got 101$"):
        RefineOptions(iters=101)
    ref = catre.Refiner("catre_256")
    assert ref.resolve_iters(MAX_ITERS) == 100
    with pytest.raises(ValueError, match=r"^iters must be at most 100, got 1000000000$"):
        ref.resolve_iters(10**9)


def test_one_construction_point_and_no_attribute_set_afterwards() -> None:
    net = catre.build_model("catre_256").eval()
    ref = catre.Refiner(net, "paper", draws=2, seed=3)
    assert ref.options == PRESETS["paper"].replace(draws=2, seed=3, chunk_size=ref.chunk_size)
    assert ref.seed == 3 and ref.precision == "fp32" and ref.iters == 4
    for name in ("recrop", "remove_plane", "seed"):
        with pytest.raises(AttributeError):
            setattr(ref, name, True)
    assert catre.Refiner(net).options.fit_gate is True  # the class's default preset: fast
    assert catre.Refiner(net, RefineOptions(iters=2)).iters == 2
    auto = catre.Refiner(net, precision="auto")
    assert auto.precision == ("bf16" if native_bf16("cpu") else "fp32")  # resolved, and recorded so
    assert auto.settings()["precision"] == auto.precision


def test_weight_policy_comes_from_the_registry_entry_only() -> None:
    entry = get_entry()
    assert (
        entry.name == "catre_synth_256"
        and entry.preset == "refine"
        and dict(entry.rot_iters) == {"camera": 2}
    )
    assert get_entry("catre_instance").rot_iters == {} and get_entry("catre_instance").preset == "fast"
    for e in REGISTRY.values():
        assert e.preset in PRESETS and len(e.sha256) == 64 and e.config
    shipped = catre.Refiner.from_pretrained()
    assert (
        shipped.entry is entry and shipped.options.draws == 4 and shipped.options.rot_iters == {"camera": 2}
    )
    assert catre.Refiner.from_pretrained(options="paper").options.rot_iters == {}
    # the same weights without their entry (a --ckpt file): no hold unless asked
    bare = catre.Refiner(load_pretrained(), "refine")
    assert bare.options.rot_iters == {} and bare.settings()["weights"] is None
    assert catre.Refiner(load_pretrained(), "refine", rot_iters={"camera": 2}).options.rot_iters == {
        "camera": 2
    }
    for bad in ("", 3):
        with pytest.raises(ValueError, match="pretrained model name"):
            catre.Refiner.from_pretrained(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="one weight source"):
        load_weights(ckpt="a.pt", official="b.pth")
    net, none = load_weights(random_config="catre_256")
    assert none is None and net.config == catre.model.config.get_config("catre_256")


def test_every_result_records_its_options() -> None:
    rng = np.random.default_rng(0)
    ref = catre.Refiner(catre.build_model("catre_256").eval(), "paper", iters=2)
    pts = rng.normal([0, 0, 0.7], 0.03, (300, 3))
    out = ref.refine(pts, "mug", np.eye(3), np.array([0, 0, 0.7]), np.array([0.1, 0.1, 0.1]))
    assert out.options is ref.options and len(out.history) == 2
    assert ref.settings()["fit_gate"] is False and ref.settings()["method"] == "catre"


def test_the_command_line_spells_the_library_names_and_parses_without_torch() -> None:
    import subprocess
    import sys

    from catre.baselines.icp import ICP_DIRECTIONS, ICP_METHODS
    from catre.cli import common, perturb
    from catre.data.inits.perturb import BOP_PROFILES, PROFILE_NAMES

    assert common.PRESET_NAMES == tuple(PRESETS)
    assert (common.ICP_METHODS, common.ICP_DIRECTIONS) == (ICP_METHODS, ICP_DIRECTIONS)
    assert (perturb.PROFILE_NAMES, perturb.BOP_PROFILES) == (PROFILE_NAMES, tuple(BOP_PROFILES))
    probe = (
        "import sys\nfrom catre.cli.main import SUBCOMMANDS, main\n"
        "for argv in [['--help']] + [[c.replace('_', '-'), '--help'] for c in SUBCOMMANDS]:\n"
        "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
        "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH')\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip().endswith("NO-TORCH")
