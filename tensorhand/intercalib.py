"""Marker size per camera and intercalibration (SPEC §4.3–§4.4).

Pure tensor maths over the (frame, camera, marker) block of a rigid
multi-marker object (the ChArUco board): the closed-form size factor, a
batched weighted Kabsch fit for every camera pair at once
(:func:`tensorhand.geometry.rotations.kabsch_from_moments`), and chaining
through the camera graph (:func:`tensorhand.geometry.camera_graph.camera_paths`)
for cameras that never share a view with the reference. No rig, detections or files here: the board stage that strings
them together for a board session is
:func:`tensorhand.pipeline.calibration.calibrate_rig_from_board`.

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

import math
from dataclasses import dataclass

import torch

from ._checks import check_shape
from .geometry.camera_graph import camera_paths
from .geometry.rotations import kabsch_from_moments
from .errors import InputError

__all__ = [
    "marker_size_factors",
    "hand_size_factors",
    "pairwise_kabsch",
    "Intercalibration",
    "intercalibrate",
    "to_reference",
    "registration_residuals",
    "select_board_solutions",
    "board_distance_spread",
]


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


def hand_size_factors(
    t: torch.Tensor, visible: torch.Tensor, R: torch.Tensor, T: torch.Tensor, registered: torch.Tensor,
    min_angle_deg: float = 10.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-camera size factor from a multi-camera session of single markers (e.g. the hand), given the rig.

    The direction of a PnP translation does not depend on the assumed side, only its length does (linearly).
    For camera j and each (frame, marker) it sees, the marker centre is triangulated from the rays of the other
    registered cameras that see it (least squares over the rays' perpendicular distances; with one other camera,
    camera j's own ray is added — the depth along j's ray then comes from the other ray). The ratio of the
    distance from camera j's centre to that point along its ray to ``|t_j|`` is camera j's apparent side over
    ``s``; ``σ_j`` is its median (robust to the few wrong detections). This measures the size factor in the
    session it is used on, with the corners' bias there, and needs no board (SPEC §4.3's factor from a board
    carries the board's own corner bias and, for a camera that saw little of the board, its noise).

    Args:
        t: (F, C, M, 3) marker centres in camera coordinates from PnP at side ``s`` (any length unit; either
            IPPE solution: their translations nearly agree).
        visible: bool (F, C, M).
        R, T: (C, 3, 3), (C, 3) extrinsics, ``P_ref = R @ p − T`` (mm).
        registered: bool (C,) cameras with extrinsics (the others neither contribute rays nor get a factor).
        min_angle_deg: a triangulation is used only where its rays span at least about this angle
            (the smallest eigenvalue of the summed ray projectors ≥ ``sin²(angle) / 2``).

    Returns:
        factor: (C,) σ_j, the side camera j's corners describe over the side ``s`` that ``t`` was solved at
            (``t`` and the rig in the same unit), NaN without observations;
        n: int (C,) observations behind each median;
        spread: (C,) half the inter-quartile range of the per-observation ratios (≈ 0.67 SD), NaN without.
    """
    s = check_shape(t, "F C M 3", "t")
    check_shape(visible, "F C M", "visible", s)
    check_shape(R, "C 3 3", "R", s)
    check_shape(T, "C 3", "T", s)
    check_shape(registered, "C", "registered", s)
    t = t.to(torch.float64)
    R, T = R.to(t), T.to(t)
    vis = visible & registered.to(visible.device)[None, :, None] & torch.isfinite(t).all(-1)
    o = -T                                                                # (C, 3) camera centres in the RCS
    d = torch.einsum("cij,fcmj->fcmi", R, torch.nan_to_num(t))
    d = d / torch.linalg.norm(d, dim=-1, keepdim=True).clamp(min=1e-12)   # (F, C, M, 3) unit rays in the RCS
    eye = torch.eye(3, dtype=t.dtype, device=t.device)
    A = torch.where(vis[..., None, None], eye - d[..., :, None] * d[..., None, :], torch.zeros((), dtype=t.dtype,
                                                                                              device=t.device))
    b = torch.einsum("fcmij,cj->fcmi", A, o)
    n_vis = vis.sum(1, keepdim=True)                                      # (F, 1, M)
    n_oth = n_vis - vis.long()                                            # (F, C, M) other cameras seeing it
    own = (n_oth == 1)[..., None, None]
    Ao = A.sum(1, keepdim=True) - torch.where(own, torch.zeros_like(A), A)  # others' rays (+ j's own with one)
    bo = b.sum(1, keepdim=True) - torch.where(own[..., 0], torch.zeros_like(b), b)
    cond = torch.linalg.eigvalsh(Ao)[..., 0]
    ok = vis & (n_oth >= 1) & (cond > math.sin(math.radians(min_angle_deg)) ** 2 / 2)
    P = torch.linalg.solve(torch.where(ok[..., None, None], Ao, eye), torch.where(ok[..., None], bo,
                                                                                  torch.zeros_like(bo)))
    ratio = ((P - o[None, :, None]) * d).sum(-1) / torch.linalg.norm(torch.nan_to_num(t), dim=-1).clamp(min=1e-12)
    r = torch.where(ok, ratio, torch.full_like(ratio, float("nan"))).permute(1, 0, 2).reshape(s["C"], -1)
    n = ok.sum((0, 2))
    q = torch.nanquantile(r, torch.tensor([0.25, 0.5, 0.75], dtype=r.dtype, device=r.device), dim=1)  # (3, C)
    return q[1], n, 0.5 * (q[2] - q[0])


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
    R, T, ok = kabsch_from_moments(sw, sp, sq, spq, min_points)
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

    Examples:
        Camera 1 sees the reference's points through ``P_ref = R p − T``:

        >>> import torch
        >>> P = 50.0 * torch.randn(20, 1, 6, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> R = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
        >>> T = torch.tensor([10.0, 0.0, -5.0], dtype=torch.float64)
        >>> p1 = (P + T) @ R  # p = Rᵀ (P_ref + T), row vectors
        >>> ic = intercalibrate(torch.cat([P, p1], 1), torch.ones(20, 2, 6, dtype=torch.bool), reference=0)
        >>> bool(torch.allclose(ic.R[1], R)), [round(v, 6) + 0.0 for v in ic.T[1].tolist()], ic.path
        (True, [10.0, 0.0, -5.0], [[0], [1, 0]])
    """
    s = check_shape(positions, "F C M 3", "positions")
    C = s["C"]
    if not 0 <= reference < C:
        raise InputError(f"intercalibrate: reference index {reference} out of range for {C} cameras")
    Rp, Tp, okp, n = pairwise_kabsch(positions, visible)
    usable = (okp & (n >= min_shared)).cpu().numpy()
    n_np = n.cpu().numpy()
    graph = camera_paths(usable, n_np, reference)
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
        path = graph[a]
        if not path:
            paths.append([])
            continue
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
