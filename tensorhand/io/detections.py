"""``detections.npz``: the dense (frame, camera, marker) block of raw corners.

File format (NumPy ``.npz``):

==============  =======================  ==================================
key             dtype, shape             meaning
==============  =======================  ==================================
``corners``     float32 (F, C, M, 4, 2)  raw (distorted) pixel corners in
                                         ArUco order TL, TR, BR, BL; NaN
                                         where the marker was not detected
``marker_ids``  int (M,)                 the marker IDs, one per M slot
``camera_names`` str (C,)                camera names, matching ``rig.json``
``fps``         float scalar             frame rate of the session
==============  =======================  ==================================

An entry counts as detected when all eight of its coordinates are finite.
Extra keys are kept in :attr:`Detections.extra` and written back.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ._atomic import atomic_path
from ._files import read_npz

__all__ = ["Detections", "load_detections", "save_detections"]

_REQUIRED = ("corners", "marker_ids", "camera_names", "fps")


@dataclass
class Detections:
    """Raw marker corners of one session.

    Attributes:
        corners: float32 (F, C, M, 4, 2) distorted pixel corners, NaN = not detected.
        marker_ids: int64 (M,) marker IDs.
        camera_names: the C camera names.
        fps: frames per second.
        extra: other arrays stored in the file (kept verbatim).
    """

    corners: np.ndarray
    marker_ids: np.ndarray
    camera_names: list[str]
    fps: float
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.corners = np.asarray(self.corners, dtype=np.float32)
        self.marker_ids = np.asarray(self.marker_ids).astype(np.int64)
        self.camera_names = [str(c) for c in self.camera_names]
        self.fps = float(self.fps)
        _validate(self, "<in memory>")

    @property
    def shape(self) -> tuple[int, int, int]:
        """(F, C, M)."""
        F, C, M = self.corners.shape[:3]
        return F, C, M

    @property
    def visible(self) -> np.ndarray:
        """bool (F, C, M): all four corners finite."""
        F, C, M = self.shape
        # the float64 sum of the 8 coordinates is finite iff all are (cannot overflow); ~4x faster than all()
        return np.isfinite(self.corners.reshape(F, C, M, 8).sum(-1, dtype=np.float64))

    def camera_index(self, name: str) -> int:
        try:
            return self.camera_names.index(name)
        except ValueError:
            raise InputError(f"camera {name!r} is not in the detections (cameras: {self.camera_names})") from None


def _validate(det: Detections, source: str) -> None:
    c = det.corners
    if c.ndim != 5 or c.shape[-2:] != (4, 2):
        raise InputError(f"{source}: key 'corners' must have shape (F, C, M, 4, 2), got {c.shape}")
    F, C, M = c.shape[:3]
    if det.marker_ids.shape != (M,):
        raise InputError(f"{source}: key 'marker_ids' must have shape (M,) = ({M},), got {det.marker_ids.shape}")
    if len(set(det.marker_ids.tolist())) != M:
        raise InputError(f"{source}: key 'marker_ids' has duplicate IDs")
    if len(det.camera_names) != C:
        raise InputError(f"{source}: key 'camera_names' must have C = {C} entries, got {len(det.camera_names)}")
    if len(set(det.camera_names)) != C:
        raise InputError(f"{source}: key 'camera_names' has duplicate names: {det.camera_names}")
    if not np.isfinite(det.fps) or det.fps <= 0:
        raise InputError(f"{source}: key 'fps' must be a positive number, got {det.fps}")
    partial = np.isfinite(c).any(axis=(-1, -2)) & ~np.isfinite(c).all(axis=(-1, -2))
    if partial.any():
        f, j, m = np.argwhere(partial)[0]
        raise InputError(
            f"{source}: key 'corners' has entries with some but not all coordinates finite "
            f"(first at frame {f}, camera {det.camera_names[j]!r}, marker {det.marker_ids[m]}); "
            "a marker is either detected (8 finite numbers) or not (all NaN)")


#: extra arrays the pipeline writes, one value per camera: checked when present
_PER_CAMERA = {"frame_offsets": "integer", "camera_frames": "integer", "frame_offsets_exact": "number",
               "subframe_shift": "number"}
MAX_FPS = 10_000.0
_WHAT = "tensorhand detections file"


def load_detections(path: str | os.PathLike) -> Detections:
    """Read ``detections.npz``; errors name the file, the key and what was expected.

    Never unpickles (a text file, a pickle or an archive holding Python
    objects is "not a tensorhand detections file"). Checked: the required
    keys, ``corners`` real floats (F, C, M, 4, 2) with F, C, M >= 1,
    ``marker_ids`` unique non-negative integers (M,), ``camera_names``
    unique non-empty strings (C,), ``fps`` one positive number, the
    per-camera extras (``frame_offsets``, ...) of shape (C,), and every entry
    either fully detected (8 numbers) or not at all (NaN). Corners far
    outside the image or degenerate quads are data, not file errors: see
    :func:`tensorhand.screen.screen_corners`.
    """
    data = read_npz(path, _WHAT)
    src = str(path)
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise InputError(f"{src}: not a {_WHAT}: missing key(s) {missing}; a detections file needs "
                         f"{list(_REQUIRED)}")
    corners = data.pop("corners")
    if not np.issubdtype(corners.dtype, np.floating):
        raise InputError(f"{src}: key 'corners' must be real floating-point pixel coordinates, got dtype "
                         f"{corners.dtype}")
    if corners.ndim != 5 or corners.shape[-2:] != (4, 2):
        raise InputError(f"{src}: key 'corners' must have shape (F, C, M, 4, 2), got {corners.shape}")
    F, C, M = corners.shape[:3]
    if min(F, C, M) == 0:
        raise InputError(f"{src}: key 'corners' is empty (F, C, M) = ({F}, {C}, {M}): no frames, cameras or "
                         "markers to measure")
    fps = np.asarray(data.pop("fps"))
    if fps.size != 1 or not (np.issubdtype(fps.dtype, np.integer) or np.issubdtype(fps.dtype, np.floating)):
        raise InputError(f"{src}: key 'fps' must be one number, got dtype {fps.dtype} shape {fps.shape}")
    fps_v = float(fps.reshape(()))
    if not (np.isfinite(fps_v) and 0 < fps_v <= MAX_FPS):
        raise InputError(f"{src}: key 'fps' must be a positive frame rate (at most {MAX_FPS:g}), got {fps_v}")
    ids = data.pop("marker_ids")
    if not np.issubdtype(ids.dtype, np.integer):
        raise InputError(f"{src}: key 'marker_ids' must be integers, got dtype {ids.dtype}")
    if ids.shape != (M,):
        raise InputError(f"{src}: key 'marker_ids' must have shape (M,) = ({M},), got {ids.shape}")
    if ids.size and (ids.min() < 0 or ids.max() > np.iinfo(np.int32).max):
        raise InputError(f"{src}: key 'marker_ids' must be non-negative marker IDs, got values from "
                         f"{ids.min()} to {ids.max()}")
    names = data.pop("camera_names")
    if names.dtype.kind != "U" or names.ndim > 1:
        raise InputError(f"{src}: key 'camera_names' must be strings of shape (C,), got dtype {names.dtype} "
                         f"shape {names.shape}")
    names_l = [str(n) for n in np.atleast_1d(names)]
    if any(not n.strip() for n in names_l):
        raise InputError(f"{src}: key 'camera_names' has an empty name: {names_l}")
    for k, kind in _PER_CAMERA.items():
        if k not in data:
            continue
        v = data[k]
        ok_kind = np.issubdtype(v.dtype, np.integer) if kind == "integer" else \
            (np.issubdtype(v.dtype, np.integer) or np.issubdtype(v.dtype, np.floating))
        if not ok_kind or v.shape != (C,) or (kind == "number" and not np.isfinite(v).all()):
            raise InputError(f"{src}: key {k!r} must be {C} finite {kind}s (one per camera), got dtype {v.dtype} "
                             f"shape {v.shape}")
    det = Detections.__new__(Detections)
    det.corners = np.asarray(corners, dtype=np.float32)
    det.marker_ids = ids.astype(np.int64)
    det.camera_names = names_l
    det.fps = fps_v
    det.extra = data
    _validate(det, src)
    return det


def save_detections(path: str | os.PathLike, det: Detections) -> None:
    """Write ``detections.npz`` atomically (a temporary file renamed into place)."""
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(
            tmp,
            corners=det.corners.astype(np.float32),
            marker_ids=det.marker_ids.astype(np.int64),
            camera_names=np.asarray(det.camera_names, dtype=str),
            fps=np.float64(det.fps),
            **det.extra,
        )
