"""Render the gathered report data (:func:`~tensorhand.report.gather.gather_report`) as one HTML file.

The page is self-contained: plotly's JavaScript is embedded once in the
``<head>`` (about 4.8 MB, the bulk of the file), no CDN, no web fonts, no
MathJax, so it opens offline and can be mailed or archived with the results.
Each section that has no data says "not available" and why.

Why one module: one private function per section of the
page (summary, sync, intrinsics, rig, selection, markers, angles, problems), in
page order, mirroring :mod:`tensorhand.report.gather`'s readers; a reader looking
for how a section is drawn finds it here, next to the small table/figure helpers
they all share.
"""

from __future__ import annotations

import datetime
import html
import math
import os
from pathlib import Path
from typing import Any, Iterable, Sequence

from ..errors import InputError

__all__ = ["render_html", "build_report", "SECTIONS"]

#: (anchor id, title) of the report's sections, in page order
SECTIONS = (
    ("summary", "Summary"),
    ("sync", "Synchronisation"),
    ("intrinsics", "Intrinsics"),
    ("rig", "Rig"),
    ("selection", "Solution selection"),
    ("markers", "Markers detected over time"),
    ("angles", "Joint angles"),
    ("problems", "Problems by stage"),
)

_RAYS = ("thumb", "index", "middle", "ring", "little", "wrist")
_METHOD_COLOR = {"pos": "#1f77b4", "orient_x": "#ff7f0e", "orient_mat": "#2ca02c", "fused": "#d62728"}
_PLOT_CONFIG = {"displaylogo": False, "responsive": True, "scrollZoom": False}

_CSS = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:0;color:#222;background:#fafafa}
header{background:#263238;color:#fff;padding:14px 24px}header h1{margin:0;font-size:22px}
header p{margin:4px 0 0;font-size:13px;color:#cfd8dc}
nav{position:sticky;top:0;background:#eceff1;padding:6px 24px;border-bottom:1px solid #cfd8dc;z-index:10}
nav a{margin-right:14px;font-size:13px;color:#37474f;text-decoration:none}nav a:hover{text-decoration:underline}
main{padding:0 24px 40px}section{background:#fff;border:1px solid #e0e0e0;border-radius:4px;margin:16px 0;
padding:8px 18px 14px}h2{font-size:18px;border-bottom:1px solid #eee;padding-bottom:4px}h3{font-size:15px}
table{border-collapse:collapse;font-size:12.5px;margin:6px 0 10px}th,td{border:1px solid #ddd;padding:3px 7px;
text-align:right}th{background:#f5f5f5}td.l,th.l{text-align:left}.na{color:#888;font-style:italic}
.note{color:#555;font-size:12.5px}.bad{color:#b71c1c;font-weight:600}.ok{color:#1b5e20}
.fatal{background:#ffebee}details{margin:6px 0}pre{font-size:12px;background:#f7f7f7;padding:6px;overflow-x:auto}
"""


# ------------------------------------------------------------------------------------------- helpers


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def fmt(v: Any, nd: int = 2) -> str:
    """A number as the report prints it (``nd`` decimals), ``n/a`` for None/NaN."""
    if v is None or isinstance(v, bool):
        return "n/a" if v is None else ("yes" if v else "no")
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v:.{nd}f}" if math.isfinite(v) else "n/a"
    return _e(v)


def _table(header: Sequence[str], rows: Iterable[Sequence[Any]], left: int = 1, cls: Sequence[str] | None = None) -> str:
    """An HTML table; the first ``left`` columns left-aligned; cells already formatted (escaped here)."""
    h = "".join(f'<th class="l">{_e(c)}</th>' if i < left else f"<th>{_e(c)}</th>" for i, c in enumerate(header))
    body = []
    for r, row in enumerate(rows):
        rc = f' class="{cls[r]}"' if cls and cls[r] else ""
        body.append(f"<tr{rc}>" + "".join(f'<td class="l">{_e(c)}</td>' if i < left else f"<td>{_e(c)}</td>"
                                          for i, c in enumerate(row)) + "</tr>")
    return f"<table><thead><tr>{h}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _na(why: str) -> str:
    return f'<p class="na">Not available: {_e(why)}</p>'


def _fig_html(fig, div_id: str) -> str:
    return fig.to_html(full_html=False, include_plotlyjs=False, include_mathjax=False, div_id=div_id,
                       config=_PLOT_CONFIG)


def _section(sid: str, body: str) -> str:
    title = dict(SECTIONS)[sid]
    return f'<section id="{sid}" data-section="{sid}"><h2>{_e(title)}</h2>{body}</section>'


def _thinned(stride: int, n: int) -> str:
    return (f'<p class="note">Shown: every {stride}th of {n} frames (thinned for display; the full series are '
            "in the result files).</p>" if stride > 1 else "")


# ------------------------------------------------------------------------------------------- sections


def _summary(d: dict) -> str:
    p = d.get("process")
    rows = [("result directory", d["result_dir"])]
    if p:
        rows += [("session", p.get("session") or "n/a"), ("cameras", ", ".join(p.get("cameras") or [])),
                 ("reference camera", p.get("reference_camera") or "n/a"), ("frames", fmt(p.get("n_frames"))),
                 ("rig used", p.get("rig_used") or "n/a"),
                 ("partial result (--allow-partial)", "yes" if p.get("partial") else "no"),
                 ("problems", fmt(p.get("n_problems")))]
        det = p.get("detected_entries_per_camera") or {}
        if det:
            rows.append(("detected entries per camera", ", ".join(f"{k}: {v}" for k, v in det.items())))
    a = d.get("angles")
    if a:
        rows.append(("angle frames", fmt(a["n_frames"])))
        rows.append(("fps", fmt(a.get("fps"), 3)))
        rows.append(("methods", ", ".join(a["methods"])))
    body = _table(("", "value"), rows, left=2)
    if p and p.get("partial"):
        n_fatal = sum(i["fatal"] for items in p["problems_by_stage"].values() for i in items)
        body = (f'<p class="bad">Partial result (written with --allow-partial): {n_fatal} failed outcome '
                f'check{"" if n_fatal == 1 else "s"}, see <a href="#problems">Problems by stage</a>.</p>') + body
    found = [n for n, ok in d["files"].items() if ok]
    missing = [n for n, ok in d["files"].items() if not ok]
    body += f'<p class="note">Files read: {_e(", ".join(found))}'
    if missing:
        body += f'; absent: {_e(", ".join(missing))}'
    body += ".</p>"
    if p and p.get("camera_table"):
        body += ("<details open><summary>Per camera, as <code>process</code> printed it</summary><pre>"
                 f"{_e(p['camera_table'])}</pre></details>")
    if p and p.get("timings"):
        body += "<details><summary>Timings (s)</summary>" + _table(
            ("stage", "s"), [(k, fmt(v)) for k, v in p["timings"].items()]) + "</details>"
    return _section("summary", body)


def _sync(d: dict) -> str:
    import plotly.graph_objects as go

    s = d.get("sync")
    if not s or not s["kinds"]:
        return _section("sync", _na("no sync.json in the result directory (a 'tensorhand angles' result, or a "
                                    "session without audio synchronisation)"))
    body = ""
    fig = go.Figure()
    any_curve = False
    for kind, k in s["kinds"].items():
        body += f"<h3>{_e(kind)} videos ({_e(k.get('method') or 'n/a')}; gate: peak ratio ≥ " \
                f"{fmt(k.get('min_confidence'))})</h3>"
        rows, cls = [], []
        for cam, c in k["cameras"].items():
            conf = c["confidence"]
            low = (conf is not None and k.get("min_confidence") is not None and conf < k["min_confidence"])
            rows.append((cam, "reference" if c["reference"] else "", fmt(c["offset_frames"]),
                         fmt(c["offset_exact_frames"], 3), fmt(c["lag_s"], 4),
                         "n/a (reference)" if c["reference"] else fmt(conf)))
            cls.append("fatal" if low else "")
        body += _table(("camera", "", "offset (frames)", "exact offset (frames)", "lag (s)",
                        "confidence (peak ratio)"), rows, left=2, cls=cls)
        cams = [c for c in k["cameras"] if not k["cameras"][c]["reference"]]
        fig.add_bar(name=kind, x=cams, y=[k["cameras"][c]["confidence"] for c in cams])
        for cam, c in k["cameras"].items():
            if c["correlation"]:
                any_curve = True
        if k.get("min_confidence") is not None:
            fig.add_hline(y=k["min_confidence"], line_dash="dot", line_color="#b71c1c",
                          annotation_text=f"gate {fmt(k['min_confidence'])}", annotation_position="top left")
    fig.update_layout(title="audio sync confidence per camera (peak ratio; the reference has none)",
                      barmode="group", height=320, margin=dict(l=50, r=20, t=50, b=40),
                      yaxis_title="peak ratio", yaxis_type="log")
    body += _fig_html(fig, "plot-sync-confidence")
    if any_curve:
        cf = go.Figure()
        for kind, k in s["kinds"].items():
            for cam, c in k["cameras"].items():
                if c["correlation"]:
                    cf.add_scatter(x=c["correlation"]["lag_s"], y=c["correlation"]["value"], mode="lines",
                                   name=f"{kind} {cam}")
        cf.update_layout(title="cross-correlation (GCC-PHAT) around the peak", height=320,
                         xaxis_title="lag (s)", margin=dict(l=50, r=20, t=50, b=40))
        body += _fig_html(cf, "plot-sync-correlation")
    else:
        body += ('<p class="note">sync.json stores no cross-correlation curve: the peak ratio (the highest '
                 "GCC-PHAT peak over the highest value outside ±10 ms) and the lag are shown instead.</p>")
    return _section("sync", body)


def _intrinsics(d: dict) -> str:
    import plotly.graph_objects as go

    it = d.get("intrinsics")
    if not it:
        return _section("intrinsics", _na("no rig.json or intrinsics/ in the result directory"))
    rows = []
    for cam, c in it["cameras"].items():
        src = c.get("source") or {}
        rows.append((cam, f"{c.get('width', 'n/a')}×{c.get('height', 'n/a')}", fmt(c.get("fx"), 1),
                     fmt(c.get("fy"), 1), fmt(c.get("cx"), 1), fmt(c.get("cy"), 1),
                     ", ".join(f"{x:.4g}" for x in c.get("dist", [])),
                     fmt(c.get("rms_px"), 3) if c["calibrated_here"] else "given (not calibrated here)",
                     fmt(c.get("n_views")) if c["calibrated_here"] else "",
                     os.path.basename(str(src.get("video", ""))) if src else ""))
    body = _table(("camera", "image (px)", "fx", "fy", "cx", "cy", "distortion", "RMS (px)", "views",
                   "checkerboard video", "image covered", "model spread at the image corners (px, max)"),
                  [r + _coverage_cells(it["cameras"][r[0]].get("coverage")) for r in rows], left=1)
    cov = {cam: c["coverage"] for cam, c in it["cameras"].items() if c.get("coverage")}
    for cam, cv in cov.items():
        body += _fig_html(_coverage_figure(cam, cv), f"plot-intrinsics-coverage-{cam}")
    if cov:
        body += ('<p class="note">Left: checkerboard corners of the calibration views per image region; right: '
                 "bootstrap spread of the fitted model (px) at the region centres — large where the board was "
                 "not.</p>")
    else:
        body += ('<p class="note">Where the checkerboard covered the image: not recorded (no calibration with '
                 "coverage in intrinsics/; intrinsics given in the session are not calibrated here).</p>")
    return _section("intrinsics", body)


def _coverage_cells(cv: dict | None) -> tuple[str, str]:
    if not cv:
        return ("n/a", "n/a")
    corners = [v for k, v in cv["spread_px"].items() if k.endswith("corner") and v is not None]
    if not corners:
        worst = "n/a"
    elif "inf" in corners:
        worst = "∞ (the model folds back)"
    else:
        worst = fmt(max(corners), 2)
    return (f"{100 * cv['fraction']:.0f} %", worst)


def _coverage_figure(cam: str, cv: dict):
    from plotly.subplots import make_subplots

    counts = cv["counts"]
    gy, gx = len(counts), len(counts[0])
    xs = [(i + 0.5) * cv["width"] / gx for i in range(gx)]
    ys = [(i + 0.5) * cv["height"] / gy for i in range(gy)]
    two = cv.get("spread_grid_px") is not None
    fig = make_subplots(rows=1, cols=2 if two else 1, horizontal_spacing=0.12,
                        subplot_titles=("checkerboard corners per region", "model spread (px)")[: 2 if two else 1])
    fig.add_heatmap(z=counts, x=xs, y=ys, colorscale="Blues", colorbar=dict(x=0.44 if two else 1.0, len=0.9),
                    hovertemplate="x %{x:.0f} px, y %{y:.0f} px: %{z} corners<extra></extra>", row=1, col=1)
    if two:
        z = [[None if v in (None, "inf") else v for v in r] for r in cv["spread_grid_px"]]  # inf: not invertible
        fig.add_heatmap(z=z, x=xs, y=ys, colorscale="Reds",
                        hovertemplate="x %{x:.0f} px, y %{y:.0f} px: %{z:.3f} px<extra></extra>", row=1, col=2)
    fig.update_yaxes(autorange="reversed", range=None)
    fig.update_layout(title=f"{cam}: where the checkerboard covered the image ({100 * cv['fraction']:.0f} % of "
                      f"the regions; model {cv.get('distortion_model') or 'n/a'})", height=330,
                      margin=dict(l=50, r=20, t=70, b=40))
    return fig


def _rig_table(b: dict) -> str:
    rows = []
    for r in b["rows"]:
        res, aft = r["residuals"] or {}, r["residuals_after"] or {}
        rows.append((r["camera"], "yes" if r["registered"] else "no", " → ".join(r["path"] or []) or "n/a",
                     fmt(r["pair_observations"]), fmt(r["size_factor"], 4), fmt(r["marker_size_mm"], 3),
                     fmt(res.get("n")), f"{fmt(res.get('mean_mm'))} ± {fmt(res.get('sd_mm'))}" if res else "n/a",
                     f"{fmt(res.get('mean_deg'))} ± {fmt(res.get('sd_deg'))}" if res else "n/a",
                     r["ba_status"] or "n/a", fmt(r["rms_px_before"], 3), fmt(r["rms_px_after"], 3),
                     f"{fmt(aft.get('mean_mm'))} ± {fmt(aft.get('sd_mm'))}" if aft else "n/a",
                     f"{fmt(aft.get('mean_deg'))} ± {fmt(aft.get('sd_deg'))}" if aft else "n/a"))
    return _table(("camera", "registered", "path to reference", "pair obs.", "size factor", "marker (mm)",
                   "residual n", "closed form: residual (mm)", "residual (deg)", "bundle adj.", "RMS before (px)",
                   "RMS after (px)", "after: residual (mm)", "residual (deg)"), rows, left=3)


def _rig_view(d: dict):
    import numpy as np
    import plotly.graph_objects as go

    rig, cf, cloud = d.get("rig"), d.get("rig_closed_form"), d.get("cloud")
    fig = go.Figure()
    centers = [c["center_mm"] for c in rig["cameras"].values() if c["center_mm"] is not None]
    pts = np.asarray(cloud["xyz_mm"]) if cloud and cloud["xyz_mm"] else np.zeros((0, 3))
    mid = np.median(pts, 0) if len(pts) else np.zeros(3)
    L = 0.35 * float(np.median([np.linalg.norm(np.asarray(c) - mid) for c in centers])) if centers else 50.0
    for label, r, sym, op in (("rig used", rig, "diamond", 1.0), ("closed form", cf, "circle-open", 0.6)):
        if not r:
            continue
        xs, ys, zs, txt, lx, ly, lz = [], [], [], [], [], [], []
        for n, c in r["cameras"].items():
            if c["center_mm"] is None:
                continue
            p, a = np.asarray(c["center_mm"]), np.asarray(c["axis"])
            q = p + L * a
            for acc, i in ((xs, 0), (ys, 1), (zs, 2)):
                acc.append(float(p[i]))
            for acc, i in ((lx, 0), (ly, 1), (lz, 2)):
                acc += [float(p[i]), float(q[i]), None]
            txt.append(n)
        fig.add_scatter3d(x=xs, y=ys, z=zs, text=txt, mode="markers+text" if op == 1.0 else "markers",
                          name=f"cameras ({label})", opacity=op, marker=dict(size=6, symbol=sym, color="#37474f"))
        fig.add_scatter3d(x=lx, y=ly, z=lz, mode="lines", name=f"optical axes ({label})", opacity=op,
                          line=dict(color="#78909c", width=4), hoverinfo="skip")
    if len(pts):
        fig.add_scatter3d(x=pts[:, 0], y=pts[:, 1], z=pts[:, 2], mode="markers", name="marker centres",
                          marker=dict(size=2, color=cloud["marker"], colorscale="Turbo", opacity=0.7),
                          text=[f"marker {m}, frame {f}" for m, f in zip(cloud["marker"], cloud["frame"])],
                          hoverinfo="text")
    fig.update_layout(title=f"cameras and marker centres in the reference camera's frame ({rig['reference_camera']}), "
                      "mm", height=560, margin=dict(l=0, r=0, t=40, b=0),
                      scene=dict(aspectmode="data", xaxis_title="x (mm)", yaxis_title="y (mm)",
                                 zaxis_title="z (mm)",
                                 camera=dict(up=dict(x=0, y=-1, z=0), eye=dict(x=0.3, y=-0.6, z=-1.9))))
    return fig


def _rig(d: dict) -> str:
    rig, b = d.get("rig"), d.get("board")
    if not rig and not b:
        return _section("rig", _na("no rig.json or board_report.json in the result directory"))
    body = ""
    if b:
        body += (f"<p class=\"note\">Per camera, as the paper's Table 2: residuals of the markers registered "
                 f"through each camera pair (closed form), the effective marker size, and the board bundle "
                 f"adjustment's reprojection RMS and residuals where it ran. Board frames: "
                 f"{fmt(b.get('n_frames'))}; rig used: {_e(b.get('rig_used') or 'n/a')}.</p>")
        body += _rig_table(b)
        ba = b.get("bundle_adjustment")
        if ba:
            body += _table(("bundle adjustment", "value"), [
                ("accepted", fmt(ba.get("accepted"))), ("solver result", ba.get("result") or "n/a"),
                ("loss", ba.get("loss") or "n/a"), ("outer steps", fmt(ba.get("outer_steps"))),
                ("cost before → after", f"{fmt(ba.get('cost_before'), 1)} → {fmt(ba.get('cost_after'), 1)}"),
                ("frames used", fmt(ba.get("frames_used"))), ("observations", fmt(ba.get("observations")))], left=2)
    else:
        body += _na("no board_report.json (no per-camera residual table)")
    rc = (d.get("process") or {}).get("rig_check")
    if rc:
        body += "<h3>The rig checked against the hand session</h3>"
        rows, cls = [], []
        for n, c in rc["cameras"].items():
            rows.append((n, "reference" if c["reference"] else ("FLAGGED" if c["flagged"] else "ok"),
                         f"{fmt(c['rotation_change_deg'])} ± {fmt(c['rotation_se_deg'])}",
                         f"{fmt(c['translation_change_mm'])} ± {fmt(c['translation_se_mm'])}",
                         f"{fmt(c['threshold_deg'])} / {fmt(c['threshold_mm'])}", fmt(c["n_frames"]),
                         "yes" if n in rc["recalibrated"] else ""))
            cls.append("fatal" if c["flagged"] else "")
        body += _table(("camera", "verdict", "rotation change (deg)", "translation change (mm)",
                        "threshold (deg / mm)", "frames", "re-estimated"), rows, left=2, cls=cls)
        if rc.get("method"):
            body += f'<p class="note">{_e(rc["method"])}.</p>'
    if rig:
        n = len(d["cloud"]["frames"]) if d.get("cloud") else 0
        body += _fig_html(_rig_view(d), "plot-rig-3d")
        body += (f'<p class="note">Marker centres from each camera\'s single-marker pose mapped through the rig, '
                 f"median over cameras, at {n} evenly spaced frames (a display aid; drag to rotate).</p>"
                 if n else '<p class="note">No detections.npz: cameras only.</p>')
    return _section("rig", body)


def _selection(d: dict) -> str:
    import plotly.graph_objects as go

    s = d.get("selection")
    if not s:
        return _section("selection", _na("no selection.json in the result directory"))
    dec = s["decided"]
    fig = go.Figure(go.Bar(x=list(dec), y=list(dec.values()), text=list(dec.values()), textposition="auto",
                           marker_color=["#d62728" if k == "undecided" else "#1f77b4" for k in dec]))
    fig.update_layout(title=f"visible entries decided by stage (of {s.get('n_visible')})", height=300,
                      margin=dict(l=50, r=20, t=50, b=40), yaxis_title="entries")
    body = _table(("stage", "entries"), [(k, fmt(v)) for k, v in dec.items()] +
                  [("visible", fmt(s.get("n_visible"))), ("undecided fraction", fmt(s.get("undecided_fraction"), 4))])
    body += _fig_html(fig, "plot-selection")
    pc = s.get("per_camera") or {}
    if pc:
        body += _table(("camera", "visible", "undecided"),
                       [(c, fmt(v.get("visible")), fmt(v.get("undecided"))) for c, v in pc.items()])
    runs = s["undecided_ranges"]
    body += f"<h3>Undecided runs ({fmt(s.get('undecided_ranges_total'))})</h3>"
    if runs:
        shown = runs[:200]
        body += _table(("camera", "marker", "first frame", "last frame", "entries"),
                       [(r.get("camera"), fmt(r.get("marker")), fmt(r.get("first_frame")), fmt(r.get("last_frame")),
                         fmt(r.get("n_entries"))) for r in shown])
        if len(runs) > len(shown):
            body += f'<p class="note">First {len(shown)} of {len(runs)} runs shown (all in selection.json).</p>'
    else:
        body += '<p class="ok">None.</p>'
    extra = [("Algorithm 2 sweeps", fmt(s.get("alg2_iterations"))), ("delta (frames)", fmt(s.get("delta")))]
    z = s.get("zero")
    if isinstance(z, dict):
        extra.append(("zero", ", ".join(f"{k}: {v}" for k, v in z.items())))
    sc = s.get("screened") or {}
    if sc.get("dropped_per_camera") is not None:
        extra.append(("screened (impossible corners dropped)",
                      ", ".join(f"{k}: {v}" for k, v in sc["dropped_per_camera"].items()) or "none"))
    body += _table(("", "value"), extra, left=2)
    return _section("selection", body)


def _markers(d: dict) -> str:
    import plotly.graph_objects as go

    m = d.get("marker_counts")
    if not m:
        return _section("markers", _na("no detections.npz in the result directory"))
    fig = go.Figure()
    for cam, y in m["cameras"].items():
        fig.add_scatter(x=m["frames"], y=y, mode="lines", name=cam, connectgaps=False)
    fig.update_layout(title="detected markers per camera (cf. the paper's Fig. 13)", height=340,
                      xaxis_title="frame", yaxis_title="markers detected", yaxis_range=[0, max(1, m["n_markers"])],
                      margin=dict(l=50, r=20, t=50, b=40))
    body = _fig_html(fig, "plot-marker-counts")
    body += _table(("camera", "mean markers per frame"), [(c, fmt(v)) for c, v in m["mean"].items()])
    body += _thinned(m["stride"], m["n_frames"])
    return _section("markers", body)


def _f32(values: Sequence[float | None]):
    """float32 with NaN for None: plotly embeds typed arrays as base64 (about 5 bytes a value instead of ~18
    as JSON text) and draws NaN as a gap."""
    import numpy as np

    return np.array([np.nan if v is None else v for v in values], np.float32)


def _angle_figure(dof: str, per_joint: dict, methods: Sequence[str]):
    import numpy as np
    from plotly.subplots import make_subplots

    grid: dict[str, list[str]] = {r: [] for r in _RAYS}
    for j in per_joint:
        grid.setdefault(j.split("_")[0] if "_" in j else j, []).append(j)
    rows = [r for r in grid if grid[r]]
    ncol = max(len(v) for v in grid.values())
    titles = [grid[r][c] if c < len(grid[r]) else "" for r in rows for c in range(ncol)]
    fig = make_subplots(rows=len(rows), cols=ncol, subplot_titles=titles, shared_xaxes="all",
                        vertical_spacing=0.5 / max(len(rows), 1) * 0.25 + 0.03, horizontal_spacing=0.04)
    shown = set()
    for r, ray in enumerate(rows):
        for c, j in enumerate(grid[ray]):
            for m in methods:
                s = per_joint[j].get(m)
                if not s:
                    continue
                fig.add_scatter(x=np.asarray(s["frame"], np.int32), y=_f32(s["angle_deg"]), mode="lines", name=m,
                                legendgroup=m,
                                showlegend=m not in shown, line=dict(color=_METHOD_COLOR.get(m), width=1.2),
                                row=r + 1, col=c + 1, connectgaps=False)
                shown.add(m)
    fig.update_annotations(font_size=11)
    fig.update_layout(title=f"{dof} (deg) over frames, every method (cf. the paper's Fig. 14); drag to zoom, "
                      "double-click to reset; click a method in the legend to hide it",
                      height=190 * len(rows) + 90, margin=dict(l=40, r=20, t=70, b=30))
    return fig


def _angles(d: dict) -> str:
    a = d.get("angles")
    if not a:
        return _section("angles", _na("no angles.parquet in the result directory"))
    if not a["dofs"]:
        return _section("angles", _na("angles.parquet has no rows"))
    body = _table(("method", "NaN fraction"), [(m, fmt(a["nan_fraction"].get(m), 3)) for m in a["methods"]])
    for dof, per_joint in a["dofs"].items():
        body += f"<h3>{_e(dof)}</h3>" + _fig_html(_angle_figure(dof, per_joint, a["methods"]), f"plot-angles-{dof}")
    body += _thinned(a["stride"], a["n_frames"])
    return _section("angles", body)


def _problems(d: dict) -> str:
    p = d.get("process")
    body = ""
    if p is None:
        body += _na("no process_report.json (a 'tensorhand angles' result keeps its warnings in selection.json, "
                    "below)")
    elif not p["problems_by_stage"]:
        body += '<p class="ok">No problems reported.</p>'
    else:
        for stage, items in p["problems_by_stage"].items():
            n_fatal = sum(i["fatal"] for i in items)
            body += f"<h3>{_e(stage)} ({len(items)}{f', {n_fatal} fatal' if n_fatal else ''})</h3>"
            body += _table(("", "camera", "file", "message"),
                           [("error" if i["fatal"] else "problem", i["camera"] or "", i["file"] or "", i["message"])
                            for i in items], left=4, cls=["fatal" if i["fatal"] else "" for i in items])
    if p and p.get("suppressed_library_warnings"):
        body += _table(("library warning (suppressed)", "count"),
                       [(k, fmt(v)) for k, v in p["suppressed_library_warnings"].items()], left=1)
    others = []
    if d.get("selection"):
        others += [("selection", w) for w in d["selection"]["warnings"]]
    if d.get("board"):
        others += [("board", w) for w in d["board"]["warnings"]]
        ba = d["board"].get("bundle_adjustment") or {}
        others += [("bundle adjustment", w) for w in ba.get("warnings", [])]
    if others:
        body += "<h3>Warnings kept in the other reports</h3>" + _table(("report", "warning"), others, left=2)
    return _section("problems", body)


# ------------------------------------------------------------------------------------------- public


def render_html(data: dict[str, Any], title: str | None = None) -> str:
    """The report page for :func:`~tensorhand.report.gather.gather_report`'s dict: one HTML string with
    plotly's JavaScript embedded (opens offline; no network access at all)."""
    from plotly.offline import get_plotlyjs

    title = title or f"tensorhand session report — {os.path.basename(data['result_dir'])}"
    nav = "".join(f'<a href="#{sid}">{_e(t)}</a>' for sid, t in SECTIONS)
    parts = [_summary(data), _sync(data), _intrinsics(data), _rig(data), _selection(data), _markers(data),
             _angles(data), _problems(data)]
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    from .. import __version__

    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>{_e(title)}</title>"
            f"<style>{_CSS}</style>\n<script type=\"text/javascript\">{get_plotlyjs()}</script>\n</head><body>"
            f"<header><h1>{_e(title)}</h1><p>{_e(data['result_dir'])} · written {stamp} by tensorhand "
            f"{_e(__version__)}</p></header><nav>{nav}</nav><main>{''.join(parts)}</main></body></html>\n")


def build_report(result_dir: str | os.PathLike, out: str | os.PathLike | None = None, *, label: str | None = None,
                 **gather_kw) -> Path:
    """Write the session report of a finished result directory: ``result_dir/report.html`` unless ``out``.

    Reads the result files (:func:`~tensorhand.report.gather.gather_report`; ``gather_kw`` goes there:
    ``max_points``, ``cloud_frames``, ``intrinsics_dir``), renders them (:func:`render_html`) and writes the
    file atomically. ``label``: the directory the page names (default ``result_dir``; e.g. the final folder
    when the report is built from a staging folder before the output set is committed).

    Raises:
        InputError: the folder is not a result directory, or one of its files is unreadable or malformed
            (the message names it); ``out`` cannot be written.
    """
    from ..io._atomic import atomic_path
    from .gather import gather_report

    data = gather_report(result_dir, **gather_kw)
    if label is not None:
        data["result_dir"] = str(label)
    text = render_html(data)
    path = Path(out) if out is not None else Path(result_dir) / "report.html"
    try:
        with atomic_path(path) as tmp:
            tmp.write_bytes(text.encode("utf-8"))
    except OSError as e:
        raise InputError(f"{path}: cannot write the report ({e.strerror or e})") from None
    return path
