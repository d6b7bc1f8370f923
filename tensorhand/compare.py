"""Agreement between the methods of one processed session, and their errors against a truth.

For a study on real recordings there is no truth: what it can report is how far
the methods (pos, orient-x, orient-mat, fused and their variants) agree with
each other, per joint and DOF — Bland–Altman bias and 95 % limits of agreement,
RMS difference, Pearson correlation, number of pairs. With a truth (the
simulator's ``truth_angles.parquet`` or a rendered session's ``truth.npz``) the
same statistics of each method against it are its true errors.

Convention: angles in degrees, flexion and radial deviation positive (the
engine's and the truth's reported convention). A difference is always
``a − b`` (the first series minus the second; against a truth, method − truth).
Pairs are the frames where both series are finite; a series is named
``method/variant``. The engine reports angles relative to a resting pose; the
truth is made comparable by :func:`relative_truth` (its value at the resting
frame subtracted, frame 0 by default: the simulated hand is at rest there).

Everything here is pure table/array maths; :mod:`tensorhand.cli.compare` reads
the files and writes the outputs.
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from ._checks import check_shape
from .errors import InputError
from .layout import DOFS

__all__ = ["LOA_Z", "agreement", "load_angles", "load_truth", "relative_truth", "wide_angles", "series_names",
           "compare_methods", "compare_truth", "pair_points", "plot_bland_altman", "markdown_table", "STAT_COLUMNS",
           "MARKER_TRUTH", "series_conventions", "marker_truth", "truth_series_for", "conventions_markdown"]

#: Limits of agreement: bias ± LOA_Z · SD of the differences (Bland & Altman 1986).
LOA_Z = 1.96
#: Columns of a comparison table, in order.
STAT_COLUMNS = ["joint", "dof", "a", "b", "n", "bias_deg", "sd_deg", "loa_low_deg", "loa_high_deg", "rms_deg", "r"]
#: Bone (kinematic) truth: the commanded chain angles.
BONE = ("kinematic", "true")
_ANGLE_COLUMNS = ("frame", "joint", "dof", "method", "variant", "angle_deg")
#: The orient-mat truth series on the true marker poses by (segment frame, zero): ``angles`` = absolute angles
#: (their value at the resting frame subtracted by :func:`relative_truth`, or none for ``--zero absolute``),
#: ``rotation`` = ``yzx(J_restᵀ J)`` with ``J_rest`` the truth at the resting frame.
MARKER_TRUTH = {("proximal", "angles"): "orient_mat/mean", ("midpoint", "angles"): "orient_mat/midpoint",
                ("proximal", "rotation"): "orient_mat/mean_rest_rotation",
                ("midpoint", "rotation"): "orient_mat/midpoint_rest_rotation"}


def agreement(a: np.ndarray, b: np.ndarray) -> dict[str, np.ndarray]:
    """Bland–Altman statistics of paired measurements, column by column.

    Args:
        a, b: (N, K) paired values (N pairs of K independent series; (N,) is one series),
            NaN where a value is missing; a pair counts where both are finite.

    Returns:
        ``n`` (K,) pairs; ``bias`` (K,) mean of ``a − b``; ``sd`` (K,) its SD (ddof 1);
        ``loa_low`` / ``loa_high`` (K,) ``bias ∓ LOA_Z · sd``; ``rms`` (K,) root mean square
        of ``a − b``; ``r`` (K,) Pearson correlation of ``a`` and ``b``. NaN where a column
        has too few pairs (``sd``, ``r``: fewer than 2, or no variance).
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    one = a.ndim == 1
    if one:
        a, b = a[:, None], b[:, None]
    s = check_shape(a, "N K", "a")
    check_shape(b, "N K", "b", s)
    ok = np.isfinite(a) & np.isfinite(b)
    n = ok.sum(0)
    az, bz = np.where(ok, a, 0.0), np.where(ok, b, 0.0)
    d = az - bz
    with np.errstate(invalid="ignore", divide="ignore"):
        nn = np.where(n > 0, n, np.nan)
        bias = d.sum(0) / nn
        rms = np.sqrt((d ** 2).sum(0) / nn)
        dc = np.where(ok, d - bias, 0.0)
        sd = np.sqrt((dc ** 2).sum(0) / np.where(n > 1, n - 1, np.nan))
        ma, mb = az.sum(0) / nn, bz.sum(0) / nn
        ac, bc = np.where(ok, a - ma, 0.0), np.where(ok, b - mb, 0.0)
        den = np.sqrt((ac ** 2).sum(0) * (bc ** 2).sum(0))
        r = np.where((n > 1) & (den > 0), (ac * bc).sum(0) / np.where(den > 0, den, np.nan), np.nan)
    out = {"n": n.astype(np.int64), "bias": bias, "sd": sd, "loa_low": bias - LOA_Z * sd,
           "loa_high": bias + LOA_Z * sd, "rms": rms, "r": r}
    return {k: (v[0] if one else v) for k, v in out.items()}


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
    from .layout import load_layout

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
    from .synth.truth import midpoint_segment_rotations, rest_rotation_angles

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
        from .synth.truth import orient_mat_angles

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


def wide_angles(df: pd.DataFrame, frames: np.ndarray | None = None) -> pd.DataFrame:
    """Long angle table → frame × (joint, dof, series) table; series = ``method/variant``.

    ``frames``: the frame index to align to (default: the table's own frames, sorted).
    """
    s = df.assign(series=df["method"].astype(str) + "/" + df["variant"].astype(str))
    w = s.pivot_table(index="frame", columns=["joint", "dof", "series"], values="angle_deg", aggfunc="first",
                      dropna=False, observed=True)
    w = w.dropna(axis=1, how="all")  # the pivot's (joint, dof, series) combinations the table does not hold
    return w.reindex(np.sort(w.index.to_numpy()) if frames is None else frames)


def series_names(wide: pd.DataFrame) -> list[str]:
    """The ``method/variant`` series of a wide table, in the engine's method order."""
    order = {m: i for i, m in enumerate(("pos", "orient_x", "orient_mat", "fused"))}
    names = list(dict.fromkeys(wide.columns.get_level_values("series")))
    return sorted(names, key=lambda s: (order.get(s.split("/")[0], 99), s))


def _block(wide: pd.DataFrame, series: str) -> pd.DataFrame:
    return wide.xs(series, axis=1, level="series")


def _rows(A: pd.DataFrame, B: pd.DataFrame, a: str, b: str) -> list[dict]:
    """Statistics rows of A − B for their common (joint, dof) columns and per DOF pooled over joints."""
    cols = A.columns.intersection(B.columns)
    if len(cols) == 0:
        return []
    Av, Bv = A[cols].to_numpy(np.float64), B[cols].to_numpy(np.float64)
    st = agreement(Av, Bv)
    rows = [{"joint": j, "dof": d, "a": a, "b": b, **{k: st[k][i] for k in st}} for i, (j, d) in enumerate(cols)]
    dofs = np.asarray(cols.get_level_values("dof"))
    for d in [x for x in DOFS if x in set(dofs)]:
        m = dofs == d
        sp = agreement(Av[:, m].reshape(-1), Bv[:, m].reshape(-1))
        rows.append({"joint": "all", "dof": d, "a": a, "b": b, **sp})
    return rows


def _table(rows: list[dict]) -> pd.DataFrame:
    t = pd.DataFrame(rows)
    if t.empty:
        return pd.DataFrame(columns=STAT_COLUMNS)
    t = t.rename(columns={"bias": "bias_deg", "sd": "sd_deg", "loa_low": "loa_low_deg", "loa_high": "loa_high_deg",
                          "rms": "rms_deg"})
    return t[STAT_COLUMNS]


def compare_methods(angles: pd.DataFrame) -> pd.DataFrame:
    """Agreement of every pair of series (``method/variant``) per joint and DOF, and pooled (joint ``all``).

    Returns:
        Table with :data:`STAT_COLUMNS`: difference ``a − b`` for each unordered pair in the
        engine's method order.
    """
    w = wide_angles(angles)
    names = series_names(w)
    rows: list[dict] = []
    for a, b in itertools.combinations(names, 2):
        rows += _rows(_block(w, a), _block(w, b), a, b)
    return _table(rows)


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


def compare_truth(angles: pd.DataFrame, truth: pd.DataFrame,
                  conventions: dict[str, dict[str, str | None]] | None = None) -> pd.DataFrame:
    """Errors of every series against the truth: ``b`` = ``truth:marker`` (the method's own
    definition on the true marker poses in its segment frame and zero, :func:`marker_truth`) and
    ``truth:bone`` (kinematic).

    ``truth`` must already be relative where ``angles`` are (:func:`relative_truth`); rows are
    matched by frame, joint and DOF. ``conventions``: :func:`series_conventions` (None: every series in
    proximal frames, by angle differences).

    Returns:
        :data:`STAT_COLUMNS` and ``truth_series`` (the truth's ``method/variant`` each row used).
    """
    w = wide_angles(angles)
    frames = w.index.to_numpy()
    tw = wide_angles(truth, frames)
    tnames = series_names(tw)
    rows: list[dict] = []
    for s in series_names(w):
        A = _block(w, s)
        ts = truth_series_for(s, tnames, None if conventions is None else conventions.get(s))
        if ts in tnames:
            rows += [{**r, "truth_series": ts} for r in _rows(A, _block(tw, ts), s, "truth:marker")]
        if "/".join(BONE) in tnames:
            rows += [{**r, "truth_series": "/".join(BONE)} for r in _rows(A, _block(tw, "/".join(BONE)), s,
                                                                          "truth:bone")]
    t = _table(rows)
    t["truth_series"] = [r["truth_series"] for r in rows] if rows else []
    return t


def conventions_markdown(series: Sequence[str], truth_series: Sequence[str],
                         conventions: dict[str, dict[str, str | None]]) -> str:
    """A markdown list: per series its segment frame, zero, the ``truth:marker`` series used and caveats."""
    L = []
    for s in series:
        c = conventions.get(s, {})
        ts, notes = marker_truth(s, truth_series, c)
        L.append(f"- `{s}`: segment frame {c.get('segment_frame') or 'unknown'}, zero {c.get('zero') or 'unknown'} "
                 f"({c.get('source')}) → `truth:marker` = `{ts}`" + ("; " + "; ".join(notes) if notes else ""))
    return "\n".join(L) + "\n"


def pair_points(angles: pd.DataFrame, a: str, b: str, truth: pd.DataFrame | None = None,
                wide: pd.DataFrame | None = None, truth_wide: pd.DataFrame | None = None,
                conventions: dict[str, dict[str, str | None]] | None = None
                ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Bland–Altman points per DOF, pooled over joints: ``{dof: (mean of a and b, a − b)}``.

    ``b`` is a series name, or ``truth:marker`` / ``truth:bone`` with ``truth`` given.
    ``wide`` / ``truth_wide``: the tables' :func:`wide_angles` when the caller has them (many pairs).
    ``conventions``: as :func:`compare_truth`.
    """
    w = wide_angles(angles) if wide is None else wide
    A = _block(w, a)
    if b.startswith("truth:"):
        if truth is None and truth_wide is None:
            raise InputError(f"pair_points: {b} needs a truth table")
        tw = wide_angles(truth, w.index.to_numpy()) if truth_wide is None else truth_wide
        tn = series_names(tw)
        B = _block(tw, truth_series_for(a, tn, None if conventions is None else conventions.get(a))
                   if b == "truth:marker" else "/".join(BONE))
    else:
        B = _block(w, b)
    cols = A.columns.intersection(B.columns)
    out = {}
    for d in DOFS:
        c = [x for x in cols if x[1] == d]
        if not c:
            continue
        x, y = A[c].to_numpy(np.float64).reshape(-1), B[c].to_numpy(np.float64).reshape(-1)
        ok = np.isfinite(x) & np.isfinite(y)
        out[d] = (0.5 * (x[ok] + y[ok]), x[ok] - y[ok])
    return out


def plot_bland_altman(points: dict[str, tuple[np.ndarray, np.ndarray]], path: str | os.PathLike, title: str,
                      dpi: int = 100) -> Path:
    """One Bland–Altman panel per DOF (difference vs mean, bias and limits of agreement) as a PNG."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    from .io._atomic import atomic_path

    dofs = list(points)
    fig = Figure(figsize=(3.6 * max(len(dofs), 1), 3.2))  # fixed margins: constrained layout doubles the cost
    axes = fig.subplots(1, max(len(dofs), 1), squeeze=False)[0]
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.15, top=0.82, wspace=0.3)
    for ax, d in zip(axes, dofs):
        m, diff = points[d]
        st = agreement(diff, np.zeros_like(diff))
        ax.scatter(m, diff, s=3, alpha=0.35, color="tab:blue", linewidths=0)
        for v, ls in ((st["bias"], "-"), (st["loa_low"], "--"), (st["loa_high"], "--")):
            if np.isfinite(v):
                ax.axhline(v, color="tab:red", ls=ls, lw=1)
        ax.set_title(f"{d}: bias {st['bias']:.2f}°, LoA [{st['loa_low']:.2f}, {st['loa_high']:.2f}]°, "
                     f"n {st['n']}", fontsize=7)
        ax.set_xlabel("mean of the two (deg)", fontsize=7)
        ax.set_ylabel("difference (deg)", fontsize=7)
        ax.tick_params(labelsize=7)
    fig.suptitle(title, fontsize=9)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return Path(path)


def _f(x, nd: int = 2) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"


def markdown_table(table: pd.DataFrame, joints: Sequence[str] | None = None) -> str:
    """A comparison table as markdown (``joints``: only these rows, e.g. ``["all"]``)."""
    t = table if joints is None else table[table["joint"].isin(list(joints))]
    L = ["| joint | dof | a | b | n | bias ° | SD ° | LoA ° | RMS ° | r |",
         "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in t.itertuples(index=False):
        L.append(f"| {r.joint} | {r.dof} | {r.a} | {r.b} | {int(r.n)} | {_f(r.bias_deg)} | {_f(r.sd_deg)} | "
                 f"[{_f(r.loa_low_deg)}, {_f(r.loa_high_deg)}] | {_f(r.rms_deg)} | {_f(r.r, 3)} |")
    return "\n".join(L) + "\n"
