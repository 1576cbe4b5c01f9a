"""The refiner: :class:`Refiner` (CATRE) behind the frame front end every method shares.

- :mod:`.options`: :class:`RefineOptions` and the named presets (:data:`PRESETS`);
- :mod:`.results`: what a refinement returns;
- :mod:`.inputs`: observed clouds and priors checked and shaped;
- :mod:`.frame`: :class:`FrameRefiner`, the interface the baselines implement (observations from
  depth + masks, failures kept at their init);
- :mod:`.loop`: the iteration loop (point draws, rotation hold, fit gate around one network step);
- :mod:`.catre`: :class:`Refiner`, the network behind it, category and instance level.
"""

from .catre import Refiner, native_bf16
from .frame import FrameRefiner, ObservedBatch
from .inputs import MIN_POINTS, POOL_POINTS, ArrayLike, prepare_points, prepare_prior
from .options import PRESETS, Precision, RefineOptions, get_options
from .results import FrameRefineResult, IcpFinish, RefineResult

__all__ = [
    "MIN_POINTS",
    "POOL_POINTS",
    "PRESETS",
    "ArrayLike",
    "FrameRefineResult",
    "FrameRefiner",
    "IcpFinish",
    "ObservedBatch",
    "Precision",
    "RefineOptions",
    "RefineResult",
    "Refiner",
    "get_options",
    "native_bf16",
    "prepare_points",
    "prepare_prior",
]
