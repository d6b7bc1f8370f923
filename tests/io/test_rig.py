import json

import numpy as np
import pytest
import torch

from tensorhand.errors import InputError
from tensorhand.io import load_rig, save_rig
from tensorhand.io.rig import rig_from_dict


def _d():
    K = [[1800, 0, 2560], [0, 1800, 1440], [0, 0, 1]]
    c = np.cos(0.3); s = np.sin(0.3)
    return {"reference_camera": "c0", "marker_size_mm": 9.0, "cameras": {
        "c0": {"K": K, "dist": [-0.3, 0.1, 0, 0, 0], "width": 5120, "height": 2880},
        "c1": {"K": K, "dist": [-0.3, 0.1, 0, 0], "width": 5120, "height": 2880,
               "R_to_ref": [[c, 0, s], [0, 1, 0], [-s, 0, c]], "T_to_ref": [10, 0, 5], "marker_size_mm": 9.1},
    }}


def test_round_trip_and_tensors(tmp_path):
    rig = rig_from_dict(_d())
    save_rig(tmp_path / "r.json", rig)
    r2 = load_rig(tmp_path / "r.json")
    t = r2.tensors(["c1", "c0"])
    assert t.reference == 1 and t.dist.shape == (2, 5)  # padded to a common OpenCV length
    assert t.has_extrinsics.tolist() == [True, True]
    torch.testing.assert_close(t.size_factor, torch.tensor([9.1 / 9.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(t.R[1], torch.eye(3, dtype=torch.float64))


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
        rig.tensors(["c0", "c9"])
    with pytest.raises(InputError, match="reference camera 'c0'"):
        rig.tensors(["c1"])


def test_bad_json(tmp_path):
    (tmp_path / "r.json").write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        load_rig(tmp_path / "r.json")
