"""What a refinement returns: :class:`RefineResult` (clouds in) and :class:`FrameRefineResult`
(a whole RGB-D frame in, failed objects kept at their init)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..data.observation import FailReason
from .options import RefineOptions

__all__ = ["FrameRefineResult", "RefineResult"]


@dataclass
class RefineResult:
    """Refined poses, numpy, with the batch shape of the input.

    ``R: (B, 3, 3)``, ``t: (B, 3)``, ``s: (B, 3)`` (or without ``B`` for one object),
    ``history``: one ``(R, t, s)`` per iteration, the last equal to ``(R, t, s)``, and ``fit``:
    ``(B,)`` (or a float) the share of observed points near the refined, posed prior
    (:func:`catre.geometry.fit.fit_score`): high when the refinement explains the observation;
    ``options``: the :class:`~catre.refiner.options.RefineOptions` used (None for the baselines);
    ``iters_run``: ``(B,)`` int (or an int) the network iterations each object ran, fewer than
    ``len(history)`` where ``early_exit`` stopped it (None for the baselines).
    """

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    history: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    fit: np.ndarray | float = float("nan")
    options: RefineOptions | None = None
    iters_run: np.ndarray | int | None = None

    def __len__(self) -> int:
        return 1 if self.R.ndim == 2 else len(self.R)


@dataclass
class FrameRefineResult:
    """Refined poses of the B objects of one frame (:meth:`Refiner.refine_frame`).

    Objects whose observation failed, or whose refinement diverged (a non-positive or non-finite
    size), are not refined: their ``R, t, s`` (and every ``history`` entry) are the initial pose
    unchanged, ``ok`` is False and ``errors`` says why. Callers decide what to do with them;
    nothing is guessed.

    Attributes:
        R: (B, 3, 3), t: (B, 3), s: (B, 3) refined (or, where ``ok`` is False, initial) poses.
        history: one ``(R (B, 3, 3), t (B, 3), s (B, 3))`` per iteration, the last equal to
            ``(R, t, s)``.
        ok: (B,) bool, True where the object was refined.
        errors: B entries, None for refined objects, else the reason (empty mask, too few points).
        n_valid: (B,) observed points available to each object before resampling (0 when failed).
        init: ``(R, t, s)`` the initial poses, ``(B, 3, 3), (B, 3), (B, 3)``.
        points: (B, N_o, 3) the sampled observed clouds (zeros where the observation failed).
        reasons: B entries, None for refined objects, else the :class:`FailReason` code.
        fit: (B,) the fit score of each refined pose (:attr:`RefineResult.fit`), NaN where
            ``ok`` is False.
        options: the :class:`~catre.refiner.options.RefineOptions` used (None for the baselines).
    """

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    history: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    ok: np.ndarray
    errors: list[str | None]
    n_valid: np.ndarray
    init: tuple[np.ndarray, np.ndarray, np.ndarray]
    points: np.ndarray
    reasons: list[FailReason | None] = field(default_factory=list)
    fit: np.ndarray = field(default_factory=lambda: np.zeros(0))
    options: RefineOptions | None = None

    def __len__(self) -> int:
        return len(self.R)

    @property
    def n_failed(self) -> int:
        """Objects that were not refined."""
        return int((~self.ok).sum())
