"""Read a result directory into one plain dict (numbers, strings, lists): the report's data, no rendering.

Each section is ``None`` when its file is absent (a ``tensorhand angles``
result has no ``sync.json``, ``rig.json`` or board files), so the renderer can
say "not available". A file that is present but unreadable or malformed is an
:class:`~tensorhand.errors.InputError` naming it: a report must not hide a
corrupt output behind a blank section.

Long series are thinned for display (every ``stride``-th frame, so at most
``max_points`` per series); the stride is kept in the data and shown in the
report. The full series stay in ``angles.parquet`` and ``detections.npz``.

Why one module: one private reader per section (per
result file), in the order :mod:`tensorhand.report.html` draws them, sharing the
JSON loading and number cleaning at the top; :func:`gather_report` is the only
public entry.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io._files import read_json

__all__ = ["gather_report", "display_stride", "DEFAULT_MAX_POINTS", "DEFAULT_CLOUD_FRAMES"]

#: most points per displayed series (angles, marker counts); longer series are thinned by a stride
DEFAULT_MAX_POINTS = 1500
#: most frames whose marker centres enter the 3-D view
DEFAULT_CLOUD_FRAMES = 60

#: the files the report reads (any one of them makes a directory a result directory)
KNOWN_FILES = ("angles.parquet", "selection.json", "process_report.json", "sync.json", "rig.json",
               "rig_closed_form.json", "board_report.json", "detections.npz")

_DOF_ORDER = ("flex_ext", "rad_uln", "self_rot")
_METHOD_ORDER = ("pos", "orient_x", "orient_mat", "fused")


def display_stride(n: int, max_points: int) -> int:
    """Smallest stride k with ceil(n / k) <= max_points (1 for short series)."""
    return max(1, math.ceil(n / max(1, max_points)))


def _finite_or_none(v: Any) -> Any:
    """A float for JSON/HTML: NaN and infinities become None (shown as 'n/a')."""
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _json(result_dir: Path, name: str, what: str) -> dict | None:
    p = result_dir / name
    if not p.exists():
        return None
    obj = read_json(p, what)
    if not isinstance(obj, dict):
        raise InputError(f"{p}: expected a JSON object (a tensorhand {what}), got {type(obj).__name__}")
    return obj


def _get(obj: dict, key: str, where: str, types: type | tuple = dict) -> Any:
    """``obj[key]`` checked for type; InputError naming the file and key otherwise."""
    if key not in obj:
        raise InputError(f"{where}: missing key {key!r}")
    v = obj[key]
    if not isinstance(v, types):
        raise InputError(f"{where}: key {key!r} has the wrong type ({type(v).__name__})")
    return v


# --------------------------------------------------------------------------------------------- sections


def _sync(result_dir: Path) -> dict | None:
    d = _json(result_dir, "sync.json", "sync report")
    if d is None:
        return None
    src = str(result_dir / "sync.json")
    kinds = {}
    for kind in ("hand", "board"):
        if kind not in d or not isinstance(d[kind], dict):
            continue
        k = d[kind]
        cams = {}
        for cam, c in _get(k, "cameras", f"{src}: {kind}").items():
            if not isinstance(c, dict):
                raise InputError(f"{src}: {kind}.cameras.{cam}: expected an object")
            corr = c.get("correlation")  # optional: {"lag_s": [...], "value": [...]} around the peak
            cams[cam] = {
                "offset_frames": c.get("offset_frames"),
                "offset_exact_frames": _finite_or_none(c.get("offset_exact_frames")),
                "lag_s": _finite_or_none(c.get("lag_s")),
                "confidence": _finite_or_none(c.get("confidence")),
                "reference": bool(c.get("reference", False)),
                "correlation": ({"lag_s": [float(x) for x in corr["lag_s"]],
                                 "value": [float(x) for x in corr["value"]]}
                                if isinstance(corr, dict) and "lag_s" in corr and "value" in corr else None),
            }
        kinds[kind] = {"method": k.get("method"), "min_confidence": _finite_or_none(k.get("min_confidence")),
                       "cameras": cams}
    return {"kinds": kinds, "offsets": d.get("offsets", {})}


def _intrinsics(idir: Path, rig: dict | None) -> dict | None:
    """Per camera: K, distortion and image size of the rig used, and the calibration's RMS where it was
    calibrated here (``intrinsics/<camera>.yaml``)."""
    from ..video.intrinsics import load_intrinsics

    calibrated = {p.stem: p for p in sorted(idir.glob("*.yaml"))} if idir.is_dir() else {}
    if rig is None and not calibrated:
        return None
    cams: dict[str, dict] = {}
    names = list(rig["cameras"]) if rig else []
    names += [n for n in calibrated if n not in names]
    for n in names:
        row: dict[str, Any] = {"calibrated_here": n in calibrated, "rms_px": None, "n_views": None,
                               "source": None, "coverage": None}
        if rig and n in rig["cameras"]:
            c = rig["cameras"][n]
            row.update(fx=c["K"][0][0], fy=c["K"][1][1], cx=c["K"][0][2], cy=c["K"][1][2], dist=c["dist"],
                       width=c["width"], height=c["height"])
        if n in calibrated:
            intr = load_intrinsics(calibrated[n], camera=n)
            row.update(rms_px=_finite_or_none(intr.rms), n_views=int(intr.n_views))
            if rig is None or n not in rig["cameras"]:
                row.update(fx=float(intr.K[0, 0]), fy=float(intr.K[1, 1]), cx=float(intr.K[0, 2]),
                           cy=float(intr.K[1, 2]), dist=[float(x) for x in intr.dist], width=intr.width,
                           height=intr.height)
            side = calibrated[n].with_suffix(".source.json")
            if side.exists():
                s = read_json(side, "intrinsics source record")
                row["source"] = s if isinstance(s, dict) else None
            row["coverage"] = _coverage(getattr(intr, "coverage", None))
        cams[n] = row
    return {"cameras": cams}


def _spread(v: float) -> float | str | None:
    """A bootstrap spread: the number, ``"inf"`` where the fit cannot be inverted, None where not computed."""
    v = float(v)
    return v if math.isfinite(v) else ("inf" if v > 0 else None)


def _coverage(cov) -> dict | None:
    """Where the checkerboard covered the image (:class:`~tensorhand.video.intrinsics.CalibrationCoverage`,
    kept in the calibration's YAML): corners per region of a GY×GX grid (row 0 at the image top) and the
    bootstrap spread (px) of the model at the image corners/edges and region centres."""
    if cov is None:
        return None
    from ..video.intrinsics import PROBE_NAMES

    counts = np.asarray(cov.counts)
    grid = getattr(cov, "spread_grid_px", None)
    return {
        "counts": counts.astype(int).tolist(),
        "fraction": float((counts > 0).mean()),
        "width": int(cov.width), "height": int(cov.height),
        "distortion_model": str(getattr(cov, "distortion_model", "")),
        "spread_px": {k: _spread(v) for k, v in zip(PROBE_NAMES, np.asarray(cov.spread_px).reshape(-1))},
        "spread_grid_px": None if grid is None else [[_spread(v) for v in r] for r in np.asarray(grid)],
    }


def _rig_json(result_dir: Path, name: str) -> tuple[dict | None, Any]:
    """(the rig as plain lists, the checked :class:`~tensorhand.io.Rig`) or (None, None) when absent."""
    from ..io import load_rig

    p = result_dir / name
    if not p.exists():
        return None, None
    rig = load_rig(p)
    cams = {}
    for n, c in rig.cameras.items():
        has = c.has_extrinsics or n == rig.reference_camera
        R = np.eye(3) if n == rig.reference_camera else (c.R_to_ref if has else None)
        T = np.zeros(3) if n == rig.reference_camera else (c.T_to_ref if has else None)
        cams[n] = {
            "K": np.asarray(c.K, float).tolist(), "dist": [float(x) for x in c.dist],
            "width": int(c.width), "height": int(c.height),
            "marker_size_mm": _finite_or_none(c.marker_size_mm),
            "has_extrinsics": bool(has),
            # P_ref = R_to_ref · p_cam − T_to_ref: the camera centre (p_cam = 0) is −T_to_ref and its optical
            # axis (p_cam ∝ z) is R_to_ref's third column
            "center_mm": (-np.asarray(T, float)).tolist() if has else None,
            "axis": np.asarray(R, float)[:, 2].tolist() if has else None,
            "R_to_ref": np.asarray(R, float).tolist() if has else None,
        }
    return {"reference_camera": rig.reference_camera, "marker_size_mm": float(rig.marker_size_mm),
            "cameras": cams}, rig


def _residual(r: Any) -> dict | None:
    if not isinstance(r, dict):
        return None
    return {k: _finite_or_none(r.get(k)) if k != "n" else r.get("n")
            for k in ("n", "mean_mm", "sd_mm", "mean_deg", "sd_deg")}


def _board(result_dir: Path) -> dict | None:
    """Board stage, per camera: the paper's Table 2 (residuals of the pairwise-registered markers), the
    marker size factor, and the bundle adjustment's before/after where it ran."""
    d = _json(result_dir, "board_report.json", "board report")
    if d is None:
        return None
    src = str(result_dir / "board_report.json")
    ba = d.get("bundle_adjustment") if isinstance(d.get("bundle_adjustment"), dict) else None
    ba_cams = ba.get("cameras", {}) if ba else {}
    rows = []
    for cam, c in _get(d, "cameras", src).items():
        if not isinstance(c, dict):
            raise InputError(f"{src}: cameras.{cam}: expected an object")
        b = ba_cams.get(cam, {}) if isinstance(ba_cams.get(cam), dict) else {}
        rows.append({
            "camera": cam,
            "registered": bool(c.get("registered", False)),
            "path": c.get("path"),
            "pair_observations": c.get("pair_observations"),
            "board_observations": c.get("board_observations"),
            "size_factor": _finite_or_none(c.get("size_factor")),
            "marker_size_mm": _finite_or_none(c.get("marker_size_mm")),
            "residuals": _residual(c.get("residuals")),
            "ba_status": b.get("status"),
            "rms_px_before": _finite_or_none((b.get("reprojection_before") or {}).get("rms_px")),
            "rms_px_after": _finite_or_none((b.get("reprojection_after") or {}).get("rms_px")),
            "residuals_after": _residual(b.get("registered_after")),
            "board_residuals_before": _residual(b.get("registered_board_before")),
            "board_residuals_after": _residual(b.get("registered_board_after")),
            "rotation_change_deg": _finite_or_none(b.get("rotation_change_deg")),
            "translation_change_mm": _finite_or_none(b.get("translation_change_mm")),
        })
    solver = ba.get("solver", {}) if ba else {}
    return {
        "rows": rows,
        "n_frames": d.get("n_frames"),
        "rig_used": d.get("rig_used"),
        "warnings": [str(w) for w in d.get("warnings", [])],
        "bundle_adjustment": None if ba is None else {
            "accepted": ba.get("accepted"), "loss": ba.get("loss"), "result": solver.get("result"),
            "outer_steps": solver.get("outer_steps"), "cost_before": _finite_or_none(solver.get("cost_before")),
            "cost_after": _finite_or_none(solver.get("cost_after")), "frames_used": ba.get("frames_used"),
            "observations": ba.get("observations"), "warnings": [str(w) for w in ba.get("warnings", [])]},
    }


def _selection(result_dir: Path) -> dict | None:
    d = _json(result_dir, "selection.json", "selection report")
    if d is None:
        return None
    src = str(result_dir / "selection.json")
    return {
        "n_visible": d.get("n_visible"),
        "decided": dict(_get(d, "decided", src)),
        "undecided_fraction": _finite_or_none(d.get("undecided_fraction")),
        "per_camera": d.get("per_camera", {}),
        "undecided_ranges": list(d.get("undecided_ranges", [])),
        "undecided_ranges_total": d.get("undecided_ranges_total", len(d.get("undecided_ranges", []))),
        "alg2_iterations": d.get("alg2_iterations"),
        "delta": d.get("delta"),
        "zero": d.get("zero"),
        "screened": d.get("screened"),
        "warnings": [str(w) for w in d.get("warnings", [])],
    }


def _process(result_dir: Path) -> dict | None:
    d = _json(result_dir, "process_report.json", "process report")
    if d is None:
        return None
    src = str(result_dir / "process_report.json")
    problems = _get(d, "problems", src, list)
    by_stage: dict[str, list[dict]] = {}
    for i, p in enumerate(problems):
        if not isinstance(p, dict) or "stage" not in p or "message" not in p:
            raise InputError(f"{src}: problems[{i}]: expected an object with 'stage' and 'message'")
        by_stage.setdefault(str(p["stage"]), []).append(
            {"message": str(p["message"]), "camera": p.get("camera"), "file": p.get("file"),
             "fatal": bool(p.get("fatal", False))})
    return {
        "session": d.get("session"), "cameras": d.get("cameras"), "reference_camera": d.get("reference_camera"),
        "n_frames": d.get("n_frames"), "rig_used": d.get("rig_used"), "partial": bool(d.get("partial", False)),
        "detected_entries_per_camera": d.get("detected_entries_per_camera"),
        "timings": {k: _finite_or_none(v) for k, v in (d.get("timings") or {}).items()},
        "problems_by_stage": by_stage,
        "n_problems": len(problems),
        "suppressed_library_warnings": d.get("suppressed_library_warnings", {}),
        "camera_table": d.get("camera_table") if isinstance(d.get("camera_table"), str) else None,
        "rig_check": _rig_check(d.get("rig_check"), src),
    }


def _rig_check(rc: Any, src: str) -> dict | None:
    """The rig checked against the hand session (``process_report.json``'s ``rig_check``), per camera."""
    if not isinstance(rc, dict) or not rc.get("cameras"):
        return None
    if not isinstance(rc["cameras"], dict):
        raise InputError(f"{src}: rig_check.cameras: expected an object")
    keys = ("flagged", "reference", "rotation_change_deg", "rotation_se_deg", "translation_change_mm",
            "translation_se_mm", "threshold_deg", "threshold_mm", "n_frames")
    return {"method": rc.get("method"), "flagged": list(rc.get("flagged", [])),
            "recalibrated": list(rc.get("recalibrated", [])),
            "cameras": {n: {k: (c.get(k) if isinstance(c, dict) else None) for k in keys}
                        for n, c in rc["cameras"].items()}}


def _detections(result_dir: Path):
    from ..io import load_detections

    p = result_dir / "detections.npz"
    return load_detections(p) if p.exists() else None


def _marker_counts(det, max_points: int) -> dict:
    """Detected markers per camera and frame (the paper's Fig. 13); None where a camera has no frame."""
    visible = np.isfinite(det.corners).all(axis=(-1, -2))  # (F, C, M): a detected entry has all 8 numbers
    counts = visible.sum(-1).astype(float)  # (F, C)
    ex = det.extra
    if "frame_offsets" in ex and "camera_frames" in ex:  # session frame k = camera frame k + offset
        k = np.arange(counts.shape[0])[:, None] + np.asarray(ex["frame_offsets"])[None, :]
        counts[~((k >= 0) & (k < np.asarray(ex["camera_frames"])[None, :]))] = np.nan
    F = counts.shape[0]
    stride = display_stride(F, max_points)
    frames = np.arange(0, F, stride)
    return {
        "frames": frames.tolist(),
        "stride": stride,
        "n_frames": F,
        "n_markers": int(visible.shape[-1]),
        "fps": float(det.fps),
        "cameras": {n: [None if not math.isfinite(v) else int(v) for v in counts[frames, j]]
                    for j, n in enumerate(det.camera_names)},
        "mean": {n: _finite_or_none(np.nanmean(counts[:, j])) if np.isfinite(counts[:, j]).any() else None
                 for j, n in enumerate(det.camera_names)},
    }


def _angles(result_dir: Path, max_points: int) -> dict | None:
    import pandas as pd

    p = result_dir / "angles.parquet"
    if not p.exists():
        return None
    try:
        df = pd.read_parquet(p)
    except Exception as e:  # pyarrow's errors for a truncated or foreign file
        raise InputError(f"{p}: cannot read the angles table ({type(e).__name__}: {str(e)[:200]})") from None
    need = ("frame", "joint", "dof", "method", "angle_deg")
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise InputError(f"{p}: missing column(s) {missing}; a tensorhand angles table has {list(need)}")
    if df.empty:
        return {"dofs": {}, "joints": [], "methods": [], "stride": 1, "n_frames": 0, "fps": None, "nan_fraction": {}}
    frames_all = np.sort(df["frame"].unique())
    stride = display_stride(len(frames_all), max_points)
    keep = set(frames_all[::stride].tolist())
    fps = None
    if "time_s" in df.columns:
        t = df[df["frame"] > 0]
        if len(t):
            r = t.iloc[0]
            fps = _finite_or_none(r["frame"] / r["time_s"]) if r["time_s"] else None
    joints = list(dict.fromkeys(str(j) for j in df["joint"].astype(str)))
    methods = sorted({str(m) for m in df["method"].astype(str)},
                     key=lambda m: _METHOD_ORDER.index(m) if m in _METHOD_ORDER else len(_METHOD_ORDER))
    nan_fraction = {m: float(g["angle_deg"].isna().mean()) for m, g in df.groupby(df["method"].astype(str))}
    sub = df[df["frame"].isin(keep)]
    dofs: dict[str, dict] = {}
    for (dof, joint, method), g in sub.groupby([sub["dof"].astype(str), sub["joint"].astype(str),
                                                sub["method"].astype(str)], sort=False):
        g = g.sort_values("frame")
        a = g["angle_deg"].to_numpy(float)
        dofs.setdefault(dof, {}).setdefault(joint, {})[method] = {
            "frame": g["frame"].to_numpy().tolist(),
            "angle_deg": [None if not math.isfinite(x) else x for x in a.tolist()],
        }
    order = {d: i for i, d in enumerate(_DOF_ORDER)}
    dofs = dict(sorted(dofs.items(), key=lambda kv: order.get(kv[0], len(order))))
    return {"dofs": dofs, "joints": joints, "methods": methods, "stride": stride, "n_frames": len(frames_all),
            "fps": fps, "nan_fraction": nan_fraction}


# --------------------------------------------------------------------------------------------- public


def gather_report(result_dir: str | os.PathLike, max_points: int = DEFAULT_MAX_POINTS,
                  cloud_frames: int = DEFAULT_CLOUD_FRAMES,
                  intrinsics_dir: str | os.PathLike | None = None) -> dict[str, Any]:
    """Everything the session report shows, read from a result directory into a plain dict.

    Args:
        result_dir: a ``tensorhand process`` or ``tensorhand angles`` output folder.
        max_points: most frames per displayed series; longer ones are thinned (``stride`` in the section).
        cloud_frames: most frames whose marker centres enter the 3-D rig view.
        intrinsics_dir: where the calibrations of this session are (default ``result_dir/intrinsics``; it is a
            cache outside the output set, so a report built in the staging folder names the final one).

    Returns:
        A dict of sections: ``sync``, ``intrinsics``, ``rig``, ``rig_closed_form``, ``board``, ``cloud``,
        ``selection``, ``marker_counts``, ``angles``, ``process`` (``None`` where the file behind it is
        absent) plus ``result_dir`` and ``files`` (which known files were found). Numbers are the files'
        own (NaN/inf as None), only the series thinned.

    Raises:
        InputError: ``result_dir`` is not a folder or holds none of the result files; a present file is
            unreadable or malformed (the message names it).
    """
    d = Path(result_dir)
    if not d.is_dir():
        raise InputError(f"{d}: not a folder; expected a tensorhand result directory (the --out of "
                         "'tensorhand process' or 'tensorhand angles')")
    files = {n: (d / n).exists() for n in KNOWN_FILES}
    if not any(files.values()):
        raise InputError(f"{d}: not a tensorhand result directory: none of {list(KNOWN_FILES)} is there")
    rig, rig_obj = _rig_json(d, "rig.json")
    rig_cf, _ = _rig_json(d, "rig_closed_form.json")
    det = _detections(d)
    cloud = None
    if det is not None and rig_obj is not None:
        from .cloud import marker_cloud

        cloud = marker_cloud(det, rig_obj, cloud_frames, source=str(d / "detections.npz"))
    return {
        "result_dir": str(d.resolve()),
        "files": files,
        "process": _process(d),
        "sync": _sync(d),
        "intrinsics": _intrinsics(Path(intrinsics_dir) if intrinsics_dir is not None else d / "intrinsics", rig),
        "rig": rig,
        "rig_closed_form": rig_cf,
        "board": _board(d),
        "cloud": cloud,
        "selection": _selection(d),
        "marker_counts": None if det is None else _marker_counts(det, max_points),
        "angles": _angles(d, max_points),
        "max_points": max_points,
    }
