"""report.html in a real headless Chromium (Debian's chromium + chromium-driver, driven by selenium), opened
from file:// with every network lookup failing: the plots render, the console has no errors, every section
is there with the numbers of the result files (read here with json/numpy/OpenCV, not by the report code),
and each section's screenshot is not blank."""

import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from tensorhand.report import build_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
pytestmark = [pytest.mark.browser, pytest.mark.slow,
              pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER), reason="chromium and chromedriver are not "
                                 "installed (Debian: apt-get install chromium chromium-driver)")]
SECTIONS = ("summary", "sync", "intrinsics", "rig", "selection", "markers", "angles", "problems")
# the brief's flags, plus: no host resolves and a dead proxy (the page must need no network at all), and the
# software WebGL the 3-D view needs without a GPU (opted into explicitly; a trusted local file)
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--host-resolver-rules=MAP * ~NOTFOUND", "--proxy-server=http://127.0.0.1:9",
         "--enable-unsafe-swiftshader", "--window-size=1400,1000")


@pytest.fixture(scope="module")
def browser():
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    with tempfile.TemporaryDirectory() as profile:
        o = webdriver.ChromeOptions()
        o.binary_location = CHROMIUM
        for a in FLAGS + (f"--user-data-dir={profile}",):
            o.add_argument(a)
        o.set_capability("goog:loggingPrefs", {"browser": "ALL"})
        d = webdriver.Chrome(service=Service(CHROMEDRIVER), options=o)  # no driver download: the Debian one
        d.set_page_load_timeout(120)
        try:
            yield d
        finally:
            d.quit()


def _load(browser, path: Path):
    browser.get(path.resolve().as_uri())
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    return errors


def _not_blank(png: bytes) -> float:
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("L"), float)
    return float(a.std())


def _text(browser, sid: str) -> str:
    return browser.execute_script(f"return document.getElementById('{sid}').innerText")


def test_rendered_session_report_in_chromium(browser, rendered_result, tmp_path):
    out = build_report(rendered_result, tmp_path / "report.html")
    html = out.read_text(encoding="utf-8")
    assert "<script src=" not in html and "<link " not in html  # nothing fetched: plotly.js is inline
    n_figs = html.count('class="plotly-graph-div"')
    assert n_figs >= 6  # sync, rig 3-D, selection, marker counts, one per DOF of the angles
    assert out.stat().st_size < 10e6

    errors = _load(browser, out)
    assert errors == [], errors
    # network: the page asked for nothing beyond itself
    assert browser.execute_script("return performance.getEntriesByType('resource').length") == 0
    # every figure was drawn by plotly.js (it adds js-plotly-plot and its SVG layers when it renders)
    assert browser.execute_script("return document.querySelectorAll('.js-plotly-plot').length") == n_figs
    assert browser.execute_script("return document.querySelectorAll('svg.main-svg').length") >= 2 * n_figs
    # the 3-D view drew into a WebGL canvas
    assert browser.execute_script(
        "return [...document.querySelectorAll('#plot-rig-3d canvas')].some(c => c.width > 100 && c.height > 100)")

    shots = os.environ.get("TENSORHAND_REPORT_SHOTS")  # a folder to keep the section screenshots in
    for sid in SECTIONS:
        el = browser.find_element("id", sid)
        browser.execute_script("arguments[0].scrollIntoView()", el)
        png = el.screenshot_as_png
        if shots:
            Path(shots).mkdir(parents=True, exist_ok=True)
            (Path(shots) / f"{sid}.png").write_bytes(png)
        assert _not_blank(png) > 5, sid
        assert "Not available" not in _text(browser, sid), sid  # a process result has every section

    # the numbers of the result files, read here independently
    sync = json.loads((rendered_result / "sync.json").read_text())
    t = _text(browser, "sync")
    for kind in ("hand", "board"):
        for cam, c in sync[kind]["cameras"].items():
            if not c.get("reference"):
                assert f"{c['confidence']:.2f}" in t and f"{c['lag_s']:.4f}" in t, (kind, cam)
                assert f"{c['offset_exact_frames']:.3f}" in t
    board = json.loads((rendered_result / "board_report.json").read_text())
    t = _text(browser, "rig")
    for cam, c in board["cameras"].items():
        if c["residuals"]:
            r = c["residuals"]
            assert f"{r['mean_mm']:.2f} ± {r['sd_mm']:.2f}" in t and f"{r['mean_deg']:.2f} ± {r['sd_deg']:.2f}" in t
        assert f"{c['size_factor']:.4f}" in t
    sel = json.loads((rendered_result / "selection.json").read_text())
    t = _text(browser, "selection")
    for stage, n in sel["decided"].items():
        assert f"{stage}\t{n}" in t, stage
    import cv2

    fs = cv2.FileStorage(str(rendered_result / "intrinsics" / "cam0.yaml"), cv2.FILE_STORAGE_READ)
    rms = fs.getNode("rms").real()
    fs.release()
    assert f"{rms:.3f}" in _text(browser, "intrinsics")
    det = np.load(rendered_result / "detections.npz")
    counts = np.isfinite(det["corners"]).all(axis=(-1, -2)).sum(-1)  # (F, C)
    t = _text(browser, "markers")
    for j, cam in enumerate(det["camera_names"]):
        k = np.arange(counts.shape[0]) + det["frame_offsets"][j]
        rec = (k >= 0) & (k < det["camera_frames"][j])
        assert f"{counts[rec, j].mean():.2f}" in t, cam
    rep = json.loads((rendered_result / "process_report.json").read_text())
    t = _text(browser, "problems")
    for p in rep["problems"]:
        assert p["message"][:60] in t
    if not rep["problems"]:
        assert "No problems reported" in t


def test_angles_only_result_shows_missing_sections(browser, angles_result, tmp_path):
    out = build_report(angles_result, tmp_path / "report.html")
    assert _load(browser, out) == []
    for sid in ("sync", "intrinsics", "rig", "markers"):
        assert "Not available" in _text(browser, sid), sid
    n_figs = out.read_text(encoding="utf-8").count('class="plotly-graph-div"')
    assert n_figs >= 2 and browser.execute_script("return document.querySelectorAll('.js-plotly-plot').length") == n_figs
    sel = json.loads((angles_result / "selection.json").read_text())
    assert f"across_cameras\t{sel['decided']['across_cameras']}" in _text(browser, "selection")
