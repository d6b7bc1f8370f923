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
Other keys (``"residuals"``, ``"source"``, …) are kept verbatim.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from ..errors import InputError
from ._atomic import write_text_atomic

__all__ = ["CameraModel", "Rig", "load_rig", "save_rig", "RigTensors"]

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
class RigTensors:
    """A rig as stacked tensors in a given camera order (C cameras).

    Attributes:
        K: (C, 3, 3) camera matrices.
        dist: (C, D) distortion, zero-padded to a common OpenCV length D.
        R: (C, 3, 3) camera→reference rotations (identity where unknown).
        T: (C, 3) translations in mm (zero where unknown).
        has_extrinsics: bool (C,).
        size_factor: (C,) s_j / s0 (1 where not estimated).
        marker_size_mm: nominal s0.
        reference: index of the reference camera in this order.
    """

    K: torch.Tensor
    dist: torch.Tensor
    R: torch.Tensor
    T: torch.Tensor
    has_extrinsics: torch.Tensor
    size_factor: torch.Tensor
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

    def tensors(
        self,
        camera_names: Sequence[str],
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float64,
        source: str = "rig",
    ) -> RigTensors:
        """Stack the cameras named in ``camera_names`` (that order) as tensors."""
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
        R = np.stack([c.R_to_ref if c.has_extrinsics else np.eye(3) for c in cams])
        T = np.stack([c.T_to_ref if c.has_extrinsics else np.zeros(3) for c in cams])
        has = np.array([c.has_extrinsics for c in cams])
        has[ref] = True
        R[ref], T[ref] = np.eye(3), np.zeros(3)
        sf = np.array([(c.marker_size_mm or self.marker_size_mm) / self.marker_size_mm for c in cams])
        kw = dict(device=device, dtype=dtype)
        return RigTensors(
            K=torch.as_tensor(np.stack([c.K for c in cams]), **kw),
            dist=torch.as_tensor(dist, **kw),
            R=torch.as_tensor(R, **kw),
            T=torch.as_tensor(T, **kw),
            has_extrinsics=torch.as_tensor(has, device=device),
            size_factor=torch.as_tensor(sf, **kw),
            marker_size_mm=float(self.marker_size_mm),
            reference=ref,
            names=list(camera_names),
        )


def _array(obj: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        a = np.asarray(obj, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected numbers of shape {shape}, got {obj!r}") from None
    if a.shape != shape:
        raise InputError(f"{where}: expected shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(f"{where}: contains non-finite values")
    return a


def rig_from_dict(d: Any, source: str = "rig.json") -> Rig:
    """Validate a parsed ``rig.json``; errors name the file and the key."""
    if not isinstance(d, dict):
        raise InputError(f"{source}: top level must be an object")
    for k in ("reference_camera", "marker_size_mm", "cameras"):
        if k not in d:
            raise InputError(f"{source}: missing key {k!r}")
    if not isinstance(d["cameras"], dict) or not d["cameras"]:
        raise InputError(f"{source}: key 'cameras' must be a non-empty object of camera name -> camera")
    s0 = d["marker_size_mm"]
    if not isinstance(s0, (int, float)) or not s0 > 0:
        raise InputError(f"{source}: key 'marker_size_mm' must be a positive number, got {s0!r}")
    cams: dict[str, CameraModel] = {}
    for name, c in d["cameras"].items():
        where = f"{source}: cameras.{name}"
        if not isinstance(c, dict):
            raise InputError(f"{where}: must be an object")
        for k in ("K", "dist", "width", "height"):
            if k not in c:
                raise InputError(f"{where}: missing key {k!r}")
        K = _array(c["K"], (3, 3), f"{where}.K")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
            raise InputError(f"{where}.K: expected [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
        dist_list = list(np.atleast_1d(np.asarray(c["dist"], dtype=np.float64)).reshape(-1))
        if len(dist_list) not in _DIST_LENGTHS and len(dist_list) != 0:
            raise InputError(f"{where}.dist: expected 0, 4, 5, 8, 12 or 14 OpenCV coefficients, got {len(dist_list)}")
        dist = _array(dist_list or [0.0] * 5, (len(dist_list) or 5,), f"{where}.dist")
        has_R, has_T = "R_to_ref" in c, "T_to_ref" in c
        if has_R != has_T:
            raise InputError(f"{where}: give both 'R_to_ref' and 'T_to_ref' or neither")
        R = T = None
        if has_R:
            R = _array(c["R_to_ref"], (3, 3), f"{where}.R_to_ref")
            if not np.allclose(R.T @ R, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
                raise InputError(f"{where}.R_to_ref: not a rotation matrix (R^T R != I or det < 0)")
            T = _array(c["T_to_ref"], (3,), f"{where}.T_to_ref")
        size = c.get("marker_size_mm")
        if size is not None and not (isinstance(size, (int, float)) and size > 0):
            raise InputError(f"{where}.marker_size_mm: must be a positive number, got {size!r}")
        known = {"K", "dist", "width", "height", "R_to_ref", "T_to_ref", "marker_size_mm"}
        cams[str(name)] = CameraModel(
            name=str(name), K=K, dist=dist, width=int(c["width"]), height=int(c["height"]),
            R_to_ref=R, T_to_ref=T, marker_size_mm=None if size is None else float(size),
            extra={k: v for k, v in c.items() if k not in known},
        )
    ref = d["reference_camera"]
    if ref not in cams:
        raise InputError(f"{source}: reference_camera {ref!r} is not in 'cameras' ({sorted(cams)})")
    known_top = {"reference_camera", "marker_size_mm", "cameras"}
    return Rig(reference_camera=str(ref), marker_size_mm=float(s0), cameras=cams,
               extra={k: v for k, v in d.items() if k not in known_top})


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
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e})") from e
    return rig_from_dict(d, str(path))


def save_rig(path: str | os.PathLike, rig: Rig) -> None:
    """Write ``rig.json`` atomically."""
    write_text_atomic(path, json.dumps(rig_to_dict(rig), indent=2, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.ndarray, np.generic)):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
