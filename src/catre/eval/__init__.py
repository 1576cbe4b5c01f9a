"""catre.eval: the standard metrics, one module per protocol (formats live in :mod:`catre.data`).

- :mod:`.nocs`: the category-level NOCS protocol with the corrected 3D IoU (``evaluate_nocs``).
- :mod:`.pose`: pose errors, ADD, ADD-S, their accuracy and AUC.
- :mod:`.bop`: BOP's MSSD, MSPD, VSD and average recalls.
- :mod:`.tracking`: tracking mIoU, errors and 5°5cm; pairing tracked results with their gt.
- :mod:`.report`: paper-style tables; :mod:`.plots`: AP curves and accuracy vs iteration
  (matplotlib is imported only when a figure is drawn).
"""

from .bop import (
    ar_bop,
    ar_mspd,
    ar_mssd,
    ar_vsd,
    mspd,
    mssd,
    symmetry_transformations,
    symmetry_transforms,
    vsd,
)
from .nocs import (
    NocsReport,
    evaluate_nocs,
    iou_3d_nocs,
    iou_matrix,
    match_iou,
    match_pose,
    rt_error_matrix,
    rt_errors,
    voc_ap,
)
from .plots import evaluate_curves, evaluate_iterations, iteration_table, plot_ap_curves
from .pose import (
    PoseErrors,
    add,
    add_accuracy,
    adds,
    auc_add,
    pose_errors,
    rotation_error_deg,
    translation_error_cm,
)
from .report import format_table, summaries_table
from .tracking import (
    TrackingPairs,
    TrackingReport,
    box_iou_frames,
    evaluate_tracking,
    pair_tracking_results,
    tracking_table,
)

__all__ = [
    "NocsReport",
    "PoseErrors",
    "TrackingPairs",
    "TrackingReport",
    "add",
    "add_accuracy",
    "adds",
    "ar_bop",
    "ar_mspd",
    "ar_mssd",
    "ar_vsd",
    "auc_add",
    "box_iou_frames",
    "evaluate_curves",
    "evaluate_iterations",
    "evaluate_nocs",
    "evaluate_tracking",
    "format_table",
    "iou_3d_nocs",
    "iou_matrix",
    "iteration_table",
    "match_iou",
    "match_pose",
    "mspd",
    "mssd",
    "pair_tracking_results",
    "plot_ap_curves",
    "pose_errors",
    "rotation_error_deg",
    "rt_error_matrix",
    "rt_errors",
    "summaries_table",
    "symmetry_transformations",
    "symmetry_transforms",
    "tracking_table",
    "translation_error_cm",
    "voc_ap",
    "vsd",
]
