"""catre.track: multi-object 9-DoF tracking with CATRE (:class:`Tracker`) and CAPTRA's init jitter.
Init files are read by :mod:`catre.data.inits.sources`; whole sequences run in :mod:`catre.pipeline.track`."""

from .tracker import CAPTRA_JITTER as CAPTRA_JITTER
from .tracker import Jitter as Jitter
from .tracker import Tracker as Tracker
from .tracker import TrackState as TrackState
from .tracker import TrackUpdate as TrackUpdate
from .tracker import jitter_pose as jitter_pose
