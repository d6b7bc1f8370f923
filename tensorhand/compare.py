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

Everything here is pure table/array maths; the tables and the choice of truth per series come from
:mod:`tensorhand.compare_inputs` (re-exported here); :mod:`tensorhand.cli.compare` writes the outputs.
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from ._checks import check_shape
from .compare_inputs import (BONE, MARKER_TRUTH, load_angles, load_truth, marker_truth, relative_truth,  # noqa: F401
                             series_conventions, truth_series_for)
from .errors import InputError
from .layout import DOFS

__all__ = ["LOA_Z", "agreement", "load_angles", "load_truth", "relative_truth", "wide_angles", "series_names",
           "compare_methods", "compare_truth", "pair_points", "plot_bland_altman", "markdown_table", "STAT_COLUMNS",
           "MARKER_TRUTH", "series_conventions", "marker_truth", "truth_series_for", "conventions_markdown"]

#: Limits of agreement: bias ± LOA_Z · SD of the differences (Bland & Altman 1986).
LOA_Z = 1.96
#: Columns of a comparison table, in order.
STAT_COLUMNS = ["joint", "dof", "a", "b", "n", "bias_deg", "sd_deg", "loa_low_deg", "loa_high_deg", "rms_deg", "r"]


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
