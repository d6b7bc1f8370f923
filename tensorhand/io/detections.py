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
            f"{source}: key 'corners' has entries with some but not all coordinates NaN "
            f"(first at frame {f}, camera {det.camera_names[j]!r}, marker {det.marker_ids[m]}); "
            "a marker is either detected (8 finite numbers) or not (all NaN)")


def load_detections(path: str | os.PathLike) -> Detections:
    """Read ``detections.npz``; errors name the file, the key and the expected shape."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile / pickle errors
        raise InputError(f"{path}: not a readable .npz file ({e})") from e
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise InputError(f"{path}: missing key(s) {missing}; a detections file needs {list(_REQUIRED)}")
    corners = data.pop("corners")
    if not np.issubdtype(corners.dtype, np.floating):
        raise InputError(f"{path}: key 'corners' must be float, got {corners.dtype}")
    fps = np.asarray(data.pop("fps"))
    if fps.size != 1:
        raise InputError(f"{path}: key 'fps' must be a scalar, got shape {fps.shape}")
    ids = data.pop("marker_ids")
    if not np.issubdtype(ids.dtype, np.integer):
        raise InputError(f"{path}: key 'marker_ids' must be integers, got {ids.dtype}")
    names = data.pop("camera_names")
    det = Detections.__new__(Detections)
    det.corners = np.asarray(corners, dtype=np.float32)
    det.marker_ids = ids.astype(np.int64).reshape(-1) if ids.ndim == 1 else ids
    det.camera_names = [str(n) for n in np.atleast_1d(names)]
    det.fps = float(fps.reshape(()))
    det.extra = data
    if det.marker_ids.ndim != 1:
        raise InputError(f"{path}: key 'marker_ids' must have shape (M,), got {ids.shape}")
    _validate(det, str(path))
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
