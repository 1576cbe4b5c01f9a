"""``catre.Refiner``: the CATRE network behind the frame front end, numpy in, numpy out.

Built once from a model and :class:`~catre.refiner.options.RefineOptions` (a preset name or an
instance); nothing is changed afterwards, so one refiner can serve several threads.
"""

from __future__ import annotations

import copy
import dataclasses
import os
from collections.abc import Callable, Mapping, Sequence
from functools import cache
from typing import Any

import numpy as np
import torch

from ..checks import as_finite_array, check_device, check_pose
from ..data.priors import instance_prior
from ..geometry.fit import fit_score
from ..geometry.icp import require_open3d
from ..model.catre import CATRE, Pose, auto_chunk, bf16_copy
from ..model.checkpoint import load_checkpoint, load_official
from ..model.config import CatreConfig, get_config
from ..model.pretrained import PretrainedEntry, get_entry, load_pretrained
from .frame import FrameRefiner, ObservedBatch
from .inputs import ArrayLike, as_clouds, prepare_points, prepare_prior
from .loop import draw_clouds, gate, icp_finish, run_iterations, trim_base
from .options import RefineOptions, get_options
from .results import IcpFinish, RefineResult

__all__ = ["Refiner", "native_bf16"]


@cache
def _cpu_flags() -> frozenset[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def native_bf16(device: str | torch.device = "cpu") -> bool:
    """Whether ``device`` computes bf16 matrix products natively: a CUDA device that supports
    bf16, or a CPU with AVX-512 BF16 or AMX (elsewhere bf16 is emulated and slower than fp32)."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    return bool({"avx512_bf16", "amx_bf16"} & _cpu_flags())


class Refiner(FrameRefiner):
    """Refine 9-DoF poses (R, t, size) of objects from their depth points and a shape prior.

    >>> ref = Refiner.from_pretrained()                                   # doctest: +SKIP
    >>> ref = Refiner.from_official("model_final_wo_optim-82cf930e.pth")  # doctest: +SKIP
    >>> out = ref.refine(points, "mug", R, t, s)                           # doctest: +SKIP

    Args:
        model: a :class:`~catre.model.CATRE` network, or a config name / config for random
            weights (tests, training).
        options: a preset name (:data:`~catre.refiner.options.PRESETS`: ``"paper"``,
            ``"refine"``, ``"fast"``, ``"track"``) or :class:`RefineOptions`; None: ``"fast"``.
        device: ``"cpu"``, ``"cuda"`` or a ``torch.device``.
        priors: category -> prior points (box side 1) instead of the bundled priors (for
            :meth:`refine_frame`; e.g. :func:`catre.data.priors.load_mean_shapes`).
        entry: the registry entry of the weights (:meth:`from_pretrained` passes it): its
            rotation hold is what ``rot_iters=None`` resolves to; without one, no hold.
        **overrides: option fields that replace the preset's (``Refiner(model, "paper", draws=8)``).

    ``self.options`` holds the options as resolved (``rot_iters`` from the entry, ``"auto"``
    precision decided); every result records them.
    """

    name = "catre"

    def __init__(
        self,
        model: CATRE | CatreConfig | str = "catre",
        options: RefineOptions | str | None = None,
        *,
        device: str | torch.device = "cpu",
        priors: Mapping[str, np.ndarray] | None = None,
        entry: PretrainedEntry | None = None,
        **overrides: Any,
    ) -> None:
        opts = get_options(options, **overrides)
        self.device = check_device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError("device='cuda' was requested but CUDA is not available")
        if not isinstance(model, CATRE):
            model = CATRE(get_config(model))
        self.model = model.to(self.device).eval()
        resolved: dict[str, Any] = {}
        if opts.rot_iters is None:
            resolved["rot_iters"] = dict(entry.rot_iters) if entry is not None else {}
        if opts.precision == "auto":
            resolved["precision"] = "bf16" if native_bf16(self.device) else "fp32"
        if opts.chunk_size is None:  # objects are independent: small chunks keep activations in cache
            resolved["chunk_size"] = auto_chunk(self.model.config)
        if opts.icp_finish is not None and not self.model.config.instance:
            resolved["icp_finish"] = None  # no model to align at the category level
        if opts.base_trim is not None and self.model.config.instance:
            resolved["base_trim"] = None  # measured at the category level only
        self.options: RefineOptions = opts.replace(**resolved) if resolved else opts
        if self.options.rot_iters and self.instance:
            raise ValueError("rot_iters: an instance-level refiner has no categories to hold")
        if priors is not None and self.instance:
            raise ValueError("priors: category priors do not apply to an instance-level refiner")
        if self.options.icp_finish is not None:
            try:
                require_open3d()
            except ValueError as exc:
                raise ValueError(f"icp_finish: {exc}; or turn the finish off (icp_finish=None, "
                                 "catre refine --no-icp-finish)") from None  # fmt: skip
        self.priors = None if priors is None else dict(priors)
        self.entry = entry
        # bf16 runs a bf16 copy of the network: weights are cast once, not on every call as
        # under autocast, and every activation stays bf16 (GroupNorm accumulates in fp32).
        self._net = bf16_copy(self.model) if self.precision == "bf16" else self.model
        if self.options.compile:
            # One iteration's network is compiled (inductor); the loop and pose maths stay eager.
            # Meant for GPUs (no faster than eager on a 2-core CPU).
            if self._net is self.model:
                self._net = copy.deepcopy(self.model)
            mode = "reduce-overhead" if self.device.type == "cuda" else None
            self._net.forward = torch.compile(self._net.forward, dynamic=False, mode=mode)

    # -- constructors ---------------------------------------------------------------------------
    @classmethod
    def from_official(
        cls, path: str | os.PathLike, options: RefineOptions | str | None = "paper", **kwargs: Any
    ) -> Refiner:
        """Load the released CATRE checkpoint (state dict under ``"model"`` or bare); by default
        with the ``paper`` preset (the reference behaviour), so that the paper's numbers can be
        reproduced."""
        return cls(load_official(path), options, **kwargs)

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike, options: RefineOptions | str | None = None, **kwargs: Any
    ) -> Refiner:
        """Load a checkpoint written by catre (``catre train`` or ``catre convert-official``); no
        registry policy applies (``rot_iters=None`` means no hold)."""
        model, _ = load_checkpoint(path)
        return cls(model, options, **kwargs)

    @classmethod
    def from_pretrained(
        cls, name: str | None = None, options: RefineOptions | str | None = None, **kwargs: Any
    ) -> Refiner:
        """Load shipped weights from the registry (:mod:`catre.model.pretrained`), checksum-verified,
        with their policy: the entry's recommended preset unless ``options`` is given, and its
        rotation hold where the options leave ``rot_iters`` to the weights."""
        entry = get_entry(name)
        return cls(
            load_pretrained(entry.name), entry.preset if options is None else options, entry=entry, **kwargs
        )

    # -- properties -----------------------------------------------------------------------------
    @property
    def config(self) -> CatreConfig:
        return self.model.config

    @property
    def instance(self) -> bool:  # type: ignore[override]
        return self.config.instance

    @property
    def n_obs(self) -> int:  # type: ignore[override]
        return self.config.n_obs

    @property
    def n_prior(self) -> int:  # type: ignore[override]
        return self.config.n_prior

    @property
    def iters(self) -> int:  # type: ignore[override]
        return self.options.iters or self.config.iters

    @property
    def seed(self) -> int:  # type: ignore[override]
        return self.options.seed

    @property
    def recrop(self) -> bool:  # type: ignore[override]
        return self.options.recrop

    @property
    def remove_plane(self) -> bool:  # type: ignore[override]
        return self.options.remove_plane

    @property
    def precision(self) -> str:
        return self.options.precision

    @property
    def chunk_size(self) -> int:
        return int(self.options.chunk_size)  # type: ignore[arg-type]

    def settings(self) -> dict[str, Any]:
        """:meth:`FrameRefiner.settings` with every option (as resolved), the device and the weights'
        registry name (None: a file of the user's)."""
        return {
            **super().settings(),
            **self.options.to_dict(),
            "device": str(self.device),
            "weights": None if self.entry is None else self.entry.name,
        }

    # -- refinement -----------------------------------------------------------------------------
    def refine(
        self,
        points: ArrayLike,
        prior: ArrayLike | str | Sequence[str],
        R: ArrayLike,
        t: ArrayLike,
        s: ArrayLike | None = None,
        iters: int | None = None,
    ) -> RefineResult:
        """Refine one object or a batch.

        Args:
            points: observed points, camera frame, metres: ``(N, 3)``, ``(B, N, 3)`` or a list of
                ``(N_i, 3)``. Used as given when N equals the model's N_o, else resampled.
            prior: normalised prior points ``(M, 3)`` / ``(B, M, 3)``, a category name or a list
                of names (bundled priors; only then does ``rot_iters`` apply). Instance-level
                models (``catre_instance``): the object's model points ``(M, 3)`` / ``(B, M, 3)``
                in metres, in the model frame (any origin); the refiner derives the FPS or box
                prior from them.
            R: ``(3, 3)`` / ``(B, 3, 3)`` initial rotation; ``t``: ``(3,)`` / ``(B, 3)`` initial
                translation (m); ``s``: ``(3,)`` / ``(B, 3)`` initial box size (m). Instance
                level: ``R, t`` map the model frame to the camera, ``s`` is omitted (passing it
                raises) and the result's ``s`` is the model's box.
            iters: iterations (default: the options', else the model's, 4).
        """
        iters = self.resolve_iters(iters)
        names = [prior] if isinstance(prior, str) else prior
        cats = None
        if isinstance(names, (list, tuple)) and names and all(isinstance(c, str) for c in names):
            B = 1 if as_finite_array(R, "R").ndim == 2 else len(R)  # a ragged R is named
            if len(names) in (1, B):  # else prepare_prior names the mismatch
                cats = list(names) * (B // len(names))
        return self._refine(points, prior, R, t, s, iters, cats, True, None, 0, None)

    def refine_observed(self, batch: ObservedBatch, iters: int) -> RefineResult:
        """A frame's observed objects (:meth:`refine_frame`): the rotation hold by category, the
        extra draws from each object's whole cloud, the init in the gate where ``batch`` allows."""
        wants_pool = self.options.draws > 1 or self.options.icp_finish is not None
        pool = batch.pool() if batch.pool is not None and wants_pool else None
        return self._refine(
            batch.points,
            batch.prior,
            batch.R,
            batch.t,
            batch.s,
            iters,
            batch.categories,
            batch.gate_init,
            pool,
            batch.first_iter,
            batch.full_prior,
        )

    def _refine(
        self,
        points: Any,
        prior: Any,
        R: Any,
        t: Any,
        s: Any,
        iters: int,
        cats: list[str] | None,
        may_gate_init: Any,
        pool: Sequence[np.ndarray] | None,
        first_iter: int,
        full_prior: Callable[[], np.ndarray] | None,
    ) -> RefineResult:
        """Both entry points: checks, point draws, iterations, the fit gate, the result."""
        self.check_level(prior, s)
        opts = self.options
        if self.instance:
            obs, models, centre, size, R0, t0, single = self.instance_inputs(points, prior, R, t)
            pri = np.stack(
                [
                    instance_prior(m - c, self.config.instance_prior, self.n_prior, seed=self.seed)
                    for m, c in zip(models, centre, strict=True)
                ]
            )
            # the fit on the model's surface (box-corner priors have no surface), normalised by the
            # box as every prior of fit_score (its tolerance scales with the size)
            surf = (
                np.stack(
                    [
                        instance_prior(m - c, "fps", min(256, len(m)), seed=self.seed)
                        for m, c in zip(models, centre, strict=True)
                    ]
                )
                / size[:, None]
            )
            s0 = size
        else:
            R0, t0, s0, single = check_pose(R, t, s)
            obs = prepare_points(points, len(R0), single, self.n_obs, self.seed)
            pri = surf = self.prepare_prior(prior, len(R0))
        B = len(R0)
        finishing = self.instance and opts.icp_finish is not None
        clouds = (
            pool
            if pool is not None
            else (as_clouds(points, B, single) if opts.draws > 1 or finishing else [])
        )
        draws = draw_clouds(obs, [np.asarray(c, np.float32) for c in clouds], opts.draws, self.seed)
        trim, trimmed = None, None
        if opts.base_trim is not None:
            dense = full_prior() if full_prior is not None else prepare_prior(prior, B, None, self.seed)
            trimmed = np.zeros(B)
            tol = opts.base_trim

            def trim(k: int, objs: np.ndarray, pose: Pose) -> np.ndarray:
                now = tuple(x.float().cpu().numpy() for x in pose)
                out, n = trim_base(draws[:, objs], dense[objs], now, tol, (self.seed, first_iter + k))
                trimmed[objs] += n / (draws.shape[0] * draws.shape[2])  # share of the draws' points
                return out

        hist, ran = run_iterations(
            self.iterate,
            draws,
            pri,
            (R0, t0, s0),
            iters,
            self.chunk_size,
            self.device,
            self._rot_until(cats, iters, first_iter),
            opts.early_exit,
            trim,
        )
        ks = range(iters) if opts.fit_gate else [iters - 1]  # without the gate only the last is scored
        # instance level: scored with the model's box itself (the network never changes it)
        fits = np.stack(
            [fit_score(obs, surf, hist[0][k], hist[1][k], s0 if self.instance else hist[2][k]) for k in ks]
        )
        gated = np.broadcast_to(np.asarray(may_gate_init, bool), (B,)) & opts.fit_gate & opts.gate_init
        *hist, fit = gate(
            fits, hist, (R0, t0, s0), lambda b: fit_score(obs[b], surf[b], R0[b], t0[b], s0[b]), gated
        )
        hist_R, hist_t, hist_s = hist
        icp = None
        if self.instance and opts.icp_finish is not None:
            model = (models - centre[:, None]) / size[:, None]
            last = (hist_R[-1], hist_t[-1], s0)
            hist_R[-1], hist_t[-1], fit, icp = icp_finish(
                obs, model, surf, last, fit, opts.icp_finish, [np.asarray(c, np.float64) for c in clouds]
            )
            if single:
                icp = IcpFinish(*(x[0] for x in dataclasses.astuple(icp)))
        if self.instance:
            hist_t = hist_t - np.einsum("kbij,bj->kbi", hist_R, centre)  # box centre -> model origin
            hist_s = np.broadcast_to(size.astype(np.float32), hist_s.shape)
        pick = (lambda x: x[0]) if single else (lambda x: x)
        history = [(pick(hist_R[k]), pick(hist_t[k]), pick(hist_s[k])) for k in range(iters)]
        R_out, t_out, s_out = history[-1]
        fit_out = fit[0] if single else fit
        if trimmed is not None:
            trimmed = pick(trimmed / np.maximum(ran, 1))  # mean share over the iterations run
        return RefineResult(R_out, t_out, s_out, history, fit_out, self.options, pick(ran), icp, trimmed)

    def _rot_until(self, cats: list[str] | None, iters: int, first_iter: int = 0) -> np.ndarray | None:
        """``(B,)`` int: how many of these ``iters`` iterations (after ``first_iter`` already run)
        turn each object (its category's ``rot_iters``), or None when every object turns every time."""
        hold = self.options.rot_iters
        if not hold or cats is None:
            return None
        until = np.array(
            [min(max(hold.get(c, first_iter + iters) - first_iter, 0), iters) for c in cats], np.int64
        )
        return until if np.any(until < iters) else None

    def iterate(
        self, obs: torch.Tensor, prior: torch.Tensor, pose: Pose, iters: int | None = None
    ) -> list[Pose]:
        """The network iterations behind :meth:`refine`, on tensors: no checks, no resampling.

        ``obs: (B, N_o, 3)`` sampled observed points, ``prior: (B, N_p, 3)`` and the initial
        ``pose = Pose(R (B, 3, 3), t (B, 3), s (B, 3))``, float32 on :attr:`device`. Runs this
        refiner's network (precision, ``compile``) in chunks of ``chunk_size`` objects without
        gradients and returns one ``Pose`` per iteration (default: the model's iterations);
        ``catre bench`` times it.
        """
        with torch.inference_mode():
            return self._net.iterate(obs, prior, pose, iters=iters, chunk=self.chunk_size)

    def __repr__(self) -> str:
        cfg = self.config
        return f"Refiner(n_obs={cfg.n_obs}, n_prior={cfg.n_prior}, device={self.device}, {self.options})"
