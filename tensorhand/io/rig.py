"""``rig.json``: intrinsics, extrinsics and marker sizes of a camera rig.

Format (all lengths in millimetres)::

    {
      "reference_camera": "cam0",
      "marker_size_mm": 9.0,                 # nominal printed size s0
      "cameras": {
        "cam0": {
          "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
          "dist": [k1, k2, p1, p2, k3, ...],  # OpenCV order, 4/5/8/12/14 values
          "width": 5120, "height": 2880,
          "R_to_ref": [[...], [...], [...]],  # optional
          "T_to_ref": [tx, ty, tz],           # optional
          "marker_size_mm": 9.05              # optional: s_j (SPEC §4.3)
        }, ...
      }
    }

Convention: extrinsics map camera coordinates into the reference camera's,
``P_ref = R_to_ref @ p_cam - T_to_ref`` (SPEC Eq. 2). The reference camera
has ``R = I, T = 0``. ``marker_size_mm`` of a camera is the effective marker
size s_j found for it; positions seen by camera j are scaled by s_j / s0.
Other keys (``"residuals"``, ``"source"``, …) are kept verbatim, except one
that is a near miss of a known key (``T_to_rf``): that is a typo and an error.

Checked on load (:func:`rig_from_dict`): types (``true`` or ``"9"`` is not a
number), finiteness, and plausibility: focal lengths within
:data:`FOCAL_RANGE` x the image width, the principal point within half an
image of the image, rotations orthonormal, ``|T_to_ref|`` at most
:data:`MAX_TRANSLATION_MM`, per-camera marker sizes within
:data:`SIZE_FACTOR_RANGE` of the nominal size.
"""

from __future__ import annotations

import difflib
import json
import os
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ..errors import InputError
from ._atomic import write_text_atomic
from ._files import as_int, as_number, read_json, type_name

__all__ = ["CameraModel", "Rig", "load_rig", "save_rig", "RigArrays"]

_DIST_LENGTHS = (4, 5, 8, 12, 14)


@dataclass
class CameraModel:
    """One camera: OpenCV pinhole + distortion, optional extrinsics to the reference."""

    name: str
    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    R_to_ref: np.ndarray | None = None
    T_to_ref: np.ndarray | None = None
    marker_size_mm: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def has_extrinsics(self) -> bool:
        return self.R_to_ref is not None and self.T_to_ref is not None


@dataclass
class RigArrays:
    """A rig as stacked NumPy arrays (float64) in a given camera order (C cameras).

    Convention: ``P_ref = R @ p_cam − T`` (SPEC Eq. 2), millimetres.
    :func:`tensorhand.rig_tensors.rig_tensors` makes torch tensors of them.

    Attributes:
        K: (C, 3, 3) camera matrices.
        dist: (C, D) distortion, zero-padded to a common OpenCV length D.
        R: (C, 3, 3) camera→reference rotations (identity where unknown and for the reference).
        T: (C, 3) translations in mm (zero where unknown and for the reference).
        has_extrinsics: bool (C,) (the reference counts as registered).
        size_factor: (C,) s_j / s0 (1 where not estimated).
        marker_size_mm: nominal s0.
        reference: index of the reference camera in this order.
        names: the camera order.
    """

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    T: np.ndarray
    has_extrinsics: np.ndarray
    size_factor: np.ndarray
    marker_size_mm: float
    reference: int
    names: list[str]


@dataclass
class Rig:
    """A camera rig: reference camera, nominal marker size and cameras by name."""

    reference_camera: str
    marker_size_mm: float
    cameras: dict[str, CameraModel]
    extra: dict[str, Any] = field(default_factory=dict)

    def camera(self, name: str, source: str = "rig") -> CameraModel:
        try:
            return self.cameras[name]
        except KeyError:
            raise InputError(f"{source}: camera {name!r} is not in the rig (cameras: {sorted(self.cameras)})") from None

    def marker_size_of(self, name: str, source: str = "rig") -> float:
        """The marker side camera ``name`` sees, mm: its own ``marker_size_mm`` s_j, else the nominal s0.

        ``marker_size_of(name) / marker_size_mm`` is the camera's size factor σ_j = s_j / s0 (SPEC §4.3); the one
        place that reads the fallback.
        """
        return float(self.camera(name, source).marker_size_mm or self.marker_size_mm)

    def check_cameras(self, camera_names: Sequence[str], source: str, rig_source: str = "the rig") -> None:
        """InputError unless every camera of a detections file is in the rig and the reference is among them.

        Args:
            camera_names: the detections' cameras; source: the detections file (named in the message);
            rig_source: the rig file (named in the message).
        """
        unknown = [n for n in camera_names if n not in self.cameras]
        if unknown:
            raise InputError(f"{source}: camera(s) {unknown} of the detections are not in {rig_source} "
                             f"(its cameras: {sorted(self.cameras)})")
        if self.reference_camera not in camera_names:
            raise InputError(f"{source}: the reference camera {self.reference_camera!r} has no detections "
                             f"(reference of {rig_source}; the detections' cameras: {list(camera_names)})")

    def arrays(self, camera_names: Sequence[str], source: str = "rig") -> RigArrays:
        """Stack the cameras named in ``camera_names`` (that order) as float64 arrays.

        Raises:
            InputError: a camera not in the rig, or the reference camera not among ``camera_names``.
        """
        cams = [self.camera(n, source) for n in camera_names]
        if self.reference_camera not in camera_names:
            raise InputError(
                f"{source}: reference camera {self.reference_camera!r} is not among the detections' "
                f"cameras {list(camera_names)}")
        D = max(len(c.dist) for c in cams)
        D = next(n for n in _DIST_LENGTHS if n >= D)
        dist = np.zeros((len(cams), D))
        for i, c in enumerate(cams):
            dist[i, : len(c.dist)] = c.dist
        ref = list(camera_names).index(self.reference_camera)
        R = np.stack([c.R_to_ref if c.has_extrinsics else np.eye(3) for c in cams]).astype(np.float64)
        T = np.stack([c.T_to_ref if c.has_extrinsics else np.zeros(3) for c in cams]).astype(np.float64)
        has = np.array([c.has_extrinsics for c in cams], dtype=bool)
        has[ref] = True
        R[ref], T[ref] = np.eye(3), np.zeros(3)
        return RigArrays(
            K=np.stack([c.K for c in cams]).astype(np.float64), dist=dist, R=R, T=T, has_extrinsics=has,
            size_factor=np.array([self.marker_size_of(n) / self.marker_size_mm for n in camera_names],
                                 dtype=np.float64),
            marker_size_mm=float(self.marker_size_mm), reference=ref, names=list(camera_names),
        )


#: plausibility bounds of the checks below (the issue-10 cases: fx = 1e30, T = 1e30 are not a camera)
FOCAL_RANGE = (0.05, 50.0)  #: fx, fy as a multiple of the image width
MAX_TRANSLATION_MM = 100_000.0  #: |T_to_ref| of a hand rig: 100 m
SIZE_FACTOR_RANGE = (0.25, 4.0)  #: a camera's marker_size_mm relative to the nominal one
MAX_IMAGE_SIDE = 100_000
MAX_DIST_COEFF = 1e4
_TOP_KNOWN = ("reference_camera", "marker_size_mm", "cameras")
_CAM_KNOWN = ("K", "dist", "width", "height", "R_to_ref", "T_to_ref", "marker_size_mm")


def _array(obj: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    """Nested JSON lists of finite numbers with exactly ``shape`` (booleans and strings refused)."""
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    if not isinstance(obj, (list, tuple)):
        raise InputError(f"{where}: expected numbers of shape {shape}, got {type_name(obj)}")
    try:
        a = np.asarray(obj, dtype=object)
    except (ValueError, TypeError, RecursionError):
        raise InputError(f"{where}: expected numbers of shape {shape}, got ragged or nested lists") from None
    if a.shape != shape:
        raise InputError(f"{where}: expected shape {shape}, got {a.shape}")
    for idx, v in np.ndenumerate(a):
        as_number(v, f"{where}{list(idx)}")
    return a.astype(np.float64)


def _dist(obj: Any, where: str) -> np.ndarray:
    if isinstance(obj, (list, tuple)) and len(obj) == 1 and isinstance(obj[0], (list, tuple)):
        obj = obj[0]  # OpenCV's 1 x N
    elif isinstance(obj, (list, tuple)) and obj and all(isinstance(x, (list, tuple)) and len(x) == 1 for x in obj):
        obj = [x[0] for x in obj]  # N x 1
    if not isinstance(obj, (list, tuple)):
        raise InputError(f"{where}: expected a list of 0, 4, 5, 8, 12 or 14 OpenCV coefficients, got {type_name(obj)}")
    if len(obj) not in _DIST_LENGTHS and len(obj) != 0:
        raise InputError(f"{where}: expected 0, 4, 5, 8, 12 or 14 OpenCV coefficients, got {len(obj)}")
    d = _array(list(obj), (len(obj),), where) if obj else np.zeros(5)
    if np.abs(d).max(initial=0.0) > MAX_DIST_COEFF:
        raise InputError(f"{where}: coefficient {d[np.abs(d).argmax()]!r} is implausibly large "
                         f"(|coefficient| <= {MAX_DIST_COEFF:g} expected)")
    return d


def _typo(d: dict, known: Sequence[str], where: str) -> None:
    """Extra keys are kept verbatim, but one that is a near miss of a known key is a typo, not an extra."""
    for k in d:
        if k in known:
            continue
        near = difflib.get_close_matches(str(k), known, n=1, cutoff=0.8)
        if near:
            raise InputError(f"{where}: unknown key {k!r} (did you mean {near[0]!r}?); known: {list(known)}")


def _camera(name: str, c: Any, s0: float, where: str) -> CameraModel:
    if not isinstance(c, dict):
        raise InputError(f"{where}: must be an object with {list(_CAM_KNOWN[:4])}, got {type_name(c)}")
    _typo(c, _CAM_KNOWN, where)
    for k in ("K", "dist", "width", "height"):
        if k not in c:
            raise InputError(f"{where}: missing key {k!r}")
    W = as_int(c["width"], f"{where}.width", low=1, high=MAX_IMAGE_SIDE)
    H = as_int(c["height"], f"{where}.height", low=1, high=MAX_IMAGE_SIDE)
    K = _array(c["K"], (3, 3), f"{where}.K")
    if not (K[1, 0] == 0 and np.allclose(K[2], [0, 0, 1])):
        raise InputError(f"{where}.K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    lo, hi = FOCAL_RANGE
    for key, f in (("fx", K[0, 0]), ("fy", K[1, 1])):
        if not lo * W <= f <= hi * W:
            raise InputError(f"{where}.K: {key} = {f:g} px is implausible for an image {W} px wide "
                             f"(expected {lo:g} to {hi:g} x width = {lo * W:g} to {hi * W:g} px)")
    if abs(K[0, 1]) > 0.5 * K[0, 0]:
        raise InputError(f"{where}.K: skew K[0][1] = {K[0, 1]:g} is implausible for fx = {K[0, 0]:g}")
    for key, v, n in (("cx", K[0, 2], W), ("cy", K[1, 2], H)):
        if not -0.5 * n <= v <= 1.5 * n:
            raise InputError(f"{where}.K: principal point {key} = {v:g} px is far outside the {W}x{H} image "
                             f"(expected {-0.5 * n:g} to {1.5 * n:g})")
    dist = _dist(c["dist"], f"{where}.dist")
    has_R, has_T = "R_to_ref" in c, "T_to_ref" in c
    if has_R != has_T:
        raise InputError(f"{where}: give both 'R_to_ref' and 'T_to_ref' or neither")
    R = T = None
    if has_R:
        R = _array(c["R_to_ref"], (3, 3), f"{where}.R_to_ref")
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
            raise InputError(f"{where}.R_to_ref: not a rotation matrix (R^T R != I or det < 0)")
        T = _array(c["T_to_ref"], (3,), f"{where}.T_to_ref")
        if np.linalg.norm(T) > MAX_TRANSLATION_MM:
            raise InputError(f"{where}.T_to_ref: |T| = {np.linalg.norm(T):g} mm is implausible for a camera rig "
                             f"(at most {MAX_TRANSLATION_MM:g} mm = {MAX_TRANSLATION_MM / 1000:g} m; "
                             "lengths are in mm)")
    size = c.get("marker_size_mm")
    if size is not None:
        size = as_number(size, f"{where}.marker_size_mm", positive=True)
        lo_s, hi_s = SIZE_FACTOR_RANGE
        if not lo_s <= size / s0 <= hi_s:
            raise InputError(f"{where}.marker_size_mm: {size:g} mm is implausible for the nominal marker size "
                             f"{s0:g} mm (expected {lo_s:g} to {hi_s:g} times it)")
    return CameraModel(
        name=str(name), K=K, dist=dist, width=W, height=H, R_to_ref=R, T_to_ref=T, marker_size_mm=size,
        extra={k: v for k, v in c.items() if k not in _CAM_KNOWN},
    )


def rig_from_dict(d: Any, source: str = "rig.json") -> Rig:
    """Validate a parsed ``rig.json``; errors name the file, the camera and the key.

    Besides types and shapes, values are checked for plausibility: focal
    lengths within ``FOCAL_RANGE`` x the image width, the principal point
    within half an image of the image, rotations orthonormal, ``|T|`` at most
    ``MAX_TRANSLATION_MM``, marker sizes positive numbers (``true`` is not a
    size) and per-camera sizes within ``SIZE_FACTOR_RANGE`` of the nominal.
    """
    if not isinstance(d, dict):
        raise InputError(f"{source}: top level must be an object, got {type_name(d)}")
    _typo(d, _TOP_KNOWN, source)
    for k in _TOP_KNOWN:
        if k not in d:
            raise InputError(f"{source}: missing key {k!r}")
    if not isinstance(d["cameras"], dict) or not d["cameras"]:
        raise InputError(f"{source}: key 'cameras' must be a non-empty object of camera name -> camera")
    s0 = as_number(d["marker_size_mm"], f"{source}: key 'marker_size_mm'", positive=True)
    if s0 > 1000:
        raise InputError(f"{source}: key 'marker_size_mm': {s0:g} mm is implausible for a marker (lengths are in mm)")
    cams = {str(name): _camera(str(name), c, s0, f"{source}: cameras.{name}") for name, c in d["cameras"].items()}
    ref = d["reference_camera"]
    if not isinstance(ref, str) or ref not in cams:
        raise InputError(f"{source}: reference_camera {ref!r} is not in 'cameras' ({sorted(cams)})")
    return Rig(reference_camera=ref, marker_size_mm=s0, cameras=cams,
               extra={k: v for k, v in d.items() if k not in _TOP_KNOWN})


def rig_to_dict(rig: Rig) -> dict[str, Any]:
    cams = {}
    for name, c in rig.cameras.items():
        e: dict[str, Any] = {"K": np.asarray(c.K).tolist(), "dist": np.asarray(c.dist).tolist(),
                             "width": int(c.width), "height": int(c.height)}
        if c.has_extrinsics:
            e["R_to_ref"] = np.asarray(c.R_to_ref).tolist()
            e["T_to_ref"] = np.asarray(c.T_to_ref).tolist()
        if c.marker_size_mm is not None:
            e["marker_size_mm"] = float(c.marker_size_mm)
        e.update(c.extra)
        cams[name] = e
    out = {"reference_camera": rig.reference_camera, "marker_size_mm": rig.marker_size_mm, "cameras": cams}
    out.update(rig.extra)
    return out


def load_rig(path: str | os.PathLike) -> Rig:
    """Read and validate ``rig.json``."""
    return rig_from_dict(read_json(path, "rig file"), str(path))


def save_rig(path: str | os.PathLike, rig: Rig) -> None:
    """Write ``rig.json`` atomically."""
    write_text_atomic(path, json.dumps(rig_to_dict(rig), indent=2, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.ndarray, np.generic)):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
