"""The core engine: marker corners in, joint angles out (SPEC §3–§6).

Orchestration only: it validates the inputs against each other, moves them
to the device, and strings the pure stages together —
:mod:`tensorhand.pose` → :mod:`tensorhand.selection` →
:mod:`tensorhand.angles` — processing frames in chunks where a stage's
temporaries would grow with the session (Algorithm 1, the angle stage). No
Python loop over frames, cameras or markers.

Poses are kept packed, one float64 row per *visible* entry
(:class:`~tensorhand.pose.PackedPoses`; under half of a simulated session's
entries, docs/DESIGN.md "Poses"): a dense NaN-padded (F, C, M, 2, …) table costs more to allocate
and scatter into than the poses cost to solve. Algorithms 1 and 2 read a
dense (F, C, M, 2, 3) table of the solutions' normals; the angle stage
gathers the selected solutions from the packed rows.

The session tensors and the gathers of the selected solutions are in :mod:`tensorhand.session_tensors`; the
fused stages (marker offsets, fused fits, the fused selection and the fused angles) in
:mod:`tensorhand.fused_stage`. Both are re-exported here.

Why one module: what is left is one run in the order it happens — options, input validation and
screening, :func:`prepare` (poses, Algorithms 1 and 2), the per-camera angle kernel and the zero stage,
the long table, :func:`run_engine` — each step short and called once; a reader follows a run top to
bottom here, and splitting it further would scatter one sequence over several files.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import numpy as np
import pandas as pd
import torch

from . import angles as A
from . import segment_frame as SF
from ._compile import CompiledOrEager
from .errors import InputError
from .io.detections import Detections
from .io.overrides import Override
from .io.rig import Rig
from .layout import DOFS, HandLayout, LayoutIndices
from .rest import (REST_MIN_CAMERAS, REST_WINDOW, RestReference, late_rest_windows, rest_reference,
                   rest_relative_rotations, zero_series)
from .pose import PackedPoses, corners_visible, solve_visible_poses
from .rig_tensors import rig_tensors
from .session_tensors import SessionTensors, _gather_selected, _packed_rows, _selected_block, selected  # noqa: F401
from .fused_stage import _UNDISTORT_KERNEL, fused_angles, fused_poses, segment_offsets, select_from_fused  # noqa: F401
from .screen import REASONS, screen_corners
from .selection import (
    STAGE_ACROSS, STAGE_NONE, STAGE_OVERRIDE, STAGE_TIME, across_cameras_from_normals, apply_overrides,
    select_along_time, selection_report,
)

__all__ = ["EngineOptions", "EngineResult", "SessionTensors", "prepare", "run_engine", "METHODS"]

METHODS = ("pos", "orient_x", "orient_mat", "fused")
DEFAULT_VARIANTS = {"pos": "paper", "orient_x": "paper", "orient_mat": "weighted", "fused": "gn"}
FUSED_VARIANTS = ("gn",)


@dataclass
class EngineOptions:
    """How to run the engine.

    Attributes:
        methods: which of ``pos``, ``orient_x``, ``orient_mat``, ``fused`` to compute.
        variants: per method, ``paper``/``projected`` (vector methods),
            ``mean``/``rotavg``/``median``/``weighted`` (orient_mat; default ``weighted``, the paper's ``mean`` with
            ``--paper``) or ``gn`` (fused: robust
            Gauss–Newton, :mod:`tensorhand.fused`).
        zero: ``"rest"`` (default: median over each series' first well-measured
            frames, :func:`tensorhand.rest.rest_reference`), ``"first"`` (the
            paper: its first measured frame), ``"absolute"``, or a frame window
            ``(f0, f1)``.
        delta: Algorithm 2 half window (frames).
        overrides: manual choices applied on top (the paper's manual step).
        device: torch device, e.g. ``"cpu"`` or ``"cuda"``.
        chunk_frames: frames per chunk for Algorithm 1 and the angle stage.
        progress: show tqdm progress bars.
        undistort_iters: fixed-point iterations of the undistortion (models
            with more than 5 coefficients).
        compile: fuse the pose arithmetic with ``torch.compile`` (faster on
            long sessions; one-off compilation, see
            :func:`tensorhand.pose.solve_marker_poses`).
        fused_selection: decide the entries Algorithms 1 and 2 leave undecided from the fused
            segment poses (:func:`select_from_fused`; off = the paper's selection).
        fused_iters: Levenberg–Marquardt iterations of the fused method.
        fused_huber_px: its Huber threshold (px, undistorted image).
        fused_chunk_frames: frames per chunk of the fused fit (its temporaries
            grow with the corners seen: ~90,000 in 256 frames of a simulated
            5-camera, 40-marker session).
        offset_frames: at most this many evenly spaced frames estimate the
            markers' offsets on their segments (fixed per session).
        segment_frame: the fused method's segment frame: ``"midpoint"`` (default: the geodesic midpoint
            of both markers' frames, so that their mounting errors average, :mod:`tensorhand.segment_frame`)
            or ``"proximal"`` (SPEC §2, the paper's: the proximal marker's frame).
    """

    methods: Sequence[str] = METHODS
    variants: dict[str, str] = field(default_factory=dict)
    zero: str | tuple[int, int] = "rest"
    delta: int = 15
    overrides: Sequence[Override] = ()
    device: str | torch.device = "cpu"
    chunk_frames: int = 2048
    progress: bool = False
    undistort_iters: int = 20
    compile: bool = False
    fused_selection: bool = True
    fused_iters: int = 3
    fused_huber_px: float = 1.0
    fused_chunk_frames: int = 256
    offset_frames: int = 512
    segment_frame: str = "midpoint"

    def variant(self, method: str) -> str:
        return self.variants.get(method, DEFAULT_VARIANTS[method])


@dataclass
class EngineResult:
    """Everything the engine produced.

    Attributes:
        angles: long table, one row per (frame, joint, dof, method): frame,
            time_s, joint, dof, method, variant, angle_deg, n_cameras.
        selection_report: JSON-ready dict (counts per stage, undecided ranges).
        angle_tensors: per method (F, J, 3) degrees (relative as requested).
        zero_frames: per method int (J, 3) reference frame of each series (the first frame of its
            resting window for ``zero="rest"``).
        rest: per method the :class:`tensorhand.rest.RestReference` (which frames entered each
            series' resting median), for ``zero="rest"``.
        session: the tensors (poses, choices) for further work.
        problems: what validating the input found, as data (nothing is warned): ``(camera, message)`` pairs,
            camera ``None`` where the message concerns no single camera (e.g. marker IDs); the messages are
            also ``selection_report["warnings"]``.
    """

    angles: pd.DataFrame
    selection_report: dict[str, Any]
    angle_tensors: dict[str, torch.Tensor]
    n_cameras: dict[str, torch.Tensor]
    zero_frames: dict[str, torch.Tensor]
    session: SessionTensors
    layout: HandLayout
    problems: list[tuple[str | None, str]]
    rest: dict[str, RestReference] = field(default_factory=dict)


def _validate(det: Detections, rig: Rig, layout: HandLayout, source: str,
              cam_seen: Sequence[bool]) -> tuple[list[int], list[tuple[str | None, str]]]:
    msgs: list[tuple[str | None, str]] = []
    rig.check_cameras(det.camera_names, source)
    slot = {int(m): i for i, m in enumerate(det.marker_ids)}
    missing = [m for m in layout.marker_ids if m not in slot]
    if missing:
        msgs.append((None, f"marker IDs {missing} of layout {layout.name!r} are not in the detections: "
                           "joints that need them are NaN"))
    extra = sorted(set(int(m) for m in det.marker_ids) - set(layout.marker_ids))
    if extra:
        msgs.append((None, f"marker IDs {extra} in the detections are not in layout {layout.name!r}: ignored"))
    for j, n in enumerate(det.camera_names):
        if not cam_seen[j]:
            msgs.append((n, f"camera {n!r} detected no marker in any frame: it contributes nothing"))
        if n != rig.reference_camera and not rig.cameras[n].has_extrinsics:
            msgs.append((n, f"camera {n!r} has no extrinsics in the rig: it is left out of Algorithm 1, pos, "
                            "orient_x and fused, and nothing decides its pose solutions but manual overrides (and "
                            "Algorithm 2 from them), so without overrides it contributes nothing; give it a board "
                            "video or extrinsics"))
    slots = [slot.get(m, -1) for m in layout.marker_ids]
    return slots, msgs


#: frames per block of the corner screening (bounds its float64 temporaries: ~120 B per entry)
SCREEN_CHUNK_FRAMES = 2048


def screen_detections(det: Detections, rig: Rig, source: str = "detections") \
        -> tuple[Detections, dict[str, Any], list[str]]:
    """Drop the entries no detector could have produced (:func:`tensorhand.screen.screen_corners`), counted.

    An entry with some but not all coordinates finite, coordinates of absurd size, corners far outside its
    camera's image, or a degenerate or non-convex quad is set to "not detected" (NaN): it then acts exactly as
    a missed detection, instead of entering poses, selection and zero references (one such entry at frame 0
    once shifted a whole series' zero by 13.9°). Every drop is counted per camera and reason, never silent.

    Returns:
        ``(detections, screened, messages)``: ``det`` itself when nothing is dropped, else a copy with those
        entries NaN; ``screened`` = ``{"dropped_per_camera": {camera: n}, "reasons": {camera: {reason: n}}}``;
        one message per camera with drops.
    """
    C = det.shape[1]
    cams = [rig.cameras.get(n) for n in det.camera_names]
    size = torch.tensor([[c.width, c.height] if c is not None else [float("inf")] * 2 for c in cams],
                        dtype=torch.float64)
    corners = torch.from_numpy(det.corners)
    drop = torch.zeros(det.shape, dtype=torch.bool)
    counts = torch.zeros((C, len(REASONS)), dtype=torch.int64)
    for f0 in range(0, det.shape[0], SCREEN_CHUNK_FRAMES):  # blocks of frames: bounded temporaries
        c = corners[f0:f0 + SCREEN_CHUNK_FRAMES]
        # any coordinate not NaN (NaN = not detected): a partly finite or infinite entry is reported, not lost
        vis = torch.isnan(c.reshape(*c.shape[:3], 8)).sum(-1, dtype=torch.int8) < 8
        sc = screen_corners(c, vis, size[:, 0], size[:, 1])
        drop[f0:f0 + SCREEN_CHUNK_FRAMES] = vis & ~sc.keep
        counts += sc.counts
    per_cam = counts[:, 1:].sum(-1).tolist()
    screened = {"dropped_per_camera": {n: int(k) for n, k in zip(det.camera_names, per_cam)},
                "reasons": {n: {r: int(k) for r, k in zip(REASONS[1:], row[1:]) if k}
                            for n, row in zip(det.camera_names, counts.tolist()) if sum(row[1:])}}
    msgs = [f"{source}: camera {n!r}: {k} detection entr{'y' if k == 1 else 'ies'} dropped as impossible "
            f"({', '.join(f'{v} {r}' for r, v in screened['reasons'][n].items())}; see tensorhand.screen)"
            for n, k in screened["dropped_per_camera"].items() if k]
    if not any(per_cam):
        return det, screened, msgs
    clean = det.corners.copy()
    clean[drop.numpy()] = np.nan
    return replace(det, corners=clean), screened, msgs


def prepare(det: Detections, rig: Rig, layout: HandLayout, options: EngineOptions | None = None,
            source: str = "detections") -> tuple[SessionTensors, list[tuple[str | None, str]]]:
    """Poses and solution selection for a whole session (SPEC §4.2, §4.5).

    Returns:
        ``(session tensors, problems)``: problems as ``(camera or None, message)`` pairs — returned, not warned
        (the callers turn them into :class:`tensorhand.problems.Problem` entries or print them).
    """
    opt = options or EngineOptions()
    if det.shape[0] == 0:
        raise InputError(f"{source}: the detections hold no frames (shape {tuple(det.corners.shape)}); "
                         "nothing to measure")
    det, screened, screen_msgs = screen_detections(det, rig, source)
    vis_all = corners_visible(torch.from_numpy(det.corners))  # (F, C, M) over all detected IDs, on the CPU
    slots, msgs = _validate(det, rig, layout, source, vis_all.any(2).any(0).tolist())
    dropped = [n for n, k in screened["dropped_per_camera"].items() if k]  # screen_msgs: one per such camera
    msgs = list(zip(dropped, screen_msgs)) + msgs
    dev = torch.device(opt.device)
    F, C, _ = det.shape
    M = len(slots)
    if slots == list(range(det.shape[2])):  # the detections hold exactly the layout's markers, in order: no copy
        corners = torch.from_numpy(det.corners).to(dev)
        visible = vis_all.to(dev)
    else:
        corners = torch.full((F, C, M, 4, 2), float("nan"), dtype=torch.float32)
        have = [i for i, s in enumerate(slots) if s >= 0]
        corners[:, :, have] = torch.from_numpy(det.corners[:, :, [slots[i] for i in have]])
        corners = corners.to(dev)
        visible = corners_visible(corners)
    rt = rig_tensors(rig, det.camera_names, device=dev, source=source)

    pk = solve_visible_poses(corners, rt.K, rt.dist, rt.marker_size_mm, opt.undistort_iters, compile=opt.compile,
                             visible=visible, progress=opt.progress)
    normals = torch.full((F, C, M, 2, 3), float("nan"), dtype=torch.float64, device=dev)  # camera frames
    normals.view(-1, 2, 3).index_copy_(0, pk.index, pk.R[..., :, 2])
    choice = torch.empty((F, C, M), dtype=torch.int8, device=dev)
    starts = range(0, F, max(1, opt.chunk_frames))
    if opt.progress:
        from tqdm.auto import tqdm
        starts = tqdm(starts, desc="Algorithm 1", unit="chunk")
    for f0 in starts:  # chunks bound the memory of Algorithm 1's temporaries
        sl = slice(f0, min(F, f0 + opt.chunk_frames))
        choice[sl] = across_cameras_from_normals(normals[sl], rt.R, visible[sl], rt.has_extrinsics,
                                                 compile=opt.compile)
    decided_by = torch.where(choice >= 0, STAGE_ACROSS, torch.full_like(choice, STAGE_NONE))  # int8 (no int64 table)
    choice, it = select_along_time(normals, visible, choice, delta=opt.delta)
    decided_by = torch.where((choice >= 0) & (decided_by == STAGE_NONE), STAGE_TIME, decided_by).to(torch.int8)
    if opt.overrides:
        layout_ids = layout.marker_ids
        choice, over = apply_overrides(choice, visible, opt.overrides, det.camera_names, layout_ids, "overrides")
        decided_by = torch.where(over, STAGE_OVERRIDE, decided_by).to(torch.int8)
        choice, it2 = select_along_time(normals, visible, choice, delta=opt.delta)
        decided_by = torch.where((choice >= 0) & (decided_by == STAGE_NONE), STAGE_TIME, decided_by).to(torch.int8)
        it += it2
    st = SessionTensors(
        corners=corners, packed=pk, normals=normals, choice=choice, decided_by=decided_by,
        R_cam=rt.R, T_cam=rt.T, registered=rt.has_extrinsics, size_factor=rt.size_factor,
        marker_ids=list(layout.marker_ids), camera_names=list(det.camera_names), fps=det.fps, alg2_iterations=it,
        K=rt.K, dist=rt.dist, marker_size_mm=rt.marker_size_mm, undistort_iters=opt.undistort_iters,
        screened=screened,
    )
    return st, msgs


def compute_angles(st: SessionTensors, layout: HandLayout, options: EngineOptions,
                   with_rest: bool = False) -> tuple[dict, ...]:
    """Angles of every requested method, (F, J, 3) degrees, relative as requested.

    Frames are independent until the zero reference, so the per-camera work
    runs in chunks of ``options.chunk_frames`` (bounded memory).

    Returns:
        (angles, n_cameras (F, J), zero frames (J, 3) — the first frame of each series' reference)
        per method, and with ``with_rest`` a fourth dict: per method the
        :class:`tensorhand.rest.RestReference` (``zero="rest"`` only).
    """
    idx: LayoutIndices = layout.indices(st.marker_ids)
    for method in options.methods:
        if method not in METHODS:
            raise InputError(f"unknown method {method!r}; methods are {list(METHODS)}")
    F = st.choice.shape[0]
    parts: dict[str, list[torch.Tensor]] = {m: [] for m in options.methods}
    nparts: dict[str, list[torch.Tensor]] = {m: [] for m in options.methods}
    step = max(1, options.chunk_frames)
    out, ncam, zeros, rest = {}, {}, {}, {}
    # fused first: with zero="rest" its resting rotation also zeroes orient_mat (as a rotation, in the kernel)
    J_ref = None
    if "fused" in options.methods:
        ang, ncam["fused"], J_fused, D = fused_angles(st, idx, options)
        if options.zero == "rest":  # relative rotation to rest (tensorhand.rest)
            out["fused"], rest["fused"] = rest_relative_rotations(J_fused, ncam["fused"], float(idx.handedness_sign))
            zeros["fused"] = rest["fused"].first
            J_ref = rest["fused"].rotation
            if D is not None:  # orient_mat's joint rotations are between the proximal markers' frames
                dev = J_ref.device
                J_ref = SF.joint_rotation_to_proximal(J_ref, D, torch.as_tensor(idx.joint_prox, device=dev),
                                                      torch.as_tensor(idx.joint_dist, device=dev))
        else:
            out["fused"], zeros["fused"], info = zero_series(ang, ncam["fused"], options.zero)
            if info is not None:
                rest["fused"] = info
    kernel_opt = replace(options, methods=tuple(m for m in options.methods if m != "fused"))
    for f0 in range(0, F, step):  # chunks bound the memory of the per-camera tensors
        sl = slice(f0, min(F, f0 + step))
        if not kernel_opt.methods:
            break
        for method, (ang, n) in _chunk_angles(st, st.packed.slots(sl.start, sl.stop), sl, idx, kernel_opt,
                                              J_ref).items():
            parts[method].append(ang)
            nparts[method].append(n)
    for method in kernel_opt.methods:
        ncam[method] = torch.cat(nparts[method])
        if method == "orient_mat" and J_ref is not None:
            out[method], zeros[method], info = _zero_on_fused_rest(torch.cat(parts[method]), ncam[method],
                                                                  rest["fused"])
        else:
            out[method], zeros[method], info = zero_series(torch.cat(parts[method]), ncam[method], options.zero)
        if info is not None:
            rest[method] = info
    out, ncam, zeros = ({m: d[m] for m in options.methods} for d in (out, ncam, zeros))
    return (out, ncam, zeros, rest) if with_rest else (out, ncam, zeros)


def _zero_on_fused_rest(angles: torch.Tensor, n_cameras: torch.Tensor,
                        fused_rest: RestReference) -> tuple[torch.Tensor, torch.Tensor, RestReference]:
    """orient-mat angles (F, J, 3) relative to the session's resting pose as the fused fit measured it.

    orient-mat measures a joint only in frames where one camera sees both proximal markers; a joint can lack
    such frames while the subject holds still, and its own resting window then falls in the movement (a
    −50° bias on a whole DIP series of a rendered session). Both methods measure the same rotation
    ``R_prxᵀ R_dis``, and the fused fit sees almost every joint at rest, so the fused resting rotation
    ``J_rest`` is the reference: the angle kernel has already turned each camera's ``J`` into
    ``J_restᵀ J`` (:func:`_angles_block`, ``J_ref``), the rotation relative to rest — as the fused method
    reports, and free of the Euler-difference error at joints that rest far from the identity
    (:func:`tensorhand.rest.rest_relative_rotations`). Joints the fused fit has no rest for (``angles`` then
    absolute) keep their own window and the paper's Euler difference (:func:`tensorhand.rest.rest_reference`).
    """
    _, own = rest_reference(angles, n_cameras[..., None])
    have = torch.isfinite(fused_rest.rotation).all(-1).all(-1)[:, None].expand_as(own.value_deg)  # (J, 3)
    pick = lambda a, b: torch.where(have, a, b)  # noqa: E731
    info = RestReference(value_deg=pick(fused_rest.value_deg, own.value_deg), first=pick(fused_rest.first, own.first),
                         last=pick(fused_rest.last, own.last), n_frames=pick(fused_rest.n_frames, own.n_frames),
                         min_cameras=pick(fused_rest.min_cameras, own.min_cameras),
                         spread_deg=pick(fused_rest.spread_deg, own.spread_deg),
                         used=torch.where(have[None], fused_rest.used, own.used))
    return angles - torch.where(have, torch.zeros_like(own.value_deg), own.value_deg)[None], info.first, info


def _angles_block(Rpk: torch.Tensor, tpk: torch.Tensor, slot: torch.Tensor, choice: torch.Tensor,
                  vis: torch.Tensor, reg: torch.Tensor, size_factor: torch.Tensor, R_cam: torch.Tensor,
                  T_cam: torch.Tensor, sp: torch.Tensor, sd: torch.Tensor, jp: torch.Tensor, jd: torch.Tensor,
                  hand_x: int, hand_plane: int, handedness_sign: float,
                  methods: tuple[tuple[str, str], ...], J_ref: torch.Tensor) -> dict[str, tuple]:
    """Angles of the requested methods for a chunk of frames; pure tensor maths (fuses under compile).

    Gathers each entry's selected solution and hands the per-camera tables to the angle stage of
    :mod:`tensorhand.angles` (:func:`~tensorhand.angles.mean_marker_positions` + ``pos_angles``,
    :func:`~tensorhand.angles.mean_x_axes` + ``orient_x_angles``, ``orient_mat_angles``): the one
    implementation of SPEC §4.6.

    Args:
        Rpk: (n, 2, 3, 3), tpk: (n, 2, 3) both solutions of the session's visible entries (packed, n ≥ 1);
        slot: int64 (f, C, M) each entry's packed row (any row ≥ 0 where not visible: it is masked);
        choice: int8 (f, C, M); vis: bool (f, C, M); reg: bool (C,); size_factor: (C,);
        R_cam, T_cam: (C, 3, 3), (C, 3);
        sp, sd: (S,) marker slots of the segments' proximal / distal markers (orientations use the proximal);
        jp, jd: (J,) segment indices of each joint's proximal and distal segments;
        hand_x, hand_plane: segments of CS_hand; handedness_sign: ±1;
        methods: ``(method, variant)`` pairs;
        J_ref: (J, 3, 3) orient-mat's reference rotations: each camera's joint rotation ``J`` becomes
            ``J_refᵀ J`` before its angles are taken (identity: absolute angles; the fused resting rotation:
            angles relative to rest, :func:`_zero_on_fused_rest`).

    Returns:
        per method: (angles (f, J, 3) degrees, n_cameras (f, J)).
    """
    u = (choice == 1).long()  # u = 0 where undecided (the two solutions' positions barely differ)
    decided = choice >= 0
    regm = reg[None, :, None]
    ai = A.AngleIndices(sp, sd, jp, jd, hand_x, hand_plane, handedness_sign)

    def vector_ncam(per_seg: torch.Tensor) -> torch.Tensor:
        # cameras behind a joint's vector angle = fewest cameras of any marker it uses (per_seg: (f, S))
        need = torch.minimum(per_seg[:, jp], per_seg[:, jd])
        return torch.minimum(need, torch.minimum(per_seg[:, hand_x], per_seg[:, hand_plane])[:, None])

    out: dict[str, tuple] = {}
    names = [m for m, _ in methods]
    if "orient_x" in names or "orient_mat" in names:
        decp = decided[:, :, sp]
        Rp = Rpk[slot[:, :, sp], u[:, :, sp]]  # (f, C, S, 3, 3) the selected proximal rotations
    for method, variant in methods:
        if method == "pos":
            ts = tpk[slot, u] * size_factor[None, :, None, None]  # (f, C, M, 3)
            Pm, n = A.mean_marker_positions(ts, vis & regm, R_cam, T_cam)
            out[method] = (A.pos_angles(Pm, ai, variant), vector_ncam(torch.minimum(n[:, sp], n[:, sd])))
        elif method == "orient_x":
            Xm, n = A.mean_x_axes(Rp, decp & regm, R_cam)
            out[method] = (A.orient_x_angles(Xm, ai, variant), vector_ncam(n))
        else:
            tps = tpk[slot[:, :, sp], u[:, :, sp]] if variant == "weighted" else None  # (f, C, S, 3) weights' t
            out[method] = A.orient_mat_angles(Rp, decp, ai, variant, J_ref, tps)
    return out


_ANGLES_KERNEL = CompiledOrEager(_angles_block, "the angle kernel")


def _chunk_angles(st: SessionTensors, slot: torch.Tensor, sl: slice, idx: LayoutIndices,
                  options: EngineOptions, J_ref: torch.Tensor | None = None) -> dict:
    """Angles (f, J, 3) and n_cameras (f, J) of each method for the frames ``sl`` (slot: their rows); absolute,
    except orient-mat's relative to ``J_ref`` (J, 3, 3) where given and finite (see :func:`_angles_block`)."""
    dev = st.choice.device
    eye = torch.eye(3, dtype=torch.float64, device=dev).expand(len(idx.joint_prox), 3, 3)
    J_ref = eye if J_ref is None else torch.where(torch.isfinite(J_ref).all(-1).all(-1)[:, None, None], J_ref, eye)
    sp = torch.as_tensor(idx.seg_prox, device=dev)
    sd = torch.as_tensor(idx.seg_dist, device=dev)
    jp, jd = torch.as_tensor(idx.joint_prox, device=dev), torch.as_tensor(idx.joint_dist, device=dev)
    methods = tuple((m, options.variant(m)) for m in options.methods)
    Rpk, tpk = _packed_rows(st.packed)
    return (_ANGLES_KERNEL if options.compile else _angles_block)(
        Rpk, tpk, slot.clamp(min=0), st.choice[sl], st.visible[sl], st.registered, st.size_factor,
        st.R_cam, st.T_cam, sp, sd, jp, jd, int(idx.hand_x), int(idx.hand_plane), float(idx.handedness_sign),
        methods, J_ref.to(st.packed.R.dtype))


def angles_table(
    angle_tensors: dict[str, torch.Tensor], n_cameras: dict[str, torch.Tensor], layout: HandLayout,
    options: EngineOptions, fps: float,
) -> pd.DataFrame:
    """Long table: one row per (frame, joint, dof, method) the layout reports.

    Vector methods report each joint's layout DOFs; orient_mat and fused report
    them plus ``self_rot``.
    """
    parts = []
    joint_names = [j.name for j in layout.joints]
    for method, ang in angle_tensors.items():
        F = ang.shape[0]
        pairs = [(ji, DOFS.index(d)) for ji, j in enumerate(layout.joints)
                 for d in (j.dofs + (("self_rot",) if method in ("orient_mat", "fused") and "self_rot" not in j.dofs
                                else ()))]
        jj = np.array([p[0] for p in pairs])
        dd = np.array([p[1] for p in pairs])
        a = ang.detach().to("cpu", torch.float64).numpy()[:, jj, dd]  # (F, P)
        n = n_cameras[method].to("cpu").numpy()[:, jj]
        frames = np.repeat(np.arange(F), len(pairs))
        parts.append(pd.DataFrame({
            "frame": frames,
            "time_s": frames / fps,
            "joint": pd.Categorical.from_codes(np.tile(jj, F), joint_names),
            "dof": pd.Categorical.from_codes(np.tile(dd, F), list(DOFS)),
            "method": pd.Categorical.from_codes(np.full(F * len(pairs), METHODS.index(method), dtype=np.int8),
                                                list(METHODS)),
            "variant": options.variant(method),
            "angle_deg": a.reshape(-1),
            "n_cameras": n.reshape(-1).astype(np.int16),
        }))
    return pd.concat(parts, ignore_index=True)  # same categories in every part: stays categorical


def run_engine(
    det: Detections, rig: Rig, layout: HandLayout, options: EngineOptions | None = None, source: str = "detections"
) -> EngineResult:
    """Corners → poses → selection → joint angles for a whole session.

    Args:
        det: the session's detections (any marker IDs; those of the layout are used).
        rig: intrinsics, extrinsics (needed for Algorithm 1, pos and orient_x)
            and marker sizes.
        layout: the hand layout.
        options: methods, variants, zero reference, device, …

    Returns:
        :class:`EngineResult`.
    """
    opt = options or EngineOptions()
    for m in opt.methods:
        if m not in METHODS:
            raise InputError(f"unknown method {m!r}; methods are {list(METHODS)}")
    for m, v in opt.variants.items():
        allowed = {"orient_mat": A.ORIENT_MAT_VARIANTS, "fused": FUSED_VARIANTS}.get(m, A.VECTOR_VARIANTS)
        if m not in METHODS or v not in allowed:
            raise InputError(f"unknown variant {m}={v}; variants: pos/orient_x {A.VECTOR_VARIANTS}, "
                             f"orient_mat {A.ORIENT_MAT_VARIANTS}, fused {FUSED_VARIANTS}")
    SF.check_segment_frame(opt.segment_frame)
    st, msgs = prepare(det, rig, layout, opt, source)
    if opt.fused_selection:
        st = select_from_fused(st, layout.indices(st.marker_ids), opt, keep_poses="fused" in opt.methods)
    ang, ncam, zeros, rest = compute_angles(st, layout, opt, with_rest=True)
    report = selection_report(st.visible, st.decided_by, st.camera_names, st.marker_ids,
                              alg2_iterations=st.alg2_iterations, delta=opt.delta)
    report["zero_frames"] = {
        m: {j.name: {d: int(zeros[m][ji, di]) for di, d in enumerate(DOFS)
                        if d in j.dofs or m in ("orient_mat", "fused")}
            for ji, j in enumerate(layout.joints)}
        for m in zeros
    }
    report["zero"] = {"mode": opt.zero if isinstance(opt.zero, str) else list(opt.zero),
                      **({"window": REST_WINDOW, "min_cameras": REST_MIN_CAMERAS} if opt.zero == "rest" else {})}
    if opt.zero == "rest" and {"fused", "orient_mat"} <= set(opt.methods):
        # orient_mat: yzx(J_restᵀ J) per camera, J_rest the fused resting rotation (_zero_on_fused_rest)
        report["zero"]["orient_mat"] = "rotation relative to the fused resting rotation"
    if "fused" in opt.methods:
        report["fused_segment_frame"] = opt.segment_frame
    if rest:
        report["rest"] = _rest_report(rest, layout)
        msgs += _late_rest_problems(rest, layout)
    report["screened"] = st.screened
    report["warnings"] = [m for _, m in msgs]
    df = angles_table(ang, ncam, layout, opt, det.fps)
    return EngineResult(df, report, ang, ncam, zeros, st, layout, msgs, rest)


def _late_rest_problems(rest: dict[str, RestReference], layout: HandLayout) -> list[tuple[None, str]]:
    """One problem per joint whose resting reference came after the session's resting window
    (:func:`tensorhand.rest.late_rest_windows`), naming the methods, the frames and what to do."""
    late: dict[str, list[str]] = {}
    where: dict[str, tuple[int, int, int]] = {}
    for m, r in rest.items():
        is_late, start = late_rest_windows(r.first, REST_WINDOW)
        for ji in torch.nonzero(is_late.any(-1)).reshape(-1).tolist():
            name = layout.joints[ji].name
            late.setdefault(name, []).append(m)
            d = int(torch.nonzero(is_late[ji])[0])
            where.setdefault(name, (int(r.first[ji, d]), int(r.last[ji, d]), start))
    return [(None, f"joint {j}: resting reference ({', '.join(ms)}) from frames {where[j][0]}–{where[j][1]}, after "
                   f"the session's resting window (frames {where[j][2]}–{where[j][2] + REST_WINDOW - 1}): it was not "
                   "measured well while the hand rested, so its zero is the pose at that later time and its whole "
                   "series is offset by however far the joint had moved; check it, or zero the session on a frame "
                   "window where it is seen at rest (--zero F0:F1)")
            for j, ms in late.items()]


def _rest_report(rest: dict[str, RestReference], layout: HandLayout) -> dict[str, Any]:
    """Per method, joint and DOF: the resting window (first/last frame, frames used, cameras needed, spread)."""
    out: dict[str, Any] = {}
    for m, r in rest.items():
        out[m] = {}
        for ji, j in enumerate(layout.joints):
            out[m][j.name] = {}
            for di, d in enumerate(DOFS):
                if not (d in j.dofs or m in ("orient_mat", "fused")):
                    continue
                sp = float(r.spread_deg[ji, di])
                out[m][j.name][d] = {"first_frame": int(r.first[ji, di]), "last_frame": int(r.last[ji, di]),
                                     "n_frames": int(r.n_frames[ji, di]), "min_cameras": int(r.min_cameras[ji, di]),
                                     "spread_deg": None if sp != sp else round(sp, 4)}
    return out
