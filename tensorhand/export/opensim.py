"""OpenSim text formats: ``.mot`` (joint angles over time) and ``.trc`` (marker trajectories).

Arrays in, file out; :mod:`tensorhand.export.result` reads a result folder.

``.mot`` (OpenSim Storage, as OpenSim's own tools and Pose2Sim write it)::

    <name>
    version=1
    nRows=<frames>
    nColumns=<1 + angle columns>
    inDegrees=yes
    endheader
    time<TAB><joint>_<dof><TAB>...
    0.00000000<TAB>...

one row per frame, ``time`` in seconds, angles in degrees (``inDegrees=yes``), NaN written as ``NaN`` (OpenSim
parses it as not-a-number). Column names are ``{joint}_{dof}`` (``index_PIPJ_flex_ext``): tensorhand's joints, not
the coordinate names of any OpenSim model — rename them to a model's coordinates before inverse dynamics.

``.trc`` (Track Row Column, the format OpenSim's ``TRCFileAdapter`` reads and writes)::

    PathFileType<TAB>4<TAB>(X/Y/Z)<TAB><file name>
    DataRate<TAB>CameraRate<TAB>NumFrames<TAB>NumMarkers<TAB>Units<TAB>OrigDataRate<TAB>OrigDataStartFrame<TAB>
        OrigNumFrames   (one line)
    <fps><TAB><fps><TAB><F><TAB><M><TAB>mm<TAB><fps><TAB><first frame><TAB><F>
    Frame#<TAB>Time<TAB><marker 1><TAB><TAB><TAB><marker 2>...
    <TAB><TAB>X1<TAB>Y1<TAB>Z1<TAB>X2...
    (empty line)
    1<TAB>0.000000<TAB>x<TAB>y<TAB>z...

frame numbers from 1, time in seconds, coordinates in mm; a marker not measured in a frame has its three fields
empty (OpenSim reads them as NaN).

Convention: marker coordinates in the reference camera's frame (RCS), mm; angles in degrees.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from .._checks import check_shape
from ..io._atomic import write_text_atomic

__all__ = ["write_mot", "write_trc"]


def _fmt(a: np.ndarray, digits: int) -> np.ndarray:
    """Fixed-point text of every entry of ``a``; NaN → ``NaN``."""
    out = np.char.mod(f"%.{digits}f", np.nan_to_num(a, nan=0.0))
    return np.where(np.isfinite(a), out, "NaN")


def write_mot(path: str | os.PathLike, time_s: np.ndarray, values: np.ndarray, columns: Sequence[str],
              name: str = "Coordinates", in_degrees: bool = True, digits: int = 8) -> Path:
    """Write an OpenSim ``.mot`` file (module doc).

    Args:
        path: output file.
        time_s: (F,) seconds.
        values: (F, N) one column per coordinate (degrees when ``in_degrees``), NaN where not measured.
        columns: N column names (no tabs or spaces).
        name: the header's first line.
        digits: decimals written (8: 1e-8°).

    Returns:
        the path written.
    """
    s = check_shape(values, "F N", "values")
    check_shape(time_s, "F", "time_s", s)
    if len(columns) != s["N"]:
        raise ValueError(f"columns: {len(columns)} names for {s['N']} value columns")
    bad = [c for c in columns if not c or any(ch.isspace() for ch in c)]
    if bad:
        raise ValueError(f"columns: names must be non-empty without white space, got {bad[0]!r}")
    head = [name, "version=1", f"nRows={s['F']}", f"nColumns={s['N'] + 1}",
            f"inDegrees={'yes' if in_degrees else 'no'}", "endheader", "\t".join(["time", *columns])]
    body = np.concatenate([_fmt(np.asarray(time_s, float)[:, None], digits), _fmt(values, digits)], axis=1)
    rows = ["\t".join(r) for r in body.tolist()]
    write_text_atomic(path, "\n".join(head + rows) + "\n")
    return Path(path)


def write_trc(path: str | os.PathLike, time_s: np.ndarray, xyz: np.ndarray, labels: Sequence[str], fps: float,
              units: str = "mm", first_frame: int = 1, digits: int = 5) -> Path:
    """Write a ``.trc`` marker-trajectory file (module doc).

    Args:
        path: output file.
        time_s: (F,) seconds.
        xyz: (F, M, 3) coordinates in ``units``, NaN where not measured (a marker's three fields then empty).
        labels: M marker names (no white space).
        fps: the frame rate (``DataRate``, ``CameraRate``, ``OrigDataRate``).
        first_frame: ``OrigDataStartFrame`` (the session frame of the first row, 1-based).
        digits: decimals written (5: 1e-5 mm).

    Returns:
        the path written.
    """
    s = check_shape(xyz, "F M 3", "xyz")
    check_shape(time_s, "F", "time_s", s)
    F, M = s["F"], s["M"]
    if len(labels) != M:
        raise ValueError(f"labels: {len(labels)} names for {M} markers")
    bad = [c for c in labels if not c or any(ch.isspace() for ch in c)]
    if bad:
        raise ValueError(f"labels: names must be non-empty without white space, got {bad[0]!r}")
    head = [f"PathFileType\t4\t(X/Y/Z)\t{Path(path).name}",
            "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
            f"{fps:g}\t{fps:g}\t{F}\t{M}\t{units}\t{fps:g}\t{int(first_frame)}\t{F}",
            "\t".join(["Frame#", "Time"] + [f"{m}\t\t" for m in labels]).rstrip("\t"),
            "\t\t" + "\t".join(f"{a}{i}" for i in range(1, M + 1) for a in "XYZ"),
            ""]
    ok = np.isfinite(xyz).all(-1, keepdims=True)  # (F, M, 1): a marker is measured or its 3 fields are empty
    txt = np.where(ok, np.char.mod(f"%.{digits}f", np.nan_to_num(xyz)), "").reshape(F, 3 * M)
    lead = np.stack([np.char.mod("%d", np.arange(1, F + 1)), np.char.mod("%.6f", np.asarray(time_s, float))], 1)
    rows = ["\t".join(r) for r in np.concatenate([lead, txt], axis=1).tolist()]
    write_text_atomic(path, "\n".join(head + rows) + "\n")
    return Path(path)
