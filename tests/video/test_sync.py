"""Audio sync: GCC-PHAT lags, confidence, refusal, missing audio."""

import numpy as np
import pytest

from tensorhand.errors import InputError
from tensorhand.synth.render import clap_audio, write_video
from tensorhand.video.sync import DEFAULT_MIN_CONFIDENCE, audio_offsets, gcc_phat, overlap_fraction, peak_ratio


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


def test_other_take_with_claps_at_the_same_times_refused_naming_both_files(tmp_path):
    """Two takes that both hold claps at the same times (a board video given as a hand video):
    only the claps' envelopes coincide. The peak-to-sidelobe ratio is fooled (well above the
    old threshold of 8); the peak ratio refuses the pair and the message names both files."""
    sr = 16000
    n = 3 * sr
    hand = clap_audio(n, sr, [int(0.6 * sr), int(1.5 * sr)], np.random.default_rng(30), noise_level=0.01)
    board = clap_audio(n, sr, [int(0.6 * sr), int(1.5 * sr)], np.random.default_rng(31), noise_level=0.01)
    _video(tmp_path / "cam0_hand.mp4", hand, sr, n=90)
    _video(tmp_path / "cam1_board.mp4", 0.7 * board, sr, n=90)
    vids = {"cam0": tmp_path / "cam0_hand.mp4", "cam1": tmp_path / "cam1_board.mp4"}
    with pytest.raises(InputError, match=r"camera 'cam1'.*cam1_board\.mp4.*reference 'cam0'.*cam0_hand\.mp4.*"
                                         r"low confidence"):
        audio_offsets(vids, "cam0", 30.0)
    r = audio_offsets(vids, "cam0", 30.0, allow_low_confidence=True)
    assert r.psr["cam1"] > 8 and r.confidence["cam1"] < DEFAULT_MIN_CONFIDENCE
    # the same take (cam1's own copy of the hand audio, 5 frames later, quieter, noisier) passes
    rng = np.random.default_rng(3)
    same = 0.5 * np.r_[np.zeros(int(5 / 30 * sr)), hand][:n] + rng.normal(0, 0.01, n)
    _video(tmp_path / "cam1_hand.mp4", same.astype(np.float32), sr, n=90)
    r = audio_offsets({"cam0": vids["cam0"], "cam1": tmp_path / "cam1_hand.mp4"}, "cam0", 30.0)
    assert r.offsets["cam1"] == 5 and r.confidence["cam1"] > 2 * DEFAULT_MIN_CONFIDENCE


def test_small_overlap_flagged(tmp_path):
    """A true offset that leaves a third of the recordings overlapping is refused unless allowed."""
    rng = np.random.default_rng(4)
    sr = 16000
    scene = clap_audio(5 * sr, sr, [int(2.5 * sr)], rng, noise_level=0.01)
    _video(tmp_path / "a.mp4", scene[: 3 * sr], sr, n=90)  # scene 0-3 s
    _video(tmp_path / "b.mp4", scene[2 * sr: 5 * sr], sr, n=90)  # scene 2-5 s: 1 s in common
    vids = {"a": tmp_path / "a.mp4", "b": tmp_path / "b.mp4"}
    with pytest.raises(InputError, match=r"camera 'b'.*b\.mp4.*reference 'a'.*a\.mp4.*-60\.0 frames.*only 33 %"):
        audio_offsets(vids, "a", 30.0)
    r = audio_offsets(vids, "a", 30.0, allow_low_confidence=True)
    assert r.offsets["b"] == -60 and r.overlap["b"] == pytest.approx(1 / 3, abs=0.01)


def test_silent_track_refused(tmp_path):
    rng = np.random.default_rng(5)
    _video(tmp_path / "a.mp4", clap_audio(16000, 16000, [8000], rng))
    _video(tmp_path / "z.mp4", np.zeros(16000, np.float32))
    with pytest.raises(InputError, match=r"camera 'z'.*z\.mp4.*silent"):
        audio_offsets({"a": tmp_path / "a.mp4", "z": tmp_path / "z.mp4"}, "a", 30.0)


def test_peak_ratio_and_overlap_fraction():
    cc = np.zeros(100)
    cc[50], cc[52], cc[80] = 1.0, 0.9, 0.25  # 52 is inside the guard band
    assert peak_ratio(cc, exclude=5) == pytest.approx(4.0)
    assert peak_ratio(np.zeros(10), exclude=2) == 0.0
    assert overlap_fraction(0.0, 10.0, 10.0) == 1.0
    assert overlap_fraction(2.0, 10.0, 5.0) == 1.0  # the shorter (ref) lies inside x
    assert overlap_fraction(-8.0, 10.0, 10.0) == pytest.approx(0.2)
    assert overlap_fraction(12.0, 10.0, 10.0) == 0.0
