"""The demo (``catre demo``): one generated scene, SPD-like inits, one refinement, errors before/after.

It renders one synthetic table-top scene in memory (:mod:`catre.data.sim.synth`), perturbs the ground
truth like a first-stage estimator would (the SPD error profile of :mod:`catre.data.inits.perturb`:
poses, sizes and detection masks), and refines every detected object of the frame in one batch.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..data.inits.perturb import perturb_objects
from ..data.sim.synth import SynthConfig, make_scene, render_frame
from ..data.types import ObjectAnnotation
from ..eval.nocs import iou_3d_nocs
from ..eval.pose import rotation_error_deg, translation_error_cm
from ..geometry.symmetry import CATEGORIES, category_name, is_symmetric
from ..geometry.transforms import compose_rt
from ..refiner import FrameRefineResult, Refiner

__all__ = ["DemoReport", "run_demo"]


@dataclass
class DemoReport:
    """What :func:`run_demo` measured.

    Attributes:
        names: B category names of the detected objects; n_gt: objects in the scene.
        gt, init: ``(R (B, 3, 3), t (B, 3), s (B, 3))`` of the ground truth and the inits.
        result: the refinement (:class:`~catre.refiner.FrameRefineResult`).
        rot_err, trans_err, iou: ``(2, B)`` before (row 0) and after (row 1): rotation error
            (degrees, symmetry-aware), translation error (cm), 3D IoU (percent).
        seconds: the refinement's time (the batch); scene_seconds: rendering and perturbation.
        color, K: the image and camera, for :func:`catre.viz.draw.save_annotated`.
    """

    names: list[str]
    n_gt: int
    gt: tuple[np.ndarray, np.ndarray, np.ndarray]
    init: tuple[np.ndarray, np.ndarray, np.ndarray]
    result: FrameRefineResult
    rot_err: np.ndarray
    trans_err: np.ndarray
    iou: np.ndarray
    seconds: float
    scene_seconds: float
    color: np.ndarray
    K: object

    @property
    def ms_per_object(self) -> float:
        """Refinement milliseconds per object (the batch time over the objects)."""
        return 1e3 * self.seconds / max(len(self.names), 1)


def _errors(
    R: np.ndarray, t: np.ndarray, s: np.ndarray, gt: tuple[np.ndarray, ...], sym: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    Rg, tg, sg = gt
    iou = [iou_3d_nocs(compose_rt(R[i], t[i]), compose_rt(Rg[i], tg[i]), s[i], sg[i], bool(sym[i]))
           for i in range(len(R))]  # fmt: skip
    return rotation_error_deg(R, Rg, sym), translation_error_cm(t, tg), 100.0 * np.asarray(iou)


def run_demo(
    refiner: Refiner,
    *,
    scene: int = 1,
    seed: int = 0,
    categories: Sequence[str] | None = None,
    iters: int | None = None,
) -> DemoReport:
    """Render scene ``scene`` of the demo's generated set, perturb it with the SPD profile and
    refine it with ``refiner``.

    Args:
        scene: scene index (>= 1); seed: seed of the scene and of the perturbation.
        categories: restrict the scene to these categories (default all six).
        iters: refinement iterations (default: the refiner's).

    Raises:
        ValueError: a bad argument, or a scene without visible / detected objects (naming it).
    """
    cats = tuple(categories) if categories else CATEGORIES
    bad = [c for c in cats if c not in CATEGORIES]
    if bad:
        raise ValueError(f"category {bad[0]!r} is not one of {CATEGORIES}")
    if scene < 1:
        raise ValueError(f"scene must be >= 1, got {scene}")
    tic = time.perf_counter()
    # A view of the whole table, as in REAL275's test scenes: from 0.7-1.1 m the objects stay in
    # the picture (the training scenes also come as close as 0.4 m, cutting objects at the border).
    cfg = SynthConfig(categories=cats, min_objects=3, max_objects=5, distance_range=(0.7, 1.1))
    frame = render_frame(make_scene(seed, scene, cfg), 0, seed, cfg)
    lab = frame.label
    if not len(lab["instance_ids"]):
        raise ValueError(f"scene {scene} (seed {seed}) has no visible object; try another scene")
    gt = [
        ObjectAnnotation(inst_id=int(i), category=category_name(int(c)), class_id=int(c), R=R, t=t,
                         size=np.asarray(sz, np.float64) * float(sc), handle_visible=bool(hv))
        for i, c, R, t, sz, sc, hv in zip(lab["instance_ids"], lab["class_ids"], lab["rotations"],
                                          lab["translations"], lab["size"], lab["scales"],
                                          lab["handle_visibility"], strict=True)
    ]  # fmt: skip
    # The detector-like SPD error profile: perturbed poses, sizes and masks; it may miss objects.
    masks = {o.inst_id: frame.mask == o.inst_id for o in gt}
    preds = perturb_objects(gt, "spd", seed, f"scene_{scene}/0000", masks=masks)
    if not preds:
        raise ValueError(f"the SPD profile missed every object of scene {scene}; try another seed")
    by_id = {o.inst_id: o for o in gt}
    gts = [by_id[p.extra["gt_inst_id"]] for p in preds]
    names = [o.category for o in gts]
    G = tuple(np.stack([getattr(o, k) for o in gts]) for k in ("R", "t", "size"))
    I0 = tuple(np.stack([getattr(p, k) for p in preds]) for k in ("R", "t", "size"))
    det_masks = np.stack([p.mask for p in preds])
    sym = np.array([is_symmetric(c, o.handle_visible) for c, o in zip(names, gts, strict=True)])
    scene_seconds = time.perf_counter() - tic

    K = cfg.intrinsics
    # warm-up on one object, one iteration: the first forward pass pays one-off set-up costs
    refiner.refine_frame(frame.depth_mm, K, det_masks[:1], names[:1], I0[0][:1], I0[1][:1], I0[2][:1], 1)
    tic = time.perf_counter()
    out = refiner.refine_frame(frame.depth_mm, K, det_masks, names, *I0, iters)
    seconds = time.perf_counter() - tic
    e0 = _errors(*I0, G, sym)
    e1 = _errors(*(np.asarray(x, np.float64) for x in (out.R, out.t, out.s)), G, sym)
    return DemoReport(names, len(gt), G, I0, out, np.stack([e0[0], e1[0]]), np.stack([e0[1], e1[1]]),  # type: ignore[arg-type]
                      np.stack([e0[2], e1[2]]), seconds, scene_seconds, frame.color, K)  # fmt: skip
