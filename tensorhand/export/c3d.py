"""C3D export (ezc3d): marker-centre trajectories and joint angles in one file.

What the file holds (arrays in, file out; :mod:`tensorhand.export.result` reads a result folder):

* **Marker points**, one per marker ID, labelled ``{prefix}M{id:02d}`` (``R_M07``): the marker centre in the
  reference camera's frame (RCS), millimetres. Residual ``-1`` (and coordinates 0) where the marker was not
  measured — the C3D convention for a gap — and 0 where it was. No residual magnitude or camera mask is written:
  ezc3d packs the two bytes of a float file's fourth word the other way round from the C3D manual and the
  ``c3d`` package (ezc3d issue #386, reproduced here: a residual of 2 with camera 1 is written as 0x201, read by
  ``c3d`` as residual 1 and camera mask 2), so any value but 0 and −1 would read differently in other tools.
* **Angle points**, one per joint, labelled ``{prefix}{joint}Angles`` (``R_index_PIPJAngles``), listed in
  ``POINT:ANGLES`` with ``POINT:ANGLE_UNITS`` ``deg``: X = flexion/extension, Y = radial/ulnar deviation,
  Z = self-rotation, in degrees (flexion and radial deviation positive, as ``angles.parquet``). Residual ``-1``
  (and components 0) in frames where a DOF the method defines is NaN; a DOF the method does not define (the
  vector methods have no self-rotation) is written as 0 and named in the point's description.
* Parameters: ``POINT:RATE`` (the frame rate), ``POINT:UNITS`` ``mm``; ``SUBJECTS:NAMES`` (``right_hand`` /
  ``left_hand``), ``SUBJECTS:USES_PREFIXES`` 1 and ``SUBJECTS:LABEL_PREFIXES`` (``R_`` / ``L_``);
  ``MANUFACTURER:COMPANY``/``SOFTWARE``; and a ``TENSORHAND`` group: ``CAMERAS`` (camera count),
  ``CAMERA_NAMES``, ``REFERENCE_CAMERA``, ``HANDEDNESS``, ``METHOD``, ``VARIANT``, ``FILTER``, ``DOFS``.

Convention: frame ``i`` of the arrays is C3D frame ``i + 1`` (1-based, as the standard wants): the session's
frame ``first session frame + i``.
Values are stored as 32-bit floats (the file's precision: ~1e-5° for angles below 100°, ~1e-4 mm for
markers within 1 m).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .._checks import check_shape

__all__ = ["write_c3d", "DOF_AXES"]

#: angle point components: X, Y, Z = these DOFs
DOF_AXES = ("flex_ext", "rad_uln", "self_rot")


def write_c3d(path: str | os.PathLike, *, fps: float, marker_xyz: np.ndarray, marker_labels: Sequence[str],
              angles: np.ndarray, angle_labels: Sequence[str],
              angle_defined: np.ndarray, handedness: str, prefix: str, camera_names: Sequence[str],
              reference_camera: str, method: str, variant: str, filter_text: str = "none",
              extra: Mapping[str, str] | None = None) -> Path:
    """Write a C3D file (module doc).

    Args:
        path: output file, ending in ``.c3d``.
        fps: frame rate (Hz).
        marker_xyz: (F, M, 3) marker centres in the RCS, mm, NaN where not measured (M may be 0).
        marker_labels: M labels.
        angles: (F, J, 3) degrees, components in :data:`DOF_AXES` order, NaN where not measured.
        angle_labels: J labels (``…Angles``).
        angle_defined: bool (J, 3) the DOFs the method defines for each joint.
        handedness: ``right`` or ``left``; prefix: the label prefix (``R_``/``L_``).
        camera_names, reference_camera: the rig's cameras (their count goes into ``TENSORHAND:CAMERAS``).
        method, variant, filter_text: what the angles are.
        extra: further ``TENSORHAND`` string parameters.

    Returns:
        the path written.
    """
    import ezc3d

    s = check_shape(marker_xyz, "F M 3", "marker_xyz")
    s = check_shape(angles, "F J 3", "angles", s)
    s = check_shape(angle_defined, "J 3", "angle_defined", s)
    F, M, J = s["F"], s["M"], s["J"]
    if len(marker_labels) != M or len(angle_labels) != J:
        raise ValueError(f"labels: {len(marker_labels)} marker and {len(angle_labels)} angle labels for "
                         f"{M} markers and {J} joints")

    m_ok = np.isfinite(marker_xyz).all(-1)  # (F, M)
    a_ok = (np.isfinite(angles) | ~angle_defined[None]).all(-1)  # (F, J): every defined DOF measured
    xyz = np.concatenate([np.where(m_ok[..., None], marker_xyz, 0.0),
                          np.where(a_ok[..., None] & angle_defined[None], np.nan_to_num(angles), 0.0)], axis=1)
    residual = np.concatenate([np.where(m_ok, 0.0, -1.0), np.where(a_ok, 0.0, -1.0)], axis=1)  # (F, P)
    P = M + J

    c = ezc3d.c3d()
    pts = np.ones((4, P, F))
    pts[:3] = xyz.transpose(2, 1, 0)
    c["data"]["points"] = pts
    c["data"]["meta_points"] = {"residuals": residual.T[None].astype(np.float64),
                                "camera_masks": np.zeros((7, P, F), dtype=bool)}  # 0 / -1 only: module doc
    labels = list(marker_labels) + list(angle_labels)
    c["parameters"]["POINT"]["LABELS"]["value"] = labels
    dof_desc = [", ".join(f"{ax}={d}" if angle_defined[j, k] else f"{ax}=0 (not defined by {method})"
                          for k, (ax, d) in enumerate(zip("XYZ", DOF_AXES))) for j in range(J)]
    c["parameters"]["POINT"]["DESCRIPTIONS"]["value"] = (
        [f"marker centre, reference camera {reference_camera} frame (mm)"] * M
        + [f"joint angles (deg), {method}/{variant}: {d}" for d in dof_desc])
    c["parameters"]["POINT"]["RATE"]["value"] = [float(fps)]
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c.add_parameter("POINT", "ANGLES", list(angle_labels) if J else [""], "labels of the angle-type points")
    c.add_parameter("POINT", "ANGLE_UNITS", "deg", "units of the angle-type points")
    c.add_parameter("SUBJECTS", "NAMES", [f"{handedness}_hand"], "subject of the labels")
    c.add_parameter("SUBJECTS", "USES_PREFIXES", 1, "labels carry the subject prefix")
    c.add_parameter("SUBJECTS", "LABEL_PREFIXES", [prefix], "label prefix of the subject")
    c.add_parameter("MANUFACTURER", "COMPANY", "tensorhand")
    c.add_parameter("MANUFACTURER", "SOFTWARE", "tensorhand export")
    c.add_parameter("TENSORHAND", "CAMERAS", int(len(camera_names)), "number of cameras in the rig")
    c.add_parameter("TENSORHAND", "CAMERA_NAMES", [str(n) for n in camera_names] or [""], "the rig's cameras")
    c.add_parameter("TENSORHAND", "REFERENCE_CAMERA", str(reference_camera), "frame of the marker points")
    c.add_parameter("TENSORHAND", "HANDEDNESS", str(handedness))
    c.add_parameter("TENSORHAND", "METHOD", str(method))
    c.add_parameter("TENSORHAND", "VARIANT", str(variant))
    c.add_parameter("TENSORHAND", "FILTER", str(filter_text))
    c.add_parameter("TENSORHAND", "DOFS", list(DOF_AXES), "angle point X, Y, Z")
    for k, v in (extra or {}).items():
        c.add_parameter("TENSORHAND", str(k).upper(), str(v))
    path = Path(path)
    if path.suffix != ".c3d":
        raise ValueError(f"{path}: a C3D file name must end in .c3d")
    c.write(str(path))
    return path
