"""How a :class:`~catre.Refiner` refines: one frozen :class:`RefineOptions` and its named presets.

Every switch of the refinement lives here, with its default, and every combination that cannot
work is refused here (:meth:`RefineOptions.__post_init__`), so the command line, the pipelines
and the tracker only choose a preset and override fields. What belongs to one weight file (its
rotation hold, its recommended preset) lives on its registry entry
(:class:`catre.model.pretrained.PretrainedEntry`), not here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

from ..checks import check_count
from ..geometry.symmetry import CATEGORIES

__all__ = ["PRESETS", "Precision", "RefineOptions", "get_options"]

#: Most iterations per call and most point draws a refinement may ask for; the history of every
#: iteration and the draws are allocated at once, so larger values are refused up front.
MAX_ITERS = 100
MAX_DRAWS = 64

Precision = Literal["fp32", "bf16", "auto"]
PRECISIONS: tuple[str, ...] = ("fp32", "bf16", "auto")


def _check_at_most(value: int, name: str, bound: int) -> None:
    if value > bound:
        raise ValueError(f"{name} must be at most {bound}, got {value!r}")


def _check_bool(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return value


def _check_rot_iters(value: Any) -> Mapping[str, int] | None:
    if value is None:
        return None
    if not isinstance(value, Mapping):
        raise ValueError(f"rot_iters must map category names to iteration counts, got {value!r}")
    unknown = sorted(str(c) for c in value if c not in CATEGORIES)
    if unknown:
        raise ValueError(
            f"rot_iters: unknown categor{'y' if len(unknown) == 1 else 'ies'} {unknown} "
            f"(known: {list(CATEGORIES)})"
        )
    return MappingProxyType(
        {str(c): check_count(k, f"rot_iters[{c!r}]", minimum=0) for c, k in value.items()}
    )


def _check_fraction(value: Any, name: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < 1:
        raise ValueError(f"{name} must be a fraction of the box diagonal in (0, 1) or None, got {value!r}")
    return float(value)


def _check_early_exit(value: Any) -> tuple[float, float] | None:
    if value is None:
        return None
    if isinstance(value, str):
        raise ValueError(f"early_exit must be (degrees, fraction) or None, got {value!r}")
    try:
        deg, frac = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"early_exit must be (degrees, fraction) or None, got {value!r}") from None
    if not (0 <= deg < 180 and 0 <= frac < 1):
        raise ValueError(f"early_exit: degrees must be in [0, 180) and fraction in [0, 1), got {value!r}")
    return deg, frac


@dataclass(frozen=True)
class RefineOptions:
    """The refinement's switches (frozen; derive variants with :meth:`replace`).

    Attributes:
        iters: iterations per call (None: the model's, 4).
        fit_gate: keep an iteration's estimate only when it fits the observation better than the
            kept one (:mod:`catre.refiner.loop`); False returns the last iteration, as the
            reference implementation does.
        gate_init: with the fit gate, the init competes too (the tracker's previous estimate);
            needs ``fit_gate``, not with ``recrop``.
        draws: independent N_o-point draws of each observed cloud whose network outputs are
            averaged at every iteration (1: the paper's).
        rot_iters: category -> how many iterations update its rotation (later ones refine only
            translation and size); ``{}``: every iteration (the paper's); None: the weight file's
            own hold (its registry entry), none for weights without an entry.
        recrop: re-crop the observed cloud around each iteration's estimate (every method).
        remove_plane: drop the points of the frame's support plane before refining (every method).
        precision: ``"fp32"``, ``"bf16"`` (a bf16 network copy, poses composed in fp32) or
            ``"auto"`` (bf16 where the device computes it natively, else fp32:
            :func:`catre.refiner.catre.native_bf16`).
        chunk_size: objects per forward pass (None: about 4096 points per chunk).
        seed: seed of the point sampling, so a call is reproducible.
        compile: compile the network with ``torch.compile`` (meant for GPUs).
        early_exit: ``(degrees, fraction)``: an object stops iterating once an iteration turned it
            by less than ``degrees`` and moved its centre and changed its size each by less than
            ``fraction`` of its box diagonal (its later iterations repeat that pose); None: every
            object runs every iteration (the paper's).
        icp_finish: instance level: after the last iteration, rigid point-to-point ICP of the
            object's own model against the observed points (Open3D), with this correspondence
            cut-off as a fraction of the model's box diagonal; its pose is kept only where it fits
            at least as well (:func:`catre.refiner.loop.icp_finish`). None: off (the paper's). A
            category-level refiner has no model to align: its options resolve it to None.
        base_trim: category level: before every iteration, replace the observed points in the
            object's base band that lie off the prior's footprint by more than this fraction of
            the box diagonal (table points of a leaking mask; :func:`catre.refiner.loop.trim_base`).
            None: off (the paper's). An instance-level refiner resolves it to None.
    """

    iters: int | None = None
    fit_gate: bool = True
    gate_init: bool = False
    draws: int = 1
    rot_iters: Mapping[str, int] | None = field(default_factory=lambda: MappingProxyType({}))
    recrop: bool = False
    remove_plane: bool = False
    precision: Precision = "fp32"
    chunk_size: int | None = None
    seed: int = 0
    compile: bool = False
    early_exit: tuple[float, float] | None = None
    icp_finish: float | None = None
    base_trim: float | None = None

    def __post_init__(self) -> None:
        for name in ("fit_gate", "gate_init", "recrop", "remove_plane", "compile"):
            _check_bool(getattr(self, name), name)
        if self.iters is not None:
            check_count(self.iters, "iters")
            _check_at_most(self.iters, "iters", MAX_ITERS)
        check_count(self.draws, "draws")
        _check_at_most(self.draws, "draws", MAX_DRAWS)
        if self.chunk_size is not None:
            check_count(self.chunk_size, "chunk_size")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a whole number >= 0, got {self.seed!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        object.__setattr__(self, "rot_iters", _check_rot_iters(self.rot_iters))
        object.__setattr__(self, "early_exit", _check_early_exit(self.early_exit))
        object.__setattr__(self, "icp_finish", _check_fraction(self.icp_finish, "icp_finish"))
        object.__setattr__(self, "base_trim", _check_fraction(self.base_trim, "base_trim"))
        # the incompatible pairs, each refused here and nowhere else
        if self.gate_init and not self.fit_gate:
            raise ValueError("gate_init: the init competes in the fit gate; it needs fit_gate=True")
        if self.recrop and (self.fit_gate or self.early_exit is not None):
            clash = [n for n, on in (("fit_gate", self.fit_gate), ("early_exit", self.early_exit)) if on]
            raise ValueError(
                f"recrop with {' and '.join(clash)}: recrop gives each iteration another observed cloud "
                "(one call per iteration), so the fit gate cannot compare iterations and there is no run "
                "of iterations to stop early; set fit_gate=False and early_exit=None with recrop=True"
            )

    def replace(self, **changes: Any) -> RefineOptions:
        """A copy with ``changes`` applied (checked like a new one)."""
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ValueError(
                f"unknown refine option(s) {unknown}; options: {[f.name for f in dataclasses.fields(self)]}"
            )
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (JSON- and pickle-safe), as results files record them."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["rot_iters"] = None if self.rot_iters is None else dict(self.rot_iters)
        out["early_exit"] = None if self.early_exit is None else list(self.early_exit)
        return out

    def __reduce__(self) -> tuple[Any, ...]:  # the read-only rot_iters mapping does not pickle
        return (_from_dict, (self.to_dict(),))


def _from_dict(values: dict[str, Any]) -> RefineOptions:
    return RefineOptions(**values)


#: The named presets. ``paper``: the reference behaviour (last iteration, one draw, every
#: rotation, fp32), to reproduce the paper's figures. ``refine``: dataset refinement, accuracy
#: first (fit gate, 4 point draws, the weights' rotation hold; docs/experiments/point_draws.md).
#: ``fast``: one draw with the fit gate and the early exit (``catre demo``, single calls;
#: docs/experiments/early_exit.md). ``track``: the tracker's, one iteration per frame (as the
#: paper tracks), whose init is the previous estimate and competes in the gate
#: (docs/experiments/tracking.md). Every preset but ``paper`` runs bf16
#: where the device computes it natively (``precision="auto"``) and, at the instance level,
#: finishes with ICP (``icp_finish``; docs/experiments/instance_level.md).
EARLY_EXIT: tuple[float, float] = (3.0, 0.03)
ICP_FINISH: float = 0.1
PRESETS: Mapping[str, RefineOptions] = MappingProxyType(
    {
        "paper": RefineOptions(fit_gate=False),
        "refine": RefineOptions(draws=4, rot_iters=None, precision="auto", icp_finish=ICP_FINISH),
        "fast": RefineOptions(early_exit=EARLY_EXIT, precision="auto", icp_finish=ICP_FINISH),
        "track": RefineOptions(iters=1, gate_init=True, precision="auto", icp_finish=ICP_FINISH),
    }
)


def get_options(
    options: RefineOptions | str | None = None, default: str = "fast", **overrides: Any
) -> RefineOptions:
    """Options from a preset name or an instance (None: the preset ``default``), with
    ``overrides`` applied: ``get_options("paper", draws=8)``."""
    if options is None:
        options = default
    if isinstance(options, str):
        if options not in PRESETS:
            raise ValueError(f"unknown preset {options!r}; presets: {', '.join(PRESETS)}")
        options = PRESETS[options]
    if not isinstance(options, RefineOptions):
        raise ValueError(f"options must be a preset name or a RefineOptions, got {type(options).__name__}")
    return options.replace(**overrides) if overrides else options
