"""Audio sync confidence: which measure separates recordings of one take from different takes.

Renders small sessions with the project's renderer (``tensorhand.synth.rendered.render_session``:
320×180, 3 cameras, no checkerboard videos, AAC audio holding the scene's claps and noise at each
camera's true start offset). Two render settings alternate over the seeds: the ``small`` preset's
audio (claps at 0.6 and 1.5 s, 75 hand / 60 board frames, starts within 12 frames) and the
``realistic`` preset's (claps at 1.0 and 2.2 s, 150 / 120 frames, starts within 20 frames,
fractional offsets). For each pair of recordings it runs the correlation that
``tensorhand.video.sync.audio_offsets`` runs (GCC-PHAT at 8 kHz, 10 ms guard band) and records
the peak ratio (``peak_ratio``: highest peak over the highest value outside the guard band, the
gated measure), the peak-to-sidelobe ratio (``psr``, the measure gated before), the overlap
fraction and, where the pair truly overlaps, the offset error against the renderer's truth.

Pair classes:

- ``same take``: hand(ref) vs hand(j), board(ref) vs board(j), j ≠ ref (files, through ``audio_offsets``);
- ``same take, degraded``: the same hand pairs with camera j's decoded audio degraded
  (white noise at 0 dB SNR over the whole track; a synthetic room: direct path plus an
  exponentially decaying noise tail, RT60 0.4 s, direct-to-reverberant ratio 0 dB, different for
  both cameras; a 300–2500 Hz band-pass; all three together): arrays, same functions;
- ``same take, hard``: white noise at −10 dB SNR (not used for the threshold: reported);
- ``board as hand``: hand(ref) vs board(j) for every j, and board(ref) vs hand(j) (files);
- ``other session``: hand(ref) of seed s vs hand(j) of seed s + 1 (files);
- ``noise only``: hand(ref) vs a video whose audio is white noise (file).

Chosen threshold: the geometric mean of the highest peak ratio among the pairs that must be
refused and the lowest among the pairs that must be accepted (same take, plain and degraded).

Usage::

    .venv/bin/python experiments/sync_confidence.py [--seeds 8] [--cache /work/renders/sync_confidence]

Writes experiments/results/sync_confidence.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tensorhand.video.media import read_audio_mono  # noqa: E402
from tensorhand.synth.render import write_video  # noqa: E402
from tensorhand.synth.rendered import RenderConfig, render_session, small_sim_config  # noqa: E402
from tensorhand.video.sync import DEFAULT_MIN_CONFIDENCE, audio_offsets, gcc_phat, peak_ratio  # noqa: E402

SR = 8000  # audio_offsets' default correlation rate
EXCLUDE = int(0.01 * SR)  # audio_offsets' guard band
MAX_LAG = int(60.0 * SR)  # audio_offsets' default search range
FPS = 30.0


def render(seed: int, cache: Path) -> tuple[Path, dict]:
    d = cache / f"seed{seed}"
    if not (d / "truth_render.json").exists():
        cfg = small_sim_config(image_size=(320, 180), focal_px=1000.0 * 320 / 960, seed=seed)
        if seed % 2 == 0:
            rc = RenderConfig(n_frames=75, board_frames=60, checker_cameras=[], seed=seed)
        else:
            rc = RenderConfig(n_frames=150, board_frames=120, max_start_frames=20, clap_s=(1.0, 2.2),
                              fractional_offsets=True, checker_cameras=[], seed=seed)
        render_session(d, cfg, rc, progress=False)
    return d, json.loads((d / "truth_render.json").read_text())


def ref_name(d: Path) -> str:
    return yaml.safe_load((d / "session.yaml").read_text())["reference_camera"]


def measure_arrays(x: np.ndarray, ref: np.ndarray) -> dict:
    lag, psr, cc = gcc_phat(x, ref, max_lag=MAX_LAG, exclude=EXCLUDE)
    return {"offset": lag / SR * FPS, "peak_ratio": peak_ratio(cc, EXCLUDE), "psr": psr}


def measure_files(x: Path, ref: Path) -> dict:
    r = audio_offsets({"ref": ref, "x": x}, "ref", FPS, allow_low_confidence=True)
    return {"offset": r.offsets_exact["x"], "peak_ratio": r.confidence["x"], "psr": r.psr["x"],
            "overlap": r.overlap["x"]}


def room(x: np.ndarray, rng: np.random.Generator, rt60: float = 0.4, drr_db: float = 0.0) -> np.ndarray:
    """Direct path plus an exponentially decaying noise tail (a crude room impulse response)."""
    from scipy.signal import fftconvolve

    n = int(rt60 * SR)
    t = np.arange(n) / SR
    tail = rng.standard_normal(n) * np.exp(-6.9 * t / rt60)
    tail[: int(0.002 * SR)] = 0.0
    tail *= 10 ** (-drr_db / 20) / np.sqrt(np.sum(tail ** 2))
    h = np.r_[1.0, np.zeros(n - 1)] + tail
    return fftconvolve(x, h)[: len(x)]


def bandpass(x: np.ndarray) -> np.ndarray:
    from scipy.signal import butter, sosfiltfilt

    return sosfiltfilt(butter(4, [300, 2500], btype="band", fs=SR, output="sos"), x)


def noisy(x: np.ndarray, snr_db: float, rng: np.random.Generator) -> np.ndarray:
    p = np.mean(np.asarray(x, np.float64) ** 2)
    return x + rng.normal(0, np.sqrt(p / 10 ** (snr_db / 10)), len(x))


def summary(v: list[float]) -> dict:
    a = np.asarray(v, np.float64)
    return {"n": int(a.size), "min": float(a.min()), "p10": float(np.percentile(a, 10)),
            "median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "max": float(a.max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--cache", type=Path, default=Path("/work/renders/sync_confidence"))
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    args = ap.parse_args()
    t0 = time.time()
    sessions = [render(s, args.cache) for s in range(args.seeds)]
    t_render = time.time() - t0
    rows: list[dict] = []

    def add(cls: str, seed: int, what: str, m: dict, true_offset: float | None = None) -> None:
        r = {"class": cls, "seed": seed, "pair": what, **m}
        if true_offset is not None:
            r["true_offset"] = true_offset
            r["offset_error"] = m["offset"] - true_offset
        rows.append(r)

    noise_file = args.cache / "noise_only.mp4"
    if not noise_file.exists():
        rng = np.random.default_rng(123)
        write_video(noise_file, [np.full((64, 64), 128, np.uint8)] * 150, FPS, 64, 64,
                    rng.normal(0, 0.1, 5 * 48000).astype(np.float32), 48000)
    for s, (d, info) in enumerate(sessions):
        v = d / "videos"
        ref = ref_name(d)
        others = [n for n in info["camera_names"] if n != ref]
        rng = np.random.default_rng([s, 99])
        for kind in ("hand", "board"):
            for n in others:
                add("same take", s, f"{kind}:{ref}~{kind}:{n}",
                    measure_files(v / f"{n}_{kind}.mp4", v / f"{ref}_{kind}.mp4"), info["offsets"][kind][n])
        for n in info["camera_names"]:
            add("board as hand", s, f"hand:{ref}~board:{n}", measure_files(v / f"{n}_board.mp4", v / f"{ref}_hand.mp4"))
            if n != ref:
                add("board as hand", s, f"board:{ref}~hand:{n}",
                    measure_files(v / f"{n}_hand.mp4", v / f"{ref}_board.mp4"))
        d2, info2 = sessions[(s + 1) % len(sessions)]
        if d2 != d:
            for n in info2["camera_names"]:
                add("other session", s, f"hand:{ref}~seed{(s + 1) % len(sessions)} hand:{n}",
                    measure_files(d2 / "videos" / f"{n}_hand.mp4", v / f"{ref}_hand.mp4"))
        add("noise only", s, f"hand:{ref}~noise", measure_files(noise_file, v / f"{ref}_hand.mp4"))
        a_ref = read_audio_mono(v / f"{ref}_hand.mp4", SR).astype(np.float64)
        for n in others:
            x = read_audio_mono(v / f"{n}_hand.mp4", SR).astype(np.float64)
            tr = info["offsets"]["hand"][n]
            add("same take, degraded", s, f"hand {n}: noise 0 dB", measure_arrays(noisy(x, 0, rng), a_ref), tr)
            add("same take, degraded", s, f"hand {n}: room (both)",
                measure_arrays(room(x, rng), room(a_ref, rng)), tr)
            add("same take, degraded", s, f"hand {n}: band-pass", measure_arrays(bandpass(x), a_ref), tr)
            add("same take, degraded", s, f"hand {n}: room + band-pass + noise 0 dB",
                measure_arrays(noisy(bandpass(room(x, rng)), 0, rng), room(a_ref, rng)), tr)
            add("same take, hard", s, f"hand {n}: noise -10 dB", measure_arrays(noisy(x, -10, rng), a_ref), tr)

    classes = ["same take", "same take, degraded", "same take, hard", "board as hand", "other session", "noise only"]
    stats = {c: {k: summary([r[k] for r in rows if r["class"] == c]) for k in ("peak_ratio", "psr")}
             for c in classes if any(r["class"] == c for r in rows)}
    accept = [r for r in rows if r["class"] in ("same take", "same take, degraded")]
    refuse = [r for r in rows if r["class"] in ("board as hand", "other session", "noise only")]
    lo_acc = min(r["peak_ratio"] for r in accept)
    hi_ref = max(r["peak_ratio"] for r in refuse)
    chosen = float(np.sqrt(lo_acc * hi_ref)) if lo_acc > hi_ref else float("nan")
    psr_lo_acc = min(r["psr"] for r in accept)
    psr_hi_ref = max(r["psr"] for r in refuse)
    err = np.abs([r["offset_error"] for r in accept])
    hard = [r for r in rows if r["class"] == "same take, hard"]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True).stdout.strip()
    except OSError:
        head = "?"
    res = {"git_head": head, "seeds": args.seeds, "render_s": t_render, "total_s": time.time() - t0,
           "stats": stats, "lowest_accept_peak_ratio": lo_acc, "highest_refuse_peak_ratio": hi_ref,
           "chosen_threshold_geometric_mean": chosen, "default_min_confidence_in_code": DEFAULT_MIN_CONFIDENCE,
           "lowest_accept_psr": psr_lo_acc, "highest_refuse_psr": psr_hi_ref,
           "accept_offset_error_frames": {"median": float(np.median(err)), "max": float(err.max())},
           "hard_accepted_at_default": int(sum(r["peak_ratio"] >= DEFAULT_MIN_CONFIDENCE for r in hard)),
           "hard_n": len(hard), "rows": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "sync_confidence.json").write_text(json.dumps(res, indent=1))

    def line(c: str, k: str) -> str:
        s = stats[c][k]
        return (f"| {c} | {s['n']} | {s['min']:.2f} | {s['p10']:.2f} | {s['median']:.2f} | {s['p90']:.2f} "
                f"| {s['max']:.2f} |")

    md = [
        "# Audio sync confidence: peak ratio vs peak-to-sidelobe ratio",
        "",
        f"`.venv/bin/python experiments/sync_confidence.py --seeds {args.seeds}` at {head} "
        f"({'renders cached' if t_render < 1 else f'renders {t_render:.0f} s'}, total {time.time() - t0:.0f} s on the "
        "2-core VM). Pair classes and settings: "
        "the script's docstring. Correlation as in `audio_offsets`: GCC-PHAT at 8 kHz, lags within ±60 s, "
        "guard band ±10 ms.",
        "",
        "## Peak ratio (highest correlation peak / highest value outside ±10 ms) — the gated measure",
        "",
        "| class | n | min | p10 | median | p90 | max |",
        "| --- | --- | --- | --- | --- | --- | --- |",
        *[line(c, "peak_ratio") for c in stats],
        "",
        "## Peak-to-sidelobe ratio ((peak − mean) / std of the rest) — the measure gated before (threshold 8)",
        "",
        "| class | n | min | p10 | median | p90 | max |",
        "| --- | --- | --- | --- | --- | --- | --- |",
        *[line(c, "psr") for c in stats],
        "",
        "## Choice",
        "",
        f"- Pairs that must be accepted (same take, plain and degraded): lowest peak ratio {lo_acc:.2f}; "
        f"pairs that must be refused (board as hand, other session, noise only): highest {hi_ref:.2f}. "
        f"Geometric mean: {chosen:.2f}; the code's `DEFAULT_MIN_CONFIDENCE` = {DEFAULT_MIN_CONFIDENCE:g}.",
        f"- The peak-to-sidelobe ratio does not separate the classes as well: accepted pairs from "
        f"{psr_lo_acc:.1f}, refused pairs up to {psr_hi_ref:.1f} (the old threshold 8 accepted every "
        f"board-as-hand and other-session pair: {sum(r['psr'] >= 8 for r in refuse if r['class'] != 'noise only')} of "
        f"{sum(r['class'] != 'noise only' for r in refuse)}).",
        f"- Why: recordings of different takes that both start with claps share the claps' envelopes, not their "
        f"waveforms; the correlation then holds a cluster of random peaks where the envelopes line up, far above "
        f"the sidelobes elsewhere (high psr) but with its top barely above the next (peak ratio near 1).",
        f"- Offsets of the accepted pairs vs the renderer's truth: median |error| {np.median(err):.3f} frames, "
        f"max {err.max():.3f}.",
        f"- Hard case (white noise at −10 dB SNR over the whole track): {res['hard_accepted_at_default']} of "
        f"{len(hard)} pass the default threshold, max |offset error| "
        f"{max(abs(r['offset_error']) for r in hard):.3f} frames.",
        "",
        "Limits: rendered audio (claps + white noise, AAC); the degradations are synthetic (white noise, an "
        "exponential-tail room, a band-pass), not recorded rooms or microphones.",
    ]
    (args.out / "sync_confidence.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
