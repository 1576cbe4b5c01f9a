"""Plain data records shared by every reader: one object annotation, one frame, a read report.

These hold data only (no format parsing, no maths) so that the readers in ``formats/``
(NOCS, BOP, results files) and the training ``dataset.py`` all speak the same types.

Pose convention (docs/CONVENTIONS.md): ``x_cam = R @ (size * p) + t`` for ``p`` in the object's
normalised box (side 1 on every axis, centred at the origin); ``size`` is the three absolute box
side lengths in metres.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .camera import Intrinsics
from .depth import read_image

__all__ = ["Frame", "ObjectAnnotation", "ReadReport"]

_log = logging.getLogger(__name__)


def _number(v: object) -> int | float:
    """A plain Python int for integral values, else a float."""
    f = float(v)  # type: ignore[arg-type]
    return int(f) if f.is_integer() and not isinstance(v, float | np.floating) else f


@dataclass(eq=False)  # numpy fields: compare explicitly, not with ==
class ObjectAnnotation:
    """One object's 9-DoF pose (ground truth, prediction or init), plus what the formats carry.

    Attributes:
        inst_id: instance id inside its frame (the NOCS mask value; for BOP the gt index; for
            predictions the index in the image's prediction list).
        category: category name, e.g. ``"mug"`` (BOP: ``"obj_000005"`` or a user name).
        class_id: NOCS class id (1..6) or BOP ``obj_id``.
        R: (3, 3) float64 rotation, object -> camera.
        t: (3,) float64 translation of the box centre, metres.
        size: (3,) float64 absolute box side lengths, metres.
        handle_visible: mug handle visible (only matters for mugs; True elsewhere).
        bbox: 2D box ``(y1, x1, y2, x2)`` in pixels (NOCS/SPD order; ints stay ints), or None.
        model_name: instance model name (NOCS meta / SPD ``model_list``), "" when unknown.
        score: detection score for predictions, None for ground truth.
        mask: optional (H, W) bool instance mask carried by the record itself (init JSON).
        extra: format-specific values kept for faithful write-back (e.g. ``nocs_scale``).
    """

    inst_id: int
    category: str
    class_id: int
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    handle_visible: bool = True
    bbox: tuple[float, float, float, float] | None = None
    model_name: str = ""
    score: float | None = None
    mask: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # Shapes are checked here once so every consumer can rely on them; value checks
        # (orthonormality, positive size) belong to the readers, which can name the file.
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        self.size = np.asarray(self.size, dtype=np.float64).reshape(3)
        if self.bbox is not None:
            # Keep integral boxes as ints (NOCS) and others as floats, so write-back is exact.
            self.bbox = tuple(_number(v) for v in self.bbox)  # type: ignore[assignment]
            if len(self.bbox) != 4:
                raise ValueError(f"bbox must have 4 values (y1, x1, y2, x2), got {self.bbox}")

    @property
    def pose(self) -> np.ndarray:
        """(4, 4) float64 rigid transform ``[R | t]`` (no scale)."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T


@dataclass(eq=False)
class Frame:
    """One RGB-D frame with its objects.

    Attributes:
        frame_id: ``"scene_1/0000"`` style id, relative to the dataset root.
        depth: (H, W) depth, uint16 in ``depth_scale`` units per metre (NOCS: mm, 1000) or
            float metres.
        intrinsics: the camera.
        mask: (H, W) integer instance-id image (pixel value = ``ObjectAnnotation.inst_id``),
            ``background_id`` elsewhere; None when the format has no masks.
        objects: annotated objects of the frame.
        depth_scale: depth units per metre for integer depth (NOCS 1000; BOP 1000/depth_scale).
        background_id: mask value of the background (NOCS 255).
        color_path: path of the colour image, loaded lazily by :attr:`color`.
        coord_path: NOCS coordinate map path, when the format has one.
    """

    frame_id: str
    depth: np.ndarray
    intrinsics: Intrinsics
    mask: np.ndarray | None
    objects: list[ObjectAnnotation]
    depth_scale: float = 1000.0
    background_id: int = 255
    color_path: Path | None = None
    coord_path: Path | None = None
    _color: np.ndarray | None = field(default=None, repr=False)

    @property
    def color(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB image, read from :attr:`color_path` on first access."""
        if self._color is None:
            if self.color_path is None:
                raise FileNotFoundError(f"frame {self.frame_id}: no colour image path")
            self._color = read_image(self.color_path, "colour image", mode="RGB")[1]
        return self._color

    @color.setter
    def color(self, value: np.ndarray) -> None:
        self._color = np.asarray(value)

    def instance_mask(self, inst_id: int) -> np.ndarray:
        """(H, W) bool mask of one instance (from :attr:`mask`, or the object's own mask)."""
        for obj in self.objects:
            if obj.inst_id == inst_id and obj.mask is not None:
                return np.asarray(obj.mask, dtype=bool)
        if self.mask is None:
            raise ValueError(f"frame {self.frame_id}: no mask for instance {inst_id}")
        return self.mask == inst_id


@dataclass
class ReadReport:
    """Counts of what readers skipped, and why (never silently: every skip is logged too).

    ``skipped`` maps a reason (e.g. ``"empty_mask"``) to a count; ``messages`` keeps the
    full text of each skip, naming the file and the object.
    """

    skipped: Counter[str] = field(default_factory=Counter)
    messages: list[str] = field(default_factory=list)

    def skip(self, reason: str, message: str) -> None:
        """Record (and log as a warning) one skipped item."""
        self.skipped[reason] += 1
        self.messages.append(message)
        _log.warning("skipped (%s): %s", reason, message)

    @property
    def n_skipped(self) -> int:
        """Total number of skipped items."""
        return sum(self.skipped.values())

    def merge(self, other: ReadReport) -> None:
        """Add the counts and messages of ``other`` to this report."""
        self.skipped.update(other.skipped)
        self.messages.extend(other.messages)
