"""Ray-cast rendering of depth, instance labels and normals (trimesh + embree), a depth-sensor
noise model, NOCS coordinate maps and Lambertian shading.

Pixel convention: one ray per pixel through the *integer* pixel coordinate ``(u, v)`` (column,
row), direction ``((u - cx) / fx, (v - cy) / fy, 1)`` in the OpenCV camera frame (x right, y down,
z forward). This is the convention of :func:`catre.data.depth.backproject`
(``x = (u - cx) z / fx``), so back-projecting a rendered depth pixel gives back the exact surface
point. Depth is the camera-frame z of the first hit (not the ray length).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage

from ..camera import Intrinsics

__all__ = [
    "RenderResult",
    "apply_depth_noise",
    "nocs_map",
    "pixel_rays",
    "render_scene",
    "rotate_points",
    "shade_lambertian",
]

log = logging.getLogger(__name__)


@dataclass
class RenderResult:
    """Per-pixel render outputs, all ``(H, W[, 3])`` in the camera frame.

    Attributes:
        depth: (H, W) float32 metres, camera-frame z of the first hit; 0 = nothing hit.
        instance: (H, W) int32 index of the hit mesh in the rendered list; -1 = nothing hit.
        face: (H, W) int64 face index within the hit mesh; -1 = nothing hit.
        points: (H, W, 3) float64 hit points (metres); 0 where nothing was hit.
        normals: (H, W, 3) float32 unit face normals turned towards the camera; 0 where nothing.
        incidence: (H, W) float32 angle between the viewing ray and the normal (radians,
            0 = head-on, pi/2 = grazing); pi/2 where nothing was hit.
    """

    depth: np.ndarray
    instance: np.ndarray
    face: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    incidence: np.ndarray


def pixel_rays(
    intrinsics: Intrinsics, window: tuple[int, int, int, int] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays through integer pixel coordinates.

    Args:
        intrinsics: the camera.
        window: optional ``(v0, u0, v1, u1)`` half-open pixel window (rows, columns); default the
            whole image.

    Returns:
        v: (N,) int rows, u: (N,) int columns, d: (N, 3) float64 directions with z = 1.
    """
    H, W = intrinsics.height, intrinsics.width
    v0, u0, v1, u1 = (0, 0, H, W) if window is None else window
    v0, u0, v1, u1 = max(0, v0), max(0, u0), min(H, v1), min(W, u1)
    vv, uu = np.meshgrid(np.arange(v0, v1), np.arange(u0, u1), indexing="ij")
    v, u = vv.ravel(), uu.ravel()
    d = np.stack(
        [(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones(len(u))], 1
    )
    return v, u, d


def rotate_points(R: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Rotate the rows of ``x: (N, 3)`` by ``R: (3, 3)`` -> ``(N, 3)`` float64, ``R @ x_i`` each.

    einsum because OpenBLAS is slow on ``(N, 3) @ (3, 3)``.
    """
    return np.einsum("ij,nj->ni", R, np.asarray(x, dtype=np.float64))


def _intersector(mesh: trimesh.Trimesh) -> trimesh.ray.ray_triangle.RayMeshIntersector:
    if trimesh.ray.has_embree:
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        return RayMeshIntersector(mesh)
    log.warning("embree is not available: falling back to trimesh's (much slower) ray_triangle")
    return trimesh.ray.ray_triangle.RayMeshIntersector(mesh)


def render_scene(
    meshes_with_poses: Sequence[tuple[trimesh.Trimesh, np.ndarray]],
    intrinsics: Intrinsics,
    window: tuple[int, int, int, int] | None = None,
) -> RenderResult:
    """Ray-cast depth, instance index, face index and normals of posed meshes.

    Args:
        meshes_with_poses: ``(mesh, T)`` pairs; ``T: (4, 4)`` maps mesh coordinates (metres) to
            the camera frame, ``x = T[:3, :3] @ v + T[:3, 3]``.
        intrinsics: the camera (image size ``height`` x ``width``).
        window: optional ``(v0, u0, v1, u1)``: cast rays only in this pixel window (the rest of
            the outputs stays empty), e.g. to render one part cheaply.

    Returns:
        A :class:`RenderResult` of full image size.
    """
    H, W = intrinsics.height, intrinsics.width
    verts, faces, inst, offsets, off = [], [], [], [0], 0
    for i, (mesh, T) in enumerate(meshes_with_poses):
        T = np.asarray(T, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"meshes_with_poses[{i}]: pose must be a finite (4, 4) matrix, got {T.shape}")
        verts.append(rotate_points(T[:3, :3], mesh.vertices) + T[:3, 3])
        faces.append(np.asarray(mesh.faces) + off)
        inst.append(np.full(len(mesh.faces), i, dtype=np.int32))
        off += len(mesh.vertices)
        offsets.append(offsets[-1] + len(mesh.faces))
    out = RenderResult(
        depth=np.zeros((H, W), np.float32),
        instance=np.full((H, W), -1, np.int32),
        face=np.full((H, W), -1, np.int64),
        points=np.zeros((H, W, 3), np.float64),
        normals=np.zeros((H, W, 3), np.float32),
        incidence=np.full((H, W), np.pi / 2, np.float32),
    )
    if not verts or off == 0:
        return out
    scene = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
    face_inst = np.concatenate(inst)
    v, u, d = pixel_rays(intrinsics, window)
    tri = np.asarray(_intersector(scene).intersects_first(np.zeros_like(d), d), dtype=np.int64)
    hit = tri >= 0
    v, u, d, tri = v[hit], u[hit], d[hit], tri[hit]
    # embree only says *which* triangle; intersect its plane in float64 for exact depth
    n = scene.face_normals[tri]
    nd = np.einsum("ij,ij->i", n, d)
    ok = np.abs(nd) > 1e-12
    v, u, d, tri, n, nd = v[ok], u[ok], d[ok], tri[ok], n[ok], nd[ok]
    lam = np.einsum("ij,ij->i", n, scene.triangles[tri, 0]) / nd
    good = lam > 0
    v, u, d, tri, n, nd, lam = v[good], u[good], d[good], tri[good], n[good], nd[good], lam[good]
    cosine = np.abs(nd) / np.linalg.norm(d, axis=1)
    out.depth[v, u] = lam  # d has z = 1, so the ray parameter is the depth
    out.points[v, u] = lam[:, None] * d
    out.instance[v, u] = face_inst[tri]
    out.face[v, u] = tri - np.asarray(offsets)[face_inst[tri]]
    out.normals[v, u] = -np.sign(nd)[:, None] * n
    out.incidence[v, u] = np.arccos(np.clip(cosine, 0.0, 1.0))
    return out


def apply_depth_noise(
    depth: np.ndarray,
    incidence: np.ndarray,
    rng: np.random.Generator,
    *,
    sigma_base: float = 0.0012,
    sigma_quad: float = 0.0019,
    sigma_angle: float = 0.0001,
    z_ref: float = 0.4,
    max_incidence_deg: float = 80.0,
    edge_jump: float = 0.01,
    edge_rel: float = 0.02,
    edge_drop: float = 0.5,
    dropout: float = 0.005,
    z_range: tuple[float, float] = (0.1, 4.0),
) -> np.ndarray:
    """Structured-light / active-stereo style depth corruption (Kinect, RealSense).

    Axial noise (Nguyen, Izadi & Lovell, 3DIMPVT 2012, Kinect v1 fit), metres:
    ``sigma = sigma_base + sigma_quad * (z - z_ref)^2 + sigma_angle / sqrt(z) * a^2 / (pi/2 - a)^2``
    with ``a`` the incidence angle. Missing pixels: incidence above ``max_incidence_deg``,
    outside ``z_range``, at depth discontinuities (a 3x3 neighbour differing by more than
    ``edge_jump + edge_rel * z`` or missing) with probability ``edge_drop``, and anywhere with
    probability ``dropout``. Millimetre quantisation happens when the depth is written.

    Args:
        depth: (H, W) metres, 0 = missing.
        incidence: (H, W) radians (see :class:`RenderResult`).
        rng: noise generator.

    Returns:
        (H, W) float32 metres, 0 = missing.
    """
    z = np.asarray(depth, dtype=np.float64)
    a = np.asarray(incidence, dtype=np.float64)
    if z.ndim != 2 or a.shape != z.shape:
        raise ValueError(f"depth and incidence must be equal (H, W) arrays, got {z.shape} and {a.shape}")
    valid = (z > z_range[0]) & (z < z_range[1]) & (a < np.deg2rad(max_incidence_deg))
    # discontinuities, measured on the clean depth (missing neighbours count as a jump)
    zz = np.where(valid, z, 0.0)
    hi = ndimage.maximum_filter(zz, size=3, mode="nearest")
    lo = ndimage.minimum_filter(np.where(valid, z, np.inf), size=3, mode="nearest")
    gap = ndimage.minimum_filter(zz, size=3, mode="nearest") == 0
    edge = valid & (gap | (hi - lo > edge_jump + edge_rel * z))
    drop = (edge & (rng.random(z.shape) < edge_drop)) | (rng.random(z.shape) < dropout)
    ac = np.minimum(a, np.deg2rad(89.0))
    sigma = (
        sigma_base
        + sigma_quad * (z - z_ref) ** 2
        + sigma_angle / np.sqrt(np.maximum(z, 1e-3)) * ac**2 / (np.pi / 2 - ac) ** 2
    )
    noisy = z + sigma * rng.standard_normal(z.shape)
    return np.where(valid & ~drop & (noisy > 0), noisy, 0.0).astype(np.float32)


def nocs_map(
    result: RenderResult, poses: Sequence[np.ndarray | None], nocs_scales: Sequence[float | None]
) -> np.ndarray:
    """NOCS coordinates per pixel: object-frame point / NOCS scale + 0.5 (in ``[0, 1]``).

    Args:
        result: the render.
        poses: per rendered mesh, its ``(4, 4)`` object-to-camera pose, or None (not an object,
            e.g. the table).
        nocs_scales: per rendered mesh, the NOCS scale (box diagonal, metres) or None.

    Returns:
        (H, W, 3) float32; 0 on pixels that show no object.
    """
    if len(poses) != len(nocs_scales):
        raise ValueError(f"poses ({len(poses)}) and nocs_scales ({len(nocs_scales)}) differ in length")
    out = np.zeros((*result.depth.shape, 3), np.float32)
    for i, (T, s) in enumerate(zip(poses, nocs_scales, strict=True)):
        if T is None or s is None:
            continue
        m = result.instance == i
        if not m.any():
            continue
        T = np.asarray(T, dtype=float)
        p = rotate_points(T[:3, :3].T, result.points[m] - T[:3, 3])  # R^T (x - t)
        out[m] = p / float(s) + 0.5
    return out


def shade_lambertian(
    albedo: np.ndarray,
    result: RenderResult,
    light: np.ndarray,
    *,
    ambient: float = 0.3,
    background: tuple[float, float, float] = (0.05, 0.05, 0.05),
    noise_std: float = 0.01,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Lambertian shading with one point light plus ambient light.

    Args:
        albedo: (H, W, 3) reflectance in ``[0, 1]``.
        result: the render (points and normals).
        light: (3,) light position in the camera frame (metres).
        ambient: ambient fraction of the illumination.
        background: colour where nothing was hit.
        noise_std: std of Gaussian image noise (fraction of full scale; needs ``rng``).

    Returns:
        (H, W, 3) uint8 RGB.
    """
    alb = np.asarray(albedo, dtype=np.float64)
    if alb.shape != (*result.depth.shape, 3):
        raise ValueError(f"albedo must have shape {(*result.depth.shape, 3)}, got {alb.shape}")
    to_light = np.asarray(light, dtype=float).reshape(1, 1, 3) - result.points
    to_light /= np.maximum(np.linalg.norm(to_light, axis=-1, keepdims=True), 1e-9)
    lambert = np.clip(np.sum(to_light * result.normals, axis=-1), 0.0, 1.0)
    img = alb * (ambient + (1 - ambient) * lambert)[..., None]
    img[result.instance < 0] = background
    if rng is not None and noise_std > 0:
        img = img + noise_std * rng.standard_normal(img.shape)
    return np.round(np.clip(img, 0.0, 1.0) * 255).astype(np.uint8)
