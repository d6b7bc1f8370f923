"""Which ChArUco layout a printed board has, told from its detections (issue 15, item 2).

:func:`detect_board_pattern` fits, per view, one homography from each layout's
marker corners (board plane) to the detected ones (:func:`layout_residual_px`);
the layout whose markers a plane maps onto (a median residual at least
``PATTERN_RATIO`` times lower) is the board's. The two layouts differ only for
an even number of rows (``squares_y``); then every other row of markers sits
one square to the side, which no homography can absorb. A residual that neither
layout brings below ``MAX_REL_RESIDUAL`` of a marker side means the spec
(squares, sizes) is not the board's.

Maths over detections (no video): the board record is :class:`tensorhand.board.BoardSpec`;
the raw-frame checks (IDs, dictionary) are :mod:`tensorhand.video.board_check`.
Convention: corners in pixels, board plane in mm (OpenCV's board frame, z = 0).
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch
from kornia.geometry.homography import find_homography_dlt
from kornia.geometry.linalg import transform_points

from ._checks import check_shape
from .board import BoardSpec
from .errors import InputError
from .geometry.camera import undistort_to_normalized

__all__ = ["BoardPattern", "layout_residual_px", "detect_board_pattern", "PATTERN_RATIO", "MAX_REL_RESIDUAL"]

#: The other layout is kept only when its median homography residual is at least this many times lower.
PATTERN_RATIO = 2.0

#: A best median residual above this fraction of the median marker side (px) means the spec is not the board's.
MAX_REL_RESIDUAL = 0.1


def layout_residual_px(
    corners: np.ndarray, board: BoardSpec, legacy: bool | None = None, K: np.ndarray | None = None,
    dist: np.ndarray | None = None, min_markers: int = 4,
) -> np.ndarray:
    """RMS residual of one plane homography per view from the board's marker corners to the detected ones.

    Args:
        corners: (F, C, M, 4, 2) detected corners (px) in the board's marker order (``board.marker_ids``),
            NaN where not seen.
        board: the board; ``legacy`` (None: ``board.legacy``) picks the layout.
        K, dist: (C, 3, 3) camera matrices and C distortion vectors (each of 4, 5, 8, 12 or 14 terms):
            the corners are undistorted first and the residual is in pixels of an ideal pinhole camera
            with the same focal length (None: raw pixels, lens distortion counts as residual).
        min_markers: views with fewer fully seen markers give NaN.

    Returns:
        float64 (F, C) residual (px), NaN where a view has fewer than ``min_markers`` markers.
    """
    s = check_shape(corners, "F C M 4 2", "corners", {"M": len(board.marker_ids)})
    F, C, M = s["F"], s["C"], s["M"]
    b = board if legacy is None or legacy == board.legacy else _with_legacy(board, legacy)
    obj = torch.as_tensor(b.marker_corners()[..., :2].reshape(1, M * 4, 2))        # (1, N, 2) mm, z = 0
    px = torch.as_tensor(np.asarray(corners, np.float64)).permute(1, 0, 2, 3, 4).reshape(C, F * M * 4, 2)
    if K is not None:
        Kt = torch.as_tensor(np.stack([np.asarray(k, np.float64) for k in K]))
        check_shape(Kt, "C 3 3", "K", {"C": C})
        ds = [np.asarray(d, np.float64).reshape(-1) for d in dist]
        n = max(5, max(len(d) for d in ds))
        dt = torch.as_tensor(np.stack([np.pad(d, (0, n - len(d))) for d in ds]))        # (C, D), zero-padded
        px = undistort_to_normalized(px, Kt, dt) * Kt[:, 0, 0, None, None]
    px = px.reshape(C, F, M * 4, 2).transpose(0, 1).reshape(F * C, M * 4, 2)      # (B, N, 2), view = (f, c)
    seen = torch.isfinite(px).all(-1).reshape(F * C, M, 4).all(-1)                 # (B, M) whole markers
    w = seen.repeat_interleave(4, dim=1).to(px.dtype)                               # (B, N)
    ok = seen.sum(1) >= min_markers
    # unseen points: the view's mean seen point (weight 0; keeps the DLT's Hartley normalisation sane)
    mean = (torch.nan_to_num(px) * w[..., None]).sum(1, keepdim=True) / w.sum(1).clamp(min=1)[:, None, None]
    filled = torch.where(w[..., None] > 0, torch.nan_to_num(px), mean)
    src = obj.expand(F * C, -1, -1)
    H = find_homography_dlt(src[ok], filled[ok], w[ok], solver="svd")
    err = ((transform_points(H, src[ok]) - filled[ok]) ** 2).sum(-1)               # (B_ok, N)
    rms = torch.full((F * C,), float("nan"), dtype=px.dtype)
    rms[ok] = torch.sqrt((err * w[ok]).sum(1) / w[ok].sum(1))
    return rms.reshape(F, C).numpy()


def _with_legacy(board: BoardSpec, legacy: bool) -> BoardSpec:
    return dataclasses.replace(board, legacy=bool(legacy))


@dataclass(frozen=True)
class BoardPattern:
    """Which ChArUco layout the board videos show.

    Attributes:
        legacy: the layout to use (OpenCV's legacy pattern or not).
        declared: the session's ``legacy`` value.
        layouts_differ: False when both layouts are the same board (odd ``squares_y``).
        decided: the videos tell the layouts apart (or they are the same); False: the declared one kept.
        residual_px: median over views of the homography residual (px) of each layout, ``{"new", "legacy"}``.
        camera_residual_px: per camera, the same (NaN: the camera saw no usable view).
        n_views: views (frame, camera) with at least 4 whole markers, of the cameras that fit a layout.
        marker_side_px: median detected marker side (px).
        misfit_cameras: cameras whose views fit neither layout (their board video shows something
            else); left out of the choice.
    """

    legacy: bool
    declared: bool
    layouts_differ: bool
    decided: bool
    residual_px: dict
    camera_residual_px: dict
    n_views: int
    marker_side_px: float
    misfit_cameras: list = field(default_factory=list)

    @property
    def changed(self) -> bool:
        """The videos show the other layout than the session declares."""
        return self.legacy != self.declared

    def message(self, source: str = "session.yaml") -> str:
        """One line for the run's output: the pattern used and why (and the cameras that fit no layout)."""
        msg = self._message(source)
        if self.misfit_cameras:
            msg += (f"; the board views of {', '.join(map(repr, self.misfit_cameras))} fit neither layout (another "
                    "board or no board in those videos?) and were left out of this choice")
        return msg

    def _message(self, source: str) -> str:
        name = "legacy" if self.legacy else "new (OpenCV >= 4.6)"
        r = self.residual_px
        fit = f"homography residual new {r['new']:.2f} px, legacy {r['legacy']:.2f} px over {self.n_views} views"
        if not self.layouts_differ:
            return f"board pattern: legacy and new layouts are the same board (odd squares_y); {fit}"
        if not self.decided:
            return (f"board pattern: {name} as declared in {source}; the board videos do not tell the layouts "
                    f"apart ({fit})")
        if self.changed:
            return (f"board pattern: {name}, detected from the board videos; {source} says legacy: "
                    f"{str(self.declared).lower()}, which does not fit ({fit}): set legacy: "
                    f"{str(self.legacy).lower()}")
        return f"board pattern: {name} as declared, confirmed by the board videos ({fit})"

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["changed"] = self.changed
        return d


def detect_board_pattern(
    corners: np.ndarray, board: BoardSpec, K: np.ndarray | None = None, dist: np.ndarray | None = None,
    camera_names: "list[str] | None" = None, source: str = "session.yaml", ratio: float = PATTERN_RATIO,
    max_rel_residual: float = MAX_REL_RESIDUAL,
) -> BoardPattern:
    """Tell the legacy / new ChArUco layout apart from board detections (see the module doc).

    Args:
        corners: (F, C, M, 4, 2) board-marker corners (px), ``board.marker_ids`` order, NaN where not seen.
        board: the declared board.
        K, dist: intrinsics as :func:`layout_residual_px` (recommended: the residual of the right layout
            is then the corner noise, not the lens distortion).
        camera_names: C names for the per-camera residuals.
        source: where the board spec comes from (for messages).
        ratio, max_rel_residual: see :data:`PATTERN_RATIO`, :data:`MAX_REL_RESIDUAL`.

    Returns:
        the :class:`BoardPattern`.

    Raises:
        InputError: neither layout fits (median residual above ``max_rel_residual`` marker sides) in any
            camera: names the board keys of ``source`` to check. Cameras that fit no layout while others
            do are listed in ``misfit_cameras`` instead.
    """
    s = check_shape(corners, "F C M 4 2", "corners", {"M": len(board.marker_ids)})
    names = list(camera_names) if camera_names is not None else [f"camera {j}" for j in range(s["C"])]
    differ = not np.array_equal(_with_legacy(board, False).marker_corners(),
                                _with_legacy(board, True).marker_corners())
    res = {k: layout_residual_px(corners, board, leg, K, dist) for k, leg in (("new", False), ("legacy", True))}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN cameras
        med = {k: float(np.nanmedian(v)) if np.isfinite(v).any() else float("nan") for k, v in res.items()}
        cam = {k: {n: float(np.nanmedian(v[:, j])) if np.isfinite(v[:, j]).any() else float("nan")
                   for j, n in enumerate(names)} for k, v in res.items()}
        c = np.asarray(corners, np.float64)
        side = float(np.nanmedian(np.linalg.norm(np.roll(c, -1, axis=-2) - c, axis=-1))) \
            if np.isfinite(c).any() else float("nan")
    declared = bool(board.legacy)
    # cameras whose views fit a layout at all (a camera filming something else must not decide, nor fail the run)
    fit_cam = np.array([min(cam["new"][n], cam["legacy"][n]) <= max_rel_residual * side for n in names])
    misfit = [n for n, ok, v in zip(names, fit_cam, cam["new"].values()) if not ok and np.isfinite(v)]
    use = {k: v[:, fit_cam] for k, v in res.items()}
    n_views = int(np.isfinite(use["new"]).sum())
    if n_views == 0 and not misfit:
        return BoardPattern(declared, declared, differ, False, med, cam, 0, side, [])
    if n_views == 0:
        layouts = "neither the new nor the legacy layout" if differ else "the layout"
        raise InputError(
            f"{source}: the board spec does not match what the board videos show: the detected markers fit "
            f"{layouts} of a {board.squares_x}x{board.squares_y}-square board with {board.square_mm:g} mm squares "
            f"and {board.marker_mm:g} mm markers ({board.dictionary}) in any camera: median homography residual "
            f"{min(med.values()):.1f} px = {100 * min(med.values()) / side:.0f}% of a marker side ({side:.0f} px) "
            f"over {int(np.isfinite(res['new']).sum())} views; check the board keys squares_x, squares_y "
            "(squares, not markers or inner corners), square_mm and marker_mm against the printed board")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = {k: float(np.nanmedian(v)) for k, v in use.items()}
    best = min(med, key=med.get)
    if not differ:
        return BoardPattern(declared, declared, False, True, med, cam, n_views, side, misfit)
    other = "legacy" if best == "new" else "new"
    decided = med[other] >= ratio * med[best]
    legacy = (best == "legacy") if decided else declared
    return BoardPattern(legacy, declared, True, decided, med, cam, n_views, side, misfit)
