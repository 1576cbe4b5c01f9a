"""catre.data: every input of the refiner.

Here: cameras, depth to points, observed-point sampling, shape priors, the shared records
(``types``), file I/O (``io``) and the training dataset. Subpackages: ``formats`` (the NOCS, BOP
and results readers and writers), ``inits`` (init sources and init profiles), ``sim`` (the
synthetic-scene generator).

Re-exports use the explicit ``name as name`` form so each module adds its own block without a
shared ``__all__`` list to merge.
"""

from .camera import CAMERA25 as CAMERA25
from .camera import REAL275 as REAL275
from .camera import Intrinsics as Intrinsics
from .dataset import ObjectSampleDataset as ObjectSampleDataset
from .depth import backproject as backproject
from .depth import backproject_pixels as backproject_pixels
from .depth import load_depth as load_depth
from .formats.nocs import list_frames as list_frames
from .formats.nocs import read_frame as read_frame
from .formats.results import ImageResult as ImageResult
from .formats.results import read_init_json as read_init_json
from .formats.results import read_results_dir as read_results_dir
from .formats.results import read_results_pkl as read_results_pkl
from .formats.results import write_results_pkl as write_results_pkl
from .observation import FailReason as FailReason
from .observation import FrameObservation as FrameObservation
from .observation import ObservationError as ObservationError
from .observation import ObservedPoints as ObservedPoints
from .observation import ball_filter as ball_filter
from .observation import ball_mask as ball_mask
from .observation import observe_frame as observe_frame
from .observation import observe_object as observe_object
from .observation import sample_points as sample_points
from .priors import axes_prior as axes_prior
from .priors import box_prior as box_prior
from .priors import bundled_prior as bundled_prior
from .priors import fps_prior as fps_prior
from .priors import load_mean_shapes as load_mean_shapes
from .priors import normalize_prior as normalize_prior
from .priors import resolve_prior as resolve_prior
from .types import Frame as Frame
from .types import ObjectAnnotation as ObjectAnnotation
