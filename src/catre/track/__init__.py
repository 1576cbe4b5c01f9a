"""catre.track: multi-object 9-DoF tracking with CATRE (:class:`Tracker`), CAPTRA's init jitter and
user-supplied init files (:mod:`.inits`)."""

from .inits import match_inits as match_inits
from .inits import read_track_inits as read_track_inits
from .tracker import CAPTRA_JITTER as CAPTRA_JITTER
from .tracker import Jitter as Jitter
from .tracker import Tracker as Tracker
from .tracker import TrackState as TrackState
from .tracker import TrackUpdate as TrackUpdate
from .tracker import jitter_pose as jitter_pose
