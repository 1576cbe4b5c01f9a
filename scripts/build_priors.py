"""Build the bundled category shape priors ``src/catre/assets/priors/priors.npz``.

One 1024-point prior per category, the mean shape of many procedural instances
(:func:`catre.data.sim.shapes.make_shape`) and the REAL275 training instances of that category
(``real_train_spd.pkl``; optional). Method (simple on purpose):

1. Every instance is sampled (surface points) and normalised to box side 1 per axis keeping its
   origin (:func:`catre.data.priors.normalize_prior`, the reference convention), which aligns all
   instances in the canonical frame.
2. Each instance becomes a binary occupancy grid (40^3 over ``[-0.5, 0.5]^3``) of its surface,
   dilated by one voxel so that slightly different instances overlap.
3. The grids are averaged (procedural and real instances each weigh one half when both exist);
   the K most occupied voxels are kept, K = the median number of occupied voxels of one
   instance (so the mean shape has a typical surface area).
4. 1024 points are drawn by farthest-point sampling of jittered voxel centres and
   normalised again to box side 1.

Only this derived mean goes into the package, never the real data.

Usage: ``python scripts/build_priors.py [--real PATH] [--out PATH] [--exclude NAME ...]``
(``--exclude`` with another ``--out`` writes a variant for ``catre refine --priors``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage

from catre.data.priors import fps_prior, normalize_prior
from catre.data.sim.shapes import load_point_models, make_shape
from catre.geometry.symmetry import CATEGORIES

_REPO = Path(__file__).resolve().parents[1]
RES = 40


def _grid(points: np.ndarray) -> np.ndarray:
    """Dilated surface occupancy ``(RES, RES, RES)`` bool of points in ``[-0.5, 0.5]^3``."""
    idx = np.clip(((points + 0.5) * RES).astype(int), 0, RES - 1)
    g = np.zeros((RES,) * 3, bool)
    g[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return ndimage.binary_dilation(g)


def mean_prior(
    procedural: list[np.ndarray], real: list[np.ndarray], n: int = 1024, seed: int = 0
) -> np.ndarray:
    """Mean shape ``(n, 3)`` float32 (box side 1) of normalised instance point sets."""
    groups = [g for g in (procedural, real) if g]
    field = np.zeros((RES,) * 3)
    counts = []
    for g in groups:
        grids = [_grid(p) for p in g]
        counts += [int(x.sum()) for x in grids]
        field += np.mean(grids, axis=0) / len(groups)
    k = int(np.median(counts))
    keep = np.argsort(field.ravel(), kind="stable")[::-1][:k]
    ijk = np.stack(np.unravel_index(keep, field.shape), 1)
    rng = np.random.default_rng(seed)
    reps = max(1, 4 * n // k + 1)
    pts = (np.repeat(ijk, reps, axis=0) + rng.random((len(ijk) * reps, 3))) / RES - 0.5
    return normalize_prior(fps_prior(pts, n, seed=seed))


def build(
    real_path: Path | None, n_procedural: int = 48, seed: int = 0, exclude: frozenset[str] = frozenset()
) -> dict[str, np.ndarray]:
    """Priors per category: ``{category: (1024, 3) float32}``; ``exclude``: real instance names
    left out (e.g. the held-out instances of the real-shape test)."""
    real: dict[str, list[np.ndarray]] = {c: [] for c in CATEGORIES}
    if real_path is not None:
        models = load_point_models(real_path)
        unknown = sorted(exclude - {m.name for m in models})
        if unknown:
            raise SystemExit(f"--exclude: {unknown} are not instances of {real_path}")
        for m in models:
            if m.name not in exclude:
                real[m.category].append(normalize_prior(m.points))
    out = {}
    for ci, cat in enumerate(CATEGORIES):
        proc = []
        for i in range(n_procedural):
            shape = make_shape(cat, np.random.default_rng([seed, ci, i]))
            pts, _ = trimesh.sample.sample_surface(shape.mesh, 8192, seed=i)
            proc.append(normalize_prior(pts))
        out[cat] = mean_prior(proc, real[cat], seed=seed)
        print(f"{cat}: {n_procedural} procedural + {len(real[cat])} real instances")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--real", default=str(_REPO.parent / "shared/data/nocs/real_train_spd.pkl"))
    ap.add_argument("--out", default=str(_REPO / "src/catre/assets/priors/priors.npz"))
    ap.add_argument("--procedural", type=int, default=48, help="procedural instances per category")
    ap.add_argument("--exclude", nargs="+", default=[], metavar="NAME",
                    help="real instances to leave out (e.g. those of configs/synth_cpu_masks.yaml's "
                    "exclude_models, the held-out instances of the real-shape test)")  # fmt: skip
    args = ap.parse_args()
    real = Path(args.real)
    if not real.is_file():
        print(f"{real} not found: procedural instances only")
    priors = build(real if real.is_file() else None, args.procedural, exclude=frozenset(args.exclude))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **priors)
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
