"""What ``tensorhand compare`` compares: angle and truth tables read from files, and the truth each series is
judged against.

:func:`load_angles` reads a processed session's angle table; :func:`load_truth` a simulated or rendered
session's truth (``truth_angles.parquet`` / ``truth.npz``, completed from its marker rotations where an
older file lacks a series, :mod:`tensorhand.truth_angles`), :func:`relative_truth` makes it relative to the
resting pose. Which truth judges a series (``truth:marker``) depends on the segment frame and zero it was
reported in, which :func:`series_conventions` reads from the result's ``selection.json`` and
:func:`marker_truth` turns into a truth series, with a caveat for everything it could not know.
:mod:`tensorhand.compare` computes the statistics.

Convention: angles in degrees (the engine's reported signs); series are named ``method/variant``; the
bone truth is ``kinematic/true``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from ._checks import check_shape
from .errors import InputError
from .layout import DOFS, load_layout
from .truth_angles import midpoint_segment_rotations, orient_mat_angles, rest_rotation_angles

__all__ = ["BONE", "MARKER_TRUTH", "load_angles", "load_truth", "relative_truth", "series_conventions",
           "marker_truth", "truth_series_for"]


#: Bone (kinematic) truth: the commanded chain angles.
BONE = ("kinematic", "true")
#: Columns an angles table must have.
_ANGLE_COLUMNS = ("frame", "joint", "dof", "method", "variant", "angle_deg")


#: The orient-mat truth series on the true marker poses by (segment frame, zero): ``angles`` = absolute angles
#: (their value at the resting frame subtracted by :func:`relative_truth`, or none for ``--zero absolute``),
#: ``rotation`` = ``yzx(J_restᵀ J)`` with ``J_rest`` the truth at the resting frame.
MARKER_TRUTH = {("proximal", "angles"): "orient_mat/mean", ("midpoint", "angles"): "orient_mat/midpoint",
                ("proximal", "rotation"): "orient_mat/mean_rest_rotation",
                ("midpoint", "rotation"): "orient_mat/midpoint_rest_rotation"}


def load_angles(path: str | os.PathLike) -> pd.DataFrame:
    """Read an ``angles.parquet`` (or ``.csv``) of the engine; checks its columns.

    Raises:
        InputError: the file is missing or unreadable, or lacks one of the columns
            frame, joint, dof, method, variant, angle_deg (naming the file).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file (expected the angles table of a processed session)")
    try:
        df = pd.read_csv(p) if p.suffix == ".csv" else pd.read_parquet(p)
    except Exception as e:  # a damaged or foreign file
        raise InputError(f"{p}: cannot read the angles table ({type(e).__name__}: {e})") from None
    miss = [c for c in _ANGLE_COLUMNS if c not in df.columns]
    if miss:
        raise InputError(f"{p}: missing column(s) {miss}; an angles table has {list(_ANGLE_COLUMNS)}")
    df = df[list(_ANGLE_COLUMNS)].copy()
    for c in ("joint", "dof", "method", "variant"):
        df[c] = df[c].astype(str)
    try:
        df["frame"] = df["frame"].astype(np.int64)
        df["angle_deg"] = df["angle_deg"].astype(np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{p}: columns frame / angle_deg must be numeric ({e})") from None
    bad = sorted(set(df["dof"]) - set(DOFS))
    if bad:
        raise InputError(f"{p}: unknown dof value(s) {bad}; expected {list(DOFS)}")
    return df


def _npz_layout_indices(z: dict[str, np.ndarray], joints: list[str]):
    """The bundled layout's indices for a truth.npz (its handedness; joint and segment names must match), or None.

    A truth.npz does not name its layout; the simulator and renderer use the bundled ``right_hand`` /
    ``left_hand`` unless given a YAML, which this cannot see (then None: no midpoint / rotation truth).
    """
    if "handedness_sign" not in z or "marker_ids" not in z:
        return None
    try:
        lay = load_layout("right_hand" if float(z["handedness_sign"]) > 0 else "left_hand")
        if [j.name for j in lay.joints] != joints:
            return None
        if "segment_names" in z and [str(x) for x in z["segment_names"]] != list(lay.segments):
            return None
        return lay.indices([int(m) for m in z["marker_ids"]], source="truth.npz")
    except InputError:
        return None


def _marker_truth_arrays(p: Path, z: dict[str, np.ndarray], joints: list[str],
                         rest_frame: int | None) -> dict[str, np.ndarray]:
    """Truth arrays computed from ``R_marker``: the midpoint angles where the file predates the key
    ``angles_orient_mat_midpoint``, and with ``rest_frame`` the two rotation-relative series (keys
    ``rest_rotation_orient_mat_mean`` / ``_midpoint``), each (F, J, 3) degrees. Empty where the file has no
    ``R_marker`` or its layout is not a bundled one."""
    if "R_marker" not in z:
        return {}
    ix = _npz_layout_indices(z, joints)
    if ix is None:
        return {}
    R = np.asarray(z["R_marker"], np.float64)
    check_shape(R, "F M 3 3", f"{p}: R_marker")
    hs = float(z["handedness_sign"])
    Rp = R[:, ix.seg_prox]
    Rm = midpoint_segment_rotations(R, ix.seg_prox, ix.seg_dist)
    out = {}
    if "angles_orient_mat_midpoint" not in z:
        out["angles_orient_mat_midpoint"] = orient_mat_angles(Rm[:, ix.joint_prox], Rm[:, ix.joint_dist], hs)
    if rest_frame is not None:
        if not 0 <= rest_frame < R.shape[0]:
            raise InputError(f"{p}: no resting frame {rest_frame} (R_marker has {R.shape[0]} frames)")
        for var, Rs in (("mean", Rp), ("midpoint", Rm)):
            out[f"rest_rotation_orient_mat_{var}"] = rest_rotation_angles(Rs, ix.joint_prox, ix.joint_dist,
                                                                          rest_frame, hs)
    return out


def _truth_from_npz(p: Path, rest_frame: int | None = None) -> pd.DataFrame:
    """A rendered/simulated session's ``truth.npz`` → long truth table (absolute angles, and with ``rest_frame``
    the rotation-relative series, :func:`_marker_truth_arrays`)."""
    try:
        with np.load(p, allow_pickle=False) as zf:
            z = {k: zf[k] for k in zf.files}
        keys = set(z)
        if "joint_names" not in keys:
            raise InputError(f"{p}: key 'joint_names' missing (expected a truth.npz of tensorhand simulate or "
                             "render-session)")
        joints = [str(j) for j in z["joint_names"]]
        arrays = {k: z[k] for k in keys if k.startswith("angles_") or k == "joint_angles_kinematic"}
    except InputError:
        raise
    except Exception as e:
        raise InputError(f"{p}: cannot read the truth ({type(e).__name__}: {e})") from None
    arrays.update(_marker_truth_arrays(p, z, joints, rest_frame))
    blocks = []
    for k, arr in sorted(arrays.items()):
        if k == "joint_angles_kinematic":
            method, variant = BONE
        elif k == "angles_orient_mat":
            method, variant = "orient_mat", "mean"
        elif k.startswith("rest_rotation_orient_mat_"):
            method, variant = "orient_mat", k[len("rest_rotation_orient_mat_"):] + "_rest_rotation"
        else:
            rest = k[len("angles_"):]
            method, _, variant = rest.rpartition("_")
        arr = np.asarray(arr, np.float64)
        if arr.ndim != 3 or arr.shape[1] != len(joints):
            raise InputError(f"{p}: key {k!r} has shape {arr.shape}, expected (F, {len(joints)}, 2 or 3)")
        F = arr.shape[0]
        for di in range(min(arr.shape[2], len(DOFS))):
            blocks.append(pd.DataFrame({
                "frame": np.repeat(np.arange(F, dtype=np.int64), len(joints)),
                "joint": np.tile(joints, F), "dof": DOFS[di], "method": method, "variant": variant,
                "angle_deg": arr[:, :, di].reshape(-1)}))
    if not blocks:
        raise InputError(f"{p}: no truth angle arrays (angles_* / joint_angles_kinematic)")
    return pd.concat(blocks, ignore_index=True)


def load_truth(path: str | os.PathLike, rest_frame: int | None = None) -> pd.DataFrame:
    """Read a truth: ``truth_angles.parquet`` (``tensorhand simulate``) or ``truth.npz`` (simulate or render-session).

    A folder is searched for ``truth_angles.parquet`` then ``truth.npz``.

    Args:
        rest_frame: with a ``truth.npz`` holding ``R_marker``, also the orient-mat truths relative to this
            frame as a rotation (variants ``mean_rest_rotation`` / ``midpoint_rest_rotation``,
            :data:`MARKER_TRUTH`; zero at that frame). None: only the absolute angles.

    Returns:
        Long table frame, joint, dof, method, variant, angle_deg of *absolute* truth
        angles (method ``kinematic`` / variant ``true`` = the bone truth; ``orient_mat/midpoint``
        in midpoint segment frames, computed from ``R_marker`` where an older file lacks it).

    Raises:
        InputError: naming the file when it is missing, unreadable or malformed.
    """
    p = Path(path)
    if p.is_dir():
        for name in ("truth_angles.parquet", "truth.npz"):
            if (p / name).is_file():
                p = p / name
                break
        else:
            raise InputError(f"{p}: no truth_angles.parquet or truth.npz in this folder")
    if not p.is_file():
        raise InputError(f"{p}: no such file (expected truth_angles.parquet or truth.npz)")
    if p.suffix == ".npz":
        return _truth_from_npz(p, rest_frame)
    return load_angles(p)


def relative_truth(truth: pd.DataFrame, rest_frame: int | None = 0) -> pd.DataFrame:
    """Truth relative to the resting pose: each series minus its value at ``rest_frame`` (None: unchanged).

    Raises:
        InputError: the truth has no row at ``rest_frame``.
    """
    if rest_frame is None:
        return truth
    keys = ["joint", "dof", "method", "variant"]
    base = truth[truth["frame"] == rest_frame].set_index(keys)["angle_deg"]
    if base.empty:
        raise InputError(f"truth: no row at the resting frame {rest_frame} (frames "
                         f"{int(truth['frame'].min())}–{int(truth['frame'].max())})")
    out = truth.copy()
    out["angle_deg"] = truth["angle_deg"].to_numpy() - base.reindex(pd.MultiIndex.from_frame(truth[keys])).to_numpy()
    return out


def series_conventions(selection: dict | None, series: Sequence[str]) -> dict[str, dict[str, str | None]]:
    """Per series, the segment frame and zero it is reported in, from the result's ``selection.json``.

    * ``fused``: ``segment_frame`` = ``selection["fused_segment_frame"]`` (``proximal`` | ``midpoint``; None
      where the file predates the key: unknown); ``zero`` = ``rotation`` for ``zero.mode == "rest"`` (the
      engine's :func:`tensorhand.rest.rest_relative_rotations`), ``absolute`` for ``absolute``, else
      ``angles``;
    * ``orient_mat``: proximal markers' frames (the engine has no other for it); ``zero`` = ``rotation`` where
      ``selection["zero"]`` has the key ``orient_mat`` (zeroed on the fused resting rotation), else as fused;
    * ``pos``, ``orient_x`` and others: proximal, zero by angles (they have their own truth definitions).

    ``selection`` None (no ``selection.json``): frame and zero unknown (None) for fused and orient-mat.

    Returns:
        ``{series: {"segment_frame": …, "zero": …, "source": what said so}}``.
    """
    z = selection.get("zero") if isinstance(selection, dict) else None
    mode = z.get("mode") if isinstance(z, dict) else None
    zk = None if mode is None else ("rotation" if mode == "rest" else "absolute" if mode == "absolute"
                                    else "angles")
    out: dict[str, dict[str, str | None]] = {}
    for s in series:
        m = s.split("/")[0]
        if m == "fused":
            sf = selection.get("fused_segment_frame") if isinstance(selection, dict) else None
            sf = sf if sf in ("proximal", "midpoint") else None
            out[s] = {"segment_frame": sf, "zero": zk,
                      "source": "no selection.json" if selection is None
                      else "selection.json fused_segment_frame, zero.mode" if sf
                      else "selection.json has no fused_segment_frame"}
        elif m == "orient_mat":
            zo = None if zk is None else ("rotation" if zk == "rotation" and "orient_mat" in z else
                                          "angles" if zk == "rotation" else zk)
            out[s] = {"segment_frame": "proximal", "zero": zo,
                      "source": "no selection.json" if selection is None else "selection.json zero"}
        else:
            out[s] = {"segment_frame": "proximal", "zero": "absolute" if zk == "absolute" else "angles",
                      "source": "the method's definition"}
    return out


def marker_truth(series: str, truth_series: Sequence[str],
                 convention: dict[str, str | None] | None = None) -> tuple[str, list[str]]:
    """The truth series a method is judged against on the marker poses, and the caveats of that choice.

    Its own definition where the truth has it (``pos/paper``, ``orient_x/projected`` …); else the orient-mat
    truth of its segment frame and zero (:data:`MARKER_TRUTH`, ``convention`` from
    :func:`series_conventions`). An unknown frame is taken as proximal and an unknown zero as angle
    differences, and a truth the file lacks falls back (rotation → angles, midpoint → proximal): each such
    step is a caveat in the returned list (empty when the truth is the series' own definition).
    ``convention`` None: the proximal angle-difference truth without caveats (the behaviour before
    conventions were known).
    """
    if series in truth_series:
        return series, []
    if convention is None:
        return MARKER_TRUTH[("proximal", "angles")], []
    notes = []
    sf, zero = convention.get("segment_frame"), convention.get("zero")
    if sf is None:
        notes.append(f"segment frame unknown ({convention.get('source')}): judged in proximal frames")
        sf = "proximal"
    if zero is None:
        notes.append(f"zero unknown ({convention.get('source')}): judged by angle differences")
        zero = "angles"
    zk = "rotation" if zero == "rotation" else "angles"
    name = MARKER_TRUTH[(sf, zk)]
    if name not in truth_series and zk == "rotation":
        notes.append("the truth has no rotation-relative series (needs truth.npz with R_marker): judged by "
                     "angle differences")
        zk = "angles"
        name = MARKER_TRUTH[(sf, zk)]
    if name not in truth_series and sf == "midpoint":
        notes.append("the truth has no midpoint series: judged in proximal frames")
        name = MARKER_TRUTH[("proximal", zk)]
    return name, notes


def truth_series_for(series: str, truth_series: Sequence[str],
                     convention: dict[str, str | None] | None = None) -> str:
    """The truth series of :func:`marker_truth` (without its caveats)."""
    return marker_truth(series, truth_series, convention)[0]
