"""Printable PDFs at exact physical scale: the hand markers and the ChArUco board.

Figures are sized in inches from millimetres and every image is placed by
figure-fraction coordinates computed from millimetres, so the vector PDF
(and a PNG saved at any dpi) holds everything at its true size. A 50 mm scale
bar on each page checks the print (printers must print at 100 %, "actual
size", no fit-to-page).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..board import BoardSpec, aruco_dictionary
from ..errors import InputError
from ..io._atomic import atomic_path
from ..layout import HandLayout, load_layout

__all__ = ["markers_figure", "board_figure", "write_markers_pdf", "write_board_pdf", "A4_MM", "MM_PER_INCH"]

MM_PER_INCH = 25.4
A4_MM = (210.0, 297.0)


def _fig(page_mm: tuple[float, float]):
    from matplotlib.figure import Figure

    return Figure(figsize=(page_mm[0] / MM_PER_INCH, page_mm[1] / MM_PER_INCH))


def _place_image(fig, img: np.ndarray, x_mm: float, y_top_mm: float, w_mm: float, h_mm: float, page_mm) -> None:
    """Put ``img`` with its top-left corner at (x_mm, y_top_mm) from the page's top-left."""
    W, H = page_mm
    ax = fig.add_axes((x_mm / W, 1 - (y_top_mm + h_mm) / H, w_mm / W, h_mm / H))
    ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="none", aspect="auto",
              extent=(0, img.shape[1], img.shape[0], 0))
    ax.set_axis_off()


def _text(fig, x_mm, y_mm, s, page_mm, **kw) -> None:
    W, H = page_mm
    fig.text(x_mm / W, 1 - y_mm / H, s, **kw)


def _scale_bar(fig, x_mm: float, y_mm: float, page_mm, length_mm: float = 50.0) -> None:
    W, H = page_mm
    from matplotlib.patches import Rectangle

    h = 2.0
    fig.patches.append(Rectangle((x_mm / W, 1 - (y_mm + h) / H), length_mm / W, h / H, transform=fig.transFigure,
                                 facecolor="black", edgecolor="none"))
    for k in range(0, int(length_mm) + 1, 10):
        fig.patches.append(Rectangle(((x_mm + k - 0.15) / W, 1 - (y_mm + h + 1.5) / H), 0.3 / W, 1.5 / H,
                                     transform=fig.transFigure, facecolor="black", edgecolor="none"))
    _text(fig, x_mm + length_mm + 3, y_mm + h, f"{length_mm:g} mm: measure this bar to check the print scale (100 %)",
          page_mm, fontsize=7, va="center")


def markers_figure(layout: HandLayout | str = "right_hand", size_mm: float = 9.0, dictionary: str = "DICT_4X4_50",
                   page_mm: tuple[float, float] = A4_MM, gap_mm: float | None = None):
    """A page with every marker of ``layout`` at ``size_mm`` (black border side), labelled by ID and segment.

    Returns:
        ``(figure, placements)``: a matplotlib Figure sized to the page, and for
        each marker ``(id, x_mm, y_mm, size_mm)`` of its top-left corner from the
        page's top-left (for tests and cutting guides).
    """
    lay = load_layout(layout) if isinstance(layout, str) else layout
    if not size_mm > 0:
        raise InputError(f"print-markers: --size-mm must be positive, got {size_mm}")
    d = aruco_dictionary(dictionary)
    bits = d.markerSize + 2
    gap = gap_mm if gap_mm is not None else max(5.0, 0.6 * size_mm)
    margin = 15.0
    W, H = page_mm
    fig = _fig(page_mm)
    _text(fig, margin, 10, f"tensorhand markers: layout {lay.name} ({lay.handedness} hand), {dictionary}, "
          f"{size_mm:g} mm (black square side). Glue with the arrow (x) pointing distally.", page_mm, fontsize=8)
    # one row per segment: proximal, distal
    segs = list(lay.segments.values())
    col_w = 2 * size_mm + 3 * gap + 18
    n_rays = len({s.ray for s in segs})
    per_col = int((H - 2 * margin - 12 - 22 - 3.5 * (n_rays + 1)) // (size_mm + gap + 3))
    if per_col < 1:
        raise InputError(f"print-markers: markers of {size_mm} mm do not fit on a {W}x{H} mm page")
    placements = []
    px_per_cell = 1  # one image pixel per marker cell: embedded unresampled (interpolation "none"), exact edges
    for k, s in enumerate(segs):
        col, row = divmod(k, per_col)
        x0 = margin + col * col_w
        y0 = margin + 12 + row * (size_mm + gap + 3)
        if x0 + col_w > W:
            raise InputError(f"print-markers: {len(segs)} segments of {size_mm} mm markers do not fit on one page")
        _text(fig, x0, y0 + size_mm / 2, f"{s.name}", page_mm, fontsize=7, va="center", family="monospace")
        for i, m in enumerate((s.proximal_marker, s.distal_marker)):
            x = x0 + 12 + i * (size_mm + gap)
            img = cv2.aruco.generateImageMarker(d, int(m), bits * px_per_cell, borderBits=1)
            _place_image(fig, img, x, y0, size_mm, size_mm, page_mm)
            _text(fig, x + size_mm / 2, y0 + size_mm + 2.2, f"{m} {'prox' if i == 0 else 'dist'} →",
                  page_mm, fontsize=5, ha="center", va="center")
            placements.append((int(m), x, y0, size_mm))
    rays: dict[str, list[str]] = {}
    for s in segs:
        rays.setdefault(s.ray or "-", []).append(f"{s.name} ({s.proximal_marker}, {s.distal_marker})")
    legend_y = H - margin - 14 - 3.5 * len(rays)
    _text(fig, margin, legend_y, "Segments, proximal → distal (proximal, distal marker IDs):", page_mm, fontsize=6)
    for i, (r, v) in enumerate(rays.items()):
        _text(fig, margin + 3, legend_y + 3.5 * (i + 1), f"{r}: {', '.join(v)}", page_mm, fontsize=6)
    legend_y = H - margin - 10
    _scale_bar(fig, margin, legend_y + 4, page_mm)
    return fig, placements


def board_figure(board: BoardSpec = BoardSpec(), page_mm: tuple[float, float] | None = None, px_per_mm: int = 8):
    """A page with the ChArUco board at true size (square side ``board.square_mm``).

    Returns:
        ``(figure, (x_mm, y_mm, w_mm, h_mm))``: the figure and the board's rectangle
        (top-left corner from the page's top-left).
    """
    w_mm, h_mm = board.squares_x * board.square_mm, board.squares_y * board.square_mm
    margin = 15.0
    if page_mm is None:
        page_mm = A4_MM if (w_mm + 2 * margin <= A4_MM[0] and h_mm + 2 * margin + 30 <= A4_MM[1]) else \
            (w_mm + 2 * margin, h_mm + 2 * margin + 30)
    W, H = page_mm
    if w_mm + 2 * margin > W or h_mm + 2 * margin + 30 > H:
        raise InputError(f"print-board: a {w_mm}x{h_mm} mm board does not fit on a {W}x{H} mm page")
    img = board.cv_board().generateImage((int(w_mm * px_per_mm), int(h_mm * px_per_mm)), marginSize=0, borderBits=1)
    fig = _fig(page_mm)
    x0 = (W - w_mm) / 2
    y0 = margin + 12
    _place_image(fig, img, x0, y0, w_mm, h_mm, page_mm)
    _text(fig, margin, 10, f"ChArUco board {board.squares_x}x{board.squares_y} squares, square {board.square_mm:g} mm, "
          f"marker {board.marker_mm:g} mm, {board.dictionary}{', legacy pattern' if board.legacy else ''}. "
          f"Glue flat on a rigid plate; measure the marker spacing (nominal {board.true_spacing_mm:g} mm).",
          page_mm, fontsize=7)
    _scale_bar(fig, margin, y0 + h_mm + 8, page_mm)
    return fig, (x0, y0, w_mm, h_mm)


def _save_pdf(fig, path: str | os.PathLike) -> Path:
    with atomic_path(path, suffix=".pdf") as tmp:
        fig.savefig(tmp, format="pdf")
    return Path(path)


def write_markers_pdf(path: str | os.PathLike, layout: str | HandLayout = "right_hand", size_mm: float = 9.0,
                      dictionary: str = "DICT_4X4_50") -> Path:
    """Write the marker sheet PDF (see :func:`markers_figure`)."""
    fig, _ = markers_figure(layout, size_mm, dictionary)
    return _save_pdf(fig, path)


def write_board_pdf(path: str | os.PathLike, board: BoardSpec = BoardSpec()) -> Path:
    """Write the board PDF (see :func:`board_figure`)."""
    fig, _ = board_figure(board)
    return _save_pdf(fig, path)
