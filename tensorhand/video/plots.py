"""Plots of a processed session (matplotlib, Agg backend, PNG).

- :func:`plot_joint_angles`: the paper's Fig. 14 layout: a grid of rays
  (rows: thumb, index, middle, ring, little, wrist) × joints (columns, proximal
  → distal), each panel the joint's angle over frames with every method of the
  table overlaid (one figure per DOF).
- :func:`plot_marker_counts`: the paper's Fig. 13: number of detected markers
  per camera over frames.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ..io._atomic import atomic_path

__all__ = ["plot_joint_angles", "plot_marker_counts"]

_RAYS = ("thumb", "index", "middle", "ring", "little", "wrist")
_STYLE = {"pos": dict(color="tab:blue", lw=1.0), "orient_x": dict(color="tab:orange", lw=1.0),
          "orient_mat": dict(color="tab:green", lw=1.2), "fused": dict(color="tab:red", lw=1.4)}


def _save(fig, path: str | os.PathLike, dpi: int) -> Path:
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return Path(path)


def plot_joint_angles(angles, path: str | os.PathLike, dof: str = "flex_ext", truth=None,
                      title: str | None = None, dpi: int = 110) -> Path:
    """Grid of joint angles over frames, rays × joints, the methods of the table overlaid.

    Args:
        angles: the engine's long table (frame, joint, dof, method, angle_deg, …).
        path: output PNG.
        dof: which DOF to plot.
        truth: optional long table (frame, joint, dof, angle_deg) drawn in black.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    df = angles[angles["dof"] == dof]
    joints = list(dict.fromkeys(df["joint"].tolist()))
    grid: dict[str, list[str]] = {r: [] for r in _RAYS}
    for j in joints:
        ray = j.split("_")[0] if "_" in j else j
        grid.setdefault(ray, []).append(j)
    rows = [r for r in grid if grid[r]]
    ncol = max((len(v) for v in grid.values()), default=1)
    fig = Figure(figsize=(3.0 * ncol, 1.9 * max(len(rows), 1)), layout="constrained")
    axes = fig.subplots(max(len(rows), 1), ncol, squeeze=False, sharex=True)
    for r, ray in enumerate(rows):
        for c in range(ncol):
            ax = axes[r][c]
            if c >= len(grid[ray]):
                ax.set_axis_off()
                continue
            jn = grid[ray][c]
            sub = df[df["joint"] == jn]
            for m, g in sub.groupby("method", observed=True):
                g = g.sort_values("frame")
                ax.plot(g["frame"].to_numpy(), g["angle_deg"].to_numpy(), label=str(m), **_STYLE.get(str(m), {}))
            if truth is not None:
                t = truth[(truth["joint"] == jn) & (truth["dof"] == dof)].sort_values("frame")
                if len(t):
                    ax.plot(t["frame"].to_numpy(), t["angle_deg"].to_numpy(), color="black", lw=0.8, ls="--",
                            label="truth")
            ax.set_title(jn, fontsize=8)
            ax.tick_params(labelsize=7)
            if c == 0:
                ax.set_ylabel("deg", fontsize=7)
            if r == len(rows) - 1:
                ax.set_xlabel("frame", fontsize=7)
    h, lab = axes[0][0].get_legend_handles_labels()
    if h:
        fig.legend(h, lab, loc="outside upper right", fontsize=7, ncols=len(h))
    fig.suptitle(title or f"joint angles ({dof})", fontsize=9)
    return _save(fig, path, dpi)


def plot_marker_counts(visible: np.ndarray, camera_names: Sequence[str], path: str | os.PathLike,
                       recorded: np.ndarray | None = None, title: str | None = None, dpi: int = 110) -> Path:
    """Detected markers per camera over frames (visible: bool (F, C, M)).

    ``recorded``: optional bool (F, C), False where a camera has no frame (gap in its line).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    counts = np.asarray(visible).sum(-1).astype(float)
    if recorded is not None:
        counts[~np.asarray(recorded, bool)] = np.nan
    fig = Figure(figsize=(8, 3), layout="constrained")
    ax = fig.subplots()
    x = np.arange(counts.shape[0])
    for j, n in enumerate(camera_names):
        ax.plot(x, counts[:, j], lw=1.0, label=n)
    ax.set_xlabel("frame")
    ax.set_ylabel("markers detected")
    ax.set_ylim(0, max(1, visible.shape[-1]))
    ax.legend(fontsize=7, ncols=min(len(camera_names), 6))
    ax.set_title(title or "detected markers per camera", fontsize=9)
    return _save(fig, path, dpi)
