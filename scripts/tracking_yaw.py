#!/usr/bin/env python
"""Does a tracker follow the turn of an object about its up axis? (docs/experiments/tracking.md).

    python scripts/tracking_yaw.py OUT [OUT ...]

Reads the results of ``catre track --out OUT`` and, for every object whose rotation about its up
axis is observable (laptops, cameras, mugs whose handle is visible), the signed error about that
axis (the y component of the rotation vector of ``R_gt^T R_est``, degrees) in the first and the
last frame of its sequence, and how far the ground truth turned about the same axis in between.
A tracker that follows the turn keeps its error; one that does not adds the turn to it.
"""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from catre.data.pickles import load_pickle
from catre.geometry.symmetry import category_id


def _rot(RT: np.ndarray) -> np.ndarray:
    R = np.asarray(RT, np.float64)[:3, :3]
    return R / np.linalg.norm(R, axis=0)  # the NOCS RTs carry the scale


def _yaw_deg(R: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(R).as_rotvec()[1]))


def main() -> None:
    if len(sys.argv) < 2:
        raise SystemExit(__doc__)
    plain = {category_id(c) for c in ("camera", "laptop")}
    mug = category_id("mug")
    for out in sys.argv[1:]:
        files = sorted(Path(out).glob("results_*.pkl"))
        if not files:
            raise SystemExit(f"{out}: no results_*.pkl")
        scenes: dict[str, list[dict]] = defaultdict(list)
        for f in files:
            r = load_pickle(f)
            scenes[str(r["image_path"]).split("/")[0]].append(r)  # "scene_k/XXXX", in frame order
        first, last, turn = [], [], []
        for frames in scenes.values():
            a, b = frames[0], frames[-1]
            for j, cid in enumerate(a["gt_class_ids"]):
                if not (cid in plain or (cid == mug and a["gt_handle_visibility"][j])):
                    continue
                G0, G1 = _rot(a["gt_RTs"][j]), _rot(b["gt_RTs"][j])
                first.append(_yaw_deg(G0.T @ _rot(a["pred_RTs"][j])))
                last.append(_yaw_deg(G1.T @ _rot(b["pred_RTs"][j])))
                turn.append(_yaw_deg(G0.T @ G1))
        f0, f1, tr = (np.array(x) for x in (first, last, turn))
        print(
            f"{out}: {len(f0)} objects; error about the up axis, first -> last frame {f0.mean():.2f} -> "
            f"{f1.mean():.2f} deg (change {np.mean(f1 - f0):+.2f}); ground truth turned {tr.mean():+.2f} deg"
        )


if __name__ == "__main__":
    main()
