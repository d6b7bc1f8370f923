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
    sync_min_confidence: 2.0      # optional (peak ratio; the default)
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
or ``{hand: {...}, board: {...}}``; a map must name every camera (the board
map every camera with a ``board_video``), 0 for the reference camera. Convention of an offset: session frame k is
camera frame ``k + offset`` (SPEC §4.1).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..board import BoardSpec, aruco_dictionary
from ..errors import InputError
from ..io._files import as_int, as_number, as_str, check_keys, read_yaml, type_name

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


MAX_FPS = 10_000.0


def _num(d: dict, key: str, where: str, default: Any = None, positive: bool = True,
         high: float | None = None) -> float:
    if key not in d:
        if default is None:
            raise InputError(f"{where}: missing key {key!r}")
        return default
    return as_number(d[key], f"{where}: key {key!r}", positive=positive, high=high)


def _offsets(d: Any, where: str, cams: list[str], required: list[str]) -> dict[str, int]:
    """A camera -> integer frame offset map that names every camera in ``required`` (no silent 0)."""
    if not isinstance(d, dict):
        raise InputError(f"{where}: must map camera name -> integer frame offset, got {type_name(d)}")
    out = {}
    for k, v in d.items():
        if k not in cams:
            raise InputError(f"{where}: camera {k!r} is not in 'cameras' ({cams})")
        out[str(k)] = as_int(v, f"{where}.{k}: frame offset")
    missing = [c for c in required if c not in out]
    if missing:
        raise InputError(f"{where}: no offset for camera(s) {missing}; give every camera's frame offset "
                         f"({required}; 0 for the reference camera) or use sync: audio")
    return {c: out[c] for c in cams if c in out}


def _sync(sync_v: Any, src: str, cams: dict[str, CameraEntry]) -> tuple[str, dict[str, dict[str, int]]]:
    names = list(cams)
    with_board = [n for n, c in cams.items() if c.board_video is not None]
    usage = "key 'sync' must be 'audio', 'none' or {offsets: {camera: frames}}"
    if isinstance(sync_v, str):
        if sync_v not in ("audio", "none"):
            raise InputError(f"{src}: {usage}, got {sync_v!r}")
        return sync_v, {}
    if not isinstance(sync_v, dict):
        raise InputError(f"{src}: {usage}, got {type_name(sync_v)}")
    check_keys(sync_v, ("offsets",), f"{src}: sync", required=("offsets",))
    o = sync_v["offsets"]
    if isinstance(o, dict) and o and set(o) <= {"hand", "board"}:
        if "hand" not in o:
            raise InputError(f"{src}: sync.offsets: key 'hand' missing (the hand videos' offsets)")
        if "board" not in o and with_board:
            raise InputError(f"{src}: sync.offsets: key 'board' missing (offsets of the board videos of "
                             f"{with_board}); or give one map camera -> offset for both")
        return "offsets", {"hand": _offsets(o["hand"], f"{src}: sync.offsets.hand", names, names),
                           "board": _offsets(o.get("board", {}), f"{src}: sync.offsets.board", names, with_board)}
    common = _offsets(o, f"{src}: sync.offsets", names, names)
    return "offsets", {"hand": common, "board": dict(common)}


def session_from_dict(d: Any, source: str | os.PathLike = "session.yaml", base: Path | None = None) -> Session:
    """Validate a parsed session; errors name the file and the key.

    Strict: unknown keys are errors (with the nearest known key suggested),
    numbers must be finite numbers (``fps: "30"`` and ``true`` are not), and
    explicit ``sync.offsets`` must name every camera (a missing camera used to
    get offset 0 silently).
    """
    src = str(source)
    base = Path(base) if base is not None else Path(src).resolve().parent
    if not isinstance(d, dict):
        raise InputError(f"{src}: top level must be a mapping, got {type_name(d)}")
    check_keys(d, _TOP_KEYS, src)
    fps = _num(d, "fps", src, high=MAX_FPS)
    s0 = _num(d, "marker_size_mm", src, default=9.0, high=1000.0)
    dictionary = as_str(d.get("dictionary", "DICT_4X4_50"), f"{src}: key 'dictionary'")
    try:
        aruco_dictionary(dictionary)
    except InputError as e:
        raise InputError(f"{src}: key 'dictionary': {e}") from None
    layout = d.get("layout", "right_hand")
    if not isinstance(layout, str) or not layout:
        raise InputError(f"{src}: key 'layout' must be a layout name or a path, got {type_name(layout)}")
    if layout.endswith((".yaml", ".yml")) and not Path(layout).is_absolute():
        layout = str(base / layout)
    cams_d = d.get("cameras")
    if not isinstance(cams_d, dict) or not cams_d:
        raise InputError(f"{src}: key 'cameras' must be a non-empty mapping of camera name -> files")
    cams: dict[str, CameraEntry] = {}
    for name, c in cams_d.items():
        where = f"{src}: cameras.{name}"
        if not isinstance(name, str) or not name:
            raise InputError(f"{where}: a camera name must be a string, got {type_name(name)}")
        if not isinstance(c, dict):
            raise InputError(f"{where}: must be a mapping with hand_video, board_video, intrinsics")
        check_keys(c, _CAM_KEYS, where)

        def path(key: str) -> Path | None:
            v = c.get(key)
            if v is None:
                return None
            if not isinstance(v, str) or not v or "\0" in v:
                raise InputError(f"{where}.{key}: must be a file path, got {type_name(v)}")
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
    if not isinstance(ref, str) or ref not in cams:
        raise InputError(f"{src}: reference_camera {ref!r} is not in 'cameras' ({names})")
    board_d = d.get("board", {})
    if board_d is None:
        board_d = {}
    if not isinstance(board_d, dict):
        raise InputError(f"{src}: key 'board' must be a mapping, got {type_name(board_d)}")
    board_d = dict(board_d)
    board_d.setdefault("marker_mm", s0)
    board_d.setdefault("dictionary", dictionary)
    board = BoardSpec.from_dict(board_d, f"{src}: board")
    sync, offsets = _sync(d.get("sync", "audio"), src, cams)
    conf = d.get("sync_min_confidence")
    if conf is not None:
        conf = _num(d, "sync_min_confidence", src)
    inner = sq = None
    cb = d.get("checkerboard")
    if cb is not None:
        if not isinstance(cb, dict):
            raise InputError(f"{src}: key 'checkerboard' must be a mapping with 'inner' and 'square_mm'")
        check_keys(cb, ("inner", "square_mm"), f"{src}: checkerboard", required=("inner", "square_mm"))
        iv = cb.get("inner")
        if not (isinstance(iv, list) and len(iv) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) and 1 < v <= 1000 for v in iv)):
            raise InputError(f"{src}: checkerboard.inner must be [columns, rows] of inner corners (integers > 1), "
                             f"got {iv!r}")
        inner = (int(iv[0]), int(iv[1]))
        sq = _num(cb, "square_mm", f"{src}: checkerboard")
    if any(c.checkerboard_video is not None for c in cams.values()) and inner is None:
        raise InputError(f"{src}: a camera calibrates from 'checkerboard_video' but key 'checkerboard' "
                         "(inner, square_mm) is missing")
    return Session(Path(src), fps, str(ref), layout, dictionary, s0, board, sync, offsets, conf, inner, sq, cams)


def load_session(path: str | os.PathLike) -> Session:
    """Read and validate ``session.yaml`` (paths resolved against its folder)."""
    p = Path(path)
    return session_from_dict(read_yaml(p, "session file"), p, p.resolve().parent)
