"""Shared pieces of the paper experiments (experiments/paper/): the paper's camera, rendered
static marker scenes, detection and pose through the package, small report helpers.

Static single-camera experiments (repeatability, 90° accuracy, measurable range) render only a
crop of the paper's 5120×2880 frame around the markers: a crop of an image is the same camera
with its principal point moved by the crop's origin (same focal length, same distortion about
the same optical centre), so a marker's pixels — and its pose — are what the full frame would
give. The detector's minimum marker perimeter is set in pixels of the full frame. Rendering:
:mod:`tensorhand.synth.render` (perspective, lens distortion, blur, noise); detection:
:func:`tensorhand.video.detect.detect_markers` (the process command's detector and corner
refinement); poses: :func:`tensorhand.pose.solve_marker_poses` (both IPPE solutions).

Convention: poses are marker→camera (``p_cam = R p_marker + t``, mm), OpenCV camera frame;
a marker's frame is SPEC §2 (x right, y up, z out of the printed face); angles in degrees.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]

#: The paper's camera (GoPro Hero 9, 5K, wide): f = 1800 px at 5120 px (the realistic preset's 900 px at
#: 2560 px), barrel distortion k1 −0.30, k2 0.10.
PAPER_SIZE = (5120, 2880)
PAPER_F = 1800.0
PAPER_DIST = np.array([-0.30, 0.10, 0.0, 0.0, 0.0])
#: The 7 marker sizes (mm). The paper's exact sizes are not in SPEC §6; 5–17 mm in 2 mm steps span
#: a small marker (~30 px at 300 mm) to a large one.
SIZES_MM = (5.0, 7.0, 9.0, 11.0, 13.0, 15.0, 17.0)
#: Image degradation at 5K (the realistic preset's blur 0.8 px / noise 3 at half resolution).
BLUR_PX = 1.2
NOISE = 3.0
#: White paper around each printed marker (mm), as in the realistic preset.
PAPER_MARGIN_MM = 1.5


def git_head() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except Exception:
        return "unknown"


def paper_K() -> np.ndarray:
    W, H = PAPER_SIZE
    return np.array([[PAPER_F, 0, (W - 1) / 2], [0, PAPER_F, (H - 1) / 2], [0, 0, 1.0]])


def look_rotation(t: np.ndarray) -> np.ndarray:
    """(N, 3, 3) object→camera rotations whose z faces the camera centre and x stays horizontal.

    Args:
        t: (N, 3) object positions in the camera (mm).
    """
    t = np.asarray(t, np.float64).reshape(-1, 3)
    z = -t / np.linalg.norm(t, axis=1, keepdims=True)
    x = np.array([1.0, 0, 0]) - z[:, :1] * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], -1)


def rot_y(deg: float | np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation about y by ``deg``."""
    a = np.deg2rad(np.asarray(deg, np.float64))
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_x(deg: float | np.ndarray) -> np.ndarray:
    a = np.deg2rad(np.asarray(deg, np.float64))
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


class StaticRenderer:
    """Renders crops of the paper's 5K frame holding a few markers, and detects them.

    One instance per marker size (textures are cached).
    """

    def __init__(self, size_mm: float, marker_ids: Sequence[int], seed: int = 0, blur_px: float = BLUR_PX,
                 noise: float = NOISE):
        from tensorhand.synth.render import marker_texture

        self.size = float(size_mm)
        self.ids = list(marker_ids)
        quiet = PAPER_MARGIN_MM / (self.size / 6.0)
        self.tex = [marker_texture(int(m), "DICT_4X4_50", quiet_cells=quiet) for m in self.ids]
        from tensorhand.synth.render import RenderCamera

        self.K = paper_K()
        self.dist = PAPER_DIST.copy()
        self.full = RenderCamera("paper", self.K, self.dist, *PAPER_SIZE)
        self.rng = np.random.default_rng(seed)
        self.blur, self.noise = blur_px, noise

    def render_detect(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Render one frame of the markers (their poses in the camera) and detect them.

        Args:
            R: (M, 3, 3) marker→camera; t: (M, 3) mm.

        Returns:
            float64 (M, 4, 2) detected corners in pixels of the full 5K frame, NaN where not found.
        """
        from tensorhand.synth.render import (DistortionMap, RenderCamera, background_texture, marker_quad,
                                             project_truth, render_view)
        from tensorhand.video.detect import DetectorSettings, detect_markers, make_detector

        quads = marker_quad(R, t, self.size, self.tex[0])  # (M, 4, 3) outer quads (paper margin included)
        W, H = PAPER_SIZE
        front = quads[..., 2].min() > 1.0
        if not front:
            return np.full((len(self.ids), 4, 2), np.nan)
        px = project_truth(quads.reshape(-1, 3), self.full)
        m = 96
        x0, y0 = np.floor(px.min(0)).astype(int) - m
        x1, y1 = np.ceil(px.max(0)).astype(int) + m
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return np.full((len(self.ids), 4, 2), np.nan)
        w, h = int(x1 - x0) // 2 * 2, int(y1 - y0) // 2 * 2
        Kc = self.K.copy()
        Kc[0, 2] -= x0
        Kc[1, 2] -= y0
        cam = RenderCamera("crop", Kc, self.dist, w, h)
        dm = DistortionMap.for_camera(cam, max_margin=8.0)
        bg = background_texture(*dm.ideal_size, self.rng, level=0.4)
        img = render_view(cam, dm, bg, self.tex, quads, self.rng, self.blur, self.noise)
        # the detector's minimum perimeter in pixels of the full 5K frame (0.02 of its larger side)
        det = make_detector(DetectorSettings(min_marker_perimeter_rate=0.02 * max(W, H) / max(w, h)))
        c = detect_markers(img, det, self.ids).astype(np.float64)
        c[..., 0] += x0
        c[..., 1] += y0
        return c


def solve_poses(corners: np.ndarray, size_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both IPPE solutions of (N, M, 4, 2) corners in the paper's camera (one camera).

    Returns:
        R (N, M, 2, 3, 3), t (N, M, 2, 3), reproj_err (N, M, 2); NaN where not detected.
    """
    from tensorhand.pose import solve_marker_poses

    c = torch.as_tensor(np.asarray(corners, np.float64))[:, None]
    ps = solve_marker_poses(c, torch.as_tensor(paper_K())[None], torch.as_tensor(PAPER_DIST)[None], size_mm)
    return ps.R[:, 0].numpy(), ps.t[:, 0].numpy(), ps.reproj_err[:, 0].numpy()


def pick(R: np.ndarray, t: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gather solution u (N, M) from (N, M, 2, …)."""
    ui = np.where(u < 0, 0, u)
    Rs = np.take_along_axis(R, ui[..., None, None, None], 2)[:, :, 0]
    ts = np.take_along_axis(t, ui[..., None, None], 2)[:, :, 0]
    return Rs, ts


def oracle_u(R: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """(N, M) the solution whose normal is nearer the true normal (the paper's manual choice, emulated)."""
    cz = np.einsum("nmui,nmi->nmu", R[..., :, 2], R_true[..., :, 2])
    cz = np.where(np.isfinite(cz), cz, -np.inf)
    return np.argmax(cz, -1)


def vec_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(...) unsigned angle between (..., 3) vectors (the magnitude of the paper's Eq. 3), degrees."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.rad2deg(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def flex_deg(R_prx: np.ndarray, R_dis: np.ndarray) -> np.ndarray:
    """orient-mat flexion β of J = R_prxᵀ R_dis (tensorhand.geometry.rotations.yzx_angles), degrees."""
    from tensorhand.angles import relative_rotations
    from tensorhand.geometry.rotations import yzx_angles

    J = relative_rotations(torch.as_tensor(R_prx), torch.as_tensor(R_dis))
    return np.rad2deg(yzx_angles(J)[..., 0].numpy())


def rot_angle_deg(R_prx: np.ndarray, R_dis: np.ndarray) -> np.ndarray:
    """Angle of the relative rotation R_prxᵀ R_dis (degrees)."""
    J = np.einsum("...ji,...jk->...ik", R_prx, R_dis)
    return np.rad2deg(np.arccos(np.clip((np.trace(J, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)))


def fmt(x, nd: int = 2) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def png_path(out: Path, name: str) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    return out / f"{name}.png"


def save_fig(fig, path: Path, dpi: int = 90) -> Path:
    fig.savefig(path, dpi=dpi, format="png")
    return path


def cpu_note() -> str:
    return f"{os.cpu_count()} CPUs (shared)"


def two_segment_scene(size_mm: float, theta_deg: float, positions: np.ndarray, tilts_deg: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Two straight segments of two markers each, joined at ``theta_deg`` (flexion about the object's y).

    Segment A carries markers 0 (proximal), 1; segment B markers 2 (proximal), 3, centre spacing 2 s
    along each segment's x (marker x along the segment). The object faces the camera (its z toward the
    camera centre), tilted by ``tilts_deg`` (P, 2) about its x and y, and turned by −θ/2 about y so that
    the camera sees both segments alike (θ = 90°: two faces of a block, each at 45° to the view).

    Args:
        positions: (P, 3) joint (object origin) positions in the camera (mm).

    Returns:
        R (P, 4, 3, 3) marker→camera, t (P, 4, 3) marker centres (mm).
    """
    d = 2.0 * size_mm
    xs = np.array([-1.5 * d, -0.5 * d, 0.5 * d, 1.5 * d])
    RB = rot_y(theta_deg)
    R_obj = np.stack([np.eye(3), np.eye(3), RB, RB])  # (4, 3, 3) marker→object
    p_obj = np.stack([[xs[0], 0, 0], [xs[1], 0, 0], RB @ [xs[2], 0, 0], RB @ [xs[3], 0, 0]])
    tilts = np.asarray(tilts_deg, np.float64).reshape(-1, 2)
    R_co = look_rotation(positions) @ rot_x(tilts[:, 0]) @ rot_y(tilts[:, 1]) @ rot_y(-theta_deg / 2.0)
    R = np.einsum("pij,mjk->pmik", R_co, R_obj)
    t = np.einsum("pij,mj->pmi", R_co, p_obj) + np.asarray(positions, np.float64)[:, None]
    return R, t


def envelope_positions(quick: bool) -> np.ndarray:
    """Static positions in the paper's 500 × 200 × 100 mm envelope (x × y × depth), centred 250 mm in front
    of the camera: the 27 points of its 3 × 3 × 3 grid (quick: 2 of them)."""
    g = np.stack(np.meshgrid([-250.0, 0.0, 250.0], [-100.0, 0.0, 100.0], [200.0, 250.0, 300.0], indexing="ij"),
                 -1).reshape(-1, 3)
    return g[[13, 26]] if quick else g


def measure_two_segments(size_mm: float, theta_deg: float, positions: np.ndarray, frames: int, seed: int = 0,
                         max_tilt_deg: float = 20.0) -> dict:
    """Render the two-segment object at each position ``frames`` times (fresh noise), detect, solve, measure.

    Returns:
        dict with per (position, frame) arrays (P, N): ``pos``, ``orient_x`` (unsigned angle between the
        segment vectors: Eq. 3's magnitude), ``orient_mat`` (flexion β of R_Aᵀ R_B), each under the
        automatic choice (u = 0, the lower reprojection error) and the oracle choice (``*_oracle``: the
        solution nearer the true normal, the paper's manual choice emulated); ``detected`` (P, N) all 4
        markers found.
    """
    rng = np.random.default_rng([seed, int(size_mm * 10), int(theta_deg)])
    P = len(positions)
    tilts = rng.uniform(-max_tilt_deg, max_tilt_deg, (P, 2))
    R_true, t_true = two_segment_scene(size_mm, theta_deg, positions, tilts)
    rend = StaticRenderer(size_mm, [0, 1, 2, 3], seed=int(rng.integers(1 << 30)))
    corners = np.stack([np.stack([rend.render_detect(R_true[p], t_true[p]) for _ in range(frames)])
                        for p in range(P)])  # (P, N, 4, 4, 2)
    R, t, _ = solve_poses(corners.reshape(P * frames, 4, 4, 2), size_mm)
    Rt = np.repeat(R_true, frames, 0)
    out = {"detected": np.isfinite(corners).all((-1, -2, -3)), "tilts_deg": tilts}
    for name, u in (("", np.zeros(R.shape[:2], np.int64)), ("_oracle", oracle_u(R, Rt))):
        Rs, ts = pick(R, t, u)
        out["pos" + name] = vec_angle_deg(ts[:, 1] - ts[:, 0], ts[:, 3] - ts[:, 2]).reshape(P, frames)
        out["orient_x" + name] = vec_angle_deg(Rs[:, 0, :, 0], Rs[:, 2, :, 0]).reshape(P, frames)
        out["orient_mat" + name] = flex_deg(Rs[:, 0], Rs[:, 2]).reshape(P, frames)
    return out


def reuse_rows(path: Path, reuse: bool, **setup) -> list | None:
    """The ``rows`` of an earlier run's JSON when ``reuse`` and its set-up keys equal ``setup``; else None."""
    if not reuse or not path.is_file():
        return None
    d = json.loads(path.read_text())
    have = {"sizes": [r["size_mm"] for r in d.get("rows", []) if "size_mm" in r],
            "n_positions": len(d["positions"]) if "positions" in d else None}
    have.update({k: v for k, v in d.items() if k != "rows"})
    if any(have.get(k) != v for k, v in setup.items()):
        return None
    return d["rows"]


def size_rows(sizes: Sequence[float], theta_deg: float, positions: np.ndarray, frames: int, seed: int,
              methods: Sequence[str], value=lambda v: v) -> list[dict]:
    """One row per marker size of :func:`measure_two_segments`: the detected fraction and, per method and choice
    (automatic, ``_oracle``), mean and SD of ``value(angle)`` over the detected positions × frames."""
    rows = []
    for s in sizes:
        r = measure_two_segments(s, theta_deg, positions, frames, seed=seed)
        row = {"size_mm": s, "detected": float(r["detected"].mean()), "n": int(r["detected"].sum())}
        for m in methods:
            for sel in ("", "_oracle"):
                v = value(r[m + sel][r["detected"]])
                row[m + sel] = (float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else float("nan")) \
                    if v.size else (float("nan"), float("nan"))
        rows.append(row)
    return rows


def write_section(res: dict, out: Path, key: str, stem: str) -> str:
    """A script run on its own: its section (table, figure, the agreement sentence of run.py) as
    ``out/<stem>.md`` (run.py gathers the sections in REPORT.md); returns the text."""
    import run as paper_run  # experiments/paper/run.py: the agreement sentences

    md = f"## {res['title']}\n\n{res['markdown']}\n{paper_run.AGREE[key](res['rows'])}\n"
    (out / f"{stem}.md").write_text(md)
    return md

