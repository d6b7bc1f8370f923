import json

import numpy as np
import pytest
import torch

from tensorhand.errors import InputError
from tensorhand.io import load_rig, save_rig
from tensorhand.io.rig import rig_from_dict
from tensorhand.rig_tensors import rig_tensors


def _d():
    K = [[1800, 0, 2560], [0, 1800, 1440], [0, 0, 1]]
    c = np.cos(0.3); s = np.sin(0.3)
    return {"reference_camera": "c0", "marker_size_mm": 9.0, "cameras": {
        "c0": {"K": K, "dist": [-0.3, 0.1, 0, 0, 0], "width": 5120, "height": 2880},
        "c1": {"K": K, "dist": [-0.3, 0.1, 0, 0], "width": 5120, "height": 2880,
               "R_to_ref": [[c, 0, s], [0, 1, 0], [-s, 0, c]], "T_to_ref": [10, 0, 5], "marker_size_mm": 9.1},
    }}


def test_round_trip_and_arrays(tmp_path):
    rig = rig_from_dict(_d())
    save_rig(tmp_path / "r.json", rig)
    r2 = load_rig(tmp_path / "r.json")
    a = r2.arrays(["c1", "c0"])
    assert a.reference == 1 and a.dist.shape == (2, 5)  # padded to a common OpenCV length
    assert a.has_extrinsics.tolist() == [True, True] and a.names == ["c1", "c0"]
    np.testing.assert_allclose(a.size_factor, [9.1 / 9.0, 1.0])
    np.testing.assert_allclose(a.R[1], np.eye(3))
    c = np.cos(0.3); s = np.sin(0.3)
    np.testing.assert_allclose(a.R[0], [[c, 0, s], [0, 1, 0], [-s, 0, c]])
    np.testing.assert_allclose(a.T[0], [10, 0, 5])
    t = rig_tensors(r2, ["c1", "c0"], dtype=torch.float32)
    assert t.K.dtype == torch.float32 and t.has_extrinsics.dtype == torch.bool and t.reference == 1
    torch.testing.assert_close(t.size_factor, torch.tensor([9.1 / 9.0, 1.0]))
    torch.testing.assert_close(t.T[0], torch.tensor([10.0, 0.0, 5.0]))


@pytest.mark.parametrize("mutate,match", [
    (lambda d: d.pop("reference_camera"), "missing key 'reference_camera'"),
    (lambda d: d.__setitem__("reference_camera", "zz"), "reference_camera 'zz'"),
    (lambda d: d["cameras"]["c0"].__setitem__("K", [[1, 0], [0, 1]]), r"cameras\.c0\.K: expected shape \(3, 3\)"),
    (lambda d: d["cameras"]["c0"].__setitem__("dist", [0.1, 0.2, 0.3]), r"cameras\.c0\.dist"),
    (lambda d: d["cameras"]["c1"].pop("T_to_ref"), "both 'R_to_ref' and 'T_to_ref'"),
    (lambda d: d["cameras"]["c1"].__setitem__("R_to_ref", [[1, 0, 0], [0, 1, 0], [0, 0, -1]]), "not a rotation"),
])
def test_bad_rig_names_key(mutate, match):
    d = _d()
    mutate(d)
    with pytest.raises(InputError, match=match):
        rig_from_dict(d, "rig.json")


def test_unknown_camera_and_missing_reference():
    rig = rig_from_dict(_d())
    with pytest.raises(InputError, match="camera 'c9' is not in the rig"):
        rig.arrays(["c0", "c9"])
    with pytest.raises(InputError, match="reference camera 'c0'"):
        rig_tensors(rig, ["c1"])


def test_bad_json(tmp_path):
    (tmp_path / "r.json").write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        load_rig(tmp_path / "r.json")


def _set(cam, key, value):
    return lambda d: d["cameras"][cam].__setitem__(key, value)


@pytest.mark.parametrize("mutate,words", [
    # the issue-10 cases: each used to exit 0 with garbage angles
    (_set("c1", "K", [[1e30, 0, 2560], [0, 1800, 1440], [0, 0, 1]]), ["cameras.c1.K", "fx", "implausible", "5120"]),
    (_set("c1", "T_to_ref", [1e30, 0, 0]), ["cameras.c1.T_to_ref", "|T|", "implausible"]),
    (lambda d: d.__setitem__("marker_size_mm", True), ["'marker_size_mm'", "boolean"]),
    (_set("c1", "marker_size_mm", True), ["cameras.c1.marker_size_mm", "boolean"]),
    (_set("c1", "marker_size_mm", 90.0), ["cameras.c1.marker_size_mm", "implausible", "nominal"]),
    (lambda d: d.__setitem__("marker_size_mm", "9"), ["'marker_size_mm'", "string"]),
    (lambda d: d["cameras"]["c0"]["K"][1].__setitem__(1, 1.0), ["cameras.c0.K", "fy", "implausible"]),
    (lambda d: d["cameras"]["c0"]["K"][0].__setitem__(2, 1e5), ["cameras.c0.K", "principal point cx", "outside"]),
    (lambda d: d["cameras"]["c0"]["K"][1].__setitem__(2, -1e4), ["cameras.c0.K", "principal point cy"]),
    (lambda d: d["cameras"]["c0"]["K"][0].__setitem__(0, True), ["cameras.c0.K[0, 0]", "boolean"]),
    (lambda d: d["cameras"]["c0"]["K"][0].__setitem__(0, "1800"), ["cameras.c0.K[0, 0]", "string"]),
    (lambda d: d["cameras"]["c0"]["K"][0].__setitem__(0, float("nan")), ["cameras.c0.K[0, 0]", "finite"]),
    (lambda d: d["cameras"]["c0"]["K"][1].__setitem__(0, 5.0), ["cameras.c0.K", "[0, fy, cy]"]),
    (_set("c0", "dist", "abc"), ["cameras.c0.dist", "string"]),
    (_set("c0", "dist", [0.1, "x", 0, 0, 0]), ["cameras.c0.dist[1]", "string"]),
    (_set("c0", "dist", [1e9, 0, 0, 0, 0]), ["cameras.c0.dist", "implausibly large"]),
    (_set("c0", "dist", [float("inf"), 0, 0, 0, 0]), ["cameras.c0.dist[0]", "finite"]),
    (_set("c0", "width", None), ["cameras.c0.width", "integer", "null"]),
    (_set("c0", "width", "5120"), ["cameras.c0.width", "integer", "string"]),
    (_set("c0", "width", True), ["cameras.c0.width", "boolean"]),
    (_set("c0", "height", -2880), ["cameras.c0.height", "in [1, 100000]"]),
    (_set("c0", "width", 5120.5), ["cameras.c0.width", "integer"]),
    (_set("c1", "T_to_ref", [10, 0, float("nan")]), ["cameras.c1.T_to_ref[2]", "finite"]),
    (_set("c1", "T_to_ref", [10, 0]), ["cameras.c1.T_to_ref", "shape (3,)"]),
    (_set("c1", "R_to_ref", [[1, 0, 0], [0, 1, 0], [0, 0, 1.1]]), ["cameras.c1.R_to_ref", "not a rotation"]),
    (_set("c1", "R_to_ref", [[1, 0, 0], [0, 1, 0], [0, 0, [1]]]), ["cameras.c1.R_to_ref[2, 2]", "list"]),
    (_set("c1", "T_to_rf", [1, 2, 3]), ["cameras.c1", "'T_to_rf'", "did you mean 'T_to_ref'"]),
    (lambda d: d.__setitem__("marker_size", 9.0), ["'marker_size'", "did you mean 'marker_size_mm'"]),
    (lambda d: d.__setitem__("cameras", {"c0": 5}), ["cameras.c0", "must be an object"]),
    (lambda d: d.__setitem__("reference_camera", 0), ["reference_camera 0"]),
])
def test_implausible_or_mistyped_values_name_camera_and_key(mutate, words):
    d = _d()
    mutate(d)
    with pytest.raises(InputError) as e:
        rig_from_dict(d, "rig.json")
    msg = str(e.value)
    assert msg.startswith("rig.json"), msg
    for w in words:
        assert w in msg, msg


def test_plausible_variants_still_load():
    d = _d()
    d["cameras"]["c0"]["dist"] = [[-0.3, 0.1, 0, 0, 0]]  # OpenCV's 1 x N
    d["cameras"]["c1"]["dist"] = []
    d["cameras"]["c1"]["residuals"] = {"mean_mm": float("nan")}  # extras are kept verbatim, NaN included
    d["source"] = "intercalibrate"
    rig = rig_from_dict(d, "rig.json")
    assert rig.cameras["c0"].dist.shape == (5,) and rig.cameras["c1"].dist.tolist() == [0.0] * 5
    assert rig.extra == {"source": "intercalibrate"} and "residuals" in rig.cameras["c1"].extra


def test_nan_in_a_kept_report_round_trips(tmp_path):
    rig = rig_from_dict(_d())
    rig.extra["bundle_adjustment"] = {"rmse_px": float("nan")}
    save_rig(tmp_path / "r.json", rig)
    assert np.isnan(load_rig(tmp_path / "r.json").extra["bundle_adjustment"]["rmse_px"])


@pytest.mark.parametrize("content,words", [
    (b"", ["not valid JSON"]),
    (b"\xff\xfe{}", ["not UTF-8"]),
    (b"[" * 100_000, ["nested too deeply"]),
    (b"[1, 2]", ["top level must be an object", "a list of 2"]),
])
def test_unreadable_rig_files(tmp_path, content, words):
    p = tmp_path / "r.json"
    p.write_bytes(content)
    with pytest.raises(InputError) as e:
        load_rig(p)
    assert str(p) in str(e.value)
    for w in words:
        assert w in str(e.value), str(e.value)
    with pytest.raises(InputError, match="is a folder"):
        load_rig(tmp_path)
