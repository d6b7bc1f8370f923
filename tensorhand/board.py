"""Calibration boards: the rigid multi-marker object of SPEC §4.3–§4.4.

The geometry comes from OpenCV's own ``cv2.aruco.CharucoBoard`` (so the
legacy/new pattern difference of OpenCV >= 4.6 is handled by OpenCV).
:class:`BoardSpec` is the board record (read from ``board.json`` or a session
by :func:`load_board` / :meth:`BoardSpec.from_dict`). Which pattern a printed
board has is told from its detections by :mod:`tensorhand.board_pattern`; a
few raw frames are checked against the spec (IDs, dictionary) by
:mod:`tensorhand.video.board_check`.

Convention: board frame = OpenCV's (origin at the board's top-left corner,
x right, y down, z = x × y into the board). A board marker's frame (SPEC §2:
x right, y up, z out of the printed face) is the board frame turned 180°
about x and moved to the marker centre: ``R_board_marker = diag(1, -1, -1)``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .errors import InputError

__all__ = ["BoardSpec", "aruco_dictionary", "load_board", "R_BOARD_MARKER"]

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
        """Spacing of adjacent markers as printed (mm): the caliper's ``spacing_mm``, else two squares."""
        return float(self.spacing_mm) if self.spacing_mm is not None else 2.0 * self.square_mm

    @property
    def true_scale(self) -> float:
        """Printed over nominal size: :attr:`true_spacing_mm` over the nominal spacing (two squares)."""
        return self.true_spacing_mm / (2.0 * self.square_mm)

    @property
    def true_marker_mm(self) -> float:
        """Side of the printed markers (mm): ``marker_mm`` scaled as :attr:`true_scale` says."""
        return self.marker_mm * self.true_spacing_mm / (2.0 * self.square_mm)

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
