"""Audio sync: GCC-PHAT lags, confidence, refusal, missing audio."""

import numpy as np
import pytest

from tensorhand.errors import InputError
from tensorhand.video.render import clap_audio, write_video
from tensorhand.video.sync import audio_offsets, gcc_phat


def test_gcc_phat_lag_and_gain_invariance():
    rng = np.random.default_rng(0)
    sr = 8000
    scene = clap_audio(10 * sr, sr, [3 * sr], rng)
    ref = scene[1000:1000 + 5 * sr] + rng.normal(0, 0.02, 5 * sr)
    x = 0.2 * scene[200:200 + 5 * sr] + rng.normal(0, 0.02, 5 * sr)  # starts 800 samples earlier, quieter
    lag, psr, _ = gcc_phat(x, ref, max_lag=sr)
    assert abs(lag - 800) < 0.1 and psr > 20
    lag2, psr2, _ = gcc_phat(rng.normal(size=5 * sr), ref, max_lag=sr, exclude=80)
    assert psr2 < 8  # unrelated audio: no confident peak


def _video(path, audio, sr=16000, n=30):
    frames = [np.full((64, 64), 128, np.uint8)] * n
    write_video(path, frames, 30, 64, 64, audio, sr, audio_codec="pcm_s16le", preset="ultrafast")


def test_offsets_from_video_files(tmp_path):
    rng = np.random.default_rng(1)
    sr = 16000
    scene = clap_audio(3 * sr, sr, [int(0.9 * sr)], rng)
    # camera b starts 4 frames (4/30 s) earlier than the reference a
    _video(tmp_path / "a.mp4", scene[int(8 / 30 * sr):][: sr], sr)
    _video(tmp_path / "b.mp4", 0.5 * scene[int(4 / 30 * sr):][: sr] + rng.normal(0, 0.01, sr), sr)
    r = audio_offsets({"a": tmp_path / "a.mp4", "b": tmp_path / "b.mp4"}, "a", 30.0)
    assert r.offsets == {"a": 0, "b": 4}
    assert abs(r.offsets_exact["b"] - 4) < 0.05 and r.confidence["b"] > 20


def test_low_confidence_refused_naming_camera(tmp_path):
    rng = np.random.default_rng(2)
    sr = 16000
    _video(tmp_path / "a.mp4", clap_audio(sr, sr, [int(0.5 * sr)], rng), sr)
    _video(tmp_path / "noise.mp4", rng.normal(0, 0.1, sr).astype(np.float32), sr)
    with pytest.raises(InputError, match="camera 'n'.*noise.mp4.*low confidence"):
        audio_offsets({"a": tmp_path / "a.mp4", "n": tmp_path / "noise.mp4"}, "a", 30.0)
    r = audio_offsets({"a": tmp_path / "a.mp4", "n": tmp_path / "noise.mp4"}, "a", 30.0, allow_low_confidence=True)
    assert r.confidence["n"] < 8


def test_video_without_audio(tmp_path):
    _video(tmp_path / "silent.mp4", None)
    _video(tmp_path / "a.mp4", np.zeros(16000, np.float32))
    with pytest.raises(InputError, match="camera 's'.*silent.mp4.*no audio"):
        audio_offsets({"a": tmp_path / "a.mp4", "s": tmp_path / "silent.mp4"}, "a", 30.0)
