"""What a calibration's coverage means for a run: warnings, the per-camera summary, a coverage picture.

:func:`coverage_warning` is the calibration's own warning (the model is uncertain at
an image corner or edge); :func:`intrinsics_coverage_warnings` warns for the hand
markers a camera saw where the checkerboard never reached;
:func:`intrinsics_summary` / :func:`intrinsics_table` give the numbers of the
run's final table; :func:`save_coverage_png` draws the coverage.

Convention: pixel coordinates are OpenCV's (origin at the centre of the
top-left pixel, x right, y down); a region ``(iy, ix)`` of a GY×GX grid spans
``x ∈ [ix·W/GX, (ix+1)·W/GX)``, ``y ∈ [iy·H/GY, (iy+1)·H/GY)``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..._checks import check_shape
from ...io._atomic import atomic_path
from ...problems import Problem
from .coverage import coverage_counts
from .model import DEFAULT_SPREAD_WARN_PX, PROBE_NAMES, CalibrationCoverage, Intrinsics

__all__ = ["coverage_warning", "intrinsics_coverage_warnings", "intrinsics_summary", "intrinsics_table",
           "save_coverage_png"]


def _uncovered_text(cov: CalibrationCoverage, cells: np.ndarray, limit: int = 4,
                    weight: np.ndarray | None = None) -> str:
    """Runs of flagged regions (``cells`` bool (GY, GX)) per row as pixel ranges, heaviest first.

    With ``weight`` (GY, GX) (hand corners per region) each run says how many corners it holds and the
    largest bootstrap spread at its region centres; runs are then ordered by corners, else by length.
    """
    runs = []  # (weight, row, first column, last column)
    for iy in range(cells.shape[0]):
        cols = np.flatnonzero(cells[iy])
        for run in np.split(cols, np.flatnonzero(np.diff(cols) > 1) + 1) if cols.size else []:
            w = float(weight[iy, run].sum()) if weight is not None else float(run.size)
            runs.append((w, iy, int(run[0]), int(run[-1])))
    runs.sort(key=lambda r: -r[0])
    parts = []
    for w, iy, i0, i1 in runs[:limit]:
        x0, x1, y0, y1 = cov.region_px(iy, i0, i1)
        txt = f"x {x0}–{x1}, y {y0}–{y1} px"
        if weight is not None:
            sp = np.asarray(cov.spread_grid_px[iy, i0:i1 + 1]) if cov.spread_grid_px is not None else np.array([])
            sp = sp[~np.isnan(sp)]
            unc = "" if not sp.size else ", model uncertainty unbounded" if np.isinf(sp).any() \
                else f", model uncertainty ±{sp.max():.1f} px"
            txt += f" ({int(w)} corners{unc})"
        parts.append(txt)
    if len(runs) > limit:
        parts.append(f"and {len(runs) - limit} more")
    return "; ".join(parts)


def coverage_warning(cov: CalibrationCoverage, spread_warn_px: float = DEFAULT_SPREAD_WARN_PX) -> str | None:
    """The calibration's own warning: the model is uncertain (bootstrap) at an image corner or edge midpoint.

    None when every probe's spread is at most ``spread_warn_px`` (or none was computed).
    """
    s = np.asarray(cov.spread_px, np.float64)
    bad = np.isinf(s) | (s > spread_warn_px)
    if not bad.any():
        return None
    worst = [f"{PROBE_NAMES[i]} {'unbounded (the fit folds back)' if np.isinf(s[i]) else f'{s[i]:.1f} px'}"
             for i in np.argsort(-np.nan_to_num(s, nan=-1.0, posinf=1e300))[:4] if bad[i]]
    gx, gy = cov.grid
    return (f"the checkerboard covered {100 * cov.fraction:.0f}% of the image ({gx}x{gy} regions) and the model "
            f"is uncertain where it did not reach (bootstrap spread over {cov.n_resamples} resamples, above "
            f"{spread_warn_px:g} px): {', '.join(worst)}; uncovered: {_uncovered_text(cov, ~cov.covered)}. "
            "Markers seen there are measured through an extrapolated lens model: record the checkerboard near "
            "the image edges and corners too")


def intrinsics_coverage_warnings(
    coverage: "CalibrationCoverage | Intrinsics | None", corners_px: np.ndarray, camera: str,
    min_fraction: float = 0.01, max_spread_px: float = 0.5,
) -> list[Problem]:
    """Warn where a camera's hand markers fall in image regions the checkerboard did not cover.

    A region counts as unconstrained when no checkerboard corner fell in it *and* the model's bootstrap
    spread at its centre exceeds ``max_spread_px`` (or is unknown): an empty region between or beside
    well-covered ones is pinned by its neighbours (a rendered test session with 80 % coverage: spread under
    0.1 px in its empty border regions), while an empty image corner beyond a central board is not.

    Args:
        coverage: the camera's calibration coverage (or its :class:`Intrinsics`); None (intrinsics from
            a file without coverage): no warning.
        corners_px: (N, 2) hand-marker corners (px) seen by the camera, any frames (NaN rows ignored).
        camera: its name (for the message).
        min_fraction: warn only when at least this fraction of the corners lie in uncovered regions.
        max_spread_px: uncovered regions whose bootstrap spread is at most this (px) are not flagged.

    Returns:
        zero or one :class:`~tensorhand.problems.Problem` (stage ``intrinsics``, not fatal) naming the camera
        and the pixel regions (with the corners there and the bootstrap uncertainty).
    """
    check_shape(corners_px, "N 2", "corners_px")
    cov = coverage.coverage if isinstance(coverage, Intrinsics) else coverage
    if cov is None:
        return []
    hand = coverage_counts(np.asarray(corners_px, np.float64), (cov.width, cov.height), cov.grid)
    total = int(hand.sum())
    flagged = (hand > 0) & ~cov.covered
    if cov.spread_grid_px is not None:
        spread = np.asarray(cov.spread_grid_px, np.float64)
        flagged &= ~(spread <= max_spread_px)  # NaN (not computed) stays flagged
    n = int(hand[flagged].sum())
    if total == 0 or n < min_fraction * total:
        return []
    return [Problem("intrinsics", f"camera {camera!r}: {n} of {total} hand-marker corners ({100 * n / total:.1f}%) "
                    "lie where the checkerboard never reached, so its lens model is extrapolated there: "
                    f"{_uncovered_text(cov, flagged, weight=hand)}; record the checkerboard in those regions too "
                    f"(intrinsics: {cov.distortion_model}, {100 * cov.fraction:.0f}% of the image covered)",
                    camera=camera)]


def intrinsics_summary(intr: Intrinsics) -> dict:
    """Per-camera numbers for the run's final table (JSON-ready; None where unknown).

    Keys: ``rms_px``, ``n_views``, ``distortion_model``, ``heldout_rms_px`` (of the chosen model),
    ``coverage_fraction``, ``uncertainty_corners_px`` (largest bootstrap spread over the four image
    corners; ``inf``: unbounded), ``uncertainty_edges_px`` (over the edge midpoints).
    """
    cov = intr.coverage
    out = {"rms_px": None if not np.isfinite(intr.rms) else float(intr.rms), "n_views": int(intr.n_views),
           "distortion_model": None, "heldout_rms_px": None, "coverage_fraction": None,
           "uncertainty_corners_px": None, "uncertainty_edges_px": None}
    if cov is None:
        return out
    s = np.asarray(cov.spread_px, np.float64)
    h = cov.heldout_rms.get(cov.distortion_model, float("nan"))
    out.update(distortion_model=cov.distortion_model, heldout_rms_px=float(h) if np.isfinite(h) else None,
               coverage_fraction=cov.fraction,
               uncertainty_corners_px=None if np.isnan(s[:4]).all() else float(np.nanmax(s[:4])),
               uncertainty_edges_px=None if np.isnan(s[4:]).all() else float(np.nanmax(s[4:])))
    return out


def intrinsics_table(intrinsics: "dict[str, Intrinsics]") -> dict[str, dict]:
    """:func:`intrinsics_summary` per camera name."""
    return {n: intrinsics_summary(i) for n, i in intrinsics.items()}


def save_coverage_png(path: str | os.PathLike, cov: CalibrationCoverage, title: str = "") -> Path:
    """Heat map of the checkerboard corners per region (log colour, counts written in), regions without
    corners hatched, and the bootstrap spread (px) at the region centres; written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gx, gy = cov.grid
    c = np.asarray(cov.counts)
    fig, ax = plt.subplots(figsize=(8, 8 * cov.height / max(cov.width, 1) + 0.8))
    im = ax.imshow(np.log10(1 + c), extent=(0, cov.width, cov.height, 0), cmap="viridis", vmin=0,
                   interpolation="nearest")
    fig.colorbar(im, ax=ax, fraction=0.03, label="log10(1 + corners)")
    for iy in range(gy):
        for ix in range(gx):
            x0, x1, y0, y1 = cov.region_px(iy, ix)
            txt = str(int(c[iy, ix]))
            if cov.spread_grid_px is not None and not np.isnan(cov.spread_grid_px[iy, ix]):
                sp = cov.spread_grid_px[iy, ix]
                txt += "\n±inf" if np.isinf(sp) else f"\n±{sp:.2g} px"
            if c[iy, ix] == 0:
                ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, hatch="//", ec="tab:red", lw=0))
            ax.text((x0 + x1) / 2, (y0 + y1) / 2, txt, ha="center", va="center", fontsize=7,
                    color="white" if c[iy, ix] < c.max() / 2 else "black")
    ax.set_xticks(np.linspace(0, cov.width, gx + 1))
    ax.set_yticks(np.linspace(0, cov.height, gy + 1))
    ax.tick_params(labelsize=7)
    ax.grid(color="w", lw=0.5)
    ax.set_title(f"{title}{' — ' if title else ''}checkerboard corners per region ({100 * cov.fraction:.0f}% "
                 f"covered), {cov.distortion_model}; ± = bootstrap spread", fontsize=9)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100, format="png", bbox_inches="tight")
    plt.close(fig)
    return Path(path)
