"""Initial poses from ground truth: the training noise of DESIGN.md §5 and detector-like profiles.

``gt-noise`` is the training distribution (DESIGN.md §5, :class:`catre.data.dataset.InitNoise`): per
object one std drawn from each table, rotation {10, 5, 2.5, 1.25}° about a random axis (capped at
45°), translation {2, 1, 0.5} cm and size {1, 0.5, 0.2} cm per axis, init z >= 0.1 m and sides
>= 0.04 m. ``multiplier`` scales every std and the rotation cap (the robustness study: the same
noise, k times larger).

``nocs``, ``spd`` and ``dualposenet`` imitate those estimators on REAL275 (DESIGN.md §6): a two-part
mixture per object ("good" and "bad" estimates sharing one draw, so a bad rotation comes with a bad
translation and size, as for a wrong NOCS map), rotation error about a random axis (half-normal
angle), translation error larger along the viewing ray (depth is the hard direction), relative
(log-normal) size error, plus the detector effects: missed objects, scores that rank good
estimates higher (with noise), eroded/dilated masks and flipped mug-handle flags. Their
parameters were fitted with ``scripts/calibrate_profiles.py`` so that :func:`catre.eval.nocs.
evaluate_nocs` of the perturbed ground truth of a synthetic test set matches the published init
rows; see :data:`PROFILES` for the calibration set and the numbers reached.

Every draw comes from a generator seeded by ``(seed, frame id, instance id)`` and each object
draws the same variates in the same order whatever the profile parameters, so a seed fixes the
output, objects do not influence each other, and the calibration sees smooth changes.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
from scipy import ndimage
from tqdm import tqdm

from ...checks import check_count
from ...geometry.boxes import mask_box
from ..dataset import InitNoise
from ..formats import nocs
from ..formats.bop import list_bop_frames, load_models_info, read_bop_frame, read_bop_scene
from ..formats.bop_results import BopEstimate, write_bop_results
from ..formats.results import ImageResult, encode_rle, write_init_json, write_results_pkl
from ..io import check_output_path, claim_output
from ..sim.masks import MaskNoise, corrupt_mask
from ..types import Frame, ObjectAnnotation
from .sources import PRED_INST_IDS_KEY, PRED_MASKS_RLE_KEY, object_seed, results_name

__all__ = [
    "BOP_PROFILES",
    "GT_NOISE",
    "PROFILES",
    "PROFILE_NAMES",
    "GtNoise",
    "NoiseProfile",
    "PerturbReport",
    "gt_noise",
    "object_rng",
    "perturb_bop",
    "perturb_dataset",
    "perturb_frame",
    "perturb_mask",
    "perturb_objects",
    "profile_by_name",
]

_log = logging.getLogger(__name__)

#: The four profile names accepted by :func:`perturb_objects` / ``catre perturb --profile``.
PROFILE_NAMES: tuple[str, ...] = ("gt-noise", "nocs", "spd", "dualposenet")


@dataclass(frozen=True)
class NoiseProfile:
    """A detector-like error model (a mixture of good and bad estimates).

    Attributes:
        name: profile name.
        miss_rate: fraction of objects the detector misses (absent from the output).
        p_bad: fraction of detected objects drawn from the "bad" component.
        rot_deg: (good, bad) std of the rotation angle (half-normal, degrees, random axis).
        trans_cm: (good, bad) std of the translation error across the viewing ray (cm, per axis).
        ray_factor: along-ray std / across-ray std (depth errors are larger).
        size_rel: (good, bad) std of the log size error per axis (0.1 = about 10 %).
        score_noise: std of the logit noise of the score (0 = scores rank exactly by error).
        error_spread: std of a per-object log factor shared by the rotation, translation and size
            errors (one bad input, such as a poor NOCS map, spoils all three together), which
            couples the rotation and translation accuracy more than the mixture alone.
        mask_px: masks are eroded or dilated by a uniform integer in [-mask_px, mask_px] pixels.
        handle_flip: probability that a mug's handle flag is wrong.
        note: where the parameters come from.
    """

    name: str
    miss_rate: float
    p_bad: float
    rot_deg: tuple[float, float]
    trans_cm: tuple[float, float]
    ray_factor: float
    size_rel: tuple[float, float]
    score_noise: float = 1.0
    mask_px: int = 3
    handle_flip: float = 0.1
    error_spread: float = 0.0
    note: str = ""

    def __post_init__(self) -> None:
        for k in ("miss_rate", "p_bad", "handle_flip"):
            v = getattr(self, k)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"NoiseProfile.{k} must be in [0, 1], got {v}")
        for k in ("rot_deg", "trans_cm", "size_rel"):
            v = getattr(self, k)
            if len(v) != 2 or not all(math.isfinite(x) and x >= 0 for x in v):
                raise ValueError(f"NoiseProfile.{k} must be two finite values >= 0, got {v}")
        if not (self.ray_factor > 0 and min(self.score_noise, self.mask_px, self.error_spread) >= 0):
            raise ValueError("NoiseProfile: ray_factor must be > 0; score_noise, mask_px, error_spread >= 0")


# Calibrated with scripts/calibrate_profiles.py on four 200-scene sets (`catre synth --scenes 200
# --seed 100..103`, 800 frames, 2819 objects), each set scored on its own and the scores averaged
# (the AP of a set depends on its size, so this is the expected score on a 200-frame test set),
# fitting the good/bad stds and the bad fraction (and error_spread for NOCS) by weighted least
# squares on DESIGN.md §6 rows (weight 1 on the numbers below, 0.3 on the rest of the row).
# Mean over the four sets reached (target):
#   nocs (seed 2):       IoU75 9.0 (9.0), 5°2cm 7.0 (7.3), 5° 11.0 (10.8), 2cm 37.9 (37.8)
#   spd (seeds 0, 1):    IoU75 27.0 (27.0), 5°2cm 19.9 (19.1), 5° 24.1 (23.8), 2cm 68.5 (68.6)
#   dualposenet (seed 0, fitted earlier on two of the sets, unchanged): IoU75 31.8 (31.4),
#                        5°2cm 29.5 (29.3), 5°5cm 36.0 (35.9), the chosen 5° 37.3 (38.5), 2cm 67.5 (66.0)
# One 200-frame set differs from that mean by 1-3 points (set-to-set and seed-to-seed spread of
# the AP; 40-frame sets spread more). The three estimators all start from the same Mask R-CNN
# detections on REAL275, hence one miss rate, mask noise and handle-flag error for all (not
# fitted: the pose metrics barely see them).
PROFILES: dict[str, NoiseProfile] = {
    "nocs": NoiseProfile(
        name="nocs",
        miss_rate=0.05,
        p_bad=0.344,
        rot_deg=(20.58, 48.52),
        trans_cm=(0.790, 3.779),
        ray_factor=2.0,
        size_rel=(0.2032, 0.8977),
        error_spread=0.472,
        note="calibrated to NOCS (init) on REAL275, DESIGN.md §6",
    ),
    "spd": NoiseProfile(
        name="spd",
        miss_rate=0.05,
        p_bad=0.191,
        rot_deg=(10.03, 75.04),
        trans_cm=(0.533, 2.933),
        ray_factor=2.0,
        size_rel=(0.1277, 0.1370),
        note="calibrated to SPD (init) on REAL275, DESIGN.md §6",
    ),
    "dualposenet": NoiseProfile(
        name="dualposenet",
        miss_rate=0.05,
        p_bad=0.186,
        rot_deg=(6.78, 48.51),
        trans_cm=(0.561, 3.444),
        ray_factor=2.0,
        size_rel=(0.1123, 0.1538),
        note="calibrated to DualPoseNet (init) on REAL275, DESIGN.md §6 (5° and 2cm chosen)",
    ),
}


#: Instance-level (BOP) error models: pose errors only (the size is the model's), no misses.
#: ``posecnn`` imitates PoseCNN's LM estimates (ADD(-S) 0.1d recall 62.7 in the CATRE paper's
#: instance-level table); calibrated on `catre synth --format bop` test splits, see MODEL_CARD.md.
BOP_PROFILES: dict[str, NoiseProfile] = {
    "posecnn": NoiseProfile(
        name="posecnn",
        miss_rate=0.0,
        p_bad=0.25,
        rot_deg=(5.75, 28.75),
        trans_cm=(0.69, 2.875),
        ray_factor=2.0,
        size_rel=(0.0, 0.0),
        mask_px=0,
        handle_flip=0.0,
        note="calibrated to PoseCNN's ADD(-S) 0.1d recall on LM (62.7) on synthetic BOP splits",
    ),
}


@dataclass(frozen=True)
class GtNoise(InitNoise):
    """The training init noise of DESIGN.md §5 (the ``gt-noise`` profile: the std tables and bounds
    of :class:`catre.data.dataset.InitNoise`) plus the detector effects of a results file."""

    miss_rate: float = 0.0
    score_noise: float = 1.0


#: The unscaled training noise.
GT_NOISE = GtNoise()


def gt_noise(multiplier: float = 1.0) -> GtNoise:
    """The DESIGN.md §5 noise with every std (and the 45° cap, up to 180°) times ``multiplier``."""
    m = _check_multiplier(multiplier)
    g = GT_NOISE
    return replace(
        g,
        rot_std_deg=tuple(m * x for x in g.rot_std_deg),
        trans_std=tuple(m * x for x in g.trans_std),
        size_std=tuple(m * x for x in g.size_std),
        max_rot_deg=min(180.0, m * g.max_rot_deg),
    )


def _check_multiplier(multiplier: float) -> float:
    m = float(multiplier)
    if not (math.isfinite(m) and m >= 0):
        raise ValueError(f"multiplier must be finite and >= 0, got {multiplier!r}")
    return m


def profile_by_name(name: str, multiplier: float = 1.0) -> NoiseProfile | GtNoise:
    """The profile called ``name`` (one of :data:`PROFILE_NAMES`), errors times ``multiplier``."""
    if name == "gt-noise":
        return gt_noise(multiplier)
    if name not in PROFILES:
        raise ValueError(f"profile must be one of {PROFILE_NAMES}, got {name!r}")
    m = _check_multiplier(multiplier)
    p = PROFILES[name]
    if m == 1.0:
        return p
    return replace(
        p,
        rot_deg=(m * p.rot_deg[0], m * p.rot_deg[1]),
        trans_cm=(m * p.trans_cm[0], m * p.trans_cm[1]),
        size_rel=(m * p.size_rel[0], m * p.size_rel[1]),
    )


def object_rng(seed: int, frame_id: str, inst_id: int) -> np.random.Generator:
    """The generator of one object: seeded by :func:`catre.data.inits.sources.object_seed`
    ``(seed, crc32(frame_id), inst_id)``."""
    return np.random.default_rng(object_seed(seed, frame_id, inst_id))


# ----------------------------------------------------------------------------- per-object draws
@dataclass(frozen=True)
class _Draws:
    """The fixed set of variates one object uses (drawn in one order for every profile)."""

    u_miss: float
    u_bad: float
    axis: np.ndarray  # (3,) unit
    n_rot: float
    n_t: np.ndarray  # (3,)
    n_s: np.ndarray  # (3,)
    n_score: float
    u_mask: float
    u_handle: float
    u_choice: np.ndarray  # (3,) uniforms picking the gt-noise stds
    n_spread: float  # drawn last: adding it left the earlier draws (and calibrations) unchanged

    @classmethod
    def draw(cls, rng: np.random.Generator) -> _Draws:
        a = rng.normal(size=3)
        return cls(
            u_miss=float(rng.random()),
            u_bad=float(rng.random()),
            axis=a / max(float(np.linalg.norm(a)), 1e-12),
            n_rot=float(rng.normal()),
            n_t=rng.normal(size=3),
            n_s=rng.normal(size=3),
            n_score=float(rng.normal()),
            u_mask=float(rng.random()),
            u_handle=float(rng.random()),
            u_choice=rng.random(3),
            n_spread=float(rng.normal()),
        )


def _rotvec(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (radians) about the unit ``axis: (3,)`` (Rodrigues)."""
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def _ray_basis(t: np.ndarray) -> np.ndarray:
    """(3, 3) rows = two directions across the viewing ray through ``t: (3,)``, then the ray."""
    r = t / max(float(np.linalg.norm(t)), 1e-9)
    helper = np.array([1.0, 0.0, 0.0]) if abs(r[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(r, helper)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(r, e1), r])


def _score(rot_deg: float, trans_cm: float, size_log: float, n: float, noise: float) -> float:
    """Detection score in (0, 1): lower for larger errors, with logit noise ``noise * n``.

    The error is measured in units of the usual thresholds (5°, 2 cm, 10 % size), so no single
    term dominates; the log keeps hopeless estimates from all tying at zero.
    """
    badness = rot_deg / 5.0 + trans_cm / 2.0 + size_log / 0.1
    logit = 3.0 - 1.5 * math.log1p(badness) + noise * n
    return float(1.0 / (1.0 + math.exp(-logit)))


def _mixture_pose(
    obj: ObjectAnnotation, p: NoiseProfile, d: _Draws
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """``(R (3, 3), t (3,), size (3,), score)`` of one detected object under profile ``p``."""
    k = int(d.u_bad < p.p_bad)
    f = math.exp(p.error_spread * d.n_spread)
    ang = min(abs(d.n_rot) * math.radians(p.rot_deg[k]) * f, math.pi)
    R = _rotvec(d.axis, ang) @ obj.R
    scale = np.array([1.0, 1.0, p.ray_factor]) * p.trans_cm[k] * 0.01 * f
    dt = (d.n_t * scale) @ _ray_basis(obj.t)
    t = obj.t + dt
    t[2] = max(t[2], 0.1)  # never behind or at the camera
    log_s = d.n_s * p.size_rel[k] * f
    size = obj.size * np.exp(log_s)
    t_cm = 100 * float(np.linalg.norm(dt))
    score = _score(math.degrees(ang), t_cm, float(np.abs(log_s).max()), d.n_score, p.score_noise)
    return R, t, size, score


def _gt_noise_pose(
    obj: ObjectAnnotation, g: GtNoise, d: _Draws
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """``(R, t, size, score)`` under DESIGN.md §5 training noise (one std per table and object)."""

    def pick(table: tuple[float, ...], u: float) -> float:
        return table[min(int(u * len(table)), len(table) - 1)]

    rs = math.radians(pick(g.rot_std_deg, d.u_choice[0]))
    cap = math.radians(g.max_rot_deg)
    ang = float(np.clip(d.n_rot * rs, -cap, cap))
    R = _rotvec(d.axis, ang) @ obj.R
    dt = d.n_t * pick(g.trans_std, d.u_choice[1])
    t = obj.t + dt
    t[2] = max(t[2], g.min_z)
    size = np.maximum(obj.size + d.n_s * pick(g.size_std, d.u_choice[2]), g.min_size)
    size_log = float(np.abs(np.log(size / obj.size)).max())
    t_cm = 100 * float(np.linalg.norm(dt))
    score = _score(math.degrees(abs(ang)), t_cm, size_log, d.n_score, g.score_noise)
    return R, t, size, score


def perturb_mask(mask: np.ndarray, pixels: int) -> np.ndarray:
    """``(H, W)`` bool mask dilated (``pixels > 0``) or eroded (``< 0``) by ``|pixels|`` pixels.

    An erosion that would empty the mask returns the mask unchanged (a detector that finds the
    object returns some pixels).
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"mask must have shape (H, W), got {m.shape}")
    if pixels == 0 or not m.any():
        return m.copy()
    # Work on a crop around the object (the morphology is the cost, the image is mostly empty).
    ys, xs = np.nonzero(m)
    r = abs(int(pixels)) + 1
    y0, y1 = max(ys.min() - r, 0), min(ys.max() + r + 1, m.shape[0])
    x0, x1 = max(xs.min() - r, 0), min(xs.max() + r + 1, m.shape[1])
    crop = m[y0:y1, x0:x1]
    op = ndimage.binary_dilation if pixels > 0 else ndimage.binary_erosion
    new = op(crop, iterations=abs(int(pixels)), border_value=0)
    if not new.any():
        return m.copy()
    out = np.zeros_like(m)
    out[y0:y1, x0:x1] = new
    return out


def perturb_objects(
    objects: Sequence[ObjectAnnotation],
    profile: str | NoiseProfile | GtNoise,
    seed: int,
    frame_id: str,
    multiplier: float = 1.0,
    masks: Mapping[int, np.ndarray] | None = None,
    mask_noise: MaskNoise | str | None = None,
    labels: np.ndarray | None = None,
    depth: np.ndarray | None = None,
) -> list[ObjectAnnotation]:
    """Init estimates of the ground-truth ``objects`` of one frame.

    Args:
        objects: gt objects (``R (3, 3)``, ``t (3,)``, ``size (3,)`` absolute, ``inst_id``).
        profile: a name from :data:`PROFILE_NAMES` (then ``multiplier`` applies) or a profile.
        seed: output seed; with ``frame_id`` and each ``inst_id`` it fixes every draw.
        frame_id: e.g. ``"scene_1/0000"``.
        masks: ``{inst_id: (H, W) bool}`` gt masks; when given each prediction gets a perturbed
            ``mask`` and the ``bbox`` of that mask, otherwise the gt ``bbox``.
        mask_noise: a detector-like mask profile (:mod:`catre.data.sim.masks`: ``"maskrcnn"``, ...)
            used instead of the profile's own dilation / erosion; needs ``labels``, the (H, W)
            instance image, and uses ``depth`` (leakage only onto pixels with a depth). Its draws
            come from a second generator of the object, so the poses do not change with it.

    Returns:
        The detected objects in gt order (missed ones left out): ``inst_id`` = index in this
        list, ``score`` set, ``handle_visible`` possibly flipped for mugs, and
        ``extra["gt_inst_id"]`` naming the source object.
    """
    prof = profile_by_name(profile, multiplier) if isinstance(profile, str) else profile
    out: list[ObjectAnnotation] = []
    for obj in objects:
        d = _Draws.draw(object_rng(seed, frame_id, obj.inst_id))
        if d.u_miss < prof.miss_rate:
            continue
        if isinstance(prof, GtNoise):
            R, t, size, score = _gt_noise_pose(obj, prof, d)
            mask_px, flip = 0, 0.0
        else:
            R, t, size, score = _mixture_pose(obj, prof, d)
            mask_px, flip = prof.mask_px, prof.handle_flip
        handle = obj.handle_visible
        if obj.category == "mug" and d.u_handle < flip:
            handle = not handle
        mask = None
        bbox = obj.bbox
        if mask_noise is not None and labels is not None:
            rng_m = np.random.default_rng([*object_seed(seed, frame_id, obj.inst_id), 1])
            mask = corrupt_mask(labels, obj.inst_id, mask_noise, rng_m, depth=depth)
            bbox = mask_box(mask) or bbox
        elif masks is not None and obj.inst_id in masks:
            k = min(int(d.u_mask * (2 * mask_px + 1)), 2 * mask_px) - mask_px
            mask = perturb_mask(masks[obj.inst_id], k)
            if mask.any():
                bbox = mask_box(mask)
        out.append(
            ObjectAnnotation(
                inst_id=len(out),
                category=obj.category,
                class_id=obj.class_id,
                R=R,
                t=t,
                size=size,
                handle_visible=handle,
                bbox=bbox,
                model_name=obj.model_name,
                score=score,
                mask=mask,
                extra={"gt_inst_id": int(obj.inst_id)},
            )
        )
    return out


def perturb_frame(
    frame: Frame,
    profile: str | NoiseProfile | GtNoise,
    seed: int,
    multiplier: float = 1.0,
    with_masks: bool = True,
    mask_noise: MaskNoise | str | None = None,
) -> list[ObjectAnnotation]:
    """:func:`perturb_objects` of a :class:`~catre.data.types.Frame`'s objects (masks from the
    frame when ``with_masks``, detector-like ones when ``mask_noise`` names a mask profile)."""
    masks = {o.inst_id: frame.instance_mask(o.inst_id) for o in frame.objects} if with_masks else None
    if mask_noise is not None and frame.mask is None:
        raise ValueError(f"frame {frame.frame_id}: mask_noise needs the frame's instance image")
    return perturb_objects(frame.objects, profile, seed, frame.frame_id, multiplier, masks,
                           mask_noise=mask_noise, labels=frame.mask, depth=frame.depth)  # fmt: skip


@dataclass
class PerturbReport:
    """What :func:`perturb_dataset` wrote.

    Attributes:
        out: the results directory or the JSON file.
        frames: frames written; objects: gt objects; detected: init estimates written.
    """

    out: Path
    frames: int = 0
    objects: int = 0
    detected: int = 0
    files: list[Path] = field(default_factory=list)


def perturb_dataset(
    data: str | os.PathLike[str],
    profile: str,
    out: str | os.PathLike[str],
    seed: int = 0,
    multiplier: float = 1.0,
    fmt: Literal["results", "json"] = "results",
    split_file: str | os.PathLike[str] | None = None,
    overwrite: bool = False,
    progress: bool = True,
    mask_noise: MaskNoise | str | None = None,
) -> PerturbReport:
    """Write init poses of every frame of the NOCS-layout ``data`` directory.

    ``fmt="results"``: ``out`` is a directory of ``results_*.pkl`` (gt from the labels; preds
    the perturbed poses; ``image_path`` = frame id; ``pred_inst_ids`` = the gt instance id of
    each prediction; ``pred_masks_rle`` = the profile's detection mask of each prediction, COCO
    RLE, as :mod:`catre.data.inits.sources` reads it). ``fmt="json"``: ``out`` is the reference init
    JSON (absolute sizes, ``pose_est``, ``bbox_est``, ``score``, ``mug_handle``, ``segmentation``
    of the perturbed mask, plus ``inst_id``).

    ``mask_noise``: detection masks from a mask profile of :mod:`catre.data.sim.masks` (leakage,
    bleed, truncation) instead of the profile's dilation / erosion.

    An ``out`` directory that already holds ``results_*.pkl`` files is refused (a later
    ``catre eval nocs`` would count them) unless ``overwrite``, which deletes those files first;
    likewise an existing JSON file. The output is held for the run (:func:`catre.data.io.claim_output`:
    a lock file in the directory, next to a JSON file), so a second run into it at the same time is
    refused (``ValueError`` naming ``out`` and the other run's PID) instead of mixing its files in.
    """
    if fmt not in ("results", "json"):
        raise ValueError(f"fmt must be 'results' or 'json', got {fmt!r}")
    prof = profile_by_name(profile, multiplier)
    check_count(seed, "seed", 0)
    out_p = check_output_path(out, {"--data": data, "--split": split_file})
    if fmt == "results" and out_p.exists() and not out_p.is_dir():
        raise ValueError(f"out {out_p} is a file; --format results writes a directory")
    if fmt == "json" and out_p.is_dir():
        raise ValueError(
            f"out {out_p} is a directory; --format json writes one file (e.g. {out_p}/init.json)"
        )
    # held from the check for earlier files to the last write: two runs into one out never mix
    with claim_output(out_p, folder=fmt == "results"):
        return _perturb_into(
            data, prof, profile, out_p, seed, fmt, split_file, overwrite, progress, mask_noise
        )


def _perturb_into(
    data: str | os.PathLike[str],
    prof: NoiseProfile | GtNoise,
    profile: str,
    out_p: Path,
    seed: int,
    fmt: Literal["results", "json"],
    split_file: str | os.PathLike[str] | None,
    overwrite: bool,
    progress: bool,
    mask_noise: MaskNoise | str | None,
) -> PerturbReport:
    """:func:`perturb_dataset` once its arguments are checked and ``out_p`` is claimed."""
    stale = sorted(out_p.glob("results_*.pkl")) if fmt == "results" and out_p.is_dir() else []
    if (stale or (fmt == "json" and out_p.exists())) and not overwrite:
        what = f"{len(stale)} results_*.pkl files" if stale else "the file"
        raise ValueError(
            f"out {out_p} already holds {what}; pass overwrite=True (catre perturb --overwrite) to replace it"
        )
    for f in stale:
        f.unlink()
    frame_ids = nocs.list_frames(data, split_file)
    if not frame_ids:
        raise FileNotFoundError(f"no frames (*_meta.txt) under {data}")
    rep = PerturbReport(out_p)
    inits: dict[str, list[ObjectAnnotation]] = {}
    for fid in tqdm(frame_ids, desc=f"perturb ({profile})", unit="frame", disable=not progress):
        frame = nocs.read_frame(data, fid)
        preds = perturb_frame(frame, prof, seed, with_masks=True, mask_noise=mask_noise)
        rep.frames += 1
        rep.objects += len(frame.objects)
        rep.detected += len(preds)
        if fmt == "json":
            for p in preds:
                p.extra["init_json"] = {"inst_id": p.extra["gt_inst_id"]}
            inits[fid] = preds
            continue
        # The profile's detection masks travel as compact RLEs, so every method reads the same ones.
        rles = [encode_rle(p.mask) if p.mask is not None else None for p in preds]
        for p in preds:
            p.mask = None
        res = ImageResult(gt=list(frame.objects), pred=preds, image_path=fid, frame_id=fid)
        ids = np.array([p.extra["gt_inst_id"] for p in preds], dtype=np.int32)
        extra = {PRED_INST_IDS_KEY: ids, PRED_MASKS_RLE_KEY: rles}
        path = write_results_pkl(rep.out / results_name(fid), res, extra=extra)
        rep.files.append(path)
    if fmt == "json":
        rep.files.append(write_init_json(rep.out, inits))
    return rep


def perturb_bop(
    data: str | os.PathLike[str],
    models: str | os.PathLike[str],
    out: str | os.PathLike[str],
    profile: str = "posecnn",
    seed: int = 0,
    multiplier: float = 1.0,
    progress: bool = True,
    overwrite: bool = False,
) -> PerturbReport:
    """Write a BOP19 results CSV of init poses for every gt object of the BOP split ``data``
    (an existing ``out`` file is refused unless ``overwrite``).

    Each object (its box centre, :mod:`catre.data.formats.bop`) is perturbed by the instance-level profile
    (:data:`BOP_PROFILES`; rotation about a random axis, translation larger along the viewing ray)
    with its own generator (:func:`object_rng` of the frame id and gt index), and written back as
    the pose of the model origin (mm); ``score`` falls with the error, ``time`` is -1.
    ``multiplier`` scales the rotation and translation stds. A second run into ``out`` at the same
    time is refused (:func:`catre.data.io.claim_output`, a lock file next to it).
    """
    if profile not in BOP_PROFILES:
        raise ValueError(f"unknown BOP profile {profile!r}; known: {', '.join(sorted(BOP_PROFILES))}")
    m = _check_multiplier(multiplier)
    check_count(seed, "seed", 0)
    check_output_path(out, {"--data": data, "--models": models})
    with claim_output(out, folder=False):  # a second run into this file at once is refused
        if Path(out).exists() and not overwrite:
            raise ValueError(
                f"out {out} already exists; pass overwrite=True (catre perturb --overwrite) to replace it"
            )
        return _perturb_bop_into(data, models, out, profile, seed, m, progress)


def _perturb_bop_into(
    data: str | os.PathLike[str],
    models: str | os.PathLike[str],
    out: str | os.PathLike[str],
    profile: str,
    seed: int,
    m: float,
    progress: bool,
) -> PerturbReport:
    """:func:`perturb_bop` once its arguments are checked and ``out`` is claimed."""
    base = BOP_PROFILES[profile]
    rot, trans = (m * base.rot_deg[0], m * base.rot_deg[1]), (m * base.trans_cm[0], m * base.trans_cm[1])
    prof = replace(base, rot_deg=rot, trans_cm=trans)
    models_dir = Path(models)
    infos = load_models_info(models_dir / "models_info.json")
    frames = list_bop_frames(data)
    if not frames:
        raise ValueError(f"--data {data}: no BOP images found (expected SCENE_ID/scene_gt.json folders)")
    rep = PerturbReport(Path(out))
    ests = []
    scenes: dict[Path, object] = {}
    for sd, im in tqdm(frames, desc="catre perturb", unit="image", disable=not progress):
        if sd not in scenes:
            scenes[sd] = read_bop_scene(sd)
        sc = scenes[sd]
        f = read_bop_frame(sc, im, infos, masks=False)  # type: ignore[arg-type]
        rep.frames += 1
        for o in f.objects:
            rep.objects += 1
            d = _Draws.draw(object_rng(seed, f.frame_id, o.inst_id))
            R, t, _, score = _mixture_pose(o, prof, d)
            t_m2c = t - R @ o.extra["model_center"]
            ests.append(BopEstimate(int(sd.name), im, o.class_id, score, R, t_m2c * 1000.0))
            rep.detected += 1
    rep.files.append(write_bop_results(out, ests))
    return rep
