"""Exports of a result folder (``tensorhand export``): read the result, compute marker centres, write the files.

A result folder (``tensorhand angles`` / ``tensorhand process``) holds ``angles.parquet``; ``process`` also
writes ``detections.npz`` and ``rig.json`` there (for an ``angles`` result, pass them). The angles come from
``angles.parquet`` as they are (one method, the ``--method``); the marker centres are not in the result, so
:func:`marker_centres` recomputes them from the detections and the rig.

Marker centres: every visible entry of a registered camera gives the marker's centre (the size-scaled IPPE
translation, SPEC §4.3) mapped into the reference camera's frame (SPEC Eq. 2), averaged over cameras — pos's
marker positions (:func:`tensorhand.angles.mean_marker_positions`). The two IPPE solutions of a marker share
nearly the same translation (0.13 mm apart in the median, 0.5 mm at most, on the default simulated session), so
the centre hardly depends on the solution choice; the choice used here is that
of Algorithms 1 and 2 (:func:`tensorhand.engine.prepare`, without the fused prediction stage the default engine adds
for the entries they leave undecided, which would need the whole fused fit again), undecided entries taking
solution 0. With the engine's result in memory (``process``), :func:`export_data_from_engine` uses the engine's
final choices instead.

Files (``STEM`` = the method, plus ``_butter6hz`` etc. with a filter): ``STEM.c3d`` (markers and angles),
``STEM.mot`` (angles), ``markers[_butter6hz].trc`` (markers); written as one output set
(:func:`tensorhand.io.outputs.output_dir`) into the result folder or ``out``.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd
import torch

from .._checks import check_shape
from ..errors import InputError
from ..filtering import FilterSpec, butterworth_sos, filter_series, parse_filter

__all__ = ["FORMATS", "ExportData", "marker_centres", "markers_from_detections", "load_export_data",
           "export_data_from_engine",
           "output_names", "write_export_files", "write_exports", "export_result", "parse_formats"]

#: Export formats (``all`` = every one).
FORMATS = ("c3d", "mot", "trc")
DOFS = ("flex_ext", "rad_uln", "self_rot")


@dataclass
class ExportData:
    """What the writers need, as arrays.

    Attributes:
        fps: frame rate (Hz); frames: (F,) session frame indices; time_s: (F,) seconds.
        joints: J joint names; angles: (F, J, 3) degrees (DOFs ``flex_ext, rad_uln, self_rot``), NaN where not
            measured; defined: bool (J, 3) the DOFs the method reports.
        method, variant: of the angles.
        marker_ids: M IDs; markers: (F, M, 3) mm in the reference camera's frame, NaN where not measured, or
            None (no detections); marker_spread: (F, M) mm RMS of the cameras' estimates about the mean;
            marker_cameras: bool (F, M, C) the cameras averaged (``camera_names`` order). Neither goes into the
            C3D (its residual is 0 / −1 only: :mod:`tensorhand.export.c3d`).
        camera_names, reference_camera, handedness: the rig and the hand.
        processing: the filter / gap-filling report (:func:`tensorhand.filtering.filter_series`), or None.
    """

    fps: float
    frames: np.ndarray
    time_s: np.ndarray
    joints: list[str]
    angles: np.ndarray
    defined: np.ndarray
    method: str
    variant: str
    handedness: str = "right"
    marker_ids: list[int] = field(default_factory=list)
    markers: np.ndarray | None = None
    marker_spread: np.ndarray | None = None
    marker_cameras: np.ndarray | None = None
    camera_names: list[str] = field(default_factory=list)
    reference_camera: str = ""
    processing: dict[str, Any] | None = None

    @property
    def prefix(self) -> str:
        return "L_" if self.handedness == "left" else "R_"


def parse_formats(text: str | Sequence[str], option: str = "--format") -> tuple[str, ...]:
    """``c3d``, ``mot``, ``trc``, ``all`` or a comma-separated list → formats (InputError naming ``option``)."""
    items = text.split(",") if isinstance(text, str) else list(text)
    out: list[str] = []
    for it in (i.strip().lower() for i in items):
        if it == "all":
            out.extend(FORMATS)
        elif it in FORMATS:
            out.append(it)
        else:
            raise InputError(f"{option}: unknown format {it!r}; formats are {', '.join(FORMATS)} or all")
    if not out:
        raise InputError(f"{option}: expected at least one of {', '.join(FORMATS)} or all, got {text!r}")
    return tuple(dict.fromkeys(out))


def marker_centres(t_cam: torch.Tensor, valid: torch.Tensor, R_cam: torch.Tensor, T_cam: torch.Tensor) \
        -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Marker centres in the RCS averaged over cameras, with the cameras' spread about the mean.

    Convention: camera j → RCS as ``P_ref = R_j p_j − T_j`` (SPEC Eq. 2); mm.

    Args:
        t_cam: (F, C, M, 3) marker centres in each camera's frame, size-scaled, mm (any values where not valid).
        valid: bool (F, C, M) entries that count (visible in a registered camera).
        R_cam, T_cam: (C, 3, 3), (C, 3) camera → RCS.

    Returns:
        centre (F, M, 3) (NaN where no camera counts), spread (F, M) RMS distance of the cameras' centres from
        it (mm, NaN where none), n_cameras (F, M).
    """
    from ..angles import mean_marker_positions

    s = check_shape(t_cam, "F C M 3", "t_cam")
    check_shape(valid, "F C M", "valid", s)
    centre, n = mean_marker_positions(torch.where(valid[..., None], t_cam, 0.0), valid, R_cam, T_cam)
    P = torch.einsum("cij,fcmj->fcmi", R_cam, torch.where(valid[..., None], t_cam, 0.0)) - T_cam[None, :, None, :]
    d2 = ((P - centre[:, None]) ** 2).sum(-1)
    spread = torch.sqrt(torch.where(valid, d2, 0.0).sum(1) / n)
    return centre, spread, n


def markers_from_detections(det, rig, layout, device: str | torch.device = "cpu", source: str = "detections") \
        -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """Marker centres of the layout's markers from detections and rig (module doc: the choice used).

    Returns:
        centres (F, M, 3) mm float64, spread (F, M) mm, cameras bool (F, M, C) the entries averaged, marker IDs (M).
    """
    from ..engine import EngineOptions, prepare, selected

    with warnings.catch_warnings():  # the engine's input notes were reported when the result was made
        warnings.simplefilter("ignore")
        st, _ = prepare(det, rig, layout, EngineOptions(progress=False, device=device), source)
    _, t, _ = selected(st)
    valid = st.visible & st.registered[None, :, None]
    c, sp, _ = marker_centres(t, valid, st.R_cam, st.T_cam)
    return c.cpu().numpy(), sp.cpu().numpy(), valid.permute(0, 2, 1).cpu().numpy(), list(st.marker_ids)


def _angles_block(df: pd.DataFrame, method: str, joints: Sequence[str], F: int, src: str) \
        -> tuple[np.ndarray, np.ndarray, str]:
    """(F, J, 3) angles, (J, 3) defined mask and the variant of ``method`` from the long table."""
    methods = sorted(str(m) for m in pd.unique(df["method"]))
    if method not in methods:
        raise InputError(f"--method: {method!r} is not in {src} (its methods: {', '.join(methods)})")
    d = df[df["method"] == method]
    variants = sorted(str(v) for v in pd.unique(d["variant"]))
    jidx = {j: i for i, j in enumerate(joints)}
    unknown = sorted(set(str(j) for j in pd.unique(d["joint"])) - set(jidx))
    if unknown:
        raise InputError(f"{src}: joints {unknown} are not in the layout (--layout); its joints: {list(joints)}")
    ji = d["joint"].astype(str).map(jidx).to_numpy()
    di = d["dof"].astype(str).map({k: i for i, k in enumerate(DOFS)}).to_numpy()
    fi = d["frame"].to_numpy()
    A = np.full((F, len(joints), 3), np.nan)
    A[fi, ji, di] = d["angle_deg"].to_numpy(dtype=np.float64)
    defined = np.zeros((len(joints), 3), dtype=bool)
    defined[ji, di] = True
    return A, defined, ",".join(variants)


def load_export_data(result_dir: str | os.PathLike, method: str = "fused", layout: Any = "right_hand",
                     detections: str | os.PathLike | None = None, rig: str | os.PathLike | None = None,
                     need_markers: bool = True, filter_spec: str | FilterSpec | None = None, fill_gaps: int = 0,
                     fill_method: str = "pchip", device: str = "cpu") -> ExportData:
    """Read a result folder into :class:`ExportData` (angles of ``method``; markers when ``need_markers``).

    ``detections``/``rig`` default to the folder's own ``detections.npz``/``rig.json``. With ``filter_spec``
    and/or ``fill_gaps``, angles and markers are gap-filled and filtered (:mod:`tensorhand.filtering`); the
    result folder's raw files are not changed.

    Raises:
        InputError: no ``angles.parquet``, ``method`` not in it, joints not in the layout, markers needed but no
            detections, a bad filter spec or a cut-off at or above the Nyquist frequency (naming the option).
    """
    from ..io import load_detections, load_rig
    from ..layout import load_layout

    res = Path(result_dir)
    if not res.is_dir():
        raise InputError(f"RESULT_DIR {res}: not a folder")
    ap = res / "angles.parquet"
    if not ap.exists():
        raise InputError(f"RESULT_DIR {res}: no angles.parquet (a folder written by tensorhand angles or process)")
    try:
        df = pd.read_parquet(ap)
    except Exception as e:  # a damaged file: say which
        raise InputError(f"{ap}: cannot be read as Parquet ({type(e).__name__}: {e})") from None
    missing = {"frame", "time_s", "joint", "dof", "method", "variant", "angle_deg"} - set(df.columns)
    if missing:
        raise InputError(f"{ap}: missing columns {sorted(missing)}")
    spec = parse_filter(filter_spec) if filter_spec is not None else None
    lay = layout if hasattr(layout, "joints") else load_layout(layout)
    joints = [j.name for j in lay.joints]

    det_p = Path(detections) if detections is not None else res / "detections.npz"
    rig_p = Path(rig) if rig is not None else res / "rig.json"
    det = load_detections(det_p) if det_p.exists() else None
    if need_markers and det is None:
        raise InputError(f"--detections: {det_p} does not exist; marker trajectories (c3d, trc) need the "
                         f"session's detections.npz and rig.json (tensorhand process writes them into its --out; "
                         f"for a tensorhand angles result give --detections and --rig)")
    if need_markers and not rig_p.exists():
        raise InputError(f"--rig: {rig_p} does not exist; marker trajectories (c3d, trc) need the rig")

    n_frames = int(df["frame"].max()) + 1 if len(df) else 0
    if det is not None:
        if det.shape[0] < n_frames:
            raise InputError(f"--detections: {det_p} has {det.shape[0]} frames, {ap} has {n_frames}")
        n_frames = det.shape[0]
        fps = float(det.fps)
    else:
        f, t = df["frame"].to_numpy(), df["time_s"].to_numpy()
        fps = float(np.median(f[f > 0] / t[f > 0])) if (f > 0).any() else float("nan")
    angles, defined, variant = _angles_block(df, method, joints, n_frames, str(ap))
    if spec is not None:
        butterworth_sos(spec, fps)  # a cut-off at or above Nyquist fails before the marker centres are computed
    frames = np.arange(n_frames)
    data = ExportData(fps=fps, frames=frames, time_s=frames / fps, joints=joints, angles=angles, defined=defined,
                      method=method, variant=variant, handedness=lay.handedness)
    if need_markers:
        r = load_rig(rig_p)
        data.markers, data.marker_spread, data.marker_cameras, data.marker_ids = markers_from_detections(
            det, r, lay, device, str(det_p))
        data.camera_names, data.reference_camera = list(det.camera_names), r.reference_camera
    else:
        if rig_p.exists():
            r = load_rig(rig_p)
            data.camera_names, data.reference_camera = list(r.cameras), r.reference_camera
    return _process(data, spec, fill_gaps, fill_method)


def _process(data: ExportData, spec: FilterSpec | None, fill_gaps: int, fill_method: str) -> ExportData:
    """Gap filling and filtering of the angles and markers (in place; the report in ``data.processing``)."""
    if spec is None and not fill_gaps:
        return data
    data.angles, rep = filter_series(data.angles, data.fps, spec, fill_gaps, fill_method)
    data.angles = np.where(data.defined[None], data.angles, np.nan)
    if data.markers is not None:
        data.markers, rep_m = filter_series(data.markers, data.fps, spec, fill_gaps, fill_method)
        spread_ok = np.isfinite(data.markers).all(-1)
        data.marker_spread = np.where(spread_ok, np.nan_to_num(data.marker_spread), np.nan)
        rep = {**rep, "markers": {k: rep_m[k] for k in ("filled_samples", "short_run_samples")}}
    data.processing = rep
    return data


def export_data_from_engine(result: Any, reference_camera: str, method: str = "fused",
                            filter_spec: str | FilterSpec | None = None, fill_gaps: int = 0,
                            fill_method: str = "pchip") -> ExportData:
    """:class:`ExportData` from an in-memory :class:`~tensorhand.engine.EngineResult` (what ``process`` has).

    The marker centres use the engine's final solution choices (``result.session``; with the fused prediction
    stage when it ran), so nothing is recomputed; the angles are ``result.angles`` (raw ``angle_deg``).

    Raises:
        InputError: ``method`` not in the result, bad filter spec (naming the option).
    """
    from ..engine import selected

    spec = parse_filter(filter_spec) if filter_spec is not None else None
    st, lay = result.session, result.layout
    F = int(st.corners.shape[0])
    joints = [j.name for j in lay.joints]
    angles, defined, variant = _angles_block(result.angles, method, joints, F, "the engine's result")
    if spec is not None:
        butterworth_sos(spec, st.fps)
    _, t, _ = selected(st)
    valid = st.visible & st.registered[None, :, None]
    c, sp, _ = marker_centres(t, valid, st.R_cam, st.T_cam)
    frames = np.arange(F)
    data = ExportData(fps=float(st.fps), frames=frames, time_s=frames / float(st.fps), joints=joints, angles=angles,
                      defined=defined, method=method, variant=variant, handedness=lay.handedness,
                      marker_ids=list(st.marker_ids), markers=c.cpu().numpy(), marker_spread=sp.cpu().numpy(),
                      marker_cameras=valid.permute(0, 2, 1).cpu().numpy(), camera_names=list(st.camera_names),
                      reference_camera=str(reference_camera))
    return _process(data, spec, fill_gaps, fill_method)


def _stem(data: ExportData) -> str:
    f = (data.processing or {}).get("filter")
    tag = FilterSpec(f["kind"], f["cutoff_hz"], f["order"]).tag if f else ""
    g = (data.processing or {}).get("fill_gaps", {}).get("max_frames", 0)
    return "_".join(x for x in (tag, f"fill{g}" if g else "") if x)


def output_names(data: ExportData, formats: Sequence[str]) -> dict[str, str]:
    """The file name of each format (module doc)."""
    suffix = _stem(data)
    stem = "_".join(x for x in (data.method, suffix) if x)
    names = {"c3d": f"{stem}.c3d", "mot": f"{stem}.mot", "trc": "_".join(x for x in ("markers", suffix) if x) + ".trc"}
    return {f: names[f] for f in formats}


def write_export_files(data: ExportData, out_dir: str | os.PathLike, formats: Sequence[str]) -> list[Path]:
    """Write ``formats`` of ``data`` into ``out_dir`` (each file atomically; names: :func:`output_names`).

    No lock or output set: for a caller that stages its own set (``process`` writing into its staging folder,
    its set then managing :func:`output_names`); otherwise use :func:`write_exports`.
    """
    from .c3d import write_c3d
    from .opensim import write_mot, write_trc

    out = Path(out_dir)
    names = output_names(data, formats)
    if ("c3d" in formats or "trc" in formats) and data.markers is None:
        raise InputError("--format: c3d and trc need marker trajectories (detections and rig)")
    labels = [f"{data.prefix}M{m:02d}" for m in data.marker_ids]
    filt = (data.processing or {}).get("filter")
    filt_txt = "none" if not filt else f"butterworth {filt['cutoff_hz']:g} Hz order {filt['order']} zero-lag"
    g = (data.processing or {}).get("fill_gaps", {}).get("max_frames", 0)
    if g:
        filt_txt += f"; gaps up to {g} frames filled ({data.processing['fill_gaps']['method']})"
    paths = []
    if "c3d" in formats:
        paths.append(write_c3d(
            out / names["c3d"], fps=data.fps, marker_xyz=data.markers, marker_labels=labels, angles=data.angles,
            angle_labels=[f"{data.prefix}{j}Angles" for j in data.joints], angle_defined=data.defined,
            handedness=data.handedness, prefix=data.prefix, camera_names=data.camera_names,
            reference_camera=data.reference_camera, method=data.method, variant=data.variant, filter_text=filt_txt))
    if "mot" in formats:
        ji, di = np.nonzero(data.defined)
        cols = [f"{data.joints[j]}_{DOFS[d]}" for j, d in zip(ji, di)]
        paths.append(write_mot(out / names["mot"], data.time_s, data.angles[:, ji, di], cols,
                               name=f"tensorhand {data.handedness} hand, {data.method}/{data.variant}, "
                                    f"filter: {filt_txt}"))
    if "trc" in formats:
        paths.append(write_trc(out / names["trc"], data.time_s, data.markers, labels, data.fps,
                               first_frame=int(data.frames[0]) + 1 if len(data.frames) else 1))
    return paths


def write_exports(data: ExportData, out_dir: str | os.PathLike, formats: Sequence[str],
                  command: str = "tensorhand export") -> list[Path]:
    """Write ``formats`` of ``data`` into ``out_dir`` as one output set (locked, staged); returns the final paths."""
    from ..io.outputs import output_dir

    if ("c3d" in formats or "trc" in formats) and data.markers is None:
        raise InputError("--format: c3d and trc need marker trajectories (detections and rig)")
    with output_dir(out_dir, command, tuple(output_names(data, formats).values())) as oset:
        write_export_files(data, oset.staging, formats)
        return oset.commit()


def export_result(result_dir: str | os.PathLike, formats: str | Sequence[str] = "all", method: str = "fused",
                  filter_spec: str | FilterSpec | None = None, fill_gaps: int = 0, out: str | os.PathLike | None = None,
                  layout: Any = "right_hand", detections: str | os.PathLike | None = None,
                  rig: str | os.PathLike | None = None, device: str = "cpu") -> list[Path]:
    """Export a result folder: ``formats`` (``c3d``, ``mot``, ``trc``, ``all`` or a list) of ``method``.

    Files go into ``result_dir`` unless ``out`` is given (names: :func:`output_names`), as their own output set
    under the folder's lock: ``process --export`` calls this after its own set is committed and its lock released
    (with the session's layout), or writes into its staging folder with :func:`write_export_files`.

    Raises:
        InputError: bad format, method, filter spec, missing inputs (naming the option).
    """
    fmts = parse_formats(formats)
    data = load_export_data(result_dir, method, layout, detections, rig,
                            need_markers=bool({"c3d", "trc"} & set(fmts)), filter_spec=filter_spec,
                            fill_gaps=fill_gaps, device=device)
    return write_exports(data, Path(out) if out is not None else Path(result_dir), fmts)
