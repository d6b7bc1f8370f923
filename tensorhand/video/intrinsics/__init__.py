"""Camera intrinsics from a checkerboard video or images (SPEC §1), and how far they can be trusted.

=================  ==========================================================================
``model``          :class:`Intrinsics`, :class:`CalibrationCoverage`, the one fit
                   (:func:`calibrate_views`), thresholds and distortion models
``calibrate``      chessboard corners, view selection, :func:`calibrate_from_video` /
                   :func:`calibrate_from_images`
``coverage``       distortion terms chosen on held-out views, coverage per image region,
                   bootstrap uncertainty: :func:`calibration_coverage` (issue 15, item 1)
``report``         warnings for a run, the per-camera summary, the coverage picture
``files``          :func:`save_intrinsics` / :func:`load_intrinsics` (OpenCV YAML)
=================  ==========================================================================

Every public name is importable from here.
"""

from .calibrate import calibrate_from_images, calibrate_from_video, find_chessboard, select_views
from .coverage import (bootstrap_spread, calibration_coverage, choose_distortion_model, coverage_counts,
                       heldout_rms, model_error_px)
from .files import load_intrinsics, save_intrinsics
from .model import (DEFAULT_RMS_WARN_PX, DEFAULT_SPREAD_WARN_PX, DISTORTION_MODELS, HELDOUT_TOLERANCE,
                    PROBE_NAMES, CalibrationCoverage, Intrinsics, calibrate_views)
from .report import (coverage_warning, intrinsics_coverage_warnings, intrinsics_summary, intrinsics_table,
                     save_coverage_png)

__all__ = ["Intrinsics", "CalibrationCoverage", "find_chessboard", "select_views", "calibrate_views",
           "calibrate_from_video", "calibrate_from_images", "save_intrinsics", "load_intrinsics",
           "coverage_counts", "heldout_rms", "choose_distortion_model", "bootstrap_spread", "calibration_coverage",
           "coverage_warning", "intrinsics_coverage_warnings", "intrinsics_summary", "intrinsics_table",
           "model_error_px", "save_coverage_png", "DISTORTION_MODELS", "DEFAULT_RMS_WARN_PX",
           "DEFAULT_SPREAD_WARN_PX", "HELDOUT_TOLERANCE", "PROBE_NAMES"]
