"""Calibration boards: the rigid multi-marker object of SPEC §4.3–§4.4.

The geometry comes from OpenCV's own ``cv2.aruco.CharucoBoard`` (so the
legacy/new pattern difference of OpenCV >= 4.6 is handled by OpenCV).

Which pattern a printed board has is read from its video (issue 15, item 2):
:func:`detect_board_pattern` fits, per view, one homography from each layout's
marker corners (board plane) to the detected ones; the layout whose markers a
plane maps onto (a median residual at least ``PATTERN_RATIO`` times lower) is
the board's. The two layouts differ only for an even number of rows
(``squares_y``); then every other row of markers sits one square to the side,
which no homography can absorb. A residual that neither layout brings below
``MAX_REL_RESIDUAL`` of a marker side means the spec (squares, sizes) is not
the board's. :func:`check_board_images` / :func:`check_board_video` look at a
few raw frames for what the detections cannot show: marker IDs beyond the
board's (a board with more squares) and markers of another dictionary.

Convention: board frame = OpenCV's (origin at the board's top-left corner,
x right, y down, z = x × y into the board). A board marker's frame (SPEC §2:
x right, y up, z out of the printed face) is the board frame turned 180°
about x and moved to the marker centre: ``R_board_marker = diag(1, -1, -1)``.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from ._checks import check_shape
from .errors import InputError

__all__ = ["BoardSpec", "aruco_dictionary", "load_board", "R_BOARD_MARKER", "BoardPattern", "layout_residual_px",
           "detect_board_pattern", "check_board_images", "check_board_video", "PATTERN_RATIO", "MAX_REL_RESIDUAL"]

#: The other layout is kept only when its median homography residual is at least this many times lower.
PATTERN_RATIO = 2.0

#: A best median residual above this fraction of the median marker side (px) means the spec is not the board's.
MAX_REL_RESIDUAL = 0.1

#: Dictionaries tried (the largest of each family) when the board's own shows no marker.
_SURVEY_DICTIONARIES = ("DICT_4X4_1000", "DICT_5X5_1000", "DICT_6X6_1000", "DICT_7X7_1000", "DICT_ARUCO_ORIGINAL",
                        "DICT_APRILTAG_36h11")

#: Rotation of every board marker's frame in the board frame (SPEC §2 vs OpenCV board).
R_BOARD_MARKER = np.diag([1.0, -1.0, -1.0])


def aruco_dictionary(name: str) -> "cv2.aruco.Dictionary":
    """``"DICT_4X4_50"`` → the OpenCV predefined dictionary (clear error if unknown)."""
    code = getattr(cv2.aruco, str(name), None)
    if not isinstance(code, int) or not str(name).startswith("DICT_"):
        known = [n for n in dir(cv2.aruco) if n.startswith("DICT_")]
        raise InputError(f"unknown ArUco dictionary {name!r}; known: {known}")
    return cv2.aruco.getPredefinedDictionary(code)


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board.

    Attributes:
        squares_x, squares_y: chessboard squares across / down (paper: 8 × 10).
        square_mm: square side (mm).
        marker_mm: printed marker side (mm); the same size as the hand markers.
        dictionary: ArUco dictionary name.
        legacy: OpenCV's legacy pattern (boards made before OpenCV 4.6 with an
            even number of rows).
        spacing_mm: caliper-measured distance between the centres of
            horizontally adjacent markers; defaults to the nominal 2 × square.
    """

    squares_x: int = 8
    squares_y: int = 10
    square_mm: float = 12.0
    marker_mm: float = 9.0
    dictionary: str = "DICT_4X4_50"
    legacy: bool = False
    spacing_mm: float | None = None

    def __post_init__(self) -> None:
        if self.squares_x < 2 or self.squares_y < 2:
            raise InputError(f"board: needs at least 2×2 squares, got {self.squares_x}×{self.squares_y}")
        if not 0 < self.marker_mm < self.square_mm:
            raise InputError(f"board: marker_mm ({self.marker_mm}) must be in (0, square_mm={self.square_mm})")

    @property
    def true_spacing_mm(self) -> float:
        return float(self.spacing_mm) if self.spacing_mm is not None else 2.0 * self.square_mm

    def cv_board(self) -> "cv2.aruco.CharucoBoard":
        b = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_mm, self.marker_mm,
                                   aruco_dictionary(self.dictionary))
        b.setLegacyPattern(bool(self.legacy))
        return b

    @property
    def marker_ids(self) -> np.ndarray:
        """int (M,) IDs of the board's markers, in board order."""
        return np.asarray(self.cv_board().getIds()).reshape(-1).astype(np.int64)

    def marker_corners(self) -> np.ndarray:
        """float64 (M, 4, 3) marker corners in the board frame (mm), detector order."""
        return np.stack([np.asarray(p, dtype=np.float64) for p in self.cv_board().getObjPoints()])

    def marker_centres(self) -> np.ndarray:
        """float64 (M, 3) marker centres in the board frame (mm)."""
        return self.marker_corners().mean(axis=1)

    def adjacent_pairs(self) -> np.ndarray:
        """int (P, 2) board-order index pairs of horizontally adjacent markers.

        Two markers are adjacent when they sit in the same row, two squares
        apart (no marker between them): the distance the caliper measures.
        """
        c = self.marker_centres()
        same_row = np.abs(c[:, None, 1] - c[None, :, 1]) < 1e-6 * self.square_mm
        dx = c[None, :, 0] - c[:, None, 0]
        adj = same_row & (np.abs(dx - 2 * self.square_mm) < 1e-6 * self.square_mm)
        return np.argwhere(adj).astype(np.int64)

    @classmethod
    def from_dict(cls, d: Any, source: str = "board") -> "BoardSpec":
        """Validate a parsed board spec (JSON/YAML mapping); errors name ``source`` and the key.

        Types are checked as JSON/YAML give them: ``squares_x: "8"``, ``square_mm: true`` or
        ``legacy: 1`` are errors, not silently converted.
        """
        from .io._files import as_int, as_number, as_str, check_keys, type_name

        if not isinstance(d, dict):
            raise InputError(f"{source}: a board must be a mapping of {sorted(cls.__dataclass_fields__)}, "
                             f"got {type_name(d)}")
        check_keys(d, tuple(cls.__dataclass_fields__), source, what="board key")
        kw: dict[str, Any] = {}
        for k in ("squares_x", "squares_y"):
            if k in d:
                kw[k] = as_int(d[k], f"{source}: key {k!r}", low=2, high=1000)
        for k in ("square_mm", "marker_mm"):
            if k in d:
                kw[k] = as_number(d[k], f"{source}: key {k!r}", positive=True, high=10_000.0)
        if d.get("spacing_mm") is not None:
            kw["spacing_mm"] = as_number(d["spacing_mm"], f"{source}: key 'spacing_mm'", positive=True,
                                         high=20_000.0)
        if "dictionary" in d:
            kw["dictionary"] = as_str(d["dictionary"], f"{source}: key 'dictionary'")
            try:
                aruco_dictionary(kw["dictionary"])
            except InputError as e:
                raise InputError(f"{source}: key 'dictionary': {e}") from None
        if "legacy" in d:
            if not isinstance(d["legacy"], bool):
                raise InputError(f"{source}: key 'legacy' must be true or false, got {type_name(d['legacy'])}")
            kw["legacy"] = d["legacy"]
        try:
            spec = cls(**kw)
        except InputError as e:
            raise InputError(f"{source}: {str(e).removeprefix('board: ')}") from None
        n_markers = (spec.squares_x * spec.squares_y) // 2
        try:
            size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary)).bytesList.shape[0]
        except Exception:  # pragma: no cover - an OpenCV without bytesList
            size = None
        if size is not None and n_markers > size:
            raise InputError(f"{source}: a {spec.squares_x}x{spec.squares_y} board has {n_markers} markers but "
                             f"dictionary {spec.dictionary} has only {size}")
        return spec


def load_board(path: "str | os.PathLike | None") -> BoardSpec:
    """Read a board JSON file (``None``: the default board); errors name the file and the key."""
    if path is None:
        return BoardSpec()
    from .io._files import read_json

    return BoardSpec.from_dict(read_json(path, "board file"), str(path))


def layout_residual_px(
    corners: np.ndarray, board: BoardSpec, legacy: bool | None = None, K: np.ndarray | None = None,
    dist: np.ndarray | None = None, min_markers: int = 4,
) -> np.ndarray:
    """RMS residual of one plane homography per view from the board's marker corners to the detected ones.

    Args:
        corners: (F, C, M, 4, 2) detected corners (px) in the board's marker order (``board.marker_ids``),
            NaN where not seen.
        board: the board; ``legacy`` (None: ``board.legacy``) picks the layout.
        K, dist: (C, 3, 3) camera matrices and C distortion vectors (each of 4, 5, 8, 12 or 14 terms):
            the corners are undistorted first and the residual is in pixels of an ideal pinhole camera
            with the same focal length (None: raw pixels, lens distortion counts as residual).
        min_markers: views with fewer fully seen markers give NaN.

    Returns:
        float64 (F, C) residual (px), NaN where a view has fewer than ``min_markers`` markers.
    """
    import torch
    from kornia.geometry.homography import find_homography_dlt
    from kornia.geometry.linalg import transform_points

    s = check_shape(corners, "F C M 4 2", "corners", {"M": len(board.marker_ids)})
    F, C, M = s["F"], s["C"], s["M"]
    b = board if legacy is None or legacy == board.legacy else _with_legacy(board, legacy)
    obj = torch.as_tensor(b.marker_corners()[..., :2].reshape(1, M * 4, 2))        # (1, N, 2) mm, z = 0
    px = torch.as_tensor(np.asarray(corners, np.float64)).permute(1, 0, 2, 3, 4).reshape(C, F * M * 4, 2)
    if K is not None:
        from .geometry.camera import undistort_to_normalized

        Kt = torch.as_tensor(np.stack([np.asarray(k, np.float64) for k in K]))
        check_shape(Kt, "C 3 3", "K", {"C": C})
        ds = [np.asarray(d, np.float64).reshape(-1) for d in dist]
        n = max(5, max(len(d) for d in ds))
        dt = torch.as_tensor(np.stack([np.pad(d, (0, n - len(d))) for d in ds]))        # (C, D), zero-padded
        px = undistort_to_normalized(px, Kt, dt) * Kt[:, 0, 0, None, None]
    px = px.reshape(C, F, M * 4, 2).transpose(0, 1).reshape(F * C, M * 4, 2)      # (B, N, 2), view = (f, c)
    seen = torch.isfinite(px).all(-1).reshape(F * C, M, 4).all(-1)                 # (B, M) whole markers
    w = seen.repeat_interleave(4, dim=1).to(px.dtype)                               # (B, N)
    ok = seen.sum(1) >= min_markers
    # unseen points: the view's mean seen point (weight 0; keeps the DLT's Hartley normalisation sane)
    mean = (torch.nan_to_num(px) * w[..., None]).sum(1, keepdim=True) / w.sum(1).clamp(min=1)[:, None, None]
    filled = torch.where(w[..., None] > 0, torch.nan_to_num(px), mean)
    src = obj.expand(F * C, -1, -1)
    H = find_homography_dlt(src[ok], filled[ok], w[ok], solver="svd")
    err = ((transform_points(H, src[ok]) - filled[ok]) ** 2).sum(-1)               # (B_ok, N)
    rms = torch.full((F * C,), float("nan"), dtype=px.dtype)
    rms[ok] = torch.sqrt((err * w[ok]).sum(1) / w[ok].sum(1))
    return rms.reshape(F, C).numpy()


def _with_legacy(board: BoardSpec, legacy: bool) -> BoardSpec:
    import dataclasses

    return dataclasses.replace(board, legacy=bool(legacy))


@dataclass(frozen=True)
class BoardPattern:
    """Which ChArUco layout the board videos show.

    Attributes:
        legacy: the layout to use (OpenCV's legacy pattern or not).
        declared: the session's ``legacy`` value.
        layouts_differ: False when both layouts are the same board (odd ``squares_y``).
        decided: the videos tell the layouts apart (or they are the same); False: the declared one kept.
        residual_px: median over views of the homography residual (px) of each layout, ``{"new", "legacy"}``.
        camera_residual_px: per camera, the same (NaN: the camera saw no usable view).
        n_views: views (frame, camera) with at least 4 whole markers, of the cameras that fit a layout.
        marker_side_px: median detected marker side (px).
        misfit_cameras: cameras whose views fit neither layout (their board video shows something
            else); left out of the choice.
    """

    legacy: bool
    declared: bool
    layouts_differ: bool
    decided: bool
    residual_px: dict
    camera_residual_px: dict
    n_views: int
    marker_side_px: float
    misfit_cameras: list = field(default_factory=list)

    @property
    def changed(self) -> bool:
        """The videos show the other layout than the session declares."""
        return self.legacy != self.declared

    def message(self, source: str = "session.yaml") -> str:
        """One line for the run's output: the pattern used and why (and the cameras that fit no layout)."""
        msg = self._message(source)
        if self.misfit_cameras:
            msg += (f"; the board views of {', '.join(map(repr, self.misfit_cameras))} fit neither layout (another "
                    "board or no board in those videos?) and were left out of this choice")
        return msg

    def _message(self, source: str) -> str:
        name = "legacy" if self.legacy else "new (OpenCV >= 4.6)"
        r = self.residual_px
        fit = f"homography residual new {r['new']:.2f} px, legacy {r['legacy']:.2f} px over {self.n_views} views"
        if not self.layouts_differ:
            return f"board pattern: legacy and new layouts are the same board (odd squares_y); {fit}"
        if not self.decided:
            return (f"board pattern: {name} as declared in {source}; the board videos do not tell the layouts "
                    f"apart ({fit})")
        if self.changed:
            return (f"board pattern: {name}, detected from the board videos; {source} says legacy: "
                    f"{str(self.declared).lower()}, which does not fit ({fit}): set legacy: "
                    f"{str(self.legacy).lower()}")
        return f"board pattern: {name} as declared, confirmed by the board videos ({fit})"

    def to_dict(self) -> dict:
        from dataclasses import asdict

        d = asdict(self)
        d["changed"] = self.changed
        return d


def detect_board_pattern(
    corners: np.ndarray, board: BoardSpec, K: np.ndarray | None = None, dist: np.ndarray | None = None,
    camera_names: "list[str] | None" = None, source: str = "session.yaml", ratio: float = PATTERN_RATIO,
    max_rel_residual: float = MAX_REL_RESIDUAL,
) -> BoardPattern:
    """Tell the legacy / new ChArUco layout apart from board detections (see the module doc).

    Args:
        corners: (F, C, M, 4, 2) board-marker corners (px), ``board.marker_ids`` order, NaN where not seen.
        board: the declared board.
        K, dist: intrinsics as :func:`layout_residual_px` (recommended: the residual of the right layout
            is then the corner noise, not the lens distortion).
        camera_names: C names for the per-camera residuals.
        source: where the board spec comes from (for messages).
        ratio, max_rel_residual: see :data:`PATTERN_RATIO`, :data:`MAX_REL_RESIDUAL`.

    Returns:
        the :class:`BoardPattern`.

    Raises:
        InputError: neither layout fits (median residual above ``max_rel_residual`` marker sides) in any
            camera: names the board keys of ``source`` to check. Cameras that fit no layout while others
            do are listed in ``misfit_cameras`` instead.
    """
    s = check_shape(corners, "F C M 4 2", "corners", {"M": len(board.marker_ids)})
    names = list(camera_names) if camera_names is not None else [f"camera {j}" for j in range(s["C"])]
    differ = not np.array_equal(_with_legacy(board, False).marker_corners(),
                                _with_legacy(board, True).marker_corners())
    res = {k: layout_residual_px(corners, board, leg, K, dist) for k, leg in (("new", False), ("legacy", True))}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN cameras
        med = {k: float(np.nanmedian(v)) if np.isfinite(v).any() else float("nan") for k, v in res.items()}
        cam = {k: {n: float(np.nanmedian(v[:, j])) if np.isfinite(v[:, j]).any() else float("nan")
                   for j, n in enumerate(names)} for k, v in res.items()}
        c = np.asarray(corners, np.float64)
        side = float(np.nanmedian(np.linalg.norm(np.roll(c, -1, axis=-2) - c, axis=-1))) \
            if np.isfinite(c).any() else float("nan")
    declared = bool(board.legacy)
    # cameras whose views fit a layout at all (a camera filming something else must not decide, nor fail the run)
    fit_cam = np.array([min(cam["new"][n], cam["legacy"][n]) <= max_rel_residual * side for n in names])
    misfit = [n for n, ok, v in zip(names, fit_cam, cam["new"].values()) if not ok and np.isfinite(v)]
    use = {k: v[:, fit_cam] for k, v in res.items()}
    n_views = int(np.isfinite(use["new"]).sum())
    if n_views == 0 and not misfit:
        return BoardPattern(declared, declared, differ, False, med, cam, 0, side, [])
    if n_views == 0:
        layouts = "neither the new nor the legacy layout" if differ else "the layout"
        raise InputError(
            f"{source}: the board spec does not match what the board videos show: the detected markers fit "
            f"{layouts} of a {board.squares_x}x{board.squares_y}-square board with {board.square_mm:g} mm squares "
            f"and {board.marker_mm:g} mm markers ({board.dictionary}) in any camera: median homography residual "
            f"{min(med.values()):.1f} px = {100 * min(med.values()) / side:.0f}% of a marker side ({side:.0f} px) "
            f"over {int(np.isfinite(res['new']).sum())} views; check the board keys squares_x, squares_y "
            "(squares, not markers or inner corners), square_mm and marker_mm against the printed board")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = {k: float(np.nanmedian(v)) for k, v in use.items()}
    best = min(med, key=med.get)
    if not differ:
        return BoardPattern(declared, declared, False, True, med, cam, n_views, side, misfit)
    other = "legacy" if best == "new" else "new"
    decided = med[other] >= ratio * med[best]
    legacy = (best == "legacy") if decided else declared
    return BoardPattern(legacy, declared, True, decided, med, cam, n_views, side, misfit)


def _detect_ids(gray: np.ndarray, dictionary: str) -> np.ndarray:
    det = cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), cv2.aruco.DetectorParameters())
    _, ids, _ = det.detectMarkers(gray)
    return np.zeros(0, np.int64) if ids is None else np.asarray(ids).reshape(-1).astype(np.int64)


def _smallest_dictionary(family: str, max_id: int) -> str:
    """``DICT_5X5_1000`` and 37 → ``DICT_5X5_50``: the smallest predefined one holding IDs up to ``max_id``."""
    if not family.endswith("_1000"):
        return family
    for n in (50, 100, 250, 1000):
        if max_id < n:
            return family.replace("_1000", f"_{n}")
    return family


def check_board_images(images: "list[np.ndarray]", board: BoardSpec, source: str = "session.yaml",
                       what: str = "the board video") -> dict:
    """Check a few raw frames of a board recording against the board spec (IDs and dictionary).

    Args:
        images: uint8 (H, W) grey frames.
        board: the declared board.
        source: where the spec comes from; what: the frames' origin (both for messages).

    Returns:
        ``{"frames", "markers_seen", "ids_outside": sorted IDs beyond the board's, "dictionary"}``.

    Raises:
        InputError: naming the key of ``source``: ``dictionary`` when no (or hardly any) marker of the
            board's dictionary is seen but markers of another are (and which one fits); ``squares_x`` /
            ``squares_y`` when 5 % or more (and at least 2) of the markers seen carry IDs the board does not
            have (a board with more squares than declared).
    """
    board_ids = set(board.marker_ids.tolist())
    ids = [_detect_ids(g, board.dictionary) for g in images]
    all_ids = np.concatenate(ids) if ids else np.zeros(0, np.int64)
    inside = int(np.isin(all_ids, list(board_ids)).sum())
    outside = sorted(set(all_ids.tolist()) - board_ids)
    n_out = int(all_ids.size - inside)
    if inside < 4 * max(1, len(images)) and images:
        survey = {}
        for d in _SURVEY_DICTIONARIES:
            if d.split("_")[1] == board.dictionary.split("_")[1]:
                continue
            got = np.concatenate([_detect_ids(g, d) for g in images])
            survey[d] = got
        best = max(survey, key=lambda d: survey[d].size) if survey else None
        if best is not None and survey[best].size >= max(8, 5 * all_ids.size):
            fit = _smallest_dictionary(best, int(survey[best].max()))
            raise InputError(
                f"{source}: key 'dictionary': {what} shows {all_ids.size} marker(s) of {board.dictionary} in "
                f"{len(images)} frame(s) but {survey[best].size} of {best.rsplit('_', 1)[0]} (IDs "
                f"{int(survey[best].min())}–{int(survey[best].max())}): the board is printed with another "
                f"dictionary; {fit} fits")
    if n_out >= 2 and n_out >= 0.05 * all_ids.size:
        n_m = len(board_ids)
        raise InputError(
            f"{source}: keys 'squares_x', 'squares_y': {what} shows marker IDs {outside[:8]}"
            f"{' …' if len(outside) > 8 else ''} ({n_out} of {all_ids.size} markers seen) that a "
            f"{board.squares_x}x{board.squares_y}-square board ({n_m} markers, IDs "
            f"{min(board_ids)}–{max(board_ids)}) "
            "does not have: the printed board has more squares (count squares, not inner corners) or another "
            "first marker ID — or other markers of this dictionary are in view of the board video")
    return {"frames": len(images), "markers_seen": inside, "ids_outside": outside, "dictionary": board.dictionary}


def check_board_video(path: "str | os.PathLike", board: BoardSpec, camera: str | None = None, n_frames: int = 3,
                      max_frames: int = 60, source: str = "session.yaml") -> dict:
    """:func:`check_board_images` on ``n_frames`` evenly spaced frames among the first ``max_frames`` of a
    board video (or on one image file).

    The frames are decoded in order from the start: a seek in a video with few keyframes decodes from
    the start anyway (measured: 7 s for frame 150 of a 2560×1440 rendered video on the loaded VM).
    """
    from pathlib import Path

    p = Path(path)
    who = f"the board video of camera {camera!r} ({p})" if camera else f"the board video {p}"
    if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(f"{p}: cannot read image")
        return check_board_images([img], board, source, who.replace("video", "image"))
    from .video.media import iter_gray_frames, probe_video

    info = probe_video(p, camera)
    last = max(0, min(info.n_frames, max_frames) - 1)
    want = set(np.unique(np.linspace(0, last, max(1, n_frames)).round().astype(int)).tolist())
    frames = []
    it = iter_gray_frames(p, camera)
    try:
        for i, img in it:
            if i in want:
                frames.append(img)
            if i >= last:
                break
    finally:
        it.close()
    return check_board_images(frames, board, source, who)
