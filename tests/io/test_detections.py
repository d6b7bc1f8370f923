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
    with pytest.raises(InputError, match="not a tensorhand detections file"):
        load_detections(tmp_path / "x.npz")


def _arrays(**change):
    d = _det()
    a = {"corners": d.corners, "marker_ids": d.marker_ids, "camera_names": np.array(d.camera_names),
         "fps": np.float64(30.0)}
    a.update(change)
    return {k: v for k, v in a.items() if v is not None}


@pytest.mark.parametrize("change,words", [
    (dict(corners=np.zeros((0, 2, 3, 4, 2), np.float32), marker_ids=np.array([5, 7, 9])), ["'corners'", "empty"]),
    (dict(corners=np.zeros((4, 2, 3, 4, 2), np.int32)), ["'corners'", "int32"]),
    (dict(corners=np.zeros((4, 2, 3, 4, 2), np.complex64)), ["'corners'", "complex64"]),
    (dict(corners=np.zeros((4, 2, 3, 8), np.float32)), ["'corners'", "(F, C, M, 4, 2)"]),
    (dict(marker_ids=np.array([5.0, 7.0, 9.0])), ["'marker_ids'", "integers", "float64"]),
    (dict(marker_ids=np.array([True, False, True])), ["'marker_ids'", "bool"]),
    (dict(marker_ids=np.array([5, 5, 9])), ["'marker_ids'", "duplicate"]),
    (dict(marker_ids=np.array([5, -7, 9])), ["'marker_ids'", "non-negative"]),
    (dict(marker_ids=np.array([5, 7, 2 ** 63 + 9], np.uint64)), ["'marker_ids'", "non-negative"]),
    (dict(marker_ids=np.array([[5, 7, 9]])), ["'marker_ids'", "shape (M,)"]),
    (dict(camera_names=np.array([1, 2])), ["'camera_names'", "strings"]),
    (dict(camera_names=np.array([b"a", b"b"])), ["'camera_names'", "strings"]),
    (dict(camera_names=np.array(["a", ""])), ["'camera_names'", "empty"]),
    (dict(camera_names=np.array(["a", "a"])), ["'camera_names'", "duplicate"]),
    (dict(fps=np.array("30")), ["'fps'", "one number"]),
    (dict(fps=np.array(True)), ["'fps'", "one number"]),
    (dict(fps=np.array([30.0, 30.0])), ["'fps'", "one number"]),
    (dict(fps=np.float64(np.inf)), ["'fps'", "positive frame rate"]),
    (dict(fps=np.float64(-30)), ["'fps'", "positive frame rate"]),
    (dict(frame_offsets=np.array([0.5, 1.0])), ["'frame_offsets'", "integers", "one per camera"]),
    (dict(frame_offsets=np.array([0, 1, 2])), ["'frame_offsets'", "2 finite integers"]),
    (dict(subframe_shift=np.array([0.1, np.nan])), ["'subframe_shift'", "finite numbers"]),
])
def test_bad_arrays_name_file_and_key(tmp_path, change, words):
    p = tmp_path / "det.npz"
    np.savez(p, **_arrays(**change))
    with pytest.raises(InputError) as e:
        load_detections(p)
    assert str(e.value).startswith(str(p)), str(e.value)
    for w in words:
        assert w in str(e.value), str(e.value)


def test_extras_round_trip(tmp_path):
    p = tmp_path / "det.npz"
    np.savez(p, **_arrays(frame_offsets=np.array([0, 3]), subframe_shift=np.array([0.0, 0.25]),
                          my_note=np.array("kept")))
    d = load_detections(p)
    assert d.extra["frame_offsets"].tolist() == [0, 3] and str(d.extra["my_note"]) == "kept"


def _pickle_bytes():
    import pickle
    return pickle.dumps({"corners": [1, 2]})


@pytest.mark.parametrize("write", [
    lambda p: p.write_text("corners,marker_ids\n1,2\n"),  # a text file given as npz
    lambda p: p.write_bytes(_pickle_bytes()),
    lambda p: np.save(p.open("wb"), np.zeros(3)),  # a lone .npy
    lambda p: np.savez(p, **_arrays(camera_names=np.array(["a", None], dtype=object))),  # object array
    lambda p: p.write_bytes(b""),
    lambda p: p.write_bytes(b"PK\x03\x04" + b"\x00" * 40),  # a truncated zip
])
def test_non_npz_files_never_suggest_allow_pickle(tmp_path, write):
    p = tmp_path / "det.npz"
    write(p)
    with pytest.raises(InputError) as e:
        load_detections(p)
    msg = str(e.value)
    assert "not a tensorhand detections file" in msg and str(p) in msg, msg
    assert "allow_pickle" not in msg and "pickle=" not in msg, msg


def test_a_zip_with_a_non_array_member_is_not_detections(tmp_path):
    import zipfile
    p = tmp_path / "det.npz"
    np.savez(p, **_arrays())
    with zipfile.ZipFile(p, "a") as z:
        z.writestr("readme.txt", "hello")
    with pytest.raises(InputError, match="not a tensorhand detections file.*'readme.txt'"):
        load_detections(p)
