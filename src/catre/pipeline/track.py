"""Track every object through NOCS-layout sequences and measure tracking (``catre track``).

``data`` is a NOCS-layout root (each ``scene_k`` one sequence, frames ``XXXX`` in order, as
``catre synth --sequence`` writes them) or one scene directory. Objects are keyed by their instance
id within a scene. Following CAPTRA / CATRE, a track starts from its ground truth perturbed with
CAPTRA's jitter (:data:`catre.track.CAPTRA_JITTER`; ``jitter="none"`` for the exact ground
truth), and is re-initialised the same way when frames are not consecutive or the object was lost
(see :class:`catre.Tracker`); re-initialisations are counted.

``init`` replaces the ground truth by user-supplied initial poses, in any format
:func:`catre.data.inits.sources.read_inits` reads, used as given (no jitter). Each entry is given to a
labelled object by the rule of :mod:`catre.data.inits.sources` (exclusive: one entry per object). A track
starts at the first frame where its object has an entry; an object without any entry is not
tracked (listed in the report). After a loss (or a skipped frame) the object is re-initialised
from the file's entry for that frame when there is one; otherwise it stays lost (no prediction is
written for it) until a frame that has one.

Output (``out``): one ``results_*.pkl`` per frame in the NOCS/SPD format (gt from the labels,
predictions = the tracked poses of the labelled objects, ``pred_scores`` 1, ``pred_bboxes`` the
gt boxes, ``pred_RTs_iter`` / ``pred_scales_iter`` with index 0 = the frame's init), plus
``track_inst_ids``, ``track_status`` and ``track_reinit`` per prediction and ``gt_inst_ids`` (the
labelled instance id of each gt entry); and ``tracking_metrics.json``. The metrics pair
predictions with gt objects through :func:`catre.eval.tracking.pair_tracking_results` on exactly
what is written, so ``catre eval tracking OUT`` reproduces them.
"""

from __future__ import annotations

import json
import os
import re
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..data.formats.nocs import list_frames, read_frame
from ..data.formats.results import ImageResult, result_to_dict, write_results_pkl
from ..data.inits.sources import InitFrame, assign_gt, frame_key, prepare_output_dir, read_inits, results_name
from ..data.io import atomic_write_text, check_output_path, claim_output
from ..data.types import Frame, ObjectAnnotation
from ..eval.tracking import pair_tracking_results
from ..geometry.transforms import srt_from_pose
from ..refiner import Refiner
from ..track import CAPTRA_JITTER, Tracker, jitter_pose
from ..viz.draw import save_annotated
from .loop import run_frames, vis_path

__all__ = ["TrackRunReport", "sequences", "track_sequences"]

_META = re.compile(r"^(\d+)_meta\.txt$")


def sequences(data: str | os.PathLike[str]) -> tuple[Path, dict[str, list[str]]]:
    """``(root, {scene: [frame ids in order]})`` of a NOCS-layout root or of one scene directory.

    Raises:
        FileNotFoundError: ``data`` is not a directory or holds no frames.
    """
    d = Path(data)
    if not d.is_dir():
        raise FileNotFoundError(f"--data directory not found: {d}")
    if any(_META.match(f.name) for f in d.iterdir()):  # one scene directory
        root = d.parent
        ids = sorted(f"{d.name}/{m.group(1)}" for f in d.iterdir() if (m := _META.match(f.name)))
    else:
        root, ids = d, list_frames(d)
    seqs: dict[str, list[str]] = {}
    for fid in ids:
        seqs.setdefault(fid.rpartition("/")[0], []).append(fid)
    for scene in seqs:
        seqs[scene].sort(key=lambda f: int(f.rpartition("/")[2]))
    if not seqs:
        raise FileNotFoundError(f"no frames (*_meta.txt) under {d}")
    return root, seqs


def _jitter_rng(seed: int, scene: str, inst: int, frame: int) -> np.random.Generator:
    # crc32, not hash(): the same seed must give the same jitter in every process
    return np.random.default_rng([seed, zlib.crc32(scene.encode()), inst, frame])


def _iter_arrays(ups: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    n = len(ups)
    k = max((len(u.history) for u in ups), default=0) + 1
    RTs, scales = np.zeros((k, n, 4, 4)), np.zeros((k, n, 3))
    for i, u in enumerate(ups):
        poses = [u.init, *u.history]
        poses += [poses[-1]] * (k - len(poses))  # lost objects: the init at every iteration
        for j, (R, t, s) in enumerate(poses):
            RTs[j, i], scales[j, i] = srt_from_pose(R, t, s)
    return RTs, scales


@dataclass
class TrackRunReport:
    """What :func:`track_sequences` did and measured.

    Attributes:
        out: the output directory; sequences / frames / updates / reinits / lost: counts.
        seconds: time spent in :meth:`catre.Tracker.step` (observation + refinement).
        metrics: the :class:`~catre.eval.tracking.TrackingReport` (None when nothing was tracked).
        summary: what ``tracking_metrics.json`` holds.
        broken: ``{frame id: why}`` skipped frames; init_not_in_data: frames of ``init`` that
        ``data`` lacks; unmatched: init entries given to no object; bad_inits: init entries that
        are no pose (a NaN, a reflection: the reader's reason), given to no object; untracked: per scene the
        objects never initialised; no_init_updates: object-frames that needed an init the file
        does not give; predicted: tracked updates whose init was moved by the camera's motion.
    """

    out: Path
    sequences: int = 0
    frames: int = 0
    updates: int = 0
    reinits: int = 0
    lost: int = 0
    seconds: float = 0.0
    metrics: Any = None
    summary: dict[str, Any] = field(default_factory=dict)
    broken: dict[str, str] = field(default_factory=dict)
    init_not_in_data: list[str] = field(default_factory=list)
    unmatched: list[str] = field(default_factory=list)
    bad_inits: list[str] = field(default_factory=list)
    untracked: dict[str, list[int]] = field(default_factory=dict)
    no_init_updates: int = 0
    predicted: int = 0
    vis: list[Path] = field(default_factory=list)

    @property
    def hz(self) -> float:
        """Frames per second of tracking (nan when nothing was timed)."""
        return self.frames / self.seconds if self.seconds > 0 else float("nan")

    @property
    def updates_per_s(self) -> float:
        """Object updates per second (nan when nothing was timed)."""
        return self.updates / self.seconds if self.seconds > 0 else float("nan")


def _read_track_inits(
    init: str | os.PathLike[str] | None, data: Any, seqs: dict[str, list[str]], rep: TrackRunReport
) -> dict[str, InitFrame] | None:
    """``{frame key: init frame}`` of ``init`` (None without one); lists in ``rep`` the frames
    ``data`` lacks, and raises when it lacks them all."""
    if init is None:
        return None
    init_frames = read_inits(init, bad_poses="keep")  # one bad entry: reported, not the whole file
    by_key = {frame_key(f.frame_id): f for f in init_frames}
    in_data = {frame_key(f) for fids in seqs.values() for f in fids}
    rep.init_not_in_data = [f.frame_id for f in init_frames if frame_key(f.frame_id) not in in_data]
    if len(rep.init_not_in_data) == len(init_frames):
        raise ValueError(f"--init {init}: none of its {len(init_frames)} frame(s) is in --data {data}")
    return by_key


@dataclass
class _TrackRun:
    """One :func:`track_sequences` run's state: the frame loop's ``before`` / ``read`` / ``use``
    over the frames of every sequence in order, one :class:`~catre.Tracker` per sequence."""

    refiner: Refiner
    root: Path
    by_key: dict[str, InitFrame] | None
    jitter: str
    seed: int
    vis: int
    rep: TrackRunReport
    tracker_args: dict[str, Any]
    written: list[dict[str, Any]] = field(default_factory=list)  # each results file, for the metrics
    scene: str | None = None
    tracker: Tracker = field(init=False)
    seen: set[int] = field(default_factory=set)
    started: set[int] = field(default_factory=set)

    def before(self, item: tuple[str, str]) -> bool:
        """A new sequence: close the last one and start a fresh tracker."""
        if item[0] != self.scene:
            self.end_scene()
            self.scene, self.seen, self.started = item[0], set(), set()
            self.tracker = Tracker(self.refiner, **self.tracker_args)
        return False

    def end_scene(self) -> None:
        """List the objects the sequence saw but never tracked."""
        if self.scene is not None and self.seen - self.started:
            self.rep.untracked[self.scene] = sorted(self.seen - self.started)

    def read(self, item: tuple[str, str]) -> Frame:
        """Read one frame (a broken one makes the next frame non-consecutive: re-initialised)."""
        return read_frame(self.root, item[1])

    def inits(self, fid: str, frame_no: int, frame: Frame) -> dict[int, tuple[Any, Any, Any]]:
        """The inits the frame offers: the init file's entries, else the (jittered) gt of the
        objects that need one."""
        rep = self.rep
        if self.by_key is not None:
            # the file's entries of this frame; the tracker uses them only for objects that
            # need an init, and reports the others of those as "no_init" (not tracked here)
            entry = self.by_key.get(frame_key(fid))
            objs = entry.objects if entry is not None else []
            rep.bad_inits += [f"{fid}: {o.error}" for o in objs if o.error]
            objs = [o for o in objs if not o.error]
            ids, _, notes = assign_gt(objs, frame.objects, exclusive=True, skip_own_masks=False)
            rep.unmatched += [f"{fid}: {n}" for n in notes]
            rep.unmatched += [
                f"{fid}: {o.source} ({o.category}): no labelled {o.category} left"
                for o, g in zip(objs, ids, strict=True)
                if g is None and o.gt_inst_id is None
            ]
            return {g: (o.R, o.t, o.s) for o, g in zip(objs, ids, strict=True) if g is not None}
        # new, lost or non-consecutive objects start again from their (jittered) ground truth
        return {
            o.inst_id: (o.R, o.t, o.size)
            if self.jitter == "none"
            else jitter_pose(
                o.R, o.t, o.size, CAPTRA_JITTER, _jitter_rng(self.seed, self.scene, o.inst_id, frame_no)
            )
            for o in frame.objects
            if self.tracker.needs_init(o.inst_id, frame_no)
        }  # fmt: skip

    def use(self, item: tuple[str, str], frame: Frame) -> None:
        """Step the tracker on one frame, count its updates, write its results file."""
        fid, rep = item[1], self.rep
        frame_no = int(fid.rpartition("/")[2])
        masks = {o.inst_id: frame.mask == o.inst_id for o in frame.objects}
        cats = {o.inst_id: o.category for o in frame.objects}
        inits = self.inits(fid, frame_no, frame)
        tic = time.perf_counter()
        ups = self.tracker.step(
            frame_no, frame.depth, frame.intrinsics, masks, cats, inits, frame.depth_scale
        )
        rep.seconds += time.perf_counter() - tic
        rep.frames += 1
        self.seen.update(masks)
        self.started.update(k for k, u in ups.items() if u.R is not None)
        rep.no_init_updates += sum(u.status == "no_init" for u in ups.values())
        have = [o for o in frame.objects if ups[o.inst_id].R is not None]
        u_have = [ups[o.inst_id] for o in have]
        rep.updates += len(u_have)
        rep.reinits += sum(u.reinit for u in u_have)
        rep.lost += sum(u.status == "lost" for u in u_have)
        rep.predicted += sum(u.predicted for u in u_have)
        self.written.append(_write_track_frame(rep.out, fid, frame, have, u_have))
        if len(rep.vis) < self.vis:
            rep.vis.append(save_annotated(
                vis_path(rep.out, fid), frame.color, frame.intrinsics,
                gt=[(o.R, o.t, o.size) for o in have], init=[u.init for u in u_have],
                refined=[(u.R, u.t, u.s) for u in u_have],
            ))  # fmt: skip


def _write_track_frame(out: Path, fid: str, frame: Frame, have: list[Any], u_have: list[Any]) -> dict:
    """Write the results file of one tracked frame; return what it holds less the bulk (the same
    arrays as the file, for the metrics)."""
    preds = [
        ObjectAnnotation(
            inst_id=j, category=o.category, class_id=o.class_id, R=u.R, t=u.t, size=u.s,
            handle_visible=o.handle_visible, bbox=o.bbox or (0, 0, 0, 0), score=1.0,
        )
        for j, (o, u) in enumerate(zip(have, u_have, strict=True))
    ]  # fmt: skip
    res = ImageResult(gt=list(frame.objects), pred=preds, image_path=fid, frame_id=fid)
    RTs, scales = _iter_arrays(u_have)
    ids_ = {
        "track_inst_ids": np.array([o.inst_id for o in have], dtype=np.int32),
        "gt_inst_ids": np.array([o.inst_id for o in frame.objects], dtype=np.int32),
        "track_status": [u.status for u in u_have],
    }
    extra = {
        "pred_RTs_iter": RTs,
        "pred_scales_iter": scales,
        **ids_,
        "track_reinit": np.array([u.reinit for u in u_have], dtype=bool),
        "track_messages": [u.message or "" for u in u_have],
    }
    write_results_pkl(out / results_name(fid), res, extra)
    return result_to_dict(res, ids_)


def track_sequences(
    data: str | os.PathLike[str],
    out: str | os.PathLike[str],
    refiner: Refiner,
    *,
    init: str | os.PathLike[str] | None = None,
    jitter: Literal["captra", "none"] = "captra",
    iters: int | None = None,
    seed: int = 0,
    max_step: float = 0.1,
    min_points: int = 32,
    vis: int = 0,
    progress: bool = True,
    overwrite: bool = False,
    motion: Literal["camera", "none"] = "camera",
) -> TrackRunReport:
    """Track every labelled object of the sequences under ``data`` (module doc).

    Args:
        refiner: the :class:`~catre.Refiner` that updates each frame.
        init: an init file instead of the (jittered) ground truth; ``jitter`` must then be
            ``"captra"`` (its default) and is not used.
        seed: seed of the init jitter.
        max_step: per-frame motion (m) beyond which a pose diverged (the object is lost).
        min_points: fewer observed points and the object is lost.
        vis: save the first ``vis`` frames annotated in ``out/vis``.
        overwrite: replace the results already in ``out`` (otherwise refused).
        motion: :class:`catre.Tracker`'s ``motion`` (``"camera"``: the previous estimate is moved
            by the camera's motion before it is refined; ``"none"``).

    Raises:
        FileNotFoundError / ValueError: no frames, an unreadable init file, or an init file
        none of whose frames is in ``data``.
    """
    if jitter not in ("captra", "none"):
        raise ValueError(f"jitter must be 'captra' or 'none', got {jitter!r}")
    if vis < 0:
        raise ValueError(f"vis must be >= 0, got {vis}")
    if refiner.instance:
        raise ValueError(f"{refiner.name} is an instance-level refiner; tracking needs a category-level one")
    iters = refiner.resolve_iters(iters)
    check_output_path(out, {"--data": data, "--init": init})
    root, seqs = sequences(data)
    rep = TrackRunReport(Path(out), sequences=len(seqs))
    by_key = _read_track_inits(init, data, seqs, rep)
    with claim_output(out):  # a second run into out at the same time is refused, not mixed in
        prepare_output_dir(rep.out, overwrite)
        tracker_args = {"iters": iters, "min_points": min_points, "max_step": max_step, "motion": motion}
        Tracker(refiner, **tracker_args)  # bad arguments fail before any work
        run = _TrackRun(refiner, root, by_key, jitter, seed, vis, rep, tracker_args)
        items = [(scene, fid) for scene, fids in seqs.items() for fid in fids]
        run_frames(items, lambda item: item[1], run.read, run.use, rep.broken, desc="catre track",
                   unit="frame", progress=progress, before=run.before)  # fmt: skip
        run.end_scene()
        if not rep.updates:
            return rep
        # the same pairing as `catre eval tracking` on the written files: one implementation
        rep.metrics = pair_tracking_results(run.written).evaluate()
        rep.summary = _track_summary(
            rep, refiner, init, jitter, motion, [d["image_path"] for d in run.written]
        )
        atomic_write_text(rep.out / "tracking_metrics.json", json.dumps(rep.summary, indent=2) + "\n")
        return rep


def _track_summary(
    rep: TrackRunReport,
    refiner: Refiner,
    init: str | os.PathLike[str] | None,
    jitter: str,
    motion: str,
    frame_ids: list[str],
) -> dict[str, Any]:
    """What ``tracking_metrics.json`` holds (``frame_ids``: the results files written, by frame)."""
    return {
        **rep.metrics.summary(),
        "hz": rep.hz,
        "object_updates_per_s": rep.updates_per_s,
        "frames": rep.frames,
        "frame_ids": frame_ids,  # what catre eval tracking checks a folder against
        "reinits": rep.reinits,
        "lost": rep.lost,
        "broken_frames": rep.broken,
        "init": str(init) if init is not None else f"ground truth, jitter {jitter}",
        "init_frames_not_in_data": rep.init_not_in_data,
        "init_entries_unmatched": rep.unmatched,
        "init_entries_no_pose": rep.bad_inits,
        "untracked_objects": rep.untracked,
        "no_init_updates": rep.no_init_updates,
        "refiner": refiner.settings(),
        "motion": motion,
        "predicted_updates": rep.predicted,
    }
