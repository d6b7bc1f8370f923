"""Ground-truth simulator: hand and ChArUco-board sessions seen by a multi-camera rig.

Independent of the engine (``tensorhand.pose`` / ``intercalib`` / ``selection``
/ ``angles`` / ``engine`` are never imported here): tests and the demo check
the engine against these numbers.

- :class:`SimConfig` — everything that defines a session (seeded).
- :func:`simulate_session` → :class:`SimSession` (``detections``, ``rig``,
  ``rig_true``, ``layout``, ``truth``, ``config``).
- :func:`simulate_board_session` → :class:`SimBoardSession` (same rig).
- :func:`write_session` — interchange files plus ground truth.
- :mod:`tensorhand.synth.render` (images and videos of markers, boards and
  checkerboards) and :mod:`tensorhand.synth.rendered` (whole rendered
  sessions: videos, audio, intrinsics, ``session.yaml``, truth), imported on demand.

The marker geometry here (corners, projections, the orient-mat decomposition
in :mod:`tensorhand.truth_angles`) is deliberately an independent copy of
:mod:`tensorhand.geometry`: the engine is checked against it.
"""

from .cameras import SimCameras, make_cameras, project_points
from .config import SimConfig
from .hand import HAND_MODEL, JOINT_RANGES_DEG, HandModel
from .session import (SimBoardSession, SimSession, coverage_stats, marker_corners_local, simulate_board_session,
                      simulate_session, write_session)
from ..truth_angles import orient_mat_angles, truth_angles_table, vector_angles

__all__ = [
    "SimConfig", "SimSession", "SimBoardSession", "simulate_session", "simulate_board_session", "write_session",
    "coverage_stats", "marker_corners_local", "SimCameras", "make_cameras", "project_points",
    "HAND_MODEL", "JOINT_RANGES_DEG", "HandModel", "orient_mat_angles", "vector_angles", "truth_angles_table",
]
