"""Printable PDFs: physical page size, markers re-detected at the right pixel size."""

import io
import re

import cv2
import numpy as np

from tensorhand.board import BoardSpec
from tensorhand.video.detect import detect_markers, make_detector
from tensorhand.video.printables import board_figure, markers_figure, write_board_pdf, write_markers_pdf


def _mediabox_mm(path):
    boxes = re.findall(rb"/MediaBox\s*\[\s*([-\d.\s]+)\]", path.read_bytes())
    assert len(boxes) == 1
    x0, y0, x1, y1 = (float(v) for v in boxes[0].split())
    return (x1 - x0) / 72 * 25.4, (y1 - y0) / 72 * 25.4


def _raster(fig, dpi):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return cv2.imdecode(np.frombuffer(buf.getvalue(), np.uint8), cv2.IMREAD_GRAYSCALE)


def test_markers_pdf_a4_and_true_size(tmp_path):
    p = write_markers_pdf(tmp_path / "m.pdf", "right_hand", 9.0)
    w, h = _mediabox_mm(p)
    assert abs(w - 210) < 0.05 and abs(h - 297) < 0.05
    fig, placed = markers_figure("right_hand", 9.0)
    dpi = 150
    img = _raster(fig, dpi)
    ids = [m for m, *_ in placed]
    c = detect_markers(img, make_detector(), ids)
    assert np.isfinite(c).all()
    side_px = np.linalg.norm(np.roll(c, -1, 1) - c, axis=-1).mean()
    assert abs(side_px - 9.0 / 25.4 * dpi) < 0.5  # ≈ 53 px
    # top-left corner where the placement says (pixel-centre convention: edge at -0.5)
    m0, x, y, _ = placed[0]
    assert np.allclose(c[0, 0], np.array([x, y]) / 25.4 * dpi - 0.5, atol=1.0)


def test_board_pdf_true_size(tmp_path):
    b = BoardSpec()
    p = write_board_pdf(tmp_path / "b.pdf", b)
    w, h = _mediabox_mm(p)
    assert abs(w - 210) < 0.05 and abs(h - 297) < 0.05
    fig, (x, y, bw, bh) = board_figure(b)
    dpi = 150
    c = detect_markers(_raster(fig, dpi), make_detector(), b.marker_ids)
    assert np.isfinite(c).all()
    # marker spacing = 2 squares = 24 mm
    cen = c.mean(1)
    d = np.linalg.norm(cen[b.adjacent_pairs()[:, 1]] - cen[b.adjacent_pairs()[:, 0]], axis=-1)
    assert abs(d.mean() - 24.0 / 25.4 * dpi) < 0.3


def test_big_board_gets_its_own_page(tmp_path):
    b = BoardSpec(squares_x=8, squares_y=10, square_mm=30, marker_mm=22)
    w, h = _mediabox_mm(write_board_pdf(tmp_path / "b.pdf", b))
    assert w >= 240 and h >= 300
