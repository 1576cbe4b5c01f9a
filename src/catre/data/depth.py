"""Depth images: loading NOCS/REAL275-style PNGs and back-projecting them to camera-frame points.

Pixel convention (the one of NOCS/SPD/CATRE): ``u`` is the column index (right), ``v`` the row
index (down), both integers without a +0.5 pixel-centre shift, and

    x = (u - cx) * z / fx,    y = (v - cy) * z / fy,    z = depth.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from .camera import Intrinsics

__all__ = [
    "as_mask",
    "backproject",
    "backproject_metres",
    "backproject_pixels",
    "depth_metres",
    "intrinsics_params",
    "load_depth",
]


#: Most pixels an image file may declare (a 8192 x 8192 image; depth and masks are at most a few
#: megapixels). Larger ones are refused from the header, before anything is decoded: a small PNG
#: can declare a huge image (a decompression bomb).
MAX_IMAGE_PIXELS = 8192 * 8192


def read_image(
    path: str | os.PathLike[str], what: str = "image", mode: str | None = None
) -> tuple[str, np.ndarray]:
    """Read an image file as ``(Pillow mode, array)`` (converted to ``mode`` when given); errors
    name the file and ``what`` it is.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: not a readable image, or one of more than :data:`MAX_IMAGE_PIXELS` pixels
            (checked from the header, before decoding).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what} not found: {p}")
    try:
        with Image.open(p) as im:
            w, h = im.size
            if w * h > MAX_IMAGE_PIXELS:
                raise ValueError(
                    f"{what} {p} declares {w} x {h} = {w * h} pixels, more than the {MAX_IMAGE_PIXELS} "
                    "an image may have (a decompression bomb?); not decoded"
                )
            if mode is not None and im.mode != mode:
                conv = im.convert(mode)
                return conv.mode, np.asarray(conv)
            im.load()
            return im.mode, np.asarray(im)
    except Image.DecompressionBombError as exc:  # Pillow's own bound, hit while opening
        raise ValueError(
            f"{what} {p} declares more pixels than the {MAX_IMAGE_PIXELS} an image may have (a "
            f"decompression bomb?); not decoded: {exc}"
        ) from None
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ValueError(f"{what} {p} cannot be read as an image: {exc}") from exc


def load_depth(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a 16-bit depth PNG (NOCS / REAL275 / CAMERA25 style, millimetres).

    Single-channel 16-bit images are returned as they are. Three- (or four-) channel 8-bit images
    are decoded the way the NOCS loader does it: NOCS reads them with OpenCV (BGR order) as
    ``ch1 * 256 + ch2``, i.e. ``G * 256 + R`` in the RGB order Pillow uses.

    Returns:
        depth: (H, W) uint16, millimetres; 0 = no measurement.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not a readable image, or not a 16-bit / NOCS 3-channel depth image.
    """
    p = Path(path)
    mode, arr = read_image(p, "depth image")

    if mode in ("I;16", "I;16B", "I;16L"):
        return arr.astype(np.uint16, copy=False)
    if mode == "I":
        # Older Pillow versions open 16-bit grayscale PNGs as 32-bit "I"; accept it only when the
        # values fit in 16 bits, otherwise it really is a 32-bit image.
        if arr.size and (arr.min() < 0 or arr.max() > np.iinfo(np.uint16).max):
            raise ValueError(f"depth image {p} is a 32-bit image with values outside the uint16 range")
        return arr.astype(np.uint16)
    if mode in ("RGB", "RGBA"):
        g = arr[..., 1].astype(np.uint16)
        r = arr[..., 0].astype(np.uint16)
        return g * np.uint16(256) + r
    raise ValueError(
        f"depth image {p} has Pillow mode {mode!r}; expected a 16-bit single-channel PNG "
        "(uint16 millimetres) or a NOCS-style 3-channel encoded depth"
    )


def intrinsics_params(
    K: np.ndarray | Intrinsics, shape: tuple[int, ...] | None = None
) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` from ``K: (3, 3)`` or an :class:`Intrinsics`.

    ValueError naming ``K`` for a wrong shape, NaN/inf, non-positive focal lengths, a skew, or a
    last row other than ``(0, 0, 1)`` (a scaled or transposed matrix would give wrong points);
    and for an :class:`Intrinsics` whose ``(height, width)`` is not ``shape``, the depth image's
    (the camera of another image size: every point would be wrong).
    """
    if isinstance(K, Intrinsics):
        if shape is not None and tuple(shape[:2]) != (K.height, K.width):
            raise ValueError(
                f"K is the camera of a {K.width} x {K.height} image, the depth image is "
                f"{shape[1]} x {shape[0]} (width x height); pass the intrinsics of this image"
            )
        return K.fx, K.fy, K.cx, K.cy
    Km = np.asarray(K, dtype=np.float64)
    if Km.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {Km.shape}")
    if not np.all(np.isfinite(Km)):
        raise ValueError("K contains NaN or inf")
    fx, fy, cx, cy = float(Km[0, 0]), float(Km[1, 1]), float(Km[0, 2]), float(Km[1, 2])
    if fx <= 0 or fy <= 0:
        raise ValueError(f"K must have positive focal lengths, got fx={fx}, fy={fy}")
    if not np.allclose(Km[2], [0.0, 0.0, 1.0], atol=1e-9) or abs(Km[1, 0]) > 1e-9:
        raise ValueError(f"K must have the last row (0, 0, 1) and K[1, 0] = 0, got {Km.tolist()}")
    if abs(Km[0, 1]) > 1e-6 * fx:
        raise ValueError(f"K has a skew K[0, 1] = {Km[0, 1]}; catre's pinhole model has none")
    return fx, fy, cx, cy


def depth_metres(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """``depth: (H, W)`` -> validated depth in metres ``(H, W)`` float64; 0 = no measurement.

    Integer depth is divided by ``depth_scale`` (units per metre, e.g. 1000 for mm); float depth
    is already metres and kept. ValueError naming ``depth`` / ``depth_scale`` for a wrong shape or
    dtype (8-bit integers included), negative values, NaN/inf or a non-positive scale.
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {d.shape}")
    if d.dtype == np.bool_ or not (np.issubdtype(d.dtype, np.integer) or np.issubdtype(d.dtype, np.floating)):
        raise ValueError(f"depth must be an integer (e.g. uint16 mm) or float (metres) array, got {d.dtype}")
    if np.issubdtype(d.dtype, np.integer):
        if d.dtype.itemsize < 2:  # 8 bits hold at most 255 mm: an image, not a depth map
            raise ValueError(
                f"depth is {d.dtype}: 8-bit values cannot hold a depth map (uint16 in depth_scale units, "
                "e.g. mm, or float metres); was a colour or mask image given as depth?"
            )
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError(f"depth_scale must be a positive finite number, got {depth_scale}")
        if d.size and d.min() < 0:
            raise ValueError("depth has negative values")
        return d.astype(np.float64) / float(depth_scale)
    # Float input is already metres: depth_scale does not apply.
    if not np.all(np.isfinite(d)):
        raise ValueError("depth contains NaN or inf (use 0 for missing measurements)")
    if d.size and d.min() < 0:
        raise ValueError("depth has negative values")
    return d.astype(np.float64, copy=False)


def as_mask(mask: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray | None:
    """``mask: (H, W)`` bool or integer (nonzero = inside) -> ``(H, W)`` bool; None stays None.

    ValueError naming ``mask`` unless its shape is ``shape`` (the depth's) and its dtype bool/integer.
    """
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != shape:
        raise ValueError(f"mask must have the depth's shape {shape}, got {m.shape}")
    if m.dtype != np.bool_ and not np.issubdtype(m.dtype, np.integer):
        raise ValueError(f"mask must be a bool or integer array, got {m.dtype}")
    return m.astype(bool, copy=False)


def backproject_metres(
    z: np.ndarray, intr: tuple[float, float, float, float], mask: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`backproject_pixels` on already validated inputs, no checks repeated.

    Args:
        z: (H, W) depth in metres (:func:`depth_metres`), 0 = no measurement.
        intr: ``(fx, fy, cx, cy)`` (:func:`intrinsics_params`).
        mask: (H, W) bool (:func:`as_mask`) or None for the whole image.

    Returns:
        points: (N, 3) float32 camera-frame points, pixels: (N, 2) int64 ``(v, u)``.
    """
    fx, fy, cx, cy = intr
    if mask is None:
        v, u = np.nonzero(z > 0)
        zz = z[v, u]
    else:
        # Only the mask's bounding box is scanned: the same pixels in the same row-major order,
        # about 6x faster for an object that covers a small part of the image.
        rows = np.flatnonzero(mask.any(axis=1))
        if len(rows) == 0:
            return np.zeros((0, 3), np.float32), np.zeros((0, 2), np.int64)
        cols = np.flatnonzero(mask.any(axis=0))
        r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        zc = z[r0:r1, c0:c1]
        v, u = np.nonzero((zc > 0) & mask[r0:r1, c0:c1])
        zz = zc[v, u]
        v, u = v + r0, u + c0
    pts = np.stack([(u - cx) * zz / fx, (v - cy) * zz / fy, zz], axis=-1).astype(np.float32)
    return pts, np.stack([v, u], axis=-1).astype(np.int64)


def backproject_pixels(
    depth: np.ndarray,
    K: np.ndarray | Intrinsics,
    mask: np.ndarray | None = None,
    depth_scale: float = 1000.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project the valid (non-zero) depth pixels inside ``mask`` to the camera frame.

    Args:
        depth: (H, W) integer depth (divided by ``depth_scale``, default mm -> m) or float depth
            in metres (``depth_scale`` ignored). Zero means "no measurement" and is skipped.
        K: (3, 3) camera matrix or :class:`~catre.data.camera.Intrinsics`.
        mask: optional (H, W) bool or integer mask (nonzero = inside).
        depth_scale: depth units per metre for integer depth.

    Returns:
        points: (N, 3) float32 camera-frame points in metres, in row-major pixel order.
        pixels: (N, 2) int64 ``(v, u)`` = (row, column) of each point.
    """
    z = depth_metres(depth, depth_scale)
    m = as_mask(mask, z.shape)
    return backproject_metres(z, intrinsics_params(K, z.shape), m)


def backproject(
    depth: np.ndarray,
    K: np.ndarray | Intrinsics,
    mask: np.ndarray | None = None,
    depth_scale: float = 1000.0,
) -> np.ndarray:
    """Like :func:`backproject_pixels` but only the points: ``(N, 3)`` float32 metres."""
    return backproject_pixels(depth, K, mask, depth_scale)[0]
