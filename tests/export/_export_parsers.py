"""Small readers of OpenSim .mot and .trc text files, written for the tests from the published formats
(OpenSim's Storage header and TRCFileAdapter layout), independent of tensorhand.export's writers."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def read_mot(path):
    """-> (header dict (lowercase keys), first line, column names, (nRows, nColumns) float array)."""
    lines = Path(path).read_text().splitlines()
    end = lines.index("endheader")
    header = {}
    for ln in lines[1:end]:
        if "=" in ln:
            k, v = ln.split("=", 1)
            header[k.strip().lower()] = v.strip()
    cols = lines[end + 1].split("\t")
    rows = [ln.split("\t") for ln in lines[end + 2:] if ln.strip()]
    data = np.array([[float(x) for x in r] for r in rows]) if rows else np.zeros((0, len(cols)))
    assert int(header["nrows"]) == data.shape[0], "nRows"
    assert int(header["ncolumns"]) == len(cols) == data.shape[1], "nColumns"
    return header, lines[0], cols, data


def read_trc(path):
    """-> (metadata dict, marker names, frame numbers, times, (F, M, 3) array with NaN for empty fields)."""
    lines = Path(path).read_text().splitlines()
    first = lines[0].split("\t")
    assert first[0] == "PathFileType" and first[1] == "4" and first[2] == "(X/Y/Z)"
    keys = [k for k in lines[1].split("\t") if k]
    vals = [v for v in lines[2].split("\t") if v]
    assert keys == ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate",
                    "OrigDataStartFrame", "OrigNumFrames"]
    meta = dict(zip(keys, vals))
    labels = lines[3].split("\t")
    assert labels[:2] == ["Frame#", "Time"]
    names = [n for n in labels[2:] if n]
    M = int(meta["NumMarkers"])
    assert len(names) == M
    # each name is followed by two empty fields (its Y and Z columns)
    assert [i for i, n in enumerate(labels) if n][2:] == [2 + 3 * k for k in range(M)]
    xyz = [t for t in lines[4].split("\t") if t]
    assert xyz == [f"{a}{i}" for i in range(1, M + 1) for a in "XYZ"]
    body = [ln for ln in lines[5:] if ln.strip()]
    F = int(meta["NumFrames"])
    assert len(body) == F
    frames, times = np.zeros(F, int), np.zeros(F)
    P = np.full((F, M, 3), np.nan)
    for i, ln in enumerate(body):
        f = ln.split("\t")
        f += [""] * (2 + 3 * M - len(f))  # trailing empty fields
        assert len(f) == 2 + 3 * M, f"row {i}: {len(f)} fields"
        frames[i], times[i] = int(f[0]), float(f[1])
        for m in range(M):
            v = f[2 + 3 * m: 5 + 3 * m]
            if all(v):
                P[i, m] = [float(x) for x in v]
            else:
                assert not any(v), f"row {i} marker {m}: partly empty"
    return meta, names, frames, times, P
