"""The engine's fused stages over a whole session: marker offsets, fused fits in chunks, fused selection,
fused angles (SPEC §4 "fused"; the maths of one fit is :mod:`tensorhand.fused`).

- :func:`segment_offsets`: each segment's distal marker in its proximal marker's frame, from the session;
- :func:`fused_poses`: the robust multi-view segment poses of a block of frames, started from the selected
  IPPE solutions (only the (frame, segment) problems with observations are fitted);
- :func:`select_from_fused`: the entries Algorithms 1 and 2 leave undecided, decided from the fused poses
  (and the two-hypothesis fit where a segment has no decided entry);
- :func:`fused_angles`: the fused method's joint angles, reusing the selection stage's poses.

Frames are processed in chunks (bounded memory); no Python loop over frames, cameras or markers inside a
chunk. The options are :class:`tensorhand.engine.EngineOptions` (read through :class:`FusedStageOptions`, so
that this module does not import the engine).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Protocol

import numpy as np
import torch

from . import fused as FU
from . import segment_frame as SF
from ._compile import CompiledOrEager
from .errors import InputError
from .geometry.camera import undistort_to_normalized
from .layout import LayoutIndices
from .pose import _one_thread
from .selection import STAGE_NONE, STAGE_PREDICTED, STAGE_TIME, select_along_time, select_from_predicted
from .session_tensors import SessionTensors, _packed_rows, _selected_block

__all__ = ["segment_offsets", "fused_poses", "select_from_fused", "fused_angles"]


class FusedStageOptions(Protocol):
    """The :class:`tensorhand.engine.EngineOptions` fields the fused stages read."""

    chunk_frames: int
    compile: bool
    delta: int
    fused_chunk_frames: int
    fused_huber_px: float
    fused_iters: int
    offset_frames: int
    segment_frame: str


def segment_offsets(st: SessionTensors, idx: LayoutIndices, max_frames: int = 1024, chunk_frames: int = 2048,
                    iters: int = 3, huber_px: float = 1.0, compile: bool = False,
                    min_samples: int = 10) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each segment's distal marker in its proximal marker's frame, from the session (fixed: glued markers).

    Two stages, each robust (:func:`tensorhand.fused.marker_offsets`), over at most ``max_frames`` frames:

    1. per camera, the selected IPPE solutions of both markers (every camera that sees both decided; evenly
       spaced frames) — a start, and the fallback;
    2. each marker's own multi-view pose (its 4 corners in every registered camera, the same robust fit as
       the fused method, started from stage 1), in 8 evenly spaced blocks of frames: samples where both
       markers are fitted by ≥ 2 cameras, weighted by the inverse of their fits' rotation variances. A
       head-on single-camera IPPE rotation errs by several degrees; these do not. Segments with fewer than
       ``min_samples`` such samples keep stage 1.

    Returns:
        R_off (S, 3, 3), t_off (S, 3) mm, n_used int (S,) (samples behind the estimate).
    """
    dev = st.choice.device
    F = st.choice.shape[0]
    stride = max(1, -(-F // max(1, max_frames)))
    sp = torch.as_tensor(idx.seg_prox, device=dev)
    sd = torch.as_tensor(idx.seg_dist, device=dev)
    keep: list[tuple[torch.Tensor, ...]] = []
    step = max(stride, chunk_frames - chunk_frames % stride)  # a multiple of the stride
    for f0 in range(0, F, step):  # chunks of frames (bounded memory), each subsampled
        R, t, dec = _selected_block(st, f0, min(F, f0 + step))
        R, t, dec = R[::stride], t[::stride], dec[::stride]
        ok = (dec[:, :, sp] & dec[:, :, sd]).flatten(0, 1)
        keep.append((R[:, :, sp].flatten(0, 1), t[:, :, sp].flatten(0, 1), R[:, :, sd].flatten(0, 1),
                     t[:, :, sd].flatten(0, 1), ok))
    Rp, tp, Rd, td, ok = (torch.cat(x) for x in zip(*keep))
    R1, t1, n1 = FU.marker_offsets(Rp, tp, Rd, td, ok)
    # stage 2: multi-view single-marker fits in evenly spaced blocks of frames
    n_blocks = 8
    L = max(1, -(-min(F, max_frames) // n_blocks))
    starts = sorted(set(int(round(x)) for x in np.linspace(0, max(0, F - L), n_blocks))) if F > 0 else []
    fits = []
    for f0 in starts:  # a few blocks, not a loop over frames
        f1 = min(F, f0 + L)
        fits.append([_fit_segments(st, m, None, None, f0, f1, iters, huber_px, compile) for m in (sp, sd)])
    if not fits:
        return R1, t1, n1
    Pp = [f[0] for f in fits]
    Pd = [f[1] for f in fits]
    cat = lambda ps, a: torch.cat([getattr(p, a) for p in ps])  # noqa: E731
    two = (cat(Pp, "n_cameras") >= 2) & (cat(Pd, "n_cameras") >= 2)
    w = 1.0 / (torch.deg2rad(cat(Pp, "rot_std_deg")) ** 2 + torch.deg2rad(cat(Pd, "rot_std_deg")) ** 2)
    R2, t2, n2 = FU.marker_offsets(cat(Pp, "R"), cat(Pp, "t"), cat(Pd, "R"), cat(Pd, "t"), two, weight=w)
    use2 = (n2 >= min_samples) & torch.isfinite(R2).all(-1).all(-1) & torch.isfinite(t2).all(-1)
    return (torch.where(use2[:, None, None], R2, R1), torch.where(use2[:, None], t2, t1),
            torch.where(use2, n2, n1))


def _fit_segments(st: SessionTensors, prox: torch.Tensor, dist: torch.Tensor | None,
                  offsets: tuple[torch.Tensor, torch.Tensor] | None, f0: int, f1: int, iters: int, huber_px: float,
                  compile: bool, only: torch.Tensor | None = None,
                  choice: torch.Tensor | None = None) -> FU.FusedPoses:
    """Rigid poses (f, S) of marker sets: each segment's markers ``prox`` (S,) and ``dist`` (S,) slots with the
    offsets, or the markers ``prox`` alone (``dist`` None: single-marker multi-view fits). ``only``: bool (f, S),
    fit just these problems (the others get no observations: NaN, not ok). ``choice``: int8 (f, C, M) the
    choices to start from (default ``st.choice[f0:f1]``).

    Everything per problem — the starting poses, the fit — runs on the problems with observations only,
    gathered from the chunk (a two-hypothesis refit has a few of a chunk's thousands)."""
    if st.K is None or st.dist is None:
        raise InputError("the session tensors carry no intrinsics (K, dist): build them with prepare()")
    S = prox.shape[0]
    dt, dev = torch.float64, st.choice.device
    if dist is None:
        both = torch.stack([prox, prox], 1)
        R_off = torch.full((S, 3, 3), float("nan"), dtype=dt, device=dev)
        t_off = torch.full((S, 3), float("nan"), dtype=dt, device=dev)
    else:
        both = torch.stack([prox, dist], 1)  # (S, 2)
        R_off, t_off = offsets
    choice = st.choice[f0:f1] if choice is None else choice
    slots = st.packed.slots(f0, f1)
    vis = st.visible[f0:f1]
    reg = st.registered[None, :, None]
    seen = (vis & reg)[:, :, both]  # (f, C, S, 2)
    if dist is None:
        seen = seen & torch.tensor([True, False], device=dev)
    if only is not None:
        seen = seen & only[:, None, :, None]
    f, C = vis.shape[0], vis.shape[1]
    # the observations: (frame, camera, segment, marker) seen by a registered camera
    fi, ci, si, ki = seen.nonzero(as_tuple=True)
    # only the problems with observations enter the fit (all of a chunk's per-problem work — starting poses,
    # solves, eigenvalues — would otherwise run for (frame, segment) pairs nobody sees, or that ``only`` leaves
    # out): their (frame, segment) pf, ps, and the (P, C, 2) entries of their markers in every camera
    pid = fi * S + si
    has = torch.zeros(f * S, dtype=torch.bool, device=dev).index_fill_(0, pid, True)
    rank = torch.cumsum(has, 0) - 1
    pf, ps = has.view(f, S).nonzero(as_tuple=True)
    e_f, e_c, e_m = pf[:, None, None], torch.arange(C, device=dev)[None, :, None], both[ps][:, None, :]
    R, t, dec = _selected_block(st, f0, f1, choice[e_f, e_c, e_m], slots[e_f, e_c, e_m])  # (P, C, 2, …)
    ok = seen[e_f, e_c, ps[:, None, None], torch.arange(2, device=dev)] & dec  # (P, C, 2)
    tr = lambda x: x.transpose(0, 1)[None]  # noqa: E731  (P, C, …) → (1, C, P, …): P problems as segments
    R0, t0 = FU.initial_segment_poses(tr(R), tr(t), tr(ok), R_off[ps], t_off[ps], st.R_cam, st.T_cam)
    if st.packed.xy is not None:  # the corners the poses were solved from, undistorted once by prepare()
        xy = st.packed.xy[slots[fi, ci, both[si, ki]]].to(dt)  # (G, 4, 2)
    else:
        c = st.corners[f0:f1][fi, ci, both[si, ki]].to(dt)  # (G, 4, 2) raw pixels
        xy = (_UNDISTORT_KERNEL if compile else undistort_to_normalized)(c, st.K[ci], st.dist[ci],
                                                                          st.undistort_iters)
    X = FU.segment_points(R_off, t_off, st.marker_size_mm, st.size_factor)
    focal = torch.stack([st.K[:, 0, 0], st.K[:, 1, 1]], -1)
    fp = FU.fuse_segment_poses(xy, rank[pid], ci, ki, X, st.R_cam, st.T_cam, focal, R0[0], t0[0], iters=iters,
                               huber_px=huber_px, compile=compile, segment=si)
    return FU.FusedPoses.scatter(fp, has).reshape(f, S)


def fused_poses(st: SessionTensors, idx: LayoutIndices, offsets: tuple[torch.Tensor, torch.Tensor],
                f0: int, f1: int, iters: int = 3, huber_px: float = 1.0, compile: bool = False,
                only: torch.Tensor | None = None, choice: torch.Tensor | None = None) -> FU.FusedPoses:
    """Fused segment poses (:func:`tensorhand.fused.fuse_segment_poses`) of frames f0…f1−1, (f, S).

    Inputs: the raw corners of each segment's two markers in every registered camera (undistorted here, with
    the session's intrinsics), the selected IPPE solutions as the starting point, the rig, and the markers'
    offsets on their segments (:func:`segment_offsets`). Cameras without extrinsics do not contribute.
    ``only``: bool (f, S), fit just these (frame, segment) problems; ``choice``: int8 (f, C, M) the choices to
    start from (default ``st.choice[f0:f1]``).
    """
    dev = st.choice.device
    return _fit_segments(st, torch.as_tensor(idx.seg_prox, device=dev), torch.as_tensor(idx.seg_dist, device=dev),
                         offsets, f0, f1, iters, huber_px, compile, only, choice)


_UNDISTORT_KERNEL = CompiledOrEager(undistort_to_normalized, "the fused method's undistortion")


def fused_angles(st: SessionTensors, idx: LayoutIndices,
                 options: FusedStageOptions) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Absolute angles (F, J, 3) degrees, n_cameras (F, J) and joint rotations ``R_seg_prxᵀ R_seg_dis``
    (F, J, 3, 3; NaN where not measured) of the fused method, in chunks of frames, in the segment frame of
    ``options.segment_frame``; fourth, that frame's correction ``D`` (S, 3, 3) of the proximal marker's frame
    (:func:`tensorhand.segment_frame.midpoint_correction`), None for ``"proximal"``."""
    dev = st.choice.device
    F = st.choice.shape[0]
    jp, jd = torch.as_tensor(idx.joint_prox, device=dev), torch.as_tensor(idx.joint_dist, device=dev)
    angs, ns, Js = [], [], []
    step = max(1, options.fused_chunk_frames)
    # many small ops per chunk: on the CPU one torch thread (several stall on a busy machine, see pose._one_thread)
    with _one_thread(dev.type == "cpu"):
        if st.fused is None or (SF.check_segment_frame(options.segment_frame) == "midpoint"
                                and st.fused_offsets is None):
            R_off, t_off, _ = segment_offsets(st, idx, options.offset_frames, options.chunk_frames,
                                              options.fused_iters, options.fused_huber_px, options.compile)
        else:
            R_off, t_off = st.fused_offsets if st.fused_offsets is not None else (None, None)
        D = SF.midpoint_correction(R_off) if options.segment_frame == "midpoint" else None
        for f0 in range(0, F, step):  # chunks bound the memory of the per-corner temporaries
            if st.fused is not None:  # fitted by select_from_fused for this selection
                fp = st.fused.slice(f0, min(F, f0 + step))
            else:
                fp = fused_poses(st, idx, (R_off, t_off), f0, min(F, f0 + step), options.fused_iters,
                                 options.fused_huber_px, options.compile)
            R_seg = fp.R if D is None else SF.apply_segment_frame(fp.R, D)
            a, n = FU.fused_joint_angles(R_seg, fp.n_cameras, jp, jd, float(idx.handedness_sign))
            Jr = R_seg[:, jp].transpose(-1, -2) @ R_seg[:, jd]
            angs.append(a)
            ns.append(n)
            Js.append(torch.where(torch.isfinite(a).all(-1)[..., None, None], Jr, torch.full_like(Jr, float("nan"))))
    if not angs:
        J = len(idx.joint_prox)
        return (torch.empty((0, J, 3), dtype=torch.float64, device=dev),
                torch.empty((0, J), dtype=torch.long, device=dev),
                torch.empty((0, J, 3, 3), dtype=torch.float64, device=dev), D)
    return torch.cat(angs), torch.cat(ns), torch.cat(Js), D


def select_from_fused(st: SessionTensors, idx: LayoutIndices, options: FusedStageOptions,
                      keep_poses: bool = False) -> SessionTensors:
    """Decide the entries Algorithms 1 and 2 left undecided from the fused segment poses (SPEC §8).

    An entry is undecided when one camera sees the marker and no decided neighbour lies within ±δ frames. Its
    segment's fused pose (:func:`fused_poses`: both markers' corners in every registered camera) predicts its
    rotation in that camera — ``R_camᵀ R_seg`` for the proximal marker, ``R_camᵀ R_seg R_off`` for the distal
    one — and :func:`tensorhand.selection.select_from_predicted` takes the solution nearer to it (or abstains).
    Algorithm 2 then runs again, so that the neighbours of newly decided entries can follow. Only frames that
    hold an undecided entry of a registered camera are fitted.

    With ``keep_poses`` every frame is fitted and the poses are kept in the result's ``fused`` (the fused
    method then reuses them instead of fitting again; segments fitted by the two-hypothesis test keep the
    winner's pose).

    Returns:
        The session tensors with the new ``choice`` and ``decided_by`` (stage ``STAGE_PREDICTED``).
    """
    und = st.visible & (st.choice < 0) & st.registered[None, :, None]
    if not bool(und.any()) and not keep_poses:
        return st
    dev = st.choice.device
    F, C, M = st.choice.shape
    sp = torch.as_tensor(idx.seg_prox, device=dev)
    sd = torch.as_tensor(idx.seg_dist, device=dev)
    choice, decided_by = st.choice.clone(), st.decided_by.clone()
    step = max(1, options.fused_chunk_frames)
    frames_und = und.any(2).any(1)
    kept: list[FU.FusedPoses] = []
    # each marker's segment and role (a marker both distal and proximal counts as distal), camera rotations
    seg_of = torch.full((M,), -1, dtype=torch.long, device=dev)
    is_dist = torch.zeros(M, dtype=torch.bool, device=dev)
    seg_of[sp], seg_of[sd] = torch.arange(sp.shape[0], device=dev), torch.arange(sd.shape[0], device=dev)
    is_dist[sd] = True
    Rc_t = st.R_cam.transpose(-1, -2)  # (C, 3, 3) RCS → camera
    with _one_thread(dev.type == "cpu"):
        R_off, t_off, _ = segment_offsets(st, idx, options.offset_frames, options.chunk_frames, options.fused_iters,
                                          options.fused_huber_px, options.compile)
        for f0 in range(0, F, step):  # chunks bound the memory; chunks without undecided entries are skipped
            f1 = min(F, f0 + step)
            if not keep_poses and not bool(frames_und[f0:f1].any()):
                continue
            fp = fused_poses(st, idx, (R_off, t_off), f0, f1, options.fused_iters, options.fused_huber_px,
                             options.compile)
            lost = ~fp.ok & (und[f0:f1][:, :, sp] | und[f0:f1][:, :, sd]).any(1)  # (f, S) no decided start
            if bool(lost.any()):
                fp = FU.FusedPoses.where(lost, _hypothesis_poses(st, idx, (R_off, t_off), f0, f1, und, options, lost),
                                         fp)
            if keep_poses:
                kept.append(fp)
            R_seg = torch.where(fp.ok[..., None, None], fp.R, torch.full_like(fp.R, float("nan")))  # (f, S, 3, 3)
            # each undecided entry's predicted rotation, RCS → camera: its segment's pose (distal: with the offset)
            fi, ci, mi = und[f0:f1].nonzero(as_tuple=True)
            sk = seg_of[mi].clamp(min=0)
            Rk = R_seg[fi, sk]  # (k, 3, 3)
            Rk = torch.where(is_dist[mi][:, None, None], Rk @ R_off[sk], Rk)
            pred = torch.where((seg_of[mi] >= 0)[:, None, None], Rc_t[ci] @ Rk, float("nan"))
            slot = st.packed.slots(f0, f1)[fi, ci, mi]
            R_sol = _packed_rows(st.packed)[0][slot.clamp(min=0)]  # (k, 2, 3, 3)
            u = select_from_predicted(R_sol, pred)
            new = u >= 0
            choice[f0 + fi[new], ci[new], mi[new]] = u[new]
            decided_by[f0 + fi[new], ci[new], mi[new]] = STAGE_PREDICTED
    choice, it = select_along_time(st.normals, st.visible, choice, delta=options.delta)
    decided_by = torch.where((choice >= 0) & (decided_by == STAGE_NONE), STAGE_TIME, decided_by).to(torch.int8)
    return replace(st, choice=choice, decided_by=decided_by, alg2_iterations=st.alg2_iterations + it,
                   fused=FU.FusedPoses.cat(kept) if keep_poses and kept else None,
                   fused_offsets=(R_off, t_off) if keep_poses and kept else None)


def _hypothesis_poses(st: SessionTensors, idx: LayoutIndices, offsets: tuple[torch.Tensor, torch.Tensor],
                      f0: int, f1: int, und: torch.Tensor, options: FusedStageOptions, lost: torch.Tensor,
                      min_ratio: float = 1.5, min_gap_px: float = 0.2) -> FU.FusedPoses:
    """Segment poses (f, S) for segments none of whose entries is decided: fit both hypotheses.

    The fused fit starts from a decided solution; where a segment has none (``lost`` (f, S): only those
    problems are fitted), it is fitted twice, from every
    undecided entry's solution 0 and from its solution 1, and the hypothesis whose fit reprojects clearly
    better (RMS lower by ``min_ratio`` and ``min_gap_px``) is kept: the segment's other marker, or another
    camera, disagrees with the wrong one. NaN where neither is clearly better (e.g. one marker in one camera:
    both solutions reproject its four corners about equally — the IPPE ambiguity itself; ``ok`` False).
    """
    fits = []
    ch0, und0 = st.choice[f0:f1], und[f0:f1]  # the chunk's frames only (a whole-session copy per chunk: O(F²))
    for v in (0, 1):
        ch = torch.where(und0, torch.full_like(ch0, v), ch0)
        fits.append(fused_poses(st, idx, offsets, f0, f1, options.fused_iters, options.fused_huber_px,
                                options.compile, only=lost, choice=ch))
    a, b = fits
    ra = torch.where(a.ok, a.rms_px, torch.full_like(a.rms_px, float("inf")))
    rb = torch.where(b.ok, b.rms_px, torch.full_like(b.rms_px, float("inf")))
    a_wins = (rb > min_ratio * ra) & (rb > ra + min_gap_px)
    b_wins = (ra > min_ratio * rb) & (ra > rb + min_gap_px)
    neither = replace(a, R=torch.full_like(a.R, float("nan")), ok=torch.zeros_like(a.ok))
    return FU.FusedPoses.where(a_wins, a, FU.FusedPoses.where(b_wins, b, neither))
