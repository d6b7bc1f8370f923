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
           "compare_methods", "compare_truth", "pair_points", "plot_bland_altman", "markdown_table", "STAT_COLUMNS"]

#: Limits of agreement: bias ± LOA_Z · SD of the differences (Bland & Altman 1986).
LOA_Z = 1.96
#: Columns of a comparison table, in order.
STAT_COLUMNS = ["joint", "dof", "a", "b", "n", "bias_deg", "sd_deg", "loa_low_deg", "loa_high_deg", "rms_deg", "r"]
#: Bone (kinematic) truth: the commanded chain angles.
BONE = ("kinematic", "true")
_ANGLE_COLUMNS = ("frame", "joint", "dof", "method", "variant", "angle_deg")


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


def _truth_from_npz(p: Path) -> pd.DataFrame:
    """A rendered/simulated session's ``truth.npz`` → long truth table (absolute angles)."""
    try:
        z = np.load(p, allow_pickle=False)
        keys = set(z.files)
        if "joint_names" not in keys:
            raise InputError(f"{p}: key 'joint_names' missing (expected a truth.npz of tensorhand simulate or "
                             "render-session)")
        joints = [str(j) for j in z["joint_names"]]
        arrays = {k: z[k] for k in keys if k.startswith("angles_") or k == "joint_angles_kinematic"}
    except InputError:
        raise
    except Exception as e:
        raise InputError(f"{p}: cannot read the truth ({type(e).__name__}: {e})") from None
    blocks = []
    for k, arr in sorted(arrays.items()):
        if k == "joint_angles_kinematic":
            method, variant = BONE
        elif k == "angles_orient_mat":
            method, variant = "orient_mat", "mean"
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


def load_truth(path: str | os.PathLike) -> pd.DataFrame:
    """Read a truth: ``truth_angles.parquet`` (``tensorhand simulate``) or ``truth.npz`` (simulate or render-session).

    A folder is searched for ``truth_angles.parquet`` then ``truth.npz``.

    Returns:
        Long table frame, joint, dof, method, variant, angle_deg of *absolute* truth
        angles (method ``kinematic`` / variant ``true`` = the bone truth).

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
        return _truth_from_npz(p)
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


def truth_series_for(series: str, truth_series: Sequence[str]) -> str:
    """The truth series a method is judged against on the marker poses: its own definition where
    the truth has it (``pos/paper``, ``orient_x/projected`` …), else the orient-mat truth
    (orient-mat variants, fused: YZX angles of the true relative marker rotations)."""
    return series if series in truth_series else "orient_mat/mean"


def compare_truth(angles: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """Errors of every series against the truth: ``b`` = ``truth:marker`` (the method's own
    definition on the true marker poses, :func:`truth_series_for`) and ``truth:bone`` (kinematic).

    ``truth`` must already be relative where ``angles`` are (:func:`relative_truth`); rows are
    matched by frame, joint and DOF.
    """
    w = wide_angles(angles)
    frames = w.index.to_numpy()
    tw = wide_angles(truth, frames)
    tnames = series_names(tw)
    rows: list[dict] = []
    for s in series_names(w):
        A = _block(w, s)
        ts = truth_series_for(s, tnames)
        if ts in tnames:
            rows += _rows(A, _block(tw, ts), s, "truth:marker")
        if "/".join(BONE) in tnames:
            rows += _rows(A, _block(tw, "/".join(BONE)), s, "truth:bone")
    return _table(rows)


def pair_points(angles: pd.DataFrame, a: str, b: str, truth: pd.DataFrame | None = None,
                wide: pd.DataFrame | None = None, truth_wide: pd.DataFrame | None = None
                ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Bland–Altman points per DOF, pooled over joints: ``{dof: (mean of a and b, a − b)}``.

    ``b`` is a series name, or ``truth:marker`` / ``truth:bone`` with ``truth`` given.
    ``wide`` / ``truth_wide``: the tables' :func:`wide_angles` when the caller has them (many pairs).
    """
    w = wide_angles(angles) if wide is None else wide
    A = _block(w, a)
    if b.startswith("truth:"):
        if truth is None and truth_wide is None:
            raise InputError(f"pair_points: {b} needs a truth table")
        tw = wide_angles(truth, w.index.to_numpy()) if truth_wide is None else truth_wide
        tn = series_names(tw)
        B = _block(tw, truth_series_for(a, tn) if b == "truth:marker" else "/".join(BONE))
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
