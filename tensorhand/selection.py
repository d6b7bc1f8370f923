"""Selection between the two planar-pose solutions (SPEC §4.5), vectorised.

* :func:`select_across_cameras` — Algorithm 1: a marker seen by n ≥ 2
  registered cameras; each camera j₀ takes the u of the pair (its u, another
  camera's v) with the smallest angle between their normals in the reference
  frame. One masked tensor op over (frame, marker, j₀, u, j, v).
* :func:`select_along_time` — Algorithm 2: an undecided entry takes the u
  whose normal is closest in angle (smallest mean angle) to the decided
  normals of the same marker in the same camera within ±δ frames; iterated
  to a fixed point.
* :func:`select_from_predicted` — beyond the paper (SPEC §8): an entry still
  undecided takes the solution closer to a rotation predicted for it by
  other evidence (the multi-view fused segment pose, :mod:`tensorhand.fused`).
* :func:`apply_overrides` — the paper's manual step (rows of
  :func:`tensorhand.io.overrides.load_overrides`).
* :func:`selection_report` — counts per stage and undecided ranges.

Convention: ``choice`` is int8 (F, C, M): 0 or 1 = the selected solution u
(u = 0 is the lower-reprojection-error solution), −1 = undecided or not
visible. ``decided_by`` is int8 (F, C, M): 0 none, 1 Algorithm 1,
2 Algorithm 2, 3 manual override, 4 predicted (fused segment pose).

Algorithm 2 update order: every iteration decides, at once, all undecided
entries that have a decided neighbour in their window *at the start of the
iteration* (Jacobi order); entries decided in one iteration serve as
references from the next. The result does not depend on frame order.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch

from ._checks import check_shape
from ._compile import CompiledOrEager
from .errors import InputError
from .io.overrides import Override

__all__ = [
    "STAGE_NONE", "STAGE_ACROSS", "STAGE_TIME", "STAGE_OVERRIDE", "STAGE_PREDICTED",
    "normals_in_reference",
    "select_across_cameras",
    "across_cameras_from_normals",
    "select_along_time",
    "select_from_predicted",
    "apply_overrides",
    "selection_report",
]

STAGE_NONE, STAGE_ACROSS, STAGE_TIME, STAGE_OVERRIDE, STAGE_PREDICTED = 0, 1, 2, 3, 4


def normals_in_reference(normals: torch.Tensor, R_cam: torch.Tensor) -> torch.Tensor:
    """Candidate normals in the reference frame, ``OZ = R_j · oz`` (SPEC §4.5).

    Args:
        normals: (F, C, M, 2, 3) both solutions' z-axes in their cameras' frames (``R[..., :, 2]`` of the
            marker→camera rotations).
        R_cam: (C, 3, 3) camera→reference rotations.

    Returns:
        (F, C, M, 2, 3) unit normals (z-axes) in the reference frame.
    """
    s = check_shape(normals, "F C M 2 3", "normals")
    check_shape(R_cam, "C 3 3", "R_cam", s)
    return torch.einsum("cij,fcmuj->fcmui", R_cam.to(normals.dtype), normals)


def select_across_cameras(
    normals: torch.Tensor, visible: torch.Tensor, registered: torch.Tensor | None = None
) -> torch.Tensor:
    """Algorithm 1 (across cameras).

    Args:
        normals: (F, C, M, 2, 3) candidate normals in the reference frame.
        visible: bool (F, C, M).
        registered: bool (C,) cameras with extrinsics (others take no part).

    Returns:
        int8 (F, C, M) choice, −1 where the marker is seen by fewer than two
        registered cameras (the set K2 of the paper) or not visible.
        Ties (identical solutions) go to u = 0.

    Examples:
        Two cameras see one marker whose true normal is z; camera 0's better-reprojecting solution (u = 0)
        is the flipped one, camera 1's is right. Each camera keeps the solution closest to the other's:

        >>> import torch
        >>> n = torch.tensor([[[0.6, 0.0, 0.8], [0.0, 0.0, 1.0]],       # camera 0: u = 0, u = 1
        ...                   [[0.0, 0.1, 0.995], [-0.6, 0.0, 0.8]]])   # camera 1
        >>> select_across_cameras(n[None, :, None], torch.ones(1, 2, 1, dtype=torch.bool)).tolist()
        [[[1], [0]]]
    """
    s = check_shape(normals, "F C M 2 3", "normals")
    check_shape(visible, "F C M", "visible", s)
    C = s["C"]
    vis = visible if registered is None else visible & registered.to(visible.device)[None, :, None]
    # only (frame, marker) pairs seen by >= 2 registered cameras take part (the paper's K1)
    f, m = (vis.sum(1) >= 2).nonzero(as_tuple=True)
    X = normals[f, :, m]  # (P, C, 2, 3)
    V = vis[f, :, m]  # (P, C)
    P = X.shape[0]
    # Gram matrix of all candidate normals of a (frame, marker): rows (a, u), columns (b, v), one batched matmul
    X = X.reshape(P, 2 * C, 3)
    G = torch.bmm(X, X.transpose(1, 2))  # (P, 2C, 2C)
    col_vis = V.repeat_interleave(2, dim=-1)[:, None, :]  # (P, 1, 2C): camera b sees it
    other = ~torch.eye(C, dtype=torch.bool, device=vis.device).repeat_interleave(2, 0).repeat_interleave(2, 1)  # b != a
    G = G.masked_fill(~(col_vis & other) | torch.isnan(G), -torch.inf)
    best = G.amax(-1).reshape(P, C, 2)  # smallest angle per (a, u)
    ch = torch.where(V, (best[..., 1] > best[..., 0]).to(torch.int8), torch.tensor(-1, dtype=torch.int8,
                                                                                   device=vis.device))
    choice = torch.full(vis.shape, -1, dtype=torch.int8, device=vis.device)
    choice[f, :, m] = ch
    return choice


def _across_cameras_dense(normals: torch.Tensor, R_cam: torch.Tensor, visible: torch.Tensor,
                          registered: torch.Tensor) -> torch.Tensor:
    """Algorithm 1 from camera-frame normals over every (frame, marker), written for ``torch.compile``.

    Same result as ``select_across_cameras(<normals in the reference frame>, visible, registered)``. The
    camera and solution axes are unrolled into 2·C separate (F, M) planes *at trace time* (the Python loops
    run once, while compiling), so that the kernel is one elementwise loop over (frame, marker) with every
    dot product and running maximum in registers instead of a max-reduction over a (F, 2C, 2C, M) table
    (docs/DESIGN.md, "Selection"). In eager mode it would be 2C·2(C−1) separate tensor ops: use the
    Gram-matrix pair there.
    """
    F, C, M = visible.shape
    v = visible & registered[None, :, None]  # (F, C, M)
    cand = []  # per candidate k = (camera, u): its reference-frame normal (3 planes (F, M)) and usability
    for c in range(C):
        for u in range(2):
            n = normals[:, c, :, u, :]  # (F, M, 3)
            x = [R_cam[c, i, 0] * n[..., 0] + R_cam[c, i, 1] * n[..., 1] + R_cam[c, i, 2] * n[..., 2]
                 for i in range(3)]
            cand.append((x, v[:, c] & ~torch.isnan(x[0] + x[1] + x[2])))  # a visible entry can have a NaN pose
    k1 = v.sum(1) >= 2  # the paper's K1: seen by >= 2 registered cameras
    out = []
    for c in range(C):
        best = []  # per u: largest cosine to any usable candidate of another camera (smallest angle)
        for u in range(2):
            xa = cand[2 * c + u][0]
            dots = [torch.where(ok, xa[0] * xb[0] + xa[1] * xb[1] + xa[2] * xb[2], -torch.inf)
                    for k, (xb, ok) in enumerate(cand) if k // 2 != c]
            b = dots[0]
            for d in dots[1:]:
                b = torch.maximum(b, d)
            best.append(b)
        out.append(torch.where(v[:, c] & k1, (best[1] > best[0]).to(torch.int8),
                               torch.full_like(k1, -1, dtype=torch.int8)))
    return torch.stack(out, 1)


def _across_cameras_eager(normals: torch.Tensor, R_cam: torch.Tensor, visible: torch.Tensor,
                          registered: torch.Tensor) -> torch.Tensor:
    return select_across_cameras(normals_in_reference(normals, R_cam), visible, registered)


# one fused loop needs more nodes than inductor's default max_fusion_size (64) allows
_ACROSS_KERNEL = CompiledOrEager(_across_cameras_dense, "Algorithm 1", fallback=_across_cameras_eager,
                               options={"max_fusion_size": 4096})


def across_cameras_from_normals(
    normals: torch.Tensor, R_cam: torch.Tensor, visible: torch.Tensor, registered: torch.Tensor,
    compile: bool = False,
) -> torch.Tensor:
    """Algorithm 1 from both solutions' normals in their cameras' frames (the engine's entry point).

    Args:
        normals: (F, C, M, 2, 3) z-axes of both marker→camera solutions, camera frames (``R[..., :, 2]``).
        R_cam: (C, 3, 3) camera→reference rotations.
        visible: bool (F, C, M).
        registered: bool (C,).
        compile: one fused kernel over all (frame, marker) pairs through
            ``torch.compile`` (no temporaries); otherwise the normals are
            rotated to the reference frame and :func:`select_across_cameras`
            runs on them.

    Returns:
        int8 (F, C, M) choice as :func:`select_across_cameras`.
    """
    s = check_shape(normals, "F C M 2 3", "normals")
    check_shape(R_cam, "C 3 3", "R_cam", s)
    check_shape(visible, "F C M", "visible", s)
    args = (normals, R_cam.to(normals.dtype), visible, registered.to(visible.device))
    return _ACROSS_KERNEL(*args) if compile else _across_cameras_eager(*args)


def select_along_time(
    normals: torch.Tensor,
    visible: torch.Tensor,
    choice: torch.Tensor,
    delta: int = 15,
    max_iters: int = 100_000,
    batch: int = 8192,
) -> tuple[torch.Tensor, int]:
    """Algorithm 2 (along time), iterated to a fixed point.

    Args:
        normals: (F, C, M, 2, 3) candidate normals (any frame fixed per
            camera: the reference frame or the camera's own).
        visible: bool (F, C, M).
        choice: int8 (F, C, M) current choice (−1 undecided).
        delta: half window in frames (paper: 15 ≈ 0.5 s at 30 fps).
        max_iters: safety cap on the iterations.
        batch: entries processed per gather, sized so that the temporaries stay in cache
            (docs/DESIGN.md, "Selection").

    Returns:
        (new choice, number of iterations that changed something).
    """
    s = check_shape(normals, "F C M 2 3", "normals")
    check_shape(visible, "F C M", "visible", s)
    check_shape(choice, "F C M", "choice", s)
    F = s["F"]
    choice = choice.clone()
    dev = normals.device
    offsets = torch.arange(-delta, delta + 1, device=dev)
    C, M = s["C"], s["M"]
    # only entries undecided at the start can change: iterate on that (usually small) set, not the whole block
    todo = (visible & (choice < 0)).reshape(-1).nonzero()[:, 0]  # linear indices (f·C + c)·M + m
    flat_n = normals.flatten(0, 2)  # (F·C·M, 2, 3)
    flat_ch = choice.view(-1)
    step = offsets * (C * M)  # window offsets in linear index
    iters = 0
    for _ in range(max_iters):
        if todo.shape[0] == 0:
            break
        has_ref = torch.empty(todo.shape[0], dtype=torch.bool, device=dev)
        new_u = torch.empty(todo.shape[0], dtype=torch.int8, device=dev)
        for b0 in range(0, todo.shape[0], batch):  # bounded memory; not a loop over frames/markers
            lin = todo[b0 : b0 + batch]
            f = lin // (C * M)
            fw = f[:, None] + offsets[None, :]  # (n, W)
            inside = (fw >= 0) & (fw < F)
            lw = torch.where(inside, lin[:, None] + step[None, :], lin[:, None])
            chw = flat_ch[lw]  # Jacobi order: the choices at the start of this iteration
            ok = inside & (chw >= 0)
            has = ok.any(-1)
            has_ref[b0 : b0 + batch] = has
            # the angles only for the entries that have a decided reference in their window
            k = has.nonzero()[:, 0]
            lw, chw, ok = lw[k], chw[k], ok[k]
            ref = flat_n[lw, chw.clamp(min=0).long()]  # (k, W, 3) decided normals
            cand_n = flat_n[lin[k]]  # (k, 2, 3)
            cosang = torch.einsum("nux,nwx->nuw", cand_n, ref).clamp(-1.0, 1.0)
            ang = torch.where(ok[:, None, :], torch.arccos(cosang), 0.0).sum(-1)  # (k, 2)
            new_u[b0 + k] = (ang[:, 1] < ang[:, 0]).to(torch.int8)
        if not bool(has_ref.any()):
            break
        iters += 1
        flat_ch[todo[has_ref]] = new_u[has_ref]
        todo = todo[~has_ref]
    return choice, iters


def select_from_predicted(
    R: torch.Tensor, R_pred: torch.Tensor, max_angle_deg: float = 30.0, min_margin_deg: float = 2.0,
) -> torch.Tensor:
    """Pick, per entry, the planar-pose solution closer to a predicted rotation.

    Algorithms 1 and 2 leave undecided the entries seen by one camera with no
    decided neighbour within ±δ frames. Where another estimate of the
    marker's rotation exists — the segment's fused pose from both markers in
    every camera (:mod:`tensorhand.fused`) mapped into this camera — the
    solution nearer to it is the right one unless both are far from it or
    nearly equally near (then the entry stays undecided).

    Args:
        R: (N, 2, 3, 3) both solutions of N entries (marker → camera).
        R_pred: (N, 3, 3) predicted marker → camera rotations; NaN where there is none.
        max_angle_deg: the nearer solution must be within this angle of the prediction.
        min_margin_deg: and nearer than the other by at least this much.

    Returns:
        int8 (N,): 0 or 1, −1 where the prediction is missing or does not decide.

    Convention: angles are geodesic (``arccos((tr(R_uᵀ R_pred) − 1) / 2)``), degrees.
    """
    s = check_shape(R, "N 2 3 3", "R")
    check_shape(R_pred, "N 3 3", "R_pred", s)
    tr = torch.einsum("nuij,nij->nu", R, R_pred.to(R.dtype))
    ang = torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1.0, 1.0)))  # (N, 2), NaN where R_pred is
    u = (ang[:, 1] < ang[:, 0]).to(torch.int8)
    best = torch.minimum(ang[:, 0], ang[:, 1])
    ok = (best <= max_angle_deg) & ((ang[:, 0] - ang[:, 1]).abs() >= min_margin_deg)  # False where NaN
    return torch.where(ok, u, torch.full_like(u, -1))


def apply_overrides(
    choice: torch.Tensor,
    visible: torch.Tensor,
    overrides: Sequence[Override],
    camera_names: Sequence[str],
    marker_ids: Sequence[int],
    source: str = "overrides",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Set the manual choices on top of the automatic ones.

    Returns:
        (new choice, bool (F, C, M) mask of overridden visible entries).
    """
    F = choice.shape[0]
    choice = choice.clone()
    mask = torch.zeros_like(visible)
    cams = {n: i for i, n in enumerate(camera_names)}
    slots = {int(m): i for i, m in enumerate(marker_ids)}
    for k, o in enumerate(overrides):  # one slice per CSV row
        if o.camera not in cams:
            raise InputError(f"{source}: row {k + 1}: camera {o.camera!r} is not in the detections ({list(cams)})")
        if o.marker not in slots:
            raise InputError(f"{source}: row {k + 1}: marker {o.marker} is not in the detections' marker_ids")
        if o.first_frame >= F:
            raise InputError(f"{source}: row {k + 1}: first_frame {o.first_frame} beyond the session's {F} frames")
        sl = (slice(o.first_frame, min(o.last_frame, F - 1) + 1), cams[o.camera], slots[o.marker])
        v = visible[sl]
        choice[sl] = torch.where(v, torch.tensor(o.u, dtype=choice.dtype, device=choice.device), choice[sl])
        mask[sl] = mask[sl] | v
    return choice, mask


def selection_report(
    visible: torch.Tensor,
    decided_by: torch.Tensor,
    camera_names: Sequence[str],
    marker_ids: Sequence[int],
    max_ranges: int = 10_000,
    **extra: Any,
) -> dict[str, Any]:
    """Counts per stage and the undecided (camera, marker, frame range) runs.

    A run is a maximal set of undecided visible entries of one marker in one
    camera with no decided visible entry between them (frames where the
    marker is not visible do not break a run).

    Args:
        visible: bool (F, C, M).
        decided_by: int8 (F, C, M) stage codes (see module docstring).

    Returns:
        JSON-ready dict.
    """
    s = check_shape(visible, "F C M", "visible")
    check_shape(decided_by, "F C M", "decided_by", s)
    F, C, M = s["F"], s["C"], s["M"]
    nvis = int(visible.sum())
    counts = {name: int((visible & (decided_by == code)).sum())
              for name, code in (("across_cameras", STAGE_ACROSS), ("along_time", STAGE_TIME),
                                 ("override", STAGE_OVERRIDE), ("predicted", STAGE_PREDICTED))}
    und = visible & (decided_by == STAGE_NONE)
    counts["undecided"] = int(und.sum())
    dec = visible & (decided_by != STAGE_NONE)
    cum = dec.to(torch.int32).cumsum(0, dtype=torch.int32)  # decided entries so far, per (c, m) (int32: half the table)
    f, c, m = und.nonzero().unbind(-1)
    key = (c * M + m) * (F + 1) + cum[f, c, m]
    uk, inv = torch.unique(key, return_inverse=True)
    first = torch.full((uk.numel(),), F, dtype=torch.long, device=f.device).scatter_reduce(0, inv, f, "amin")
    last = torch.full((uk.numel(),), -1, dtype=torch.long, device=f.device).scatter_reduce(0, inv, f, "amax")
    n = torch.zeros(uk.numel(), dtype=torch.long, device=f.device).scatter_add(0, inv, torch.ones_like(f))
    cm = uk // (F + 1)
    order = torch.argsort(n, descending=True)[:max_ranges]
    ranges = [
        {"camera": camera_names[int(cm[i] // M)], "marker": int(marker_ids[int(cm[i] % M)]),
         "first_frame": int(first[i]), "last_frame": int(last[i]), "n_entries": int(n[i])}
        for i in order.tolist()
    ]
    ranges.sort(key=lambda r: (r["camera"], r["marker"], r["first_frame"]))
    per_camera = {camera_names[j]: {"visible": int(visible[:, j].sum()), "undecided": int(und[:, j].sum())}
                  for j in range(C)}
    return {
        "n_visible": nvis,
        "decided": counts,
        "undecided_fraction": counts["undecided"] / nvis if nvis else 0.0,
        "per_camera": per_camera,
        "undecided_ranges": ranges,
        "undecided_ranges_total": int(uk.numel()),
        **extra,
    }
