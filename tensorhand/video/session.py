"""``session.yaml``: everything ``tensorhand process`` needs to turn videos into angles.

Example (paths are relative to the YAML file)::

    fps: 30                       # session frame rate; every video must match
    reference_camera: cam2
    layout: right_hand            # bundled layout name or a YAML path
    dictionary: DICT_4X4_50       # ArUco dictionary of the hand markers
    marker_size_mm: 9.0           # nominal printed marker side s0
    board:                        # the ChArUco board of the board videos
      squares_x: 8
      squares_y: 10
      square_mm: 12.0
      marker_mm: 9.0
      dictionary: DICT_4X4_50
      legacy: false               # true for boards made with OpenCV < 4.6 (even row count)
      spacing_mm: 24.0            # caliper: centre distance of horizontally adjacent markers
    sync: audio                   # audio (default) | none | {offsets: {cam0: 0, cam1: 3, ...}}
    sync_min_confidence: 8.0      # optional
    checkerboard:                 # only needed where a camera calibrates from a video
      inner: [12, 9]              # inner corners (columns, rows)
      square_mm: 20.0
    cameras:
      cam0:
        hand_video: videos/cam0_hand.mp4
        board_video: videos/cam0_board.mp4
        intrinsics: calib/cam0.yaml          # OpenCV YAML, or instead:
        # checkerboard_video: videos/cam0_checker.mp4
      cam1: ...

With explicit offsets, ``sync.offsets`` may hold one mapping for both videos
or ``{hand: {...}, board: {...}}``. Convention of an offset: session frame k is
camera frame ``k + offset`` (SPEC §4.1).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ..board import BoardSpec, aruco_dictionary
from ..errors import InputError

__all__ = ["CameraEntry", "Session", "load_session", "session_from_dict"]

_TOP_KEYS = {"fps", "reference_camera", "layout", "dictionary", "marker_size_mm", "board", "sync",
             "sync_min_confidence", "checkerboard", "cameras", "name", "notes"}
_CAM_KEYS = {"hand_video", "board_video", "intrinsics", "checkerboard_video"}


@dataclass
class CameraEntry:
    """One camera's files (absolute paths; ``None`` where not given)."""

    name: str
    hand_video: Path | None
    board_video: Path | None
    intrinsics: Path | None
    checkerboard_video: Path | None


@dataclass
class Session:
    """A validated ``session.yaml``.

    Attributes:
        source: the YAML file.
        fps: session frame rate.
        reference_camera: the RCS camera.
        layout: layout name or path (for :func:`tensorhand.layout.load_layout`).
        dictionary: ArUco dictionary of the hand markers.
        marker_size_mm: nominal marker side s0.
        board: the ChArUco board.
        sync: ``"audio"``, ``"none"`` or ``"offsets"``.
        offsets: with ``sync == "offsets"``: ``{"hand": {cam: k}, "board": {cam: k}}``.
        sync_min_confidence: audio confidence threshold (None = default).
        checkerboard_inner, checkerboard_square_mm: for calibration from video.
        cameras: name → :class:`CameraEntry`, in file order.
    """

    source: Path
    fps: float
    reference_camera: str
    layout: str
    dictionary: str
    marker_size_mm: float
    board: BoardSpec
    sync: str
    offsets: dict[str, dict[str, int]]
    sync_min_confidence: float | None
    checkerboard_inner: tuple[int, int] | None
    checkerboard_square_mm: float | None
    cameras: dict[str, CameraEntry] = field(default_factory=dict)

    @property
    def camera_names(self) -> list[str]:
        return list(self.cameras)


def _num(d: dict, key: str, where: str, default: Any = None, positive: bool = True) -> float:
    if key not in d:
        if default is None:
            raise InputError(f"{where}: missing key {key!r}")
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(f"{where}: key {key!r} must be a number, got {v!r}")
    if positive and not v > 0:
        raise InputError(f"{where}: key {key!r} must be positive, got {v!r}")
    return float(v)


def _offsets(d: Any, where: str, cams: list[str]) -> dict[str, int]:
    if not isinstance(d, dict):
        raise InputError(f"{where}: must map camera name -> integer frame offset, got {d!r}")
    out = {}
    for k, v in d.items():
        if k not in cams:
            raise InputError(f"{where}: camera {k!r} is not in 'cameras' ({cams})")
        if isinstance(v, bool) or not isinstance(v, int):
            raise InputError(f"{where}.{k}: frame offset must be an integer, got {v!r}")
        out[str(k)] = int(v)
    return {c: out.get(c, 0) for c in cams}


def session_from_dict(d: Any, source: str | os.PathLike = "session.yaml", base: Path | None = None) -> Session:
    """Validate a parsed session; errors name the file and the key."""
    src = str(source)
    base = Path(base) if base is not None else Path(src).resolve().parent
    if not isinstance(d, dict):
        raise InputError(f"{src}: top level must be a mapping")
    bad = sorted(set(d) - _TOP_KEYS)
    if bad:
        raise InputError(f"{src}: unknown key(s) {bad}; known: {sorted(_TOP_KEYS)}")
    fps = _num(d, "fps", src)
    s0 = _num(d, "marker_size_mm", src, default=9.0)
    dictionary = str(d.get("dictionary", "DICT_4X4_50"))
    try:
        aruco_dictionary(dictionary)
    except InputError as e:
        raise InputError(f"{src}: key 'dictionary': {e}") from None
    layout = d.get("layout", "right_hand")
    if not isinstance(layout, str):
        raise InputError(f"{src}: key 'layout' must be a layout name or a path, got {layout!r}")
    if layout.endswith((".yaml", ".yml")) and not Path(layout).is_absolute():
        layout = str(base / layout)
    cams_d = d.get("cameras")
    if not isinstance(cams_d, dict) or not cams_d:
        raise InputError(f"{src}: key 'cameras' must be a non-empty mapping of camera name -> files")
    cams: dict[str, CameraEntry] = {}
    for name, c in cams_d.items():
        where = f"{src}: cameras.{name}"
        if not isinstance(c, dict):
            raise InputError(f"{where}: must be a mapping with hand_video, board_video, intrinsics")
        badc = sorted(set(c) - _CAM_KEYS)
        if badc:
            raise InputError(f"{where}: unknown key(s) {badc}; known: {sorted(_CAM_KEYS)}")

        def path(key: str) -> Path | None:
            v = c.get(key)
            if v is None:
                return None
            if not isinstance(v, str) or not v:
                raise InputError(f"{where}.{key}: must be a file path, got {v!r}")
            p = Path(v).expanduser()
            return p if p.is_absolute() else (base / p)

        e = CameraEntry(str(name), path("hand_video"), path("board_video"), path("intrinsics"),
                        path("checkerboard_video"))
        if e.hand_video is None:
            raise InputError(f"{where}: missing key 'hand_video'")
        if e.intrinsics is None and e.checkerboard_video is None:
            raise InputError(f"{where}: give 'intrinsics' (OpenCV YAML) or 'checkerboard_video'")
        if e.intrinsics is not None and e.checkerboard_video is not None:
            raise InputError(f"{where}: give either 'intrinsics' or 'checkerboard_video', not both")
        cams[str(name)] = e
    names = list(cams)
    ref = d.get("reference_camera", names[0])
    if ref not in cams:
        raise InputError(f"{src}: reference_camera {ref!r} is not in 'cameras' ({names})")
    board_d = d.get("board", {})
    if not isinstance(board_d, dict):
        raise InputError(f"{src}: key 'board' must be a mapping")
    board_d = dict(board_d)
    board_d.setdefault("marker_mm", s0)
    board_d.setdefault("dictionary", dictionary)
    board = BoardSpec.from_dict(board_d, f"{src}: board")
    sync_v = d.get("sync", "audio")
    offsets: dict[str, dict[str, int]] = {}
    if isinstance(sync_v, str):
        if sync_v not in ("audio", "none"):
            raise InputError(f"{src}: key 'sync' must be 'audio', 'none' or {{offsets: {{camera: frames}}}}, "
                             f"got {sync_v!r}")
        sync = sync_v
    elif isinstance(sync_v, dict) and set(sync_v) == {"offsets"}:
        sync = "offsets"
        o = sync_v["offsets"]
        if isinstance(o, dict) and set(o) <= {"hand", "board"} and o:
            offsets = {k: _offsets(o.get(k, {}), f"{src}: sync.offsets.{k}", names) for k in ("hand", "board")}
        else:
            common = _offsets(o, f"{src}: sync.offsets", names)
            offsets = {"hand": common, "board": dict(common)}
    else:
        raise InputError(f"{src}: key 'sync' must be 'audio', 'none' or {{offsets: {{camera: frames}}}}, got {sync_v!r}")
    conf = d.get("sync_min_confidence")
    if conf is not None:
        conf = _num(d, "sync_min_confidence", src)
    inner = sq = None
    cb = d.get("checkerboard")
    if cb is not None:
        if not isinstance(cb, dict):
            raise InputError(f"{src}: key 'checkerboard' must be a mapping with 'inner' and 'square_mm'")
        iv = cb.get("inner")
        if not (isinstance(iv, (list, tuple)) and len(iv) == 2 and all(isinstance(v, int) and v > 1 for v in iv)):
            raise InputError(f"{src}: checkerboard.inner must be [columns, rows] of inner corners, got {iv!r}")
        inner = (int(iv[0]), int(iv[1]))
        sq = _num(cb, "square_mm", f"{src}: checkerboard")
    if any(c.checkerboard_video is not None for c in cams.values()) and inner is None:
        raise InputError(f"{src}: a camera calibrates from 'checkerboard_video' but key 'checkerboard' "
                         "(inner, square_mm) is missing")
    return Session(Path(src), fps, str(ref), layout, dictionary, s0, board, sync, offsets, conf, inner, sq, cams)


def load_session(path: str | os.PathLike) -> Session:
    """Read and validate ``session.yaml`` (paths resolved against its folder)."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: session file not found")
    try:
        d = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise InputError(f"{p}: not valid YAML ({e})") from e
    return session_from_dict(d, p, p.resolve().parent)
