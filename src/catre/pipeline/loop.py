"""The frame loop the NOCS, BOP and tracking runs share: read -> refine -> write -> report.

Each run hands :func:`run_frames` its items (frames, images) and three steps: ``before`` (resume:
an item already written is skipped; per-sequence state), ``read`` (everything that may fail on a
broken input: reading, refining, writing atomically) and ``use`` (accumulating the report). A
``ValueError`` / ``FileNotFoundError`` from ``read`` marks the item broken: it is recorded in
``broken``, reported on the progress bar's stream and skipped. Per-format reading and writing stay
in the run's own module.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

from tqdm import tqdm

__all__ = ["frames_without_init", "run_frames", "vis_path"]

T = TypeVar("T")
R = TypeVar("R")


def run_frames(
    items: Sequence[T],
    frame_id: Callable[[T], str],
    read: Callable[[T], R],
    use: Callable[[T, R], None],
    broken: dict[str, str],
    *,
    desc: str,
    unit: str,
    progress: bool = True,
    before: Callable[[T], bool] | None = None,
) -> float:
    """Run ``read`` then ``use`` on every item, with a progress bar; return the wall seconds.

    Args:
        items: the frames / images, in order; frame_id: an item's id (``scene/frame``).
        read: the steps that fail on broken inputs; its ``ValueError`` / ``FileNotFoundError``
            puts ``{id: message}`` in ``broken``, writes ``skipped {unit} {id}: {message}`` and
            skips the item (``use`` is not called).
        use: accumulate the report from ``read``'s result (its errors propagate).
        before: called first on every item; True skips it (e.g. a frame an earlier run wrote).
    """
    tic = time.perf_counter()
    for item in tqdm(items, desc=desc, unit=unit, disable=not progress):
        if before is not None and before(item):
            continue
        try:
            got = read(item)
        except (ValueError, FileNotFoundError) as exc:
            fid = frame_id(item)
            broken[fid] = str(exc)
            tqdm.write(f"skipped {unit} {fid}: {exc}")
            continue
        use(item, got)
    return time.perf_counter() - tic


def vis_path(out_dir: Path, frame_id: str) -> Path:
    """Where the annotated picture of a frame goes: ``out_dir/vis/scene_frame.png``."""
    return out_dir / "vis" / (frame_id.replace("/", "_") + ".png")


def frames_without_init(count: Callable[[], int], covered: int) -> int:
    """``count() - covered`` (at least 0): the data's frames no init reached; 0 when the data
    cannot be listed (``ValueError`` / ``FileNotFoundError`` from ``count``)."""
    try:
        return max(count() - covered, 0)
    except (ValueError, FileNotFoundError):
        return 0
