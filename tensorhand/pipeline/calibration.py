"""Board stage: marker size per camera and extrinsics of a rig from board detections (SPEC §4.3–§4.4).

Orchestration over :mod:`tensorhand.intercalib` (pure tensor maths): picks
the board's markers out of the :class:`~tensorhand.io.Detections`, solves their
poses at the board's true marker side, refuses detections that are not of
this board, and writes the size factors and extrinsics into a new
:class:`~tensorhand.io.Rig`. :func:`board_start_rig` gives a board bundle adjustment its start.
:func:`board_registration_residuals` (re-exported from :mod:`tensorhand.registration`) measures a
rig's extrinsics on whole-board poses.

Convention: extrinsics map camera-j coordinates to the reference camera's,
``P_ref = R_j @ p_j - T_j`` (SPEC Eq. 2), millimetres; ``R_j`` is what
``rig.json`` calls ``R_to_ref``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..board import BoardSpec
from ..errors import InputError
from ..intercalib import board_distance_spread, intercalibrate, marker_size_factors, registration_residuals
from ..io.detections import Detections
from ..io.rig import CameraModel, Rig
from ..registration import board_marker_poses, board_registration_residuals
from ..rig_tensors import rig_tensors

__all__ = ["calibrate_rig_from_board", "board_start_rig", "board_registration_residuals",
           "BOARD_MAX_DISTANCE_SPREAD", "BOARD_FACTOR_RANGE"]

#: Median relative deviation of the distances between adjacent board markers (each camera's
#: distances over their median) above which board detections are refused as not showing the
#: board. Rendered and simulated board videos: ≤ 0.044 pooled over the cameras; hand detections
#: fed as a board (whose marker IDs 0..39 are the default board's): ≥ 0.27.
BOARD_MAX_DISTANCE_SPREAD = 0.12

#: Plausible range of a camera's marker size factor (apparent / true side, SPEC §4.3).
BOARD_FACTOR_RANGE = (0.5, 2.0)



def calibrate_rig_from_board(
    det: Detections,
    rig: Rig,
    board: BoardSpec,
    *,
    estimate_sizes: bool = True,
    min_shared: int = 12,
    device: str | torch.device = "cpu",
    source: str | None = None,
    videos: dict[str, str] | None = None,
) -> tuple[Rig, dict[str, Any]]:
    """Marker size per camera and extrinsics from a board session (SPEC §4.3–§4.4).

    Args:
        det: board detections (marker IDs are board IDs; unknown IDs ignored).
        rig: the rig with intrinsics (extrinsics, if any, are replaced).
        board: the board's geometry and the true marker spacing.
        estimate_sizes: find s_j per camera (else use the rig's).
        min_shared: minimum shared observations for a camera-graph edge.
        source: the detections' file, named in messages.
        videos: camera → board video, named in messages.

    Returns:
        The new rig (``marker_size_mm`` and extrinsics per camera filled in,
        cameras that could not be registered left without extrinsics) and a
        report: per-camera factor, residuals (n, mean ± SD mm and deg), path;
        ``problems``: ``{"camera", "message"}`` for each camera the board stage
        could not use fully (never saw the board, no pair of adjacent markers,
        too few shared views), and the same messages as ``warnings``. Nothing
        is raised as a Python warning: the caller reports them.

    Raises:
        InputError: detections that are not of this board: too few of its marker IDs,
            no camera that saw it, distances between adjacent markers that do not fit a
            rigid board (:data:`BOARD_MAX_DISTANCE_SPREAD`; e.g. hand detections, whose IDs
            0..39 are the default board's), or an implausible size factor.
    """
    where = f"board detections ({source})" if source else "board detections"
    spec = (f"board spec: {board.squares_x}x{board.squares_y} squares of {board.square_mm:g} mm, "
            f"{board.marker_mm:g} mm markers, {board.dictionary}{', legacy pattern' if board.legacy else ''}")

    def cam(name: str) -> str:
        v = (videos or {}).get(name)
        return f"camera {name!r} ({v})" if v else f"camera {name!r}"

    ids = board.marker_ids
    slot = {int(m): i for i, m in enumerate(det.marker_ids)}
    keep = [slot[int(m)] for m in ids if int(m) in slot]
    if len(keep) < 3:
        have = np.asarray(det.marker_ids).reshape(-1)
        held = f"marker IDs {int(have.min())}..{int(have.max())} ({have.size})" if have.size else "no marker IDs"
        raise InputError(f"{where}: hold {held}; only {len(keep)} of the board's IDs {int(ids.min())}.."
                         f"{int(ids.max())} ({len(ids)}) among them; are these the board video's detections, and is "
                         f"the {spec} right?")
    board_idx = {int(m): i for i, m in enumerate(ids)}
    kept_ids = det.marker_ids[keep]
    # adjacency in terms of slots of the kept markers
    pos_in_kept = {board_idx[int(m)]: k for k, m in enumerate(kept_ids)}
    pairs = [(pos_in_kept[a], pos_in_kept[b]) for a, b in board.adjacent_pairs() if a in pos_in_kept and b in pos_in_kept]

    rt = rig_tensors(rig, det.camera_names, device=device, source="rig")
    corners = torch.as_tensor(det.corners[:, :, keep], device=device)
    # planar poses at the board markers' true side: the factor is then apparent / true side (module doc)
    t, Rsel, visible = board_marker_poses(corners, rt.K, rt.dist, board)
    warn: list[tuple[str, str]] = []  # (camera, message)
    C = len(det.camera_names)
    n_vis = visible.sum((0, 2)).cpu()
    causes = (f"likely causes: the board's dictionary ({board.dictionary}) or squares ({board.squares_x}x"
              f"{board.squares_y}) differ from the printed board's, a board printed with OpenCV < 4.6 needs "
              "legacy: true, or the board was out of view")
    if int(n_vis.sum()) == 0:
        raise InputError(f"{where}: no camera saw the board in any of {det.shape[0]} frames ({causes}; {spec})")
    for j in range(C):
        if n_vis[j] == 0:
            warn.append((det.camera_names[j], f"{cam(det.camera_names[j])} never saw the board: no size factor, "
                                              f"no extrinsics ({causes})"))
    pairs_t = torch.as_tensor(pairs, dtype=torch.long).reshape(-1, 2)
    ratio, spread, n_obs = board_distance_spread(t, visible, pairs_t, board.true_spacing_mm)
    if n_obs >= 20 and float(spread) > BOARD_MAX_DISTANCE_SPREAD:
        have = np.asarray(det.marker_ids).reshape(-1)
        raise InputError(
            f"{where}: the detections do not fit the board's geometry: the distances between adjacent board "
            f"markers vary by a median {100 * float(spread):.0f} % over {n_obs} observations (a board gives a few "
            f"per cent; refused above {100 * BOARD_MAX_DISTANCE_SPREAD:.0f} %). Are these hand detections (they "
            f"hold marker IDs {int(have.min())}..{int(have.max())}; the board's are {int(ids.min())}.."
            f"{int(ids.max())}), or is the {spec} wrong?")
    if estimate_sizes:
        factor, n_pairs = marker_size_factors(t, visible, pairs_t, board.true_spacing_mm)
        lo, hi = BOARD_FACTOR_RANGE
        bad = [j for j in range(C) if torch.isfinite(factor[j]) and not lo <= float(factor[j]) <= hi]
        if bad:
            j = bad[0]
            raise InputError(
                f"{where}: {cam(det.camera_names[j])}: marker size factor {float(factor[j]):.2f} (its markers look "
                f"{float(factor[j]) * board.marker_mm:.2f} mm for {board.marker_mm:g} mm) is implausible (expected "
                f"{lo:g}-{hi:g}); check the {spec} and spacing_mm ({board.true_spacing_mm:g} mm), and the rig's "
                "intrinsics")
        for j in range(C):
            if n_vis[j] > 0 and not torch.isfinite(factor[j]):
                warn.append((det.camera_names[j], f"{cam(det.camera_names[j])} saw no pair of adjacent board "
                                                  "markers: size factor left at the rig's value"))
        factor = torch.where(torch.isfinite(factor), factor, rt.size_factor)
    else:
        factor = rt.size_factor
        n_pairs = torch.zeros(C, dtype=torch.long)
    positions = t * factor[None, :, None, None]
    ic = intercalibrate(positions, visible, rt.reference, min_shared=min_shared)
    res = registration_residuals(positions, visible, torch.nan_to_num(ic.R), torch.nan_to_num(ic.T), rt.reference,
                                 Rsel)
    cams: dict[str, CameraModel] = {}
    report_cams: dict[str, Any] = {}
    for j, name in enumerate(det.camera_names):
        c = rig.cameras[name]
        okj = bool(ic.ok[j])
        if not okj and n_vis[j] > 0:
            warn.append((name, f"{cam(name)} shares too few board views with any registered camera "
                               f"(needs {min_shared}): left without extrinsics"))
        cams[name] = CameraModel(
            name=name, K=c.K, dist=c.dist, width=c.width, height=c.height,
            R_to_ref=ic.R[j].cpu().numpy() if okj else None,
            T_to_ref=ic.T[j].cpu().numpy() if okj else None,
            marker_size_mm=float(factor[j] * rt.marker_size_mm),
            extra=dict(c.extra),
        )
        report_cams[name] = {
            "size_factor": float(factor[j]),
            "marker_size_mm": float(factor[j] * rt.marker_size_mm),
            "pair_observations": int(n_pairs[j]),
            "registered": okj,
            "path": [det.camera_names[k] for k in ic.path[j]],
            "residuals": res[j] if j != rt.reference and okj else None,
            "board_observations": int(n_vis[j]),
        }
    for name in rig.cameras:  # cameras of the rig that the board video lacks stay as they were
        cams.setdefault(name, rig.cameras[name])
    new = Rig(reference_camera=rig.reference_camera, marker_size_mm=rig.marker_size_mm, cameras=cams,
              extra=dict(rig.extra))
    report = {"cameras": report_cams, "warnings": [m for _, m in warn],
              "problems": [{"camera": c, "message": m} for c, m in warn], "n_frames": int(det.shape[0]),
              "true_spacing_mm": board.true_spacing_mm, "n_shared": ic.n_shared.cpu().tolist(),
              "distance_spread": float(spread), "distance_pair_observations": n_obs}
    new.extra["intercalibration"] = {k: {kk: vv for kk, vv in v.items() if kk in ("size_factor", "residuals", "path")}
                                     for k, v in report_cams.items()}
    return new, report


def board_start_rig(det: Detections, rig: Rig, board: BoardSpec, **kwargs: Any) -> tuple[Rig, list[str]]:
    """The rig a board bundle adjustment starts from: ``rig`` itself, or its closed-form calibration.

    Where a camera of ``det`` other than the reference has no extrinsics,
    :func:`calibrate_rig_from_board` (``kwargs`` passed on) gives every camera its
    closed-form ones first; :func:`tensorhand.ba.api.refine_board_session` refines
    only cameras that have extrinsics.

    Returns:
        ``(rig, warnings)``: the starting rig and what was done (empty when ``rig`` is used as it is),
        for ``refine_board_session(..., start_warnings=warnings)``.
    """
    missing = [n for n in det.camera_names if n != rig.reference_camera and n in rig.cameras
               and not rig.cameras[n].has_extrinsics]
    if not missing:
        return rig, []
    new, report = calibrate_rig_from_board(det, rig, board, **kwargs)
    # the cameras the closed form could not use come back in the report (returned, not warned)
    return new, [f"cameras {missing} had no extrinsics: started from the closed-form calibration",
                 *report["warnings"]]
