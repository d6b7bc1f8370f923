"""Output files of the engine: ``angles.parquet``, ``angles.csv``, ``selection.json``.

``angles.*`` hold one row per (frame, joint, dof, method):

============  ======================================================
column        meaning
============  ======================================================
frame         session frame index
time_s        frame / fps
joint         ``thumb_TMCJ``, ``index_PIPJ``, …, ``wrist``
dof           ``flex_ext``, ``rad_uln``, ``self_rot``
method        ``pos``, ``orient_x``, ``orient_mat``, ``fused``
variant       ``paper``/``projected`` (vector methods),
              ``mean``/``rotavg``/``median`` (orient_mat), ``gn`` (fused)
angle_deg     degrees, flexion and radial deviation positive; relative to
              the resting pose unless run with ``--zero absolute``; NaN
              where not measurable
n_cameras     cameras behind the value (orient_mat: cameras seeing both
              markers; vector methods: fewest cameras of any marker used;
              fused: the fewer of the two segments' contributing
              registered cameras)
============  ======================================================

``selection.json`` is the selection report (counts per stage, undecided
(camera, marker, frame range) runs, zero frames, warnings).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import pandas as pd

from ._atomic import atomic_path, write_text_atomic

__all__ = ["write_angles", "write_json", "write_outputs"]


def write_angles(out_dir: str | os.PathLike, df: pd.DataFrame, csv: bool = True) -> list[Path]:
    """Write ``angles.parquet`` (and ``angles.csv``) atomically."""
    out = Path(out_dir)
    paths = [out / "angles.parquet"]
    with atomic_path(paths[0]) as tmp:
        df.to_parquet(tmp, index=False)
    if csv:
        paths.append(out / "angles.csv")
        with atomic_path(paths[1]) as tmp:
            df.to_csv(tmp, index=False, float_format="%.6g")
    return paths


def _clean(o: Any) -> Any:
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write JSON atomically (NaN → null)."""
    write_text_atomic(path, json.dumps(_clean(obj), indent=2) + "\n")
    return Path(path)


def write_outputs(out_dir: str | os.PathLike, result: Any, csv: bool = True) -> list[Path]:
    """Write an :class:`~tensorhand.engine.EngineResult`'s files into ``out_dir``."""
    paths = write_angles(out_dir, result.angles, csv=csv)
    paths.append(write_json(Path(out_dir) / "selection.json", result.selection_report))
    return paths
