"""catre: category-level 9-DoF object pose refinement and tracking (CATRE, ECCV 2022).

>>> import catre
>>> ref = catre.Refiner.from_pretrained()                                  # doctest: +SKIP
>>> out = ref.refine(points, prior, R, t, s, iters=4)                      # doctest: +SKIP

The public names are imported on first use (PEP 562), so that the command line parses its
arguments without importing torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: public name -> the module that defines it
_EXPORTS = {
    "CATEGORIES": "catre.geometry.symmetry",
    "CATRE": "catre.model.catre",
    "Pose": "catre.model.catre",
    "build_model": "catre.model.catre",
    "MODEL_CONFIGS": "catre.model.config",
    "CatreConfig": "catre.model.config",
    "FrameRefineResult": "catre.refiner",
    "RefineOptions": "catre.refiner",
    "RefineResult": "catre.refiner",
    "Refiner": "catre.refiner",
    "PRESETS": "catre.refiner",
    "Tracker": "catre.track.tracker",
}

__all__ = [
    "CATEGORIES",
    "CATRE",
    "MODEL_CONFIGS",
    "PRESETS",
    "CatreConfig",
    "FrameRefineResult",
    "Pose",
    "RefineOptions",
    "RefineResult",
    "Refiner",
    "Tracker",
    "__version__",
    "build_model",
]

if TYPE_CHECKING:
    from .geometry.symmetry import CATEGORIES
    from .model.catre import CATRE, Pose, build_model
    from .model.config import MODEL_CONFIGS, CatreConfig
    from .refiner import PRESETS, FrameRefineResult, RefineOptions, Refiner, RefineResult
    from .track.tracker import Tracker


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'catre' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
