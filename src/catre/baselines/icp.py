"""Baselines that write the same results files as the refiner: ICP (Open3D) and "no refinement".

ICP aligns the category prior placed at the init pose (``x = R (s * p) + t``, the bundled prior
of :func:`catre.data.priors.bundled_prior`) to the observed points the refiner would see (the
instance mask back-projected and ball-sampled around the init, 1024 points, spec §2):

- ``point``: rigid point-to-point ICP;
- ``point-scale``: point-to-point with a uniform scale (Umeyama similarity); the similarity
  ``y = c Q x + u`` that moves the prior becomes ``R' = Q R``, ``t' = c Q t + u``, ``s' = c s``;
- ``plane``: rigid point-to-plane, normals estimated on the ICP target.

By default the observed points are the ICP source and the placed prior the target
(``direction="scene-to-prior"``; the transform is inverted): the view is partial, so every
observed point has a true counterpart on the prior but the prior's hidden side has none, and
matching prior -> scene drags the hidden side onto the visible surface (on the synthetic test set
with the SPD-profile init, rigid point-to-point reaches 5°2cm 64 scene-to-prior against 19
prior-to-scene). ``"prior-to-scene"`` (normals then on the observed points) is kept for
comparison.

``none`` copies the init poses unchanged (the "no refinement" row).

Open3D is an optional extra (``pip install "catre[icp]"``); :func:`require_open3d` says how to
install it when it is missing.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..data.types import Frame, ObjectAnnotation

__all__ = [
    "ICP_DIRECTIONS",
    "ICP_METHODS",
    "BaselineReport",
    "IcpResult",
    "icp_refine",
    "read_inits",
    "require_open3d",
    "run_baseline",
]

_log = logging.getLogger(__name__)

IcpMethod = Literal["point", "plane", "point-scale"]
ICP_METHODS: tuple[str, ...] = ("point", "plane", "point-scale")
IcpDirection = Literal["scene-to-prior", "prior-to-scene"]
ICP_DIRECTIONS: tuple[str, ...] = ("scene-to-prior", "prior-to-scene")

_INSTALL = (
    "Open3D is needed for the ICP baseline: pip install 'open3d>=0.18' (or pip install "
    "'catre[icp]'); on Debian/Ubuntu it also needs libusb: apt-get install -y libusb-1.0-0"
)


def require_open3d() -> Any:
    """The ``open3d`` module, or ``ValueError`` with the install commands when it is missing."""
    try:
        import open3d
    except ImportError as exc:  # also OSError-like ImportErrors such as a missing libusb-1.0.so
        raise ValueError(f"{_INSTALL} (import failed: {exc})") from exc
    return open3d


@dataclass(frozen=True)
class IcpResult:
    """One ICP alignment.

    Attributes:
        R: (3, 3) refined rotation; t: (3,) translation (m); s: (3,) size (m).
        fitness: Open3D's fraction of source points with a correspondence.
        rmse: inlier RMSE (m).
    """

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    fitness: float
    rmse: float


def _cloud(o3d: Any, points: np.ndarray) -> Any:
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
    return pc


def icp_refine(
    observed: np.ndarray,
    prior: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    s: np.ndarray,
    method: IcpMethod = "point",
    direction: IcpDirection = "scene-to-prior",
    max_distance: float = 0.25,
    max_iter: int = 50,
) -> IcpResult:
    """Align ``prior`` at the pose ``(R, t, s)`` with the ``observed`` points (Open3D ICP).

    Args:
        observed: (N, 3) camera-frame points (metres).
        prior: (M, 3) object-frame prior normalised to side 1 (placed as ``R (s * p) + t``).
        R: (3, 3) init rotation; t: (3,) init translation; s: (3,) init size (metres).
        method: ``"point"``, ``"plane"`` or ``"point-scale"`` (module doc).
        direction: ``"scene-to-prior"`` (default): the observed points are the ICP source and
            each finds its nearest prior point, which suits a partial view (every observed point
            has a counterpart on the full prior, not the other way round); the transform is then
            inverted. ``"prior-to-scene"``: the placed prior is the source. Point-to-plane uses
            normals of the target (the prior, resp. the observed points).
        max_distance: correspondence cut-off as a fraction of the init box diagonal ``||s||``
            (0.25: wide enough for init errors of a few cm, narrow enough to ignore most of the
            background that the ball sampling lets in).
        max_iter: ICP iterations.

    Returns:
        An :class:`IcpResult`; the size changes only with ``point-scale`` (uniformly). When ICP
        returns a degenerate transform the init is returned with ``fitness`` 0.
    """
    o3d = require_open3d()
    if method not in ICP_METHODS:
        raise ValueError(f"method must be one of {ICP_METHODS}, got {method!r}")
    if direction not in ICP_DIRECTIONS:
        raise ValueError(f"direction must be one of {ICP_DIRECTIONS}, got {direction!r}")
    obs = np.asarray(observed, dtype=np.float64)
    pri = np.asarray(prior, dtype=np.float64)
    for name, a in (("observed", obs), ("prior", pri)):
        if a.ndim != 2 or a.shape[1] != 3 or len(a) < 3:
            raise ValueError(f"{name} must have shape (N, 3) with N >= 3, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN or inf")
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    s = np.asarray(s, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(s)) and np.all(s > 0)):
        raise ValueError(f"s must be positive, got {s.tolist()}")
    if not (np.isfinite(max_distance) and max_distance > 0):
        raise ValueError(f"max_distance must be positive, got {max_distance}")
    diag = float(np.linalg.norm(s))

    reg = o3d.pipelines.registration
    placed = _cloud(o3d, (pri * s) @ R.T + t)
    scene = _cloud(o3d, obs)
    source, target = (scene, placed) if direction == "scene-to-prior" else (placed, scene)
    if method == "plane":
        # Normals from a neighbourhood of ~1/10 of the object, facing the camera (at the origin).
        target.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(radius=max(0.1 * diag, 0.005), max_nn=30)
        )
        target.orient_normals_towards_camera_location(np.zeros(3))
        estimation = reg.TransformationEstimationPointToPlane()
    else:
        estimation = reg.TransformationEstimationPointToPoint(with_scaling=method == "point-scale")
    criteria = reg.ICPConvergenceCriteria(max_iteration=int(max_iter))
    res = reg.registration_icp(source, target, max_distance * diag, np.eye(4), estimation, criteria)
    T = np.asarray(res.transformation, dtype=np.float64)
    failed = IcpResult(R.copy(), t.copy(), s.copy(), 0.0, float("nan"))
    if not np.all(np.isfinite(T)):
        return failed
    # T = [c Q | u] (c = 1 for the rigid methods up to rounding); it maps the source onto the
    # target, so scene-to-prior needs its inverse to move the prior.
    c = float(np.cbrt(np.linalg.det(T[:3, :3])))
    if not (np.isfinite(c) and c > 1e-6):
        return failed
    Q, u = T[:3, :3] / c, T[:3, 3]
    # Re-orthonormalise: Open3D's SVD result is a rotation to ~1e-15, but readers check it.
    U, _, Vt = np.linalg.svd(Q)
    Q = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    if direction == "scene-to-prior":
        Q, u, c = Q.T, -(Q.T @ u) / c, 1.0 / c
    if method != "point-scale":
        c = 1.0
    return IcpResult(Q @ R, c * (Q @ t) + u, c * s, float(res.fitness), float(res.inlier_rmse))


# ----------------------------------------------------------------------------- init files
@dataclass
class InitFrame:
    """The inits of one frame, with the gt they came with (results-format inits only).

    Attributes:
        frame_id: ``"scene_1/0000"``.
        preds: the init objects (``inst_id`` = index).
        result: the source :class:`~catre.data.results.ImageResult` (results format) or None.
        pred_inst_ids: (P,) gt instance id of each prediction when the file names them, or None.
    """

    frame_id: str
    preds: list[ObjectAnnotation]
    result: Any = None
    pred_inst_ids: np.ndarray | None = None


def read_inits(path: str | os.PathLike[str]) -> tuple[str, list[InitFrame]]:
    """Read an init-pose file in either format: ``("results" | "json", frames)``.

    A directory or a ``.pkl`` is read with :func:`catre.data.results.read_results_dir`, anything
    else with :func:`catre.data.results.read_init_json`. ``pred_inst_ids`` (written by
    ``catre perturb``) or the JSON ``inst_id`` field name each prediction's gt instance.
    """
    from ..data.results import read_init_json, read_results_dir

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"init file not found: {p}")
    if p.is_dir() or p.suffix.lower() in (".pkl", ".pickle"):
        frames = []
        for r in read_results_dir(p):
            if r.frame_id is None:
                raise ValueError(f"{r.source}: cannot tell the frame (no image_path, no scene_k_XXXX name)")
            ids = r.extra.get("pred_inst_ids")
            ids = np.asarray(ids).reshape(-1) if ids is not None else None
            if ids is not None and len(ids) != len(r.pred):
                ids = None
            frames.append(InitFrame(r.frame_id, r.pred, r, ids))
        return "results", frames
    out = []
    for fid, objs in read_init_json(p).items():
        ids = [o.extra.get("init_json", {}).get("inst_id") for o in objs]
        arr = np.asarray(ids, dtype=np.int64) if objs and all(i is not None for i in ids) else None
        out.append(InitFrame(fid, objs, None, arr))
    return "json", out


def _box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """IoU of two ``(y1, x1, y2, x2)`` boxes."""
    h = min(a[2], b[2]) - max(a[0], b[0])
    w = min(a[3], b[3]) - max(a[1], b[1])
    if h <= 0 or w <= 0:
        return 0.0
    inter = h * w
    area = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / area) if area > 0 else 0.0


def _masks_for(init: InitFrame, frame: Frame) -> list[np.ndarray | None]:
    """The mask of each prediction: its own (JSON), the named gt instance's, or the gt instance
    of the same class whose 2D box overlaps most (IoU >= 0.5), else None."""
    out: list[np.ndarray | None] = []
    by_id = {o.inst_id: o for o in frame.objects}
    for i, p in enumerate(init.preds):
        if p.mask is not None:
            out.append(np.asarray(p.mask, dtype=bool))
            continue
        if init.pred_inst_ids is not None and int(init.pred_inst_ids[i]) in by_id:
            out.append(frame.instance_mask(int(init.pred_inst_ids[i])))
            continue
        best, best_iou = None, 0.5
        for g in frame.objects:
            if g.class_id == p.class_id and g.bbox is not None and p.bbox is not None:
                iou = _box_iou(p.bbox, g.bbox)
                if iou >= best_iou:
                    best, best_iou = g, iou
        out.append(frame.instance_mask(best.inst_id) if best is not None else None)
    return out


@dataclass
class BaselineReport:
    """What :func:`run_baseline` did.

    Attributes:
        out: results directory; frames / objects: counts written; refined: objects ICP moved;
        failed: objects kept at their init, with the reason.
    """

    out: Path
    frames: int = 0
    objects: int = 0
    refined: int = 0
    failed: list[str] = field(default_factory=list)


def _iter_frames(inits: list[InitFrame], progress: bool, desc: str) -> Iterator[InitFrame]:
    from tqdm import tqdm

    yield from tqdm(inits, desc=desc, unit="frame", disable=not progress)


def _result_for(init: InitFrame, preds: list[ObjectAnnotation], data: str | None) -> Any:
    """The :class:`ImageResult` to write: the source's gt (results) or the dataset's (JSON)."""
    from ..data import nocs
    from ..data.results import ImageResult

    if init.result is not None:
        return replace(init.result, pred=preds)
    if data is None:
        raise ValueError("--data is needed to take the ground truth of a JSON init from the dataset")
    gt = nocs.read_annotations(data, init.frame_id)
    return ImageResult(gt=gt, pred=preds, image_path=init.frame_id, frame_id=init.frame_id)


def run_baseline(
    method: Literal["none", "point", "plane", "point-scale"],
    init: str | os.PathLike[str],
    out: str | os.PathLike[str],
    data: str | os.PathLike[str] | None = None,
    seed: int = 0,
    n_points: int = 1024,
    max_iter: int = 50,
    direction: IcpDirection = "scene-to-prior",
    max_distance: float = 0.25,
    progress: bool = True,
    priors: Mapping[str, np.ndarray] | None = None,
) -> BaselineReport:
    """Run a baseline on every frame of ``init`` and write ``results_*.pkl`` files to ``out``.

    Args:
        method: ``"none"`` (copy the inits) or an ICP method (:data:`ICP_METHODS`).
        init: results directory / pickle, or the reference init JSON.
        data: the NOCS-layout dataset (depth and masks for ICP; gt for JSON inits).
        seed: seed of the observed-point sampling (per frame: ``(seed, crc32(frame id))``).
        n_points: observed points per object (the refiner's N_o).
        max_iter, direction, max_distance: see :func:`icp_refine`.
        priors: category -> (M, 3) prior override (default: the bundled priors).

    Results-format inits keep their source file names and every other key (``none`` writes the
    same arrays back); JSON inits become ``results_<scene>_<frame>.pkl`` with the dataset's gt.
    Objects whose observation or ICP fails keep their init pose and are listed in ``failed``.
    """
    import zlib

    from ..data import nocs
    from ..data.observation import observe_object
    from ..data.priors import bundled_prior
    from ..data.results import write_results_pkl
    from .perturb import results_name

    if method not in ("none", *ICP_METHODS):
        raise ValueError(f"method must be 'none' or one of {ICP_METHODS}, got {method!r}")
    if method != "none":
        require_open3d()
        if data is None:
            raise ValueError("ICP needs --data (depth and masks of the frames)")
    _, frames = read_inits(init)
    # A source pickle holding several images cannot give its name to each of them.
    per_source: dict[Any, int] = {}
    for fr in frames:
        src = fr.result.source if fr.result is not None else None
        per_source[src] = per_source.get(src, 0) + 1
    rep = BaselineReport(Path(out))
    prior_cache: dict[str, np.ndarray] = dict(priors or {})
    for fr in _iter_frames(frames, progress, f"baseline {method}"):
        preds = fr.preds
        if method != "none" and preds:
            frame = nocs.read_frame(data, fr.frame_id)  # type: ignore[arg-type]
            rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(fr.frame_id.encode())])
            masks = _masks_for(fr, frame)
            new = []
            for p, m in zip(preds, masks, strict=True):
                where = f"{fr.frame_id} pred {p.inst_id} ({p.category})"
                if m is None:
                    rep.failed.append(f"{where}: no mask found for the prediction")
                    new.append(p)
                    continue
                try:
                    obs = observe_object(
                        frame.depth,
                        frame.intrinsics,
                        m,
                        p.t,
                        p.size,
                        n_points,
                        rng,
                        depth_scale=frame.depth_scale,
                    )
                    if p.category not in prior_cache:
                        prior_cache[p.category] = bundled_prior(p.category)
                    prior = prior_cache[p.category]
                    r = icp_refine(
                        obs.points, prior, p.R, p.t, p.size, method, direction, max_distance, max_iter
                    )
                except ValueError as exc:
                    rep.failed.append(f"{where}: {exc}")
                    new.append(p)
                    continue
                new.append(replace(p, R=r.R, t=r.t, size=r.s, extra={}))
                rep.refined += 1
            preds = new
        res = _result_for(fr, preds, None if data is None else str(data))
        src = fr.result.source if fr.result is not None else None
        own = src is not None and per_source[src] == 1 and src.name.startswith("results_")
        name = src.name if own else results_name(fr.frame_id)
        write_results_pkl(rep.out / name, res)
        rep.frames += 1
        rep.objects += len(preds)
    for msg in rep.failed:
        _log.warning("kept the init: %s", msg)
    return rep
