import numpy as np
import pytest

from tensorhand.errors import InputError
from tensorhand.io import Detections, load_detections, save_detections


def _det(F=4, C=2, M=3):
    rng = np.random.default_rng(0)
    c = rng.uniform(0, 100, (F, C, M, 4, 2)).astype(np.float32)
    c[1, 0, 2] = np.nan
    return Detections(c, np.array([5, 7, 9]), ["a", "b"], 30.0)


def test_round_trip(tmp_path):
    d = _det()
    save_detections(tmp_path / "d.npz", d)
    e = load_detections(tmp_path / "d.npz")
    np.testing.assert_array_equal(np.isnan(e.corners), np.isnan(d.corners))
    np.testing.assert_allclose(e.corners[~np.isnan(e.corners)], d.corners[~np.isnan(d.corners)])
    assert e.camera_names == ["a", "b"] and e.fps == 30.0 and list(e.marker_ids) == [5, 7, 9]
    assert not e.visible[1, 0, 2] and e.visible.sum() == 4 * 2 * 3 - 1
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


def test_missing_key_names_file_and_key(tmp_path):
    p = tmp_path / "bad.npz"
    np.savez(p, corners=np.zeros((1, 1, 1, 4, 2), np.float32), marker_ids=np.array([0]), fps=30.0)
    with pytest.raises(InputError, match=r"bad\.npz.*camera_names"):
        load_detections(p)


def test_wrong_corner_shape(tmp_path):
    p = tmp_path / "bad.npz"
    np.savez(p, corners=np.zeros((1, 1, 1, 3, 2), np.float32), marker_ids=np.array([0]),
             camera_names=np.array(["a"]), fps=30.0)
    with pytest.raises(InputError, match=r"'corners' must have shape \(F, C, M, 4, 2\)"):
        load_detections(p)


def test_partial_nan_entry_is_rejected_with_location():
    c = np.zeros((2, 1, 2, 4, 2), np.float32)
    c[1, 0, 1, 2, 0] = np.nan
    with pytest.raises(InputError, match=r"frame 1, camera 'a', marker 8"):
        Detections(c, np.array([3, 8]), ["a"], 30.0)


def test_ids_and_names_must_match_axes():
    c = np.zeros((1, 2, 2, 4, 2), np.float32)
    with pytest.raises(InputError, match="marker_ids"):
        Detections(c, np.array([1, 2, 3]), ["a", "b"], 30.0)
    with pytest.raises(InputError, match="camera_names"):
        Detections(c, np.array([1, 2]), ["a"], 30.0)
    with pytest.raises(InputError, match="fps"):
        Detections(c, np.array([1, 2]), ["a", "b"], 0.0)


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        load_detections(tmp_path / "nope.npz")
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable"):
        load_detections(tmp_path / "x.npz")
