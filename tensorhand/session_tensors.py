"""The session's tensors on the engine's device, and the selected solutions gathered from them.

:class:`SessionTensors` is what :func:`tensorhand.engine.prepare` builds and every later stage reads:
the raw corners, both pose solutions of the visible entries (packed, :class:`~tensorhand.pose.PackedPoses`),
the solutions' normals, the per-entry choice and its stage code, the rig as tensors. :func:`selected` and
:func:`_selected_block` gather the chosen solution of each entry (the whole session, a block of frames, or any
set of entries) from the packed rows.

Convention: rotations marker → camera; translations in mm, scaled by each camera's size factor s_j / s0.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from . import fused as FU
from .pose import PackedPoses, PoseSolutions

__all__ = ["SessionTensors", "selected"]


@dataclass
class SessionTensors:
    """The session's block on the engine's device, restricted to layout markers.

    Attributes:
        corners: (F, C, M, 4, 2) raw pixel corners (float32, NaN = not detected).
        packed: both solutions of the visible entries (:class:`~tensorhand.pose.PackedPoses`), float64.
        normals: (F, C, M, 2, 3) both solutions' z-axes in the camera frame (NaN where not visible): what
            Algorithms 1 and 2 compare.
        choice: int8 (F, C, M) selected u, −1 undecided.
        decided_by: int8 (F, C, M) stage codes (:mod:`tensorhand.selection`).
        R_cam, T_cam: (C, 3, 3), (C, 3) extrinsics; registered: bool (C,).
        size_factor: (C,) s_j / s0.
        screened: what :func:`screen_detections` dropped (``dropped_per_camera``, ``reasons``).
        fused: the fused segment poses of every frame, (F, S) :class:`tensorhand.fused.FusedPoses`, when
            :func:`select_from_fused` fitted them (the fused method then reuses them; they belong to this
            ``choice``: replace it and set ``fused=None``).
        K, dist: (C, 3, 3), (C, D) intrinsics; marker_size_mm: nominal side s0; undistort_iters: as
            :class:`EngineOptions` (the fused method reprojects the raw corners).

    ``poses`` gives the dense (F, C, M, 2, …) NaN-padded form, built on first use (26 float64 per entry:
    0.4 GB per 10,000 frames of 5 cameras × 40 markers).
    """

    corners: torch.Tensor
    packed: PackedPoses
    normals: torch.Tensor
    choice: torch.Tensor
    decided_by: torch.Tensor
    R_cam: torch.Tensor
    T_cam: torch.Tensor
    registered: torch.Tensor
    size_factor: torch.Tensor
    marker_ids: list[int]
    camera_names: list[str]
    fps: float
    alg2_iterations: int = 0
    K: torch.Tensor | None = None
    dist: torch.Tensor | None = None
    marker_size_mm: float = float("nan")
    undistort_iters: int = 20
    fused: FU.FusedPoses | None = None
    screened: dict[str, Any] = field(default_factory=dict)
    fused_offsets: tuple[torch.Tensor, torch.Tensor] | None = None  # (R_off, t_off) behind ``fused``
    _dense: PoseSolutions | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def visible(self) -> torch.Tensor:
        """bool (F, C, M) entries with four finite corners."""
        return self.packed.visible

    @property
    def poses(self) -> PoseSolutions:
        """Both solutions as dense (F, C, M, 2, …) tables, NaN where not visible (built once, on first use)."""
        if self._dense is None:
            self._dense = self.packed.dense()
        return self._dense


def selected(st: SessionTensors, frames: slice = slice(None)) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Selected rotations (f, C, M, 3, 3) (NaN where undecided), size-scaled
    translations (f, C, M, 3) (mm; u = 0 where undecided — the two solutions'
    positions barely differ; NaN where not visible) and the decided mask (f, C, M), for ``frames``."""
    choice = st.choice[frames]
    slot = st.packed.slots()[frames]
    R, t = _gather_selected(st.packed, slot, choice)
    decided = choice >= 0
    R = torch.where(decided[..., None, None], R, float("nan"))
    t = torch.where((slot >= 0)[..., None], t, float("nan"))
    return R, t * st.size_factor[None, :, None, None], decided


def _gather_selected(pk: PackedPoses, slot: torch.Tensor, choice: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """R (..., 3, 3), t (..., 3) of solution max(u, 0) at packed rows ``slot`` (...) (row 0 where slot < 0)."""
    R, t = _packed_rows(pk)
    g, u = slot.clamp(min=0), (choice == 1).long()
    return R[g, u], t[g, u]


def _packed_rows(pk: PackedPoses) -> tuple[torch.Tensor, torch.Tensor]:
    """``pk.R, pk.t``, or one NaN row of each when nothing is visible (a gather needs a row; all are masked)."""
    if pk.R.shape[0] > 0:
        return pk.R, pk.t
    return (torch.full((1, 2, 3, 3), float("nan"), dtype=pk.R.dtype, device=pk.R.device),
            torch.full((1, 2, 3), float("nan"), dtype=pk.t.dtype, device=pk.t.device))


def _selected_block(st: SessionTensors, f0: int, f1: int, choice: torch.Tensor | None = None,
                    slot: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """As :func:`selected` for frames f0…f1−1, with the packed rows of those frames only (bounded memory).

    ``choice``, ``slot``: (n, C, k) the entries' choices (default ``st.choice[f0:f1]``) and packed rows
    (default ``st.packed.slots(f0, f1)``), camera second; the results are shaped like them."""
    choice = st.choice[f0:f1] if choice is None else choice
    slot = st.packed.slots(f0, f1) if slot is None else slot
    R, t = _gather_selected(st.packed, slot, choice)
    decided = choice >= 0
    R = torch.where(decided[..., None, None], R, float("nan"))
    t = torch.where((slot >= 0)[..., None], t, float("nan"))
    return R, t * st.size_factor[None, :, None, None], decided
