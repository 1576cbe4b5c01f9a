"""catre.pipeline: whole runs over data sets, each a plain function returning a typed report.

- :func:`refine_dataset` (``catre refine``, every ``--method``): a NOCS-layout data set, any
  method (:func:`make_refiner`: CATRE, ICP, none) on identical inputs.
- :func:`refine_bop` / :func:`evaluate_bop` / :func:`evaluate_add` (``catre refine --format bop``,
  ``catre eval bop [--add]``).
- :func:`track_sequences` (``catre track``).
- :func:`run_demo` (``catre demo``).

The command line (:mod:`catre.cli`) only parses arguments, calls one of these and prints.
"""

from .bop import AddReport, BopEvalReport, evaluate_add, evaluate_bop, parse_categories, refine_bop
from .demo import DemoReport, run_demo
from .refine import METHODS, FrameOutcome, RefineReport, make_refiner, refine_dataset, refine_inits
from .track import TrackRunReport, sequences, track_sequences

__all__ = [
    "METHODS",
    "AddReport",
    "BopEvalReport",
    "DemoReport",
    "FrameOutcome",
    "RefineReport",
    "TrackRunReport",
    "evaluate_add",
    "evaluate_bop",
    "make_refiner",
    "parse_categories",
    "refine_bop",
    "refine_dataset",
    "refine_inits",
    "run_demo",
    "sequences",
    "track_sequences",
]
