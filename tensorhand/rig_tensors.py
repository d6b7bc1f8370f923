"""A rig as stacked tensors: the one Rig → tensors conversion of the engine, the board stage and the checks.

:mod:`tensorhand.io` stays free of torch: :meth:`tensorhand.io.Rig.arrays`
stacks the cameras as NumPy arrays (the bundle adjustment uses those
directly), and :func:`rig_tensors` puts them on a device with a dtype.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from .io.rig import Rig

__all__ = ["RigTensors", "rig_tensors"]


@dataclass
class RigTensors:
    """A rig as stacked tensors in a given camera order (C cameras).

    Convention: ``P_ref = R @ p_cam − T`` (SPEC Eq. 2), millimetres.

    Attributes:
        K: (C, 3, 3) camera matrices.
        dist: (C, D) distortion, zero-padded to a common OpenCV length D.
        R: (C, 3, 3) camera→reference rotations (identity where unknown).
        T: (C, 3) translations in mm (zero where unknown).
        has_extrinsics: bool (C,) (the reference counts as registered).
        size_factor: (C,) s_j / s0 (1 where not estimated).
        marker_size_mm: nominal s0.
        reference: index of the reference camera in this order.
        names: the camera order.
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


def rig_tensors(rig: Rig, camera_names: Sequence[str], device: torch.device | str = "cpu",
                dtype: torch.dtype = torch.float64, source: str = "rig") -> RigTensors:
    """Stack the cameras named in ``camera_names`` (that order) as tensors on ``device``.

    Args:
        rig: the rig.
        camera_names: the cameras, in the order of the detections' camera axis.
        device, dtype: where and how the float tensors are made (``has_extrinsics`` is bool).
        source: what to call the rig in messages.

    Returns:
        :class:`RigTensors`.

    Raises:
        InputError: a camera not in the rig, or the reference camera not among ``camera_names``.

    Examples:
        >>> import numpy as np
        >>> from tensorhand.io import CameraModel, Rig
        >>> K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])
        >>> rig = Rig("a", 9.0, {"a": CameraModel("a", K, np.zeros(5), 1280, 720),
        ...                      "b": CameraModel("b", K, np.zeros(4), 1280, 720, marker_size_mm=9.9)})
        >>> rt = rig_tensors(rig, ["b", "a"])
        >>> rt.reference, tuple(rt.dist.shape), rt.size_factor.tolist(), rt.has_extrinsics.tolist()
        (1, (2, 5), [1.1, 1.0], [False, True])
    """
    a = rig.arrays(camera_names, source)
    kw = dict(device=device, dtype=dtype)
    return RigTensors(
        K=torch.as_tensor(a.K, **kw), dist=torch.as_tensor(a.dist, **kw), R=torch.as_tensor(a.R, **kw),
        T=torch.as_tensor(a.T, **kw), has_extrinsics=torch.as_tensor(a.has_extrinsics, device=device),
        size_factor=torch.as_tensor(a.size_factor, **kw), marker_size_mm=a.marker_size_mm,
        reference=a.reference, names=list(a.names),
    )
