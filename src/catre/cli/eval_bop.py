"""``catre eval bop``: the BOP19 protocol on a BOP results CSV (wired into ``catre eval``).

``catre eval bop RESULTS.csv --data SPLIT_DIR --models MODELS_DIR [--json OUT] [--errors mssd mspd
vsd] [--per-object] [--targets TARGETS.json]``: reads the estimates
(:func:`catre.data.bop_results.read_bop_results`), the gt of the split (e.g. ``lmo/test``) and the
models (mm), and hands each image to :func:`catre.eval.bop_protocol.evaluate_image`. Every image of
the split with gt is evaluated (with ``--targets``, only the listed image/object pairs, with their
``inst_count``): an object without an estimate is a miss. Prints AR_MSSD, AR_MSPD, AR_VSD and AR
(fractions in [0, 1]; AR needs all three errors); ``--json`` writes them with the counts, ``null``
for what was not computed. Broken inputs (missing models, depth, malformed files) raise: an
evaluation that silently drops ground truth would report a wrong number.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

__all__ = ["add_bop_parser", "run_bop"]


def add_bop_parser(protocols: argparse._SubParsersAction) -> None:
    """Add ``bop`` to ``catre eval``'s protocol sub-parsers."""
    b = protocols.add_parser("bop", help="BOP19 protocol (AR of VSD, MSSD, MSPD) on a BOP results CSV")
    b.add_argument("results", help="BOP19 results CSV (scene_id,im_id,obj_id,score,R,t,time)")
    b.add_argument("--data", required=True, help="BOP split directory with the gt (e.g. lmo/test)")
    b.add_argument("--models", required=True, help="models directory (models_info.json, obj_XXXXXX.ply)")
    b.add_argument("--json", metavar="OUT", help="write AR_MSSD, AR_MSPD, AR_VSD, AR and counts as JSON")
    b.add_argument(
        "--errors",
        nargs="+",
        choices=("mssd", "mspd", "vsd"),
        default=["mssd", "mspd", "vsd"],
        help="pose errors to compute (default: all three; AR needs all three)",
    )
    b.add_argument("--per-object", action="store_true", help="add one row per obj_id")
    b.add_argument("--targets", metavar="JSON", help="BOP targets file (e.g. test_targets_bop19.json)")
    b.add_argument(
        "--visib-min", type=float, default=0.1, help="without --targets: minimum visible fraction of a gt"
    )
    b.add_argument("--vsd-delta", type=float, default=15.0, help="VSD visibility tolerance, mm (ITODD: 5)")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.set_defaults(func=run_bop)


def _bop_models(models_dir: Path, obj_ids: set[int], with_mesh: bool) -> dict[int, Any]:
    """The evaluation's view of each needed object, in mm."""
    import numpy as np

    from catre.data.bop import load_bop_mesh, load_bop_model, load_models_info
    from catre.eval.bop_protocol import BopObjectModel

    info_p = models_dir / "models_info.json"
    infos = load_models_info(info_p)
    missing = sorted(obj_ids - set(infos))
    if missing:
        raise ValueError(f"{info_p}: no entry for obj_id(s) {missing}, which have ground truth")
    out = {}
    for oid in sorted(obj_ids):
        ply = models_dir / f"obj_{oid:06d}.ply"
        mesh = load_bop_mesh(ply, unit_scale=1.0) if with_mesh else None  # the file is read once
        out[oid] = BopObjectModel(
            oid,
            np.asarray(mesh.vertices) if mesh is not None else load_bop_model(ply, unit_scale=1.0),
            _symmetries_mm(infos[oid]),
            infos[oid].diameter * 1000.0,
            mesh,
        )
    return out


def _symmetries_mm(info: Any) -> Any:
    """A :class:`BopModelInfo`'s symmetry transforms ``(K, 4, 4)`` with BOP's mm translations."""
    from catre.eval.bop import symmetry_transforms

    # t = offset - R @ offset is linear in the offset: scaling the results equals scaling the inputs
    syms = symmetry_transforms(info.symmetries_discrete, info.symmetries_continuous)
    syms[:, :3, 3] *= 1000.0
    return syms


def _image_width(scene_dir: Path, im_id: int) -> int:
    from PIL import Image

    for sub in ("depth", "rgb", "gray"):
        for ext in (".png", ".jpg", ".tif"):
            p = scene_dir / sub / f"{im_id:06d}{ext}"
            if p.is_file():
                with Image.open(p) as im:  # reads the header only
                    return int(im.size[0])
    raise FileNotFoundError(f"{scene_dir}: no depth/rgb image for image {im_id} (its width scales MSPD)")


def _fmt(v: float) -> str:
    return "n/a" if math.isnan(v) else f"{v:.4f}"


def _json_ready(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _json_ready(v) for k, v in x.items()}
    if isinstance(x, float) and math.isnan(x):
        return None  # not computed
    return x


def run_bop(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from catre.data.bop import list_bop_frames, read_bop_gt, read_bop_scene
    from catre.data.bop_results import group_by_image, read_bop_results, read_bop_targets
    from catre.data.depth import load_depth
    from catre.eval.bop_protocol import BOP_ERRORS, BopReport, evaluate_image

    split, models_dir = Path(args.data), Path(args.models)
    if not split.is_dir():
        raise FileNotFoundError(f"--data directory not found: {split}")
    if not models_dir.is_dir():
        raise FileNotFoundError(f"--models directory not found: {models_dir}")
    errors = tuple(e for e in BOP_ERRORS if e in args.errors)
    ests = read_bop_results(args.results)
    by_image = group_by_image(ests)
    scenes: dict[int, Any] = {}

    def scene(scene_id: int) -> Any:
        if scene_id not in scenes:
            scenes[scene_id] = read_bop_scene(split / f"{scene_id:06d}")
        return scenes[scene_id]

    # the images to evaluate; with a targets file, which objects and how many instances
    targets: dict[tuple[int, int], dict[int, int] | None] = {}
    if args.targets:
        listed: dict[tuple[int, int], dict[int, int]] = {}
        for tg in read_bop_targets(args.targets):
            listed.setdefault((tg.scene_id, tg.im_id), {})[tg.obj_id] = tg.inst_count
        targets.update(listed)
    else:
        for sd, im in list_bop_frames(split):
            if scene(int(sd.name)).gt.get(im):
                targets[(int(sd.name), im)] = None
    if not targets:
        raise ValueError(f"{split}: no image with ground truth to evaluate")
    gts = {key: read_bop_gt(scene(key[0]), key[1]) for key in targets}
    obj_ids = {g.obj_id for lst in gts.values() for g in lst}
    models = _bop_models(models_dir, obj_ids, "vsd" in errors)

    results = []
    for key, counts in tqdm(targets.items(), desc="catre eval bop", unit="image", disable=args.no_progress):
        sc, im = scene(key[0]), key[1]
        gt = gts[key]
        if counts is not None:
            absent = sorted(set(counts) - {g.obj_id for g in gt})
            if absent:
                raise ValueError(f"{args.targets}: scene {key[0]} image {im} has no gt of obj_id {absent}")
        if im not in sc.camera or "cam_K" not in sc.camera[im]:
            raise ValueError(f"{sc.scene_dir / 'scene_camera.json'}: no cam_K for image {im}")
        cam = sc.camera[im]
        K = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
        depth = None
        if "vsd" in errors:
            depth = load_depth(sc.scene_dir / "depth" / f"{im:06d}.png").astype(np.float64)
            depth *= float(cam.get("depth_scale", 1.0))  # raw * depth_scale = mm
        width = depth.shape[1] if depth is not None else _image_width(sc.scene_dir, im)
        e = [ests[i] for i in by_image.get(key, [])]
        results += evaluate_image(
            key[0],
            im,
            [x.obj_id for x in e],
            [x.score for x in e],
            np.array([x.R for x in e]).reshape(-1, 3, 3),
            np.array([x.t for x in e]).reshape(-1, 3),
            [g.obj_id for g in gt],
            np.array([g.R for g in gt]).reshape(-1, 3, 3),
            np.array([g.t for g in gt]).reshape(-1, 3),
            [g.visib_fract for g in gt],
            models,
            K,
            width,
            errors=errors,
            depth=depth,
            inst_counts=counts,
            visib_min=args.visib_min,
            vsd_delta=args.vsd_delta,
        )
    report = BopReport(results, errors)
    if report.n_gt() == 0:
        raise ValueError(f"{split}: no valid gt instance (visib_fract >= {args.visib_min}) to evaluate")
    summary = report.summary(per_object=args.per_object)
    unused = sum(len(v) for k, v in by_image.items() if k not in targets)
    summary["n_estimates_outside_evaluated_images"] = unused

    rows = [("all", summary)]
    if args.per_object:
        rows += [(f"obj {o}", s) for o, s in summary["per_object"].items()]
    print(f"{'':>10} {'AR_MSSD':>8} {'AR_MSPD':>8} {'AR_VSD':>8} {'AR':>8} {'n_gt':>6}")
    for name, s in rows:
        cells = " ".join(f"{_fmt(s[k]):>8}" for k in ("AR_MSSD", "AR_MSPD", "AR_VSD", "AR"))
        print(f"{name:>10} {cells} {s['n_gt']:>6}")
    if unused:
        print(f"{unused} estimate(s) are for images outside the evaluation and were not used")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(_json_ready(summary), indent=2, allow_nan=False) + "\n")
    return 0
