"""``overrides.csv``: the paper's manual choice of the pose solution, per camera, marker and frame range.

Format: a header ``camera,marker,first_frame,last_frame,u`` and one row per
override; frames are session frames, inclusive; ``u`` is the solution (0 or
1, SPEC §4.5). :func:`tensorhand.selection.apply_overrides` sets them on top
of the automatic selection.
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from ..errors import InputError
from ._files import read_text

__all__ = ["Override", "load_overrides"]


@dataclass(frozen=True)
class Override:
    """A manual choice for one marker in one camera over a frame range (inclusive)."""

    camera: str
    marker: int
    first_frame: int
    last_frame: int
    u: int


_OVERRIDE_HEADER = ("camera", "marker", "first_frame", "last_frame", "u")


def load_overrides(
    path: str | os.PathLike,
    camera_names: Sequence[str] | None = None,
    marker_ids: Sequence[int] | None = None,
    n_frames: int | None = None,
) -> list[Override]:
    """Read a manual-override CSV with header ``camera,marker,first_frame,last_frame,u``.

    Excel's CSV (a UTF-8 byte-order mark, CRLF line ends, blank lines,
    spaces around values) is accepted. Errors name the file and the line
    (``overrides.csv:3: ...``). Given the detections' ``camera_names``,
    ``marker_ids`` and ``n_frames``, rows naming an unknown camera or marker or
    starting beyond the session are errors at that line too.
    """
    path = Path(path)
    text = read_text(path, "override file")
    need = list(_OVERRIDE_HEADER)
    rd = csv.reader(io.StringIO(text, newline=""))
    out = []
    header = None
    cams = None if camera_names is None else [str(c) for c in camera_names]
    ids = None if marker_ids is None else {int(m) for m in marker_ids}
    try:
        for row in rd:
            line = rd.line_num
            cells = [c.strip() for c in row]
            if not any(cells):
                continue  # blank line (Excel writes ",,,," rows too)
            if header is None:
                header = cells
                if header != need:
                    delim = " (the file seems to use ';': save it as comma-separated CSV)" \
                        if len(header) == 1 and ";" in header[0] else ""
                    raise InputError(f"{path}:{line}: header must be {','.join(need)}, got {','.join(header)}{delim}")
                continue
            if len(cells) != len(need):
                raise InputError(f"{path}:{line}: expected {len(need)} values ({','.join(need)}), got {len(cells)}: "
                                 f"{','.join(cells)}")
            try:
                o = Override(cells[0], *(int(c) for c in cells[1:]))
            except ValueError:
                raise InputError(f"{path}:{line}: expected camera,int,int,int,int; got {','.join(cells)}") from None
            if not o.camera:
                raise InputError(f"{path}:{line}: empty camera name")
            if o.u not in (0, 1) or o.first_frame > o.last_frame or o.first_frame < 0:
                raise InputError(f"{path}:{line}: need u in {{0, 1}} and 0 <= first_frame <= last_frame; "
                                 f"got {','.join(cells)}")
            if cams is not None and o.camera not in cams:
                raise InputError(f"{path}:{line}: camera {o.camera!r} is not in the detections (cameras: {cams})")
            if ids is not None and o.marker not in ids:
                raise InputError(f"{path}:{line}: marker {o.marker} is not in the detections' marker_ids")
            if n_frames is not None and o.first_frame >= n_frames:
                raise InputError(f"{path}:{line}: first_frame {o.first_frame} is beyond the session's "
                                 f"{n_frames} frames")
            out.append(o)
    except csv.Error as e:
        raise InputError(f"{path}:{rd.line_num}: not a readable CSV ({e})") from None
    if header is None:
        raise InputError(f"{path}: empty override file; the header must be {','.join(need)}")
    return out
