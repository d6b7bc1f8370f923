"""Accuracy of a ``tensorhand process`` run on a rendered session, from its output files only.

The truth comes from the renderer (:func:`tensorhand.synth.rendered.render_session`:
``truth.npz``, ``truth_render.json``), never from the engine. The engine's
outputs are read from disk as a user would have them: ``angles.parquet``,
``rig.json``, ``detections.npz``, ``sync.json``, ``selection.json``.

Convention: angles in degrees, flexion and radial deviation positive (the
reported convention of both the engine and the simulator's truth). The engine
reports angles relative to a resting pose it chose; the simulated hand is at
rest at session frame 0, so the primary truth is *relative to the true resting
pose*, ``truth(f) − truth(0)`` (independent of which zero frame the engine
picked). Pixel coordinates are OpenCV's; mm everywhere else.

Why one module: every check of one rendered run (angles, rig, corners, sync, selection) against the
renderer's truth, deliberately independent of the engine's code; kept together so that a reader can audit
the whole judgement of the headline table in one file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np
import pandas as pd

from .._checks import check_shape
from ..layout import DOFS

__all__ = ["angle_arrays", "relative_truth", "marker_truth_key", "true_segment_frames", "error_stats", "rig_errors",
           "true_corners", "corner_errors", "sync_errors", "undecided_fraction", "evaluate_process_output"]


def angle_arrays(df: pd.DataFrame, joint_names: list[str], n_frames: int) -> dict[tuple[str, str], np.ndarray]:
    """Pivot an ``angles.parquet`` table into one (F, J, 3) array per (method, variant).

    Rows outside ``[0, n_frames)`` or naming an unknown joint are dropped. A series the
    table does not hold at all is NaN in every frame; :func:`error_stats` tells it from
    an unmeasured one with ``present``.

    Returns:
        ``{(method, variant): (F, J, 3) float64}`` in ``DOFS`` order, NaN where no value.
    """
    ji = {n: i for i, n in enumerate(joint_names)}
    di = {d: i for i, d in enumerate(DOFS)}
    out: dict[tuple[str, str], np.ndarray] = {}
    for (m, v), g in df.groupby(["method", "variant"], sort=True):
        a = np.full((n_frames, len(joint_names), len(DOFS)), np.nan)
        f = g["frame"].to_numpy(np.int64)
        j = g["joint"].map(ji).to_numpy()
        d = g["dof"].map(di).to_numpy()
        ok = (f >= 0) & (f < n_frames) & pd.notna(j) & pd.notna(d)
        a[f[ok], j[ok].astype(np.int64), d[ok].astype(np.int64)] = g["angle_deg"].to_numpy(np.float64)[ok]
        out[(str(m), str(v))] = a
    return out


def series_present(df: pd.DataFrame, joint_names: list[str]) -> dict[tuple[str, str], np.ndarray]:
    """(J, 3) bool per (method, variant): the series the table reports (rows exist, finite or not)."""
    ji = {n: i for i, n in enumerate(joint_names)}
    di = {d: i for i, d in enumerate(DOFS)}
    out = {}
    for (m, v), g in df.groupby(["method", "variant"], sort=True):
        p = np.zeros((len(joint_names), len(DOFS)), bool)
        k = g[["joint", "dof"]].drop_duplicates()
        j, d = k["joint"].map(ji), k["dof"].map(di)
        ok = j.notna() & d.notna()
        p[j[ok].astype(int).to_numpy(), d[ok].astype(int).to_numpy()] = True
        out[(str(m), str(v))] = p
    return out


def relative_truth(truth_abs: np.ndarray, rest_frame: int = 0) -> np.ndarray:
    """(F, J, K) absolute truth → relative to the resting pose at ``rest_frame``: ``truth(f) − truth(rest)``."""
    t = np.asarray(truth_abs, np.float64)
    return t - t[rest_frame][None]


def marker_truth_key(method: str, variant: str, truth_keys) -> str:
    """The ``truth.npz`` key holding a method's own definition on the true marker poses.

    ``angles_<method>_<variant>`` (the vector methods' paper / projected variants) where
    the truth has it; every other method (``orient_mat`` variants, ``fused`` or new ones
    that decompose relative segment rotations) is judged against the orient-mat truth,
    the YZX decomposition of the true relative marker rotations.
    """
    k = f"angles_{method}_{variant}"
    return k if k in truth_keys else "angles_orient_mat"


def true_segment_frames(R_marker: np.ndarray, seg_prox: np.ndarray, seg_dist: np.ndarray,
                        segment_frame: str = "proximal") -> np.ndarray:
    """The true marker rotations with each segment's proximal marker replaced by the segment frame's definition.

    ``proximal`` (SPEC §2) leaves them as they are; ``midpoint`` (:mod:`tensorhand.segment_frame`) turns each
    segment's proximal marker rotation into the geodesic midpoint of its two markers' true rotations,
    ``R_p exp(½ log(R_pᵀ R_d))`` (the bundled layouts glue both markers parallel), computed here with SciPy's
    rotation vectors, independently of the engine's quaternion form.

    Args:
        R_marker: (F, M, 3, 3) true marker → common frame rotations.
        seg_prox, seg_dist: int (S,) each segment's marker slots.

    Returns:
        (F, M, 3, 3) float64, the rows ``seg_prox`` replaced (a copy).
    """
    from scipy.spatial.transform import Rotation

    check_shape(R_marker, "F M 3 3", "R_marker")
    R = np.array(R_marker, np.float64)
    if segment_frame == "proximal":
        return R
    if segment_frame != "midpoint":
        raise ValueError(f"segment_frame: expected proximal or midpoint, got {segment_frame!r}")
    sp, sd = np.asarray(seg_prox), np.asarray(seg_dist)
    off = np.einsum("fsba,fsbc->fsac", R[:, sp], R[:, sd])  # R_pᵀ R_d
    fin = np.isfinite(off).all((-1, -2))
    rv = np.zeros(off.shape[:-1])
    rv[fin] = Rotation.from_matrix(off[fin]).as_rotvec()
    half = Rotation.from_rotvec(0.5 * rv.reshape(-1, 3)).as_matrix().reshape(off.shape)
    R[:, sp] = R[:, sp] @ half
    return R


def _pad3(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float64)
    if a.shape[-1] == 3:
        return a
    return np.concatenate([a, np.full(a.shape[:-1] + (3 - a.shape[-1],), np.nan)], -1)


def error_stats(est: np.ndarray, truth_rel: np.ndarray, present: np.ndarray) -> dict[str, dict[str, Any]]:
    """Error statistics of one method per DOF over the series it reports.

    Args:
        est: (F, J, 3) engine angles (deg), NaN where not measured.
        truth_rel: (F, J, 3) truth relative to rest (deg); NaN DOFs are skipped.
        present: (J, 3) bool, the series the engine reports.

    Returns:
        ``{dof: {n, rmse_deg, p95_abs_deg, mean_deg, worst_bias_deg, worst_bias_joint,
        coverage, rmse_per_joint_deg}}`` for each DOF with at least one reported series
        (``rmse_per_joint_deg``: (J,) list, None for series not reported); ``worst_bias_deg`` is
        the largest |mean error| of one (joint) series (signed), ``coverage`` the fraction
        of frames × reported series with a finite value.
    """
    s = check_shape(est, "F J 3", "est")
    check_shape(truth_rel, "F J 3", "truth_rel", s)
    check_shape(present, "J 3", "present", s)
    err = np.asarray(est, np.float64) - np.asarray(truth_rel, np.float64)
    out: dict[str, dict[str, Any]] = {}
    for di, dof in enumerate(DOFS):
        use = np.asarray(present)[:, di] & np.isfinite(truth_rel).any(0)[:, di]
        if not use.any():
            continue
        e = err[:, use, di]
        fin = np.isfinite(e)
        cov = float(np.isfinite(np.asarray(est)[:, use, di]).mean())
        x = e[fin]
        with np.errstate(invalid="ignore"):
            cnt = fin.sum(0)
            bias = np.where(cnt > 0, np.where(fin, e, 0).sum(0) / np.maximum(cnt, 1), np.nan)
        if x.size == 0:
            out[dof] = {"n": 0, "rmse_deg": None, "p95_abs_deg": None, "mean_deg": None, "worst_bias_deg": None,
                        "worst_bias_joint": None, "coverage": cov, "rmse_per_joint_deg": [None] * len(use)}
            continue
        w = int(np.nanargmax(np.abs(bias)))
        sq = np.where(fin, e, 0.0) ** 2
        per = np.full(len(use), np.nan)
        per[use] = np.where(cnt > 0, np.sqrt(sq.sum(0) / np.maximum(cnt, 1)), np.nan)
        out[dof] = {"n": int(x.size), "rmse_deg": float(np.sqrt(np.mean(x ** 2))),
                    "p95_abs_deg": float(np.percentile(np.abs(x), 95)), "mean_deg": float(x.mean()),
                    "worst_bias_deg": float(bias[w]), "worst_bias_joint": int(np.flatnonzero(use)[w]),
                    "coverage": cov, "rmse_per_joint_deg": [None if not np.isfinite(v) else float(v) for v in per]}
    return out


def _rot_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    tr = np.einsum("...ji,...ji->...", Ra, Rb)  # trace(Raᵀ Rb)
    return np.rad2deg(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def rig_errors(R_est: np.ndarray, T_est: np.ndarray, size_est: np.ndarray, R_true: np.ndarray, T_true: np.ndarray,
               size_true: float) -> dict[str, np.ndarray]:
    """Per-camera extrinsic errors of an estimated rig.

    Convention: camera → reference, ``P_ref = R p_cam − T`` (SPEC §4.3, the rig files'), so a
    camera's centre in the reference frame is ``−T`` and the translation error is ``|T_est − T_true|``.

    Args:
        R_est, R_true: (C, 3, 3); T_est, T_true: (C, 3) mm; size_est: (C,) marker size (mm)
            the rig assigns each camera (NaN if none); size_true: the printed size (mm).

    Returns:
        ``rot_deg`` (C,), ``trans_mm`` (C,), ``size_mm`` (C,), ``size_rel_err`` (C,) = size/true − 1.
    """
    s = check_shape(R_est, "C 3 3", "R_est")
    check_shape(R_true, "C 3 3", "R_true", s)
    check_shape(T_est, "C 3", "T_est", s)
    check_shape(T_true, "C 3", "T_true", s)
    size = np.asarray(size_est, np.float64).reshape(-1)
    return {"rot_deg": _rot_angle_deg(np.asarray(R_est, np.float64), np.asarray(R_true, np.float64)),
            "trans_mm": np.linalg.norm(np.asarray(T_est, np.float64) - np.asarray(T_true, np.float64), axis=-1),
            "size_mm": size, "size_rel_err": size / float(size_true) - 1.0}


def true_corners(R_cam: np.ndarray, t_cam: np.ndarray, size_mm: float, K: np.ndarray, dist: np.ndarray
                 ) -> np.ndarray:
    """True distorted corners of markers seen by each camera (``cv2.projectPoints``, as the renderer draws them).

    Args:
        R_cam: (F, C, M, 3, 3) marker → camera; t_cam: (F, C, M, 3) mm; K: (C, 3, 3); dist: (C, D).

    Returns:
        (F, C, M, 4, 2) px, corners TL, TR, BR, BL of SPEC §2 (behind-camera corners NaN).
    """
    s = check_shape(R_cam, "F C M 3 3", "R_cam")
    check_shape(t_cam, "F C M 3", "t_cam", s)
    check_shape(K, "C 3 3", "K", s)
    h = 0.5 * float(size_mm)
    sq = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float64)
    P = np.einsum("fcmij,kj->fcmki", np.asarray(R_cam, np.float64), sq) + np.asarray(t_cam, np.float64)[..., None, :]
    out = np.full(P.shape[:-1] + (2,), np.nan)
    for j in range(s["C"]):  # one cv2 call per camera (its own K and distortion)
        p = P[:, j].reshape(-1, 3)
        px, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), np.asarray(K[j], np.float64),
                                  np.asarray(dist[j], np.float64))
        px = px.reshape(-1, 2)
        px[p[:, 2] <= 1.0] = np.nan
        out[:, j] = px.reshape(out[:, j].shape)
    return out


def corner_errors(det: np.ndarray, truth_px: np.ndarray, R_cam: np.ndarray, t_cam: np.ndarray,
                  head_on_deg: float = 10.0) -> dict[str, Any]:
    """Detected vs true corners: median distance and mean signed inward bias, head-on vs tilted.

    The inward bias of a corner is the component of (detected − true) along the unit vector
    from the true corner toward the true marker centre (mean of its four true corners):
    positive = the detected square is smaller than the true one. A marker is head-on when
    the angle between its normal (z) and the direction to the camera is below ``head_on_deg``.

    Args:
        det, truth_px: (F, C, M, 4, 2) px (NaN = not detected / no truth).
        R_cam, t_cam: (F, C, M, 3, 3), (F, C, M, 3) true marker → camera poses.

    Returns:
        ``{"all" | "head_on" | "tilted": {n_markers, median_px, mean_px, inward_bias_px}}``
        and ``per_camera`` (median_px, inward_bias_px per camera).
    """
    s = check_shape(det, "F C M 4 2", "det")
    check_shape(truth_px, "F C M 4 2", "truth_px", s)
    check_shape(R_cam, "F C M 3 3", "R_cam", s)
    check_shape(t_cam, "F C M 3", "t_cam", s)
    det = np.asarray(det, np.float64)
    tp = np.asarray(truth_px, np.float64)
    ok = np.isfinite(det).all((-1, -2)) & np.isfinite(tp).all((-1, -2))
    d = det - tp
    dist = np.linalg.norm(d, axis=-1)  # (F, C, M, 4)
    inward = tp.mean(-2, keepdims=True) - tp
    inward /= np.maximum(np.linalg.norm(inward, axis=-1, keepdims=True), 1e-12)
    bias = (d * inward).sum(-1)
    z = np.asarray(R_cam, np.float64)[..., :, 2]
    tc = np.asarray(t_cam, np.float64)
    cosv = -(z * tc).sum(-1) / np.maximum(np.linalg.norm(tc, axis=-1), 1e-12)
    view = np.rad2deg(np.arccos(np.clip(cosv, -1, 1)))

    def summ(mask: np.ndarray) -> dict[str, Any]:
        m = ok & mask
        if not m.any():
            return {"n_markers": 0, "median_px": None, "mean_px": None, "inward_bias_px": None}
        return {"n_markers": int(m.sum()), "median_px": float(np.median(dist[m])), "mean_px": float(dist[m].mean()),
                "inward_bias_px": float(bias[m].mean())}

    res = {"all": summ(np.ones_like(ok)), "head_on": summ(view < head_on_deg), "tilted": summ(view >= head_on_deg),
           "head_on_deg": float(head_on_deg)}
    cj = np.zeros(ok.shape, int) + np.arange(s["C"])[None, :, None]
    res["per_camera"] = [summ(cj == j) for j in range(s["C"])]
    return res


def sync_errors(estimated: Mapping[str, float], true: Mapping[str, float]) -> dict[str, float]:
    """Offset error (frames, estimated − true) per camera present in both."""
    return {n: float(estimated[n]) - float(true[n]) for n in true if n in estimated and estimated[n] is not None}


def undecided_fraction(selection: Mapping[str, Any]) -> float | None:
    """Undecided share of the visible entries from a ``selection.json`` (None when it has no counts)."""
    try:
        nv = float(selection["n_visible"])
        und = float(selection["decided"]["undecided"])
    except (KeyError, TypeError):
        return None
    return und / nv if nv > 0 else None


def _load_rig_arrays(path: Path, names: list[str]):
    from ..io import load_rig

    rig = load_rig(path)
    R = np.full((len(names), 3, 3), np.nan)
    T = np.full((len(names), 3), np.nan)
    size = np.full(len(names), np.nan)
    for j, n in enumerate(names):
        c = rig.cameras.get(n)
        if c is None:
            continue
        if c.has_extrinsics:
            R[j], T[j] = np.asarray(c.R_to_ref).reshape(3, 3), np.asarray(c.T_to_ref).reshape(3)
        size[j] = c.marker_size_mm if c.marker_size_mm is not None else rig.marker_size_mm
    return R, T, size


def evaluate_process_output(out_dir: str | Path, render_dir: str | Path, head_on_deg: float = 10.0) -> dict[str, Any]:
    """Evaluate one ``tensorhand process`` output folder against its rendered session's truth.

    Reads ``angles.parquet``, ``rig.json``, ``detections.npz``, ``sync.json``, ``selection.json``
    from ``out_dir`` and ``truth.npz``, ``truth_render.json`` from ``render_dir``.

    Returns:
        JSON-ready dict: ``angles`` (list of rows: method, variant, truth (``marker`` |
        ``bone`` | ``bone_floor``: the marker-pose truth itself against the bones), dof and the
        :func:`error_stats` fields), ``rig`` (per camera), ``corners``,
        ``sync`` (offset errors, used and exact), ``undecided_fraction``.
    """
    from ..io import load_detections

    out, rd = Path(out_dir), Path(render_dir)
    with np.load(rd / "truth.npz", allow_pickle=False) as z:
        truth = {k: z[k] for k in z.files}
    info = json.loads((rd / "truth_render.json").read_text())
    names = [str(n) for n in info["camera_names"]]
    joints = [str(j) for j in truth["joint_names"]]
    F = int(truth["time_s"].shape[0])
    res: dict[str, Any] = {"n_frames": F, "cameras": names}

    df = pd.read_parquet(out / "angles.parquet")
    arrays, present = angle_arrays(df, joints, F), series_present(df, joints)
    bone = relative_truth(truth["joint_angles_kinematic"])
    rows = []
    layout = None
    for (m, v), est in arrays.items():
        key = marker_truth_key(m, v, truth.keys())
        mt = relative_truth(_pad3(truth[key]))
        sel = json.loads((out / "selection.json").read_text()) if (out / "selection.json").exists() else {}
        om_rel = m == "orient_mat" and "orient_mat" in sel.get("zero", {})  # zeroed as a rotation (engine)
        if m == "fused" or om_rel:  # the rotation relative to rest: its truth is the true one (frame 0)
            from .evaluate import rest_relative_truth
            from ..layout import load_layout

            sc = info.get("sim_config", {})
            layout = layout or load_layout(sc.get("layout") or f"{sc.get('handedness', 'right')}_hand")
            tr, key = truth, "R_marker (rotation relative to frame 0)"
            sf = sel.get("fused_segment_frame", "proximal") if m == "fused" else "proximal"
            if sf != "proximal":  # the fused method's own segment frame on the true marker poses
                ix = layout.indices([int(x) for x in truth["marker_ids"]])
                tr = {**truth, "R_marker": true_segment_frames(truth["R_marker"], ix.seg_prox, ix.seg_dist, sf)}
                key = f"R_marker, {sf} segment frames (rotation relative to frame 0)"
            mt = rest_relative_truth(tr, layout, None)
        # bone_floor: the method's own definition on the TRUE marker poses against the bone truth
        # (what a perfect measurement of that definition would score against the bones)
        for tname, e, t in (("marker", est, mt), ("bone", est, bone), ("bone_floor", mt, bone)):
            for dof, st in error_stats(e, t, present[(m, v)]).items():
                wj = st.pop("worst_bias_joint")
                rows.append({"method": m, "variant": v, "truth": tname, "truth_key": key if tname == "marker"
                             else "joint_angles_kinematic", "dof": dof, **st, "joints": joints,
                             "worst_bias_series": None if wj is None else joints[wj]})
    res["angles"] = rows

    if (out / "rig.json").exists():
        R, T, size = _load_rig_arrays(out / "rig.json", names)
        e = rig_errors(R, T, size, truth["R_to_ref"], truth["T_to_ref"], float(info["sim_config"]["marker_size_mm"]))
        ref = int(np.asarray(truth["reference"]))
        res["rig"] = {n: {**{k: float(e[k][j]) for k in e}, "reference": j == ref} for j, n in enumerate(names)}

    if (out / "detections.npz").exists() and "cam_R_marker_cam" in truth:
        det = load_detections(out / "detections.npz")
        dnames = list(det.camera_names)
        idx = [names.index(n) for n in dnames]
        off = np.asarray(det.extra.get("frame_offsets", np.zeros(len(dnames))), np.int64).reshape(-1)
        Fd = det.corners.shape[0]
        n_own = truth["cam_R_marker_cam"].shape[0]
        mid = {int(m): k for k, m in enumerate(truth["marker_ids"])}
        mk = np.asarray([mid.get(int(m), -1) for m in det.marker_ids])
        keep = mk >= 0
        cj = np.asarray(idx)[None, :]
        shift = np.asarray(det.extra.get("subframe_shift", np.zeros(len(dnames))), np.float64).reshape(-1)
        if np.any(shift != 0):
            # corners resampled to the reference camera's frame times: judge them against the
            # scene at those times (session-frame truth), which includes the resampling error
            basis = "reference_frame_times"
            n_t = truth["R_marker_cam"].shape[0]
            k = np.arange(Fd)[:, None] + np.zeros(len(dnames), np.int64)[None, :]
            okf = k < n_t
            kc = np.clip(k, 0, n_t - 1)
            R_c = truth["R_marker_cam"][kc, cj][:, :, mk[keep]].astype(np.float64)
            t_c = truth["t_marker_cam"][kc, cj][:, :, mk[keep]].astype(np.float64)
        else:
            # raw detections: camera j's frame k + offset_j (SPEC §4.1), judged at its own frame time
            basis = "camera_frame_times"
            n_own = truth["cam_R_marker_cam"].shape[0]
            i = np.arange(Fd)[:, None] + off[None, :]
            okf = (i >= 0) & (i < n_own)
            ic = np.clip(i, 0, n_own - 1)
            R_c = truth["cam_R_marker_cam"][ic, cj][:, :, mk[keep]].astype(np.float64)
            t_c = truth["cam_t_marker_cam"][ic, cj][:, :, mk[keep]].astype(np.float64)
        K = np.asarray(info["K"], np.float64)[idx]
        D = np.asarray(info["dist"], np.float64)[idx]
        tp = true_corners(R_c, t_c, float(info["sim_config"]["marker_size_mm"]), K, D)
        tp[~okf] = np.nan
        res["corners"] = corner_errors(det.corners[:, :, keep], tp, R_c, t_c, head_on_deg)
        res["corners"]["per_camera"] = dict(zip(dnames, res["corners"]["per_camera"]))
        res["corners"]["truth_basis"] = basis

    if (out / "sync.json").exists():
        sj = json.loads((out / "sync.json").read_text())
        true_h = info["offsets"]["hand"]
        used = sj.get("offsets", {}).get("hand", {})
        exact = {n: c.get("offset_exact_frames", c.get("offset_frames"))
                 for n, c in sj.get("hand", {}).get("cameras", {}).items() if isinstance(c, dict)}
        if info["camera_names"][int(np.asarray(truth["reference"]))] in exact:
            exact[info["camera_names"][int(np.asarray(truth["reference"]))]] = 0.0
        res["sync"] = {"true": true_h, "used_error": sync_errors(used, true_h),
                       "exact_error": sync_errors(exact, true_h)}
    if (out / "selection.json").exists():
        res["undecided_fraction"] = undecided_fraction(json.loads((out / "selection.json").read_text()))
    return res
