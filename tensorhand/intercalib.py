"""Marker size per camera and intercalibration (SPEC §4.3–§4.4).

Pure tensor maths over the (frame, camera, marker) block of a rigid
multi-marker object (the ChArUco board): the closed-form size factor, a
batched weighted Kabsch fit for every camera pair at once, and chaining
through the camera graph for cameras that never share a view with the
reference. :func:`calibrate_rig_from_board` strings them together for a
board session and returns an updated :class:`~tensorhand.io.Rig`.

Size factor: camera j sees every marker as a square of side ``σ_j ×`` its
true side about its true centre (the detector's corners sit inside or outside
the printed square); ``σ_j = s_j / s0`` is stored as ``marker_size_mm = s_j``
of camera j in ``rig.json`` and the engine's PnP of a hand marker is the one
at side ``s_j`` (the nominal-size pose with its translation × σ_j). The
bundle adjustment (:mod:`tensorhand.ba.problem`) uses the same model.

Convention: extrinsics map camera-j coordinates to the reference camera's,
``P_ref = R_j @ p_j - T_j`` (SPEC Eq. 2), millimetres; ``R_j`` is what
``rig.json`` calls ``R_to_ref``.
"""

from __future__ import annotations

import heapq
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ._checks import check_shape
from .board import BoardSpec
from .errors import InputError
from .io.detections import Detections
from .io.rig import CameraModel, Rig
from .pose import solve_marker_poses

__all__ = [
    "marker_size_factors",
    "kabsch",
    "pairwise_kabsch",
    "Intercalibration",
    "intercalibrate",
    "to_reference",
    "registration_residuals",
    "select_board_solutions",
    "calibrate_rig_from_board",
    "board_registration_residuals",
    "board_distance_spread",
    "BOARD_MAX_DISTANCE_SPREAD",
    "BOARD_FACTOR_RANGE",
]

#: Median relative deviation of the distances between adjacent board markers (each camera's
#: distances over their median) above which board detections are refused as not showing the
#: board. Rendered and simulated board videos: ≤ 0.044 pooled over the cameras; hand detections
#: fed as a board (whose marker IDs 0..39 are the default board's): ≥ 0.27.
BOARD_MAX_DISTANCE_SPREAD = 0.12

#: Plausible range of a camera's marker size factor (apparent / true side, SPEC §4.3).
BOARD_FACTOR_RANGE = (0.5, 2.0)


def marker_size_factors(
    t: torch.Tensor, visible: torch.Tensor, pairs: torch.Tensor, true_spacing_mm: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-camera marker-size factor ``σ_j = d_true / mean d_cam(s)`` (SPEC §4.3).

    PnP translations scale linearly with the assumed marker size, so the
    paper's trial-and-error search has this closed form: with poses solved at
    side ``s``, ``σ_j · s`` is the side camera j's corners describe.

    Args:
        t: (F, C, M, 3) marker centres in camera coordinates solved at side s (mm).
        visible: bool (F, C, M).
        pairs: int (P, 2) marker slots of horizontally adjacent board markers.
        true_spacing_mm: caliper-measured spacing of adjacent markers.

    Returns:
        factor: (C,) s_j / s0, NaN for a camera that saw no pair.
        n_pairs: int (C,) pair observations each mean is over.
    """
    s = check_shape(t, "F C M 3", "t")
    check_shape(visible, "F C M", "visible", s)
    check_shape(pairs, "P 2", "pairs")
    pairs = pairs.to(t.device)
    a, b = pairs[:, 0], pairs[:, 1]
    both = visible[:, :, a] & visible[:, :, b]  # (F, C, P)
    d = torch.linalg.norm(t[:, :, a] - t[:, :, b], dim=-1)
    d = torch.where(both, d, torch.zeros_like(d))
    n = both.sum((0, 2))
    mean_d = d.sum((0, 2)) / n
    return true_spacing_mm / mean_d, n


def _kabsch_from_moments(
    sw: torch.Tensor, sp: torch.Tensor, sq: torch.Tensor, spq: torch.Tensor, min_points: int = 3
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Kabsch from weighted moments: Σw, Σw·p, Σw·q, Σw·p qᵀ of shapes (B,), (B, 3), (B, 3), (B, 3, 3)."""
    pm = sp / sw[..., None]
    qm = sq / sw[..., None]
    H = spq - sw[..., None, None] * pm[..., :, None] * qm[..., None, :]  # Σ w (p - pm)(q - qm)^T
    ok = sw >= min_points
    H = torch.where(ok[..., None, None], H, torch.eye(3, dtype=H.dtype, device=H.device).expand_as(H))
    U, S, Vh = torch.linalg.svd(H)
    V = Vh.transpose(-1, -2)
    d = torch.sign(torch.linalg.det(V @ U.transpose(-1, -2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = V @ D @ U.transpose(-1, -2)
    # needs at least 3 non-collinear points: the second singular value must not vanish
    ok = ok & (S[..., 1] > 1e-9 * S[..., 0].clamp(min=1e-300))
    T = (R @ pm[..., None])[..., 0] - qm
    nan = torch.tensor(float("nan"), dtype=R.dtype, device=R.device)
    return torch.where(ok[..., None, None], R, nan), torch.where(ok[..., None], T, nan), ok


def kabsch(
    p: torch.Tensor, q: torch.Tensor, w: torch.Tensor | None = None, min_points: int = 3
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weighted rigid fit without scale: ``argmin_{R,T} Σ w ‖(R p − T) − q‖²`` (SPEC Eq. 1).

    Args:
        p: (B, N, 3) source points (camera j).
        q: (B, N, 3) target points (reference camera).
        w: (B, N) non-negative weights (0 = ignore; NaN points must have 0).
        min_points: fewer (total weight) gives NaN and ``ok = False``.

    Returns:
        R: (B, 3, 3) proper rotations, T: (B, 3) with ``q ≈ R p − T``,
        ok: bool (B,); NaN where the fit is undetermined (too few or
        collinear points).
    """
    s = check_shape(p, "B N 3", "p")
    check_shape(q, "B N 3", "q", s)
    if w is None:
        w = torch.ones(p.shape[:2], dtype=p.dtype, device=p.device)
    check_shape(w, "B N", "w", s)
    w = w.to(p.dtype)
    good = w > 0
    p0 = torch.where(good[..., None], p, torch.zeros_like(p))
    q0 = torch.where(good[..., None], q, torch.zeros_like(q))
    sw = w.sum(-1)
    sp = (w[..., None] * p0).sum(-2)
    sq = (w[..., None] * q0).sum(-2)
    spq = torch.einsum("bn,bni,bnj->bij", w, p0, q0)
    return _kabsch_from_moments(sw, sp, sq, spq, min_points)


def pairwise_kabsch(
    positions: torch.Tensor, visible: torch.Tensor, min_points: int = 3
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Kabsch fit of every ordered camera pair (a → b) at once.

    Args:
        positions: (F, C, M, 3) marker positions per camera (mm, size-scaled).
        visible: bool (F, C, M).

    Returns:
        R: (C, C, 3, 3), T: (C, C, 3) with ``p_b ≈ R[a, b] p_a − T[a, b]``;
        ok: bool (C, C); n_shared: int (C, C) (marker, frame) observations
        shared by a and b.
    """
    s = check_shape(positions, "F C M 3", "positions")
    check_shape(visible, "F C M", "visible", s)
    C = s["C"]
    x = positions.permute(1, 0, 2, 3).reshape(C, -1, 3)  # (C, N, 3)
    v = visible.permute(1, 0, 2).reshape(C, -1).to(positions.dtype)  # (C, N)
    x = torch.where(v[..., None] > 0, x, torch.zeros_like(x))
    sw = v @ v.T  # (C, C): Σ_n v_a v_b
    sp = torch.einsum("an,bn,ani->abi", v, v, x)  # Σ w p_a
    sq = torch.einsum("an,bn,bni->abi", v, v, x)  # Σ w p_b
    spq = torch.einsum("ani,bnj->abij", x * v[..., None], x * v[..., None])  # v is 0/1, so v_a v_b == v_a^2 v_b^2
    R, T, ok = _kabsch_from_moments(sw, sp, sq, spq, min_points)
    return R, T, ok, sw.round().long()


@dataclass
class Intercalibration:
    """Extrinsics of every camera to the reference.

    Attributes:
        R: (C, 3, 3), T: (C, 3): ``P_ref = R @ p − T`` (NaN where not reachable).
        ok: bool (C,) camera reached (directly or through the graph).
        path: for each camera, the camera indices from it to the reference.
        n_shared: int (C, C) shared observations of each pair.
    """

    R: torch.Tensor
    T: torch.Tensor
    ok: torch.Tensor
    path: list[list[int]]
    n_shared: torch.Tensor


def intercalibrate(
    positions: torch.Tensor, visible: torch.Tensor, reference: int, min_shared: int = 12
) -> Intercalibration:
    """Extrinsics of all cameras to the reference from a rigid object (SPEC §4.4).

    Every pair is fitted at once (:func:`pairwise_kabsch`); each camera then
    takes the path to the reference through the camera graph that minimises
    ``Σ 1 / n_shared`` over its edges (a direct view shared with the
    reference usually wins; cameras that never share one are chained), and
    composes the pairwise transforms along it.

    Args:
        positions: (F, C, M, 3) marker centres in each camera (mm, already
            rescaled by the camera's size factor).
        visible: bool (F, C, M).
        reference: index of the reference camera.
        min_shared: an edge needs at least this many shared observations.

    Returns:
        :class:`Intercalibration`; unreachable cameras get NaN and ``ok = False``.
    """
    s = check_shape(positions, "F C M 3", "positions")
    C = s["C"]
    if not 0 <= reference < C:
        raise InputError(f"intercalibrate: reference index {reference} out of range for {C} cameras")
    Rp, Tp, okp, n = pairwise_kabsch(positions, visible)
    usable = (okp & (n >= min_shared)).cpu().numpy()
    n_np = n.cpu().numpy()
    # Dijkstra from the reference over the (tiny) camera graph
    cost = [float("inf")] * C
    nxt = [-1] * C  # next camera towards the reference
    cost[reference] = 0.0
    heap = [(0.0, reference)]
    while heap:
        c, b = heapq.heappop(heap)
        if c > cost[b]:
            continue
        for a in range(C):
            if a != b and usable[a, b]:
                ca = c + 1.0 / n_np[a, b]
                if ca < cost[a]:
                    cost[a], nxt[a] = ca, b
                    heapq.heappush(heap, (ca, a))
    dt, dev = positions.dtype, positions.device
    R = torch.full((C, 3, 3), float("nan"), dtype=dt, device=dev)
    T = torch.full((C, 3), float("nan"), dtype=dt, device=dev)
    ok = torch.zeros(C, dtype=torch.bool, device=dev)
    paths: list[list[int]] = []
    for a in range(C):
        if a == reference:
            R[a], T[a], ok[a] = torch.eye(3, dtype=dt, device=dev), 0.0, True
            paths.append([a])
            continue
        if nxt[a] < 0:
            paths.append([])
            continue
        path = [a]
        while path[-1] != reference:
            path.append(nxt[path[-1]])
        # compose p_ref = R_k (... (R_1 p - T_1) ...) - T_k along the path
        Ra = torch.eye(3, dtype=dt, device=dev)
        Ta = torch.zeros(3, dtype=dt, device=dev)
        for u, v in zip(path[:-1], path[1:]):
            Ra, Ta = Rp[u, v] @ Ra, Rp[u, v] @ Ta + Tp[u, v]
        R[a], T[a], ok[a] = Ra, Ta, True
        paths.append(path)
    return Intercalibration(R, T, ok, paths, n)


def to_reference(p: torch.Tensor, R: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Camera coordinates → reference coordinates, ``R p − T`` (SPEC Eq. 2).

    Args:
        p: (F, C, M, 3) points per camera.
        R: (C, 3, 3), T: (C, 3).

    Returns:
        (F, C, M, 3).
    """
    s = check_shape(p, "F C M 3", "p")
    check_shape(R, "C 3 3", "R", s)
    return torch.einsum("cij,fcmj->fcmi", R, p) - T[None, :, None, :]


def _rotation_angle_deg(Ra: torch.Tensor, Rb: torch.Tensor) -> torch.Tensor:
    """Angle (deg) of Raᵀ Rb, for (..., 3, 3) inputs."""
    tr = (Ra * Rb).sum((-1, -2))
    return torch.rad2deg(torch.arccos(((tr - 1.0) / 2.0).clamp(-1.0, 1.0)))


def registration_residuals(
    positions: torch.Tensor,
    visible: torch.Tensor,
    R: torch.Tensor,
    T: torch.Tensor,
    reference: int,
    rotations: torch.Tensor | None = None,
) -> list[dict[str, float]]:
    """Per-camera residuals of the registration, like the paper's Table 2.

    For every (marker, frame) seen by camera j and the reference: the
    distance ‖(R_j p_j − T_j) − p_ref‖ (mm) and, when ``rotations`` are
    given, the angle between ``R_j R_marker,j`` and ``R_marker,ref`` (deg).

    Args:
        positions: (F, C, M, 3) size-scaled marker positions per camera.
        visible: bool (F, C, M).
        R, T: (C, 3, 3), (C, 3) extrinsics.
        reference: reference camera index.
        rotations: optional (F, C, M, 3, 3) selected marker→camera rotations.

    Returns:
        One dict per camera: ``n``, ``mean_mm``, ``sd_mm``, ``mean_deg``,
        ``sd_deg`` (NaN where nothing is shared).
    """
    check_shape(positions, "F C M 3", "positions")
    P = to_reference(positions, R, T)
    both = visible & visible[:, reference : reference + 1]
    d = torch.linalg.norm(P - P[:, reference : reference + 1], dim=-1)
    if rotations is not None:
        Rr = torch.einsum("cij,fcmjk->fcmik", R, rotations)
        ang = _rotation_angle_deg(Rr, Rr[:, reference : reference + 1])
    out = []
    for j in range(positions.shape[1]):
        m = both[:, j]
        dj = d[:, j][m]
        row = {"n": int(m.sum()), "mean_mm": _f(dj.mean()), "sd_mm": _sd(dj)}
        if rotations is not None:
            aj = ang[:, j][m]
            aj = aj[torch.isfinite(aj)]
            row.update(mean_deg=_f(aj.mean()), sd_deg=_sd(aj))
        out.append(row)
    return out


def _f(x: torch.Tensor) -> float:
    return float(x) if x.numel() else float("nan")


def _sd(x: torch.Tensor) -> float:
    """Sample SD of a 1-D tensor; NaN (without torch's warning) for fewer than 2 values."""
    return float(x.std()) if x.numel() > 1 else float("nan")


def select_board_solutions(R: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """Pick, for every board marker, the solution that agrees with the board.

    All markers of a flat board share one orientation, so in each (frame,
    camera) the board normal is the mean of the markers' best-solution
    normals; each marker takes the solution whose normal is closer to it.

    Args:
        R: (F, C, M, 2, 3, 3) both solutions.
        visible: bool (F, C, M).

    Returns:
        int (F, C, M) chosen u (0 where not visible).
    """
    s = check_shape(R, "F C M 2 3 3", "R")
    check_shape(visible, "F C M", "visible", s)
    z = R[..., :, 2]  # (F, C, M, 2, 3) normals
    z0 = torch.where(visible[..., None], z[..., 0, :], torch.zeros_like(z[..., 0, :]))
    board_n = z0.sum(2, keepdim=True)  # (F, C, 1, 3)
    score = (z * board_n[..., None, :]).sum(-1)  # (F, C, M, 2)
    return torch.where(visible & (score[..., 1] > score[..., 0]), 1, 0)


def board_distance_spread(
    t: torch.Tensor, visible: torch.Tensor, pairs: torch.Tensor, spacing_mm: float,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """How well the detections fit a rigid board: the spread of adjacent-marker distances.

    Args:
        t: float (F, C, M, 3) marker positions in each camera (mm).
        visible: bool (F, C, M).
        pairs: int (P, 2) indices of horizontally adjacent board markers (into M).
        spacing_mm: their true centre distance.

    Returns:
        ``(ratio, spread, n)``: float (C,) each camera's median distance / spacing (NaN
        without a pair seen), the median of |distance / its camera's median − 1| over
        every pair seen in every view (a board: a few per cent; NaN when none), and the
        number of pair observations.
    """
    P = pairs.reshape(-1, 2).to(t.device)
    a, b = P[:, 0], P[:, 1]
    d = (t[:, :, a] - t[:, :, b]).norm(dim=-1)                         # (F, C, P)
    v = visible[:, :, a] & visible[:, :, b]
    r = torch.where(v, d / spacing_mm, torch.full_like(d, float("nan")))
    C = t.shape[1]
    ratio = torch.nanmedian(r.transpose(0, 1).reshape(C, -1), dim=1).values if r.numel() else \
        torch.full((C,), float("nan"), dtype=t.dtype, device=t.device)
    dev = (r / ratio[None, :, None] - 1.0).abs()
    spread = torch.nanmedian(dev.reshape(-1)) if dev.numel() else torch.tensor(float("nan"))
    return ratio, spread, int(v.sum())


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
        report: per-camera factor, residuals (n, mean ± SD mm and deg), path,
        and warnings.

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

    rt = rig.tensors(det.camera_names, device=device, source="rig")
    corners = torch.as_tensor(det.corners[:, :, keep], device=device)
    # planar poses at the board markers' true side: the factor is then apparent / true side (module doc)
    s_board = board.marker_mm * board.true_spacing_mm / (2.0 * board.square_mm)
    sol = solve_marker_poses(corners, rt.K, rt.dist, s_board)
    u = select_board_solutions(sol.R, sol.visible)
    t = torch.take_along_dim(sol.t, u[..., None, None], dim=3)[..., 0, :]
    Rsel = torch.take_along_dim(sol.R, u[..., None, None, None], dim=3)[..., 0, :, :]
    warn: list[str] = []
    C = len(det.camera_names)
    n_vis = sol.visible.sum((0, 2)).cpu()
    causes = (f"likely causes: the board's dictionary ({board.dictionary}) or squares ({board.squares_x}x"
              f"{board.squares_y}) differ from the printed board's, a board printed with OpenCV < 4.6 needs "
              "legacy: true, or the board was out of view")
    if int(n_vis.sum()) == 0:
        raise InputError(f"{where}: no camera saw the board in any of {det.shape[0]} frames ({causes}; {spec})")
    for j in range(C):
        if n_vis[j] == 0:
            warn.append(f"{cam(det.camera_names[j])} never saw the board: no size factor, no extrinsics "
                        f"({causes})")
    pairs_t = torch.as_tensor(pairs, dtype=torch.long).reshape(-1, 2)
    ratio, spread, n_obs = board_distance_spread(t, sol.visible, pairs_t, board.true_spacing_mm)
    if n_obs >= 20 and float(spread) > BOARD_MAX_DISTANCE_SPREAD:
        have = np.asarray(det.marker_ids).reshape(-1)
        raise InputError(
            f"{where}: the detections do not fit the board's geometry: the distances between adjacent board "
            f"markers vary by a median {100 * float(spread):.0f} % over {n_obs} observations (a board gives a few "
            f"per cent; refused above {100 * BOARD_MAX_DISTANCE_SPREAD:.0f} %). Are these hand detections (they "
            f"hold marker IDs {int(have.min())}..{int(have.max())}; the board's are {int(ids.min())}.."
            f"{int(ids.max())}), or is the {spec} wrong?")
    if estimate_sizes:
        factor, n_pairs = marker_size_factors(t, sol.visible, pairs_t, board.true_spacing_mm)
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
                warn.append(f"{cam(det.camera_names[j])} saw no pair of adjacent board markers: size factor "
                            "left at the rig's value")
        factor = torch.where(torch.isfinite(factor), factor, rt.size_factor)
    else:
        factor = rt.size_factor
        n_pairs = torch.zeros(C, dtype=torch.long)
    positions = t * factor[None, :, None, None]
    ic = intercalibrate(positions, sol.visible, rt.reference, min_shared=min_shared)
    res = registration_residuals(positions, sol.visible, torch.nan_to_num(ic.R), torch.nan_to_num(ic.T), rt.reference,
                                 Rsel)
    cams: dict[str, CameraModel] = {}
    report_cams: dict[str, Any] = {}
    for j, name in enumerate(det.camera_names):
        c = rig.cameras[name]
        okj = bool(ic.ok[j])
        if not okj and n_vis[j] > 0:
            warn.append(f"{cam(name)} shares too few board views with any registered camera "
                        f"(needs {min_shared}): left without extrinsics")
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
    for w in warn:
        warnings.warn(w, stacklevel=2)
    for name in rig.cameras:  # cameras of the rig that the board video lacks stay as they were
        cams.setdefault(name, rig.cameras[name])
    new = Rig(reference_camera=rig.reference_camera, marker_size_mm=rig.marker_size_mm, cameras=cams,
              extra=dict(rig.extra))
    report = {"cameras": report_cams, "warnings": warn, "n_frames": int(det.shape[0]),
              "true_spacing_mm": board.true_spacing_mm, "n_shared": ic.n_shared.cpu().tolist(),
              "distance_spread": float(spread), "distance_pair_observations": n_obs}
    new.extra["intercalibration"] = {k: {kk: vv for kk, vv in v.items() if kk in ("size_factor", "residuals", "path")}
                                     for k, v in report_cams.items()}
    return new, report


def board_registration_residuals(det: Detections, rig: Rig, board: BoardSpec,
                                 min_markers: int = 6) -> list[dict[str, float]]:
    """Registration residuals of a rig from whole-board poses (a sharper Table 2).

    Like :func:`registration_residuals`, but each camera's view of the board is
    one planar pose fitted to the centres of all markers it sees (homography of
    the undistorted marker centres against the board's true centres) instead of
    one pose per marker: the centres (the intersection of the undistorted
    corners' diagonals, exactly the projected centre of a square) do not depend
    on the marker-size factor (a marker shrunk about its centre keeps it), and a pose from 6–40 points
    spread over the board has a fraction of a single 9 mm marker's depth noise
    and view-dependent bias, which the closed-form Kabsch fit absorbs into the
    extrinsics. So these residuals measure the extrinsics themselves.

    For every frame where camera j and the reference both have a board pose:
    the mean distance (mm) between the board's marker centres mapped to the
    reference by the two, and the angle (deg) between the two board rotations.

    Args:
        det: board detections; rig: extrinsics (cameras without get NaN rows).
        board: the board (true spacing from ``spacing_mm``).
        min_markers: markers a view needs for a board pose.

    Returns:
        One dict per camera of ``det``: ``n`` frames, ``mean_mm``, ``sd_mm``,
        ``mean_deg``, ``sd_deg`` (the reference: NaN).
    """
    from .ba.api import planar_poses
    from .geometry.camera import undistort_to_normalized

    ids = board.marker_ids
    slot = {int(m): i for i, m in enumerate(det.marker_ids)}
    keep = [k for k, m in enumerate(ids) if int(m) in slot]
    names = list(det.camera_names)
    rt = rig.tensors(names, source="rig")
    corners = np.asarray(det.corners, np.float64)[:, :, [slot[int(ids[k])] for k in keep]]
    F, C, M = corners.shape[:3]
    px = torch.as_tensor(np.moveaxis(corners, 1, 0).reshape(C, -1, 2))
    xy = undistort_to_normalized(px, rt.K.to(px.dtype), rt.dist.to(px.dtype)).numpy()
    q = np.concatenate([xy.reshape(C, F, M, 4, 2), np.ones((C, F, M, 4, 1))], -1)
    c3 = np.cross(np.cross(q[..., 0, :], q[..., 2, :]), np.cross(q[..., 1, :], q[..., 3, :]))
    ctr = np.moveaxis(c3[..., :2] / c3[..., 2:], 0, 1)   # (F, C, M, 2): diagonals' intersection = projected centre
    scale = board.true_spacing_mm / (2.0 * board.square_mm)
    X = board.marker_centres()[keep] * scale                                # (M, 3), z = 0
    vis = np.isfinite(ctr).all(-1)
    R, t = planar_poses(ctr.reshape(F * C, M, 2), X[:, :2], vis.reshape(F * C, M).astype(np.float64))
    ok = (vis.sum(-1) >= min_markers).reshape(-1) & np.isfinite(R).all((-1, -2)) & np.isfinite(t).all(-1)
    R, t = R.reshape(F, C, 3, 3), t.reshape(F, C, 3)
    ok = ok.reshape(F, C) & rt.has_extrinsics.numpy()[None, :]
    Rr = np.einsum("cij,fcjk->fcik", rt.R.numpy(), np.nan_to_num(R))       # board → reference
    P = np.einsum("fcij,mj->fcmi", Rr, X) + (np.einsum("cij,fcj->fci", rt.R.numpy(), np.nan_to_num(t))
                                              - rt.T.numpy()[None])[:, :, None]
    ref = rt.reference
    both = ok & ok[:, ref:ref + 1]
    d = np.linalg.norm(P - P[:, ref:ref + 1], axis=-1).mean(-1)            # (F, C)
    tr = np.einsum("fcij,fij->fc", Rr, Rr[:, ref])
    ang = np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))
    out = []
    for j in range(C):
        m = both[:, j] if j != ref else np.zeros(F, bool)
        dj, aj = d[m, j], ang[m, j]
        nan = float("nan")
        out.append({"n": int(m.sum()), "mean_mm": float(dj.mean()) if dj.size else nan,
                    "sd_mm": float(dj.std()) if dj.size else nan,
                    "mean_deg": float(aj.mean()) if aj.size else nan, "sd_deg": float(aj.std()) if aj.size else nan})
    return out
