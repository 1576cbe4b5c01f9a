"""What a refinement returns: :class:`RefineResult` (clouds in) and :class:`FrameRefineResult`
(a whole RGB-D frame in, failed objects kept at their init)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..data.observation import FailReason
from .options import RefineOptions

__all__ = ["FrameRefineResult", "IcpFinish", "RefineResult"]


@dataclass(frozen=True)
class IcpFinish:
    """What the instance-level ICP finish (``RefineOptions.icp_finish``) did, per object: ``(B,)``
    arrays (NaN / False for objects it did not try: not refined).

    Attributes:
        kept: ICP's pose is the result (it fits the observation at least as well as CATRE's).
        rot_deg: how far ICP turned the object from CATRE's estimate (kept or not).
        trans_mm: how far ICP moved the object's box centre (kept or not).
        fit_before: the fit score of CATRE's estimate; fit_icp: that of ICP's.
    """

    kept: np.ndarray
    rot_deg: np.ndarray
    trans_mm: np.ndarray
    fit_before: np.ndarray
    fit_icp: np.ndarray

    def take(self, sel: np.ndarray, n: int) -> IcpFinish:
        """The same for ``n`` objects of which these are ``sel`` (integer indices); the others
        untried (a frame's failed objects)."""
        out = []
        for x in (self.kept, self.rot_deg, self.trans_mm, self.fit_before, self.fit_icp):
            full = np.zeros(n, bool) if x.dtype == bool else np.full(n, np.nan)
            full[sel] = x
            out.append(full)
        return IcpFinish(*out)


@dataclass
class RefineResult:
    """Refined poses, numpy, with the batch shape of the input.

    ``R: (B, 3, 3)``, ``t: (B, 3)``, ``s: (B, 3)`` (or without ``B`` for one object),
    ``history``: one ``(R, t, s)`` per iteration, the last equal to ``(R, t, s)``, and ``fit``:
    ``(B,)`` (or a float) the share of observed points near the refined, posed prior
    (:func:`catre.geometry.fit.fit_score`): high when the refinement explains the observation;
    ``options``: the :class:`~catre.refiner.options.RefineOptions` used (None for the baselines);
    ``iters_run``: ``(B,)`` int (or an int) the network iterations each object ran, fewer than
    ``len(history)`` where ``early_exit`` stopped it (None for the baselines); ``icp``: what the
    instance-level ICP finish did (:class:`IcpFinish`; None when it did not run), whose kept poses
    are the result and the last history entry; ``trimmed``: ``(B,)`` (or a float) the share of
    each object's observed points that the base trim replaced, averaged over its iterations (None
    when the trim is off).
    """

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    history: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    fit: np.ndarray | float = float("nan")
    options: RefineOptions | None = None
    iters_run: np.ndarray | int | None = None
    icp: IcpFinish | None = None
    trimmed: np.ndarray | float | None = None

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
        icp: the instance-level ICP finish, one entry per object (:class:`IcpFinish`), None when
            it did not run.
        trimmed: (B,) the share of each object's observed points the base trim replaced
            (:attr:`RefineResult.trimmed`; NaN where ``ok`` is False), None when it did not run.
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
    icp: IcpFinish | None = None
    trimmed: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.R)

    @property
    def n_failed(self) -> int:
        """Objects that were not refined."""
        return int((~self.ok).sum())
