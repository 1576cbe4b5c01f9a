"""Refine the inits of a whole NOCS-layout data set with any method, and write results files.

Inputs: a NOCS-layout ``data`` directory (``scene_k/XXXX_{depth,mask,meta,label}``) and init
poses in any format :func:`catre.data.inits.sources.read_inits` reads (a ``results_*.pkl`` directory from
NOCS / SPD / DualPoseNet / ``catre perturb``, or the reference init JSON). All objects of a frame
are refined in one batch; each object's mask follows the rule of :mod:`catre.data.inits.sources` and its
points are drawn with :func:`catre.data.inits.sources.object_seed`, so CATRE, ICP and "no refinement"
(:func:`make_refiner`) see exactly the same observations.

Output (``out``): one ``results_*.pkl`` per frame that ``catre eval nocs`` and SPD's
``compute_mAP`` read: ``pred_RTs`` / ``pred_scales`` hold the refined poses, every other key is
copied (gt_*, pred_scores, pred_bboxes, pred_class_ids, ...), plus

- ``pred_RTs_iter (K+1, n, 4, 4)`` / ``pred_scales_iter (K+1, n, 3)``: index 0 the initial pose,
  then one entry per iteration (the layout :mod:`catre.eval.plots` reads);
- ``refine_ok (n,)`` bool: False for objects that were *not* refined (no mask, empty mask, no
  depth, too few points, diverged, an init that is no pose): they keep their initial pose
  everywhere; ``refine_errors`` (n strings, "" when refined) says why, naming the init's file and
  entry for an unusable init, ``refine_reasons`` (n strings) the reason's code;
  ``refine_mask_source`` (n strings: ``own``, ``named``, ``box``, ``nearest`` or "") where each
  mask came from; ``refine_fit (n,)`` the fit score of each refined pose (share of its observed
  points near the posed prior, :func:`catre.geometry.fit.fit_score`; NaN where not refined);
  ``refine_trimmed (n,)``, where the base trim ran, the share of each object's observed points it
  replaced (NaN where not refined); ``refine_info`` a dict of settings.

Frames whose inputs are broken (missing or unreadable files, shapes that disagree) are reported
and skipped, and counted; nothing is guessed. One init that is no pose (a NaN, a reflection, a
rotation that is not orthonormal: ``bad_init``) refuses neither its frame nor the run: its row is
written with the values as given (a NaN stays NaN, never a guessed pose), ``refine_ok`` False,
and ``catre eval nocs`` counts it as a detection that matches nothing (a false positive at its
score); every other object is refined exactly as it would be without it.
"""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..baselines import IcpRefiner, NoRefiner
from ..checks import check_pose
from ..data.formats.nocs import list_frames, read_frame
from ..data.formats.results import (
    POSE_ERROR_KEY,
    REFINE_REASONS_KEY,
    ImageResult,
    result_to_dict,
    write_results_pkl,
)
from ..data.inits.sources import (
    InitFrame,
    InitObject,
    init_masks,
    object_seed,
    output_name,
    poses_of,
    prepare_output_dir,
    read_inits,
)
from ..data.io import check_output_path, claim_output
from ..data.observation import FailReason
from ..data.pickles import load_pickle
from ..data.types import Frame, ObjectAnnotation
from ..geometry.boxes import mask_box
from ..model.catre import CATRE
from ..model.pretrained import PretrainedEntry, get_entry, load_pretrained
from ..refiner import FrameRefiner, FrameRefineResult, IcpFinish, RefineOptions, Refiner, get_options
from ..viz.draw import save_annotated
from .loop import frames_without_init, run_frames, vis_path

__all__ = [
    "METHODS",
    "FrameOutcome",
    "RefineReport",
    "default_preset",
    "make_refiner",
    "refine_dataset",
    "refine_inits",
]

Method = Literal["catre", "icp", "none"]
METHODS: tuple[str, ...] = ("catre", "icp", "none")


def default_preset(model: CATRE, entry: PretrainedEntry | None = None) -> str:
    """The preset a dataset refinement uses when none is named: the weights' recommended one
    (their registry entry), else ``refine`` at the category level and ``fast`` at the instance
    level (point draws do not pay there: docs/experiments/point_draws.md)."""
    if entry is not None:
        return entry.preset
    return "fast" if model.config.instance else "refine"


def make_refiner(
    method: Method = "catre",
    model: CATRE | None = None,
    options: RefineOptions | str | None = None,
    *,
    entry: PretrainedEntry | None = None,
    device: str = "cpu",
    priors: Mapping[str, np.ndarray] | None = None,
    n_obs: int | None = None,
    icp_method: str = "point",
    icp_direction: str = "scene-to-prior",
    icp_max_distance: float = 0.25,
    icp_max_iter: int = 50,
    **overrides: Any,
) -> FrameRefiner:
    """The refiner of a method name, every method on the same observations.

    Args:
        method: ``"catre"`` (``model``, default the shipped weights with their registry entry),
            ``"icp"`` (:class:`~catre.baselines.IcpRefiner`) or ``"none"`` (the inits unchanged).
        model: the CATRE network; for ``icp`` / ``none`` it only fixes N_o (the shipped model's
            when None) and the level, so the baselines see CATRE's points.
        options: a preset name or :class:`~catre.refiner.RefineOptions` (None:
            :func:`default_preset`); ``overrides`` replace single fields. The baselines use its
            ``seed``, ``recrop`` and ``remove_plane`` and refuse CATRE-only switches
            (``draws`` > 1, a rotation hold, ``gate_init``).
        entry: the weights' registry entry (policy: rotation hold, recommended preset).
        priors: category -> prior points instead of the bundled priors, for every method alike.
        n_obs: observed points per object, overriding the model's N_o (baselines only).
        icp_*: the ICP options (:func:`catre.baselines.icp_refine`).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "catre" and n_obs is not None:
        raise ValueError("n_obs is the CATRE model's own; it can only be set for the baselines")
    if model is None and method == "none" and n_obs is None:
        n_obs = 1024  # observes nothing: no weights to load
    if model is None and (method == "catre" or n_obs is None):
        entry = get_entry()
        model = load_pretrained(entry.name)
    preset = default_preset(model, entry) if method == "catre" else "fast"  # type: ignore[arg-type]
    opts = get_options(options, default=preset, **overrides)
    if method == "catre":
        return Refiner(model, opts, device=device, priors=priors, entry=entry)  # type: ignore[arg-type]
    for name, bad in (("draws", opts.draws > 1), ("rot_iters", bool(opts.rot_iters)),
                      ("gate_init", opts.gate_init)):  # fmt: skip
        if bad:
            raise ValueError(f"{name}: a CATRE option; method {method!r} does not take it")
    front = {"recrop": opts.recrop, "remove_plane": opts.remove_plane, "priors": priors}
    if method == "none":
        return NoRefiner(n_obs=n_obs or model.config.n_obs, seed=opts.seed, **front)  # type: ignore[union-attr]
    return IcpRefiner(
        icp_method,  # type: ignore[arg-type]
        direction=icp_direction,  # type: ignore[arg-type]
        max_distance=icp_max_distance,
        max_iter=icp_max_iter,
        n_obs=n_obs or model.config.n_obs,  # type: ignore[union-attr]
        seed=opts.seed,
        instance=model is not None and model.config.instance,
        **front,
    )


@dataclass
class FrameOutcome:
    """One frame's refinement (:func:`refine_inits`).

    Attributes:
        init: ``(R (B, 3, 3), t (B, 3), s (B, 3))`` float64, the inits.
        final: the same for the refined poses (bit-exact inits where ``ok`` is False).
        history: ``[init, iteration 1, ...]`` poses, each as ``final``.
        ok: (B,) bool; errors: B messages ("" when refined); reasons: B reason codes ("" when
            refined); mask_source: B rules of :mod:`catre.data.inits.sources` ("" = no mask);
            gt_ids: the gt instance lending each mask (None for own / no mask).
        n_valid: (B,) observed points before resampling; seconds: observation + refinement time.
        fit: (B,) fit score of each refined pose, NaN where not refined.
        result: the :class:`~catre.refiner.FrameRefineResult`, None for "no refinement".
        icp: the instance-level ICP finish per object (:class:`~catre.refiner.IcpFinish`), None
            when it did not run.
        trimmed: (B,) the share of each object's observed points the base trim replaced (NaN
            where not refined), None when it did not run.
    """

    init: tuple[np.ndarray, np.ndarray, np.ndarray]
    final: tuple[np.ndarray, np.ndarray, np.ndarray]
    history: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    ok: np.ndarray
    errors: list[str]
    reasons: list[str]
    mask_source: list[str]
    gt_ids: list[int | None]
    n_valid: np.ndarray
    seconds: float
    notes: list[str] = field(default_factory=list)
    result: FrameRefineResult | None = None
    fit: np.ndarray = field(default_factory=lambda: np.zeros(0))
    icp: IcpFinish | None = None
    trimmed: np.ndarray | None = None


def refine_inits(
    refiner: FrameRefiner,
    inits: InitFrame,
    frame: Frame | None,
    iters: int | None = None,
    prior: np.ndarray | None = None,
    exclusive: bool = False,
) -> FrameOutcome:
    """Refine the inits of one frame: masks by the rule of :mod:`catre.data.inits.sources`, observations
    with per-object seeds, objects that fail kept at their init (bit for bit) and reported.

    Args:
        refiner: any :class:`~catre.refiner.FrameRefiner` (:func:`make_refiner`).
        inits: the frame's inits; frame: its depth, masks and gt (may be None only for
            :class:`~catre.baselines.NoRefiner`, which observes nothing).
        prior: optional ``(B, M, 3)`` priors (default: the bundled prior of each category).
        exclusive: a gt instance lends its mask to one init only.
    """
    objs = inits.objects
    B = len(objs)
    init = poses_of(objs)
    if isinstance(refiner, NoRefiner):
        return _unrefined(inits, frame, exclusive, init)
    if frame is None:
        raise ValueError(f"frame {inits.frame_id}: {refiner.name} needs the frame's depth and masks")
    tic = time.perf_counter()
    masks, how, gids, notes = init_masks(inits, frame, exclusive)
    unusable = _unusable_inits(objs, init)
    has = np.array([h is not None and i not in unusable for i, h in enumerate(how)], dtype=bool)
    sel = np.flatnonzero(has)
    ok = np.zeros(B, dtype=bool)
    errors = [f"no mask: the init carries none and no visible gt instance of class id {o.class_id} "
              f"({o.category}) matches it" for o in objs]  # fmt: skip
    reasons = [FailReason.NO_MASK.value] * B
    for i, why in unusable.items():  # one bad init is reported; the frame's others are refined
        errors[i], reasons[i] = f"unusable init: {why}", FailReason.BAD_INIT.value
    n_valid = np.zeros(B, dtype=np.int64)
    fit = np.full(B, np.nan)
    icp = trimmed = None
    hist: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = [init]
    out = None
    if len(sel):
        out = refiner.refine_frame(
            frame.depth,
            frame.intrinsics,
            masks[sel],
            [objs[i].category for i in sel],
            init[0][sel],
            init[1][sel],
            None if refiner.instance else init[2][sel],  # instance level: the model's box
            iters,
            depth_scale=frame.depth_scale,
            prior=None if prior is None else prior[sel],
            object_seeds=[object_seed(refiner.seed, inits.frame_id, objs[i].index) for i in sel],
        )
        ok[sel] = out.ok
        for k, i in enumerate(sel):
            errors[i] = "" if out.ok[k] else str(out.errors[k])
            reasons[i] = "" if out.ok[k] else _reason(out, k)
        n_valid[sel] = out.n_valid
        fit[sel] = out.fit
        icp = None if out.icp is None else out.icp.take(sel, B)
        if out.trimmed is not None:
            trimmed = np.full(B, np.nan)
            trimmed[sel] = out.trimmed
        hist += _refined_history(init, sel, out)
    else:
        hist.append(init)
    seconds = time.perf_counter() - tic
    return FrameOutcome(
        init,
        hist[-1],
        hist,
        ok,
        errors,
        reasons,
        [h or "" for h in how],
        gids,
        n_valid,
        seconds,
        notes,
        out,
        fit,
        icp,
        trimmed,
    )


def _check_resumable(out_dir: Path, names: Sequence[str], info: Mapping[str, Any]) -> None:
    """``--resume`` keeps only results written with this run's settings (method, options, weights,
    init): kept files of another run would be reported as this one's."""
    same = [k for k in info if k not in ("note", "notes")]
    for name in names:
        path = out_dir / name
        if not path.is_file():
            continue
        kept = load_pickle(path)
        old = kept.get("refine_info") if isinstance(kept, Mapping) else None
        if not isinstance(old, Mapping):
            raise ValueError(f"--resume: {path} records no refine_info; rerun with --overwrite")
        diff = [k for k in same if _plain(old.get(k)) != _plain(info[k])]
        if diff:
            shown = ", ".join(f"{k} {old.get(k)!r} (now {info[k]!r})" for k in diff[:4])
            raise ValueError(
                f"--resume: {path} was written with other settings: {shown}; rerun with those settings, "
                "or pass --overwrite"
            )
        return  # every file of a run records the same settings


def _plain(x: Any) -> Any:
    """Settings compared as written to a file (tuples as lists)."""
    if isinstance(x, Mapping):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _unusable_inits(
    objs: Sequence[InitObject], init: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> dict[int, str]:
    """``{object index: why}`` of the inits that are no pose, each checked on its own: the
    reader's reason (:attr:`~catre.data.inits.sources.InitObject.error`: a NaN, a reflection, kept
    as given), else :func:`catre.checks.check_pose`'s (a size of 9 m, a translation in mm). The
    message names the init's file and entry."""
    bad = {}
    for i, o in enumerate(objs):
        if o.error:
            bad[i] = o.error
            continue
        try:
            check_pose(init[0][i], init[1][i], init[2][i])
        except ValueError as exc:
            bad[i] = f"{o.source}: {exc}" if o.source else str(exc)
    return bad


def _unrefined(
    inits: InitFrame, frame: Frame | None, exclusive: bool, init: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> FrameOutcome:
    """The outcome of :class:`~catre.baselines.NoRefiner`: every object kept at its init, the
    masks found only to be reported; an init that is no pose is flagged as with any method, so
    its row reads the same whichever method wrote it."""
    B = len(inits.objects)
    src = [""] * B
    gids: list[int | None] = [None] * B
    notes: list[str] = []
    if frame is not None:
        _, how, gids, notes = init_masks(inits, frame, exclusive)
        src = [h or "" for h in how]
    ok, errors, reasons = np.ones(B, bool), [""] * B, [""] * B
    for i, why in _unusable_inits(inits.objects, init).items():
        ok[i], errors[i], reasons[i] = False, f"unusable init: {why}", FailReason.BAD_INIT.value
    return FrameOutcome(init, init, [init, init], ok, errors, reasons, src, gids,
                        np.zeros(B, np.int64), 0.0, notes, None, np.full(B, np.nan))  # fmt: skip


def _refined_history(
    init: tuple[np.ndarray, np.ndarray, np.ndarray], sel: np.ndarray, out: FrameRefineResult
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """One pose per iteration of ``out``, for all the frame's objects: the refined objects
    (``sel[out.ok]``) at that iteration's pose, every other one at its init."""
    hist: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for Rk, tk, sk in out.history:
        step = tuple(a.copy() for a in init)
        keep = sel[out.ok]
        good = np.flatnonzero(out.ok)
        step[0][keep], step[1][keep], step[2][keep] = Rk[good], tk[good], sk[good]
        hist.append(step)  # type: ignore[arg-type]
    return hist


def _reason(out: FrameRefineResult, k: int) -> str:
    r = out.reasons[k] if out.reasons else None
    return "" if r is None else r.value


@dataclass
class RefineReport:
    """What one :func:`refine_dataset` / :func:`catre.pipeline.refine_bop` run did.

    Attributes:
        method: the refiner's name; unit: what a row of the data is (``"frame"`` / ``"image"``).
        out: the output directory (BOP: its ``results.csv``); source: the data set.
        n_obj: objects handed to the refiner; n_failed: of those, not refined (kept at init).
        done: frames written; broken: ``{frame id: why}`` frames skipped; n_without_init: data
            frames the init does not cover.
        t_refine: observation + refinement seconds; wall: the whole run's seconds.
        iters, device, precision: the settings used.
        notes: distinct notes (e.g. inits naming instances the frame does not have).
        resumed: frames whose results an earlier run had written (kept, counted in ``done``).
        failed: one ``"frame id, object k: why"`` line per object not refined.
    """

    method: str
    unit: str
    out: Path
    source: Path
    n_obj: int = 0
    n_failed: int = 0
    done: int = 0
    broken: dict[str, str] = field(default_factory=dict)
    n_without_init: int = 0
    t_refine: float = 0.0
    wall: float = 0.0
    iters: int = 0
    device: str = "cpu"
    precision: str = "fp32"
    notes: list[str] = field(default_factory=list)
    vis: list[Path] = field(default_factory=list)
    resumed: int = 0
    failed: list[str] = field(default_factory=list)

    @property
    def objects_per_s(self) -> float:
        """Objects per second of observation + refinement (nan when nothing was timed)."""
        return self.n_obj / self.t_refine if self.t_refine > 0 else float("nan")


def _iteration_arrays(
    result: Any, history: Sequence[tuple[np.ndarray, ...]]
) -> tuple[np.ndarray, np.ndarray]:
    """``pred_RTs_iter (K, n, 4, 4)``, ``pred_scales_iter (K, n, 3)`` for the K poses of
    ``history`` (each ``(R (n,3,3), t (n,3), s (n,3))``), written exactly as ``pred_RTs`` would be."""
    n = len(result.pred)
    RTs, scales = np.zeros((len(history), n, 4, 4)), np.zeros((len(history), n, 3))
    for k, (R, t, s) in enumerate(history):
        r = copy.copy(result)
        r.pred = [_with_pose(o, R[i], t[i], s[i]) for i, o in enumerate(result.pred)]
        d = result_to_dict(r)
        RTs[k], scales[k] = d["pred_RTs"], d["pred_scales"]
    return RTs, scales


def _with_pose(obj: Any, R: np.ndarray, t: np.ndarray, s: np.ndarray) -> Any:
    """A copy of ``obj`` with a new pose; the unchanged init (same values, NaN included) stays
    bit-exact."""
    o = copy.copy(obj)
    same = (np.array_equal(a, b, equal_nan=True) for a, b in ((R, obj.R), (t, obj.t), (s, obj.size)))
    if not all(same):
        o.R, o.t, o.size = (np.asarray(v, np.float64) for v in (R, t, s))
    return o


def _output_result(inits: InitFrame, frame: Frame | None) -> tuple[Any, list[str]]:
    """The :class:`ImageResult` to write (the source's, or one built from the JSON init and the
    frame's gt) with every prediction given a score and a box; notes on what was filled in."""
    notes: list[str] = []
    if inits.result is not None:
        result = copy.copy(inits.result)
        preds = [copy.copy(o) for o in result.pred]
    else:
        if frame is None:
            raise ValueError(f"frame {inits.frame_id}: a JSON init needs --data for the ground truth")
        result = ImageResult(
            gt=list(frame.objects), pred=[], image_path=frame.frame_id, frame_id=frame.frame_id
        )
        preds = [
            ObjectAnnotation(inst_id=i, category=o.category, class_id=o.class_id, R=o.R, t=o.t, size=o.s,
                             handle_visible=o.handle_visible, bbox=o.box, score=o.score,
                             extra={POSE_ERROR_KEY: o.error} if o.error else {})  # written as given
            for i, o in enumerate(inits.objects)
        ]  # fmt: skip
    for o, rec in zip(preds, inits.objects, strict=True):
        if o.score is None:  # the JSON's score is optional, SPD's results need one
            o.score = 1.0
            notes.append("score absent from the init: set to 1.0")
        if o.bbox is None:
            o.bbox = (rec.mask is not None and mask_box(rec.mask)) or (0, 0, 0, 0)
        o.mask = None  # results files carry no masks
    result.pred = preds
    return result, notes


def _check_dataset_args(data: str | os.PathLike[str] | None, refiner: FrameRefiner, vis: int) -> Path | None:
    """The data root; raises on arguments that cannot run."""
    if vis < 0:
        raise ValueError(f"vis must be >= 0, got {vis}")
    if refiner.instance:
        raise ValueError(
            f"{refiner.name} is an instance-level refiner: it needs each object's CAD model, which NOCS "
            "data sets do not carry; refine BOP data (--format bop) with it"
        )
    return Path(data) if data is not None else None


def _read_dataset_inits(
    root: Path | None, init: str | os.PathLike[str], refiner: FrameRefiner
) -> tuple[list[InitFrame], list[str]]:
    """The init frames and their output names; raises when they cannot be refined or written."""
    if root is not None and not root.is_dir():
        raise FileNotFoundError(f"data directory not found: {root}")
    frames = read_inits(init, bad_poses="keep")  # one bad init is reported, never the whole run refused
    if not frames:
        raise ValueError(f"init {init} holds no frames")
    none = isinstance(refiner, NoRefiner)
    if root is None and not (none and all(f.result is not None for f in frames)):
        raise ValueError(f"{refiner.name} needs data (the frames' depth and masks; a JSON init's gt)")
    names = [output_name(f) for f in frames]
    if len(set(names)) != len(names):
        raise ValueError(f"{init}: several results name the same frame; output names would clash")
    return frames, names


@dataclass
class _NocsRun:
    """One :func:`refine_dataset` run's state: the frame loop's ``before`` / ``read`` / ``use``."""

    refiner: FrameRefiner
    root: Path | None
    out_dir: Path
    iters: int
    info: dict[str, Any]
    rep: RefineReport
    vis: int
    resume: bool
    notes: set[str] = field(default_factory=set)

    def before(self, item: tuple[InitFrame, str]) -> bool:
        """A frame an earlier run wrote (``resume``): counted and skipped."""
        if self.resume and (self.out_dir / item[1]).is_file():
            self.rep.resumed += 1
            self.rep.done += 1
            return True
        return False

    def read(self, item: tuple[InitFrame, str]) -> tuple[Frame | None, FrameOutcome, list[str]]:
        """Read, refine and write one frame."""
        f, name = item
        frame = read_frame(self.root, f.frame_id) if self.root is not None else None
        result, fnotes = _output_result(f, frame)
        res = refine_inits(self.refiner, f, frame, self.iters)
        preds = result.pred
        RTs, scales = _iteration_arrays(result, res.history)
        final = res.final
        result.pred = [_with_pose(o, final[0][i], final[1][i], final[2][i]) for i, o in enumerate(preds)]
        extra = {
            "pred_RTs_iter": RTs,
            "pred_scales_iter": scales,
            "refine_ok": res.ok.copy(),
            "refine_errors": res.errors,
            REFINE_REASONS_KEY: res.reasons,
            "refine_mask_source": res.mask_source,
            "refine_fit": res.fit.copy(),
            "refine_info": {**self.info, "notes": sorted(set(fnotes))},
        }
        if res.trimmed is not None:
            extra["refine_trimmed"] = res.trimmed.copy()
        write_results_pkl(self.out_dir / name, result, extra)
        return frame, res, fnotes

    def use(self, item: tuple[InitFrame, str], got: tuple[Frame | None, FrameOutcome, list[str]]) -> None:
        """Count a written frame in the report (and draw it while ``vis`` asks for more)."""
        f, rep = item[0], self.rep
        frame, res, fnotes = got
        self.notes.update(fnotes)
        self.notes.update(res.notes)
        rep.done += 1
        rep.t_refine += res.seconds
        if not isinstance(self.refiner, NoRefiner):
            rep.n_obj += len(res.ok)
            rep.n_failed += int((~res.ok).sum())
        # "none" fails only unusable inits: listed too, so no method hides one
        rep.failed += [f"{f.frame_id}, object {k}: {res.errors[k]}" for k in np.flatnonzero(~res.ok)]
        if len(rep.vis) < self.vis and frame is not None:
            posed = [p for p, r in zip(zip(*res.init, strict=True), res.reasons, strict=True)
                     if r != FailReason.BAD_INIT.value]  # fmt: skip
            rep.vis.append(save_annotated(
                vis_path(self.out_dir, f.frame_id), frame.color, frame.intrinsics,
                gt=[(o.R, o.t, o.size) for o in frame.objects], init=posed,
                refined=[p for p, k in zip(zip(*res.final, strict=True), res.ok, strict=True) if k],
            ))  # fmt: skip


def refine_dataset(
    data: str | os.PathLike[str] | None,
    init: str | os.PathLike[str],
    out: str | os.PathLike[str],
    refiner: FrameRefiner,
    *,
    iters: int | None = None,
    vis: int = 0,
    progress: bool = True,
    overwrite: bool = False,
    resume: bool = False,
) -> RefineReport:
    """Refine every frame of ``init`` on the NOCS-layout ``data`` and write ``results_*.pkl``.

    Args:
        data: the data set root (depth, masks, labels); may be None only for a results-format
            init with :class:`~catre.baselines.NoRefiner` (nothing to observe).
        init: results directory / pickle, or the reference init JSON.
        out: output directory (created).
        refiner: :func:`make_refiner`'s (CATRE, ICP, none).
        iters: iterations (default: the refiner's).
        vis: save this many annotated frames in ``out/vis``.
        overwrite: replace the ``results_*.pkl`` already in ``out`` (otherwise refused:
            :func:`catre.data.inits.sources.prepare_output_dir`).
        resume: keep the results already in ``out`` (an interrupted run: files are written
            atomically) and refine only the frames without one; the files end up identical to
            an uninterrupted run's. Counted in :attr:`RefineReport.resumed`.

    Returns:
        A :class:`RefineReport`. Broken frames are reported there, not raised.

    Raises:
        FileNotFoundError / ValueError: ``data`` or ``init`` missing or unreadable as a whole.
    """
    root = _check_dataset_args(data, refiner, vis)
    iters = refiner.resolve_iters(iters)
    check_output_path(out, {"--init": init, "--data": data})
    frames, names = _read_dataset_inits(root, init, refiner)
    with claim_output(out):  # a second run into out at the same time is refused, not mixed in
        out_dir = prepare_output_dir(out, overwrite, resume=resume)
        settings = refiner.settings()
        rep = RefineReport(refiner.name, "frame", out_dir, root or Path(init), iters=iters,
                           device=settings["device"], precision=settings["precision"])  # fmt: skip
        info = {
            **settings,
            "iters": iters,
            "init": str(Path(init).resolve()),  # absolute: missing_results finds it from any folder
            "note": "pred_RTs/pred_scales are the refined poses; objects with refine_ok False were not "
            "refined (see refine_errors) and keep the initial pose; pred_RTs_iter[0] is the initial pose, "
            "[k] the pose after iteration k; an init that is no pose (refine_reasons bad_init: NaN, a "
            "reflection) is kept as given and catre eval nocs counts it as a detection matching nothing",
        }
        if resume:
            _check_resumable(out_dir, names, info)
        run = _NocsRun(refiner, root, out_dir, iters, info, rep, vis, resume)
        rep.wall = run_frames(
            list(zip(frames, names, strict=True)), lambda item: item[0].frame_id, run.read, run.use,
            rep.broken, desc=f"catre refine ({refiner.name})", unit="frame", progress=progress,
            before=run.before,
        )  # fmt: skip
        rep.notes = sorted(run.notes)
        if root is not None:
            seen = rep.done + len(rep.broken)
            rep.n_without_init = frames_without_init(lambda: len(list_frames(root)), seen)
        return rep
