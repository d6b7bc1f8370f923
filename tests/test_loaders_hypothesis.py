"""Property-based tests of every loader (issue 10, item 9).

For ``load_detections``, ``load_rig``, ``load_layout``, ``load_session``,
``load_overrides``, ``load_intrinsics`` and ``load_board``: random bytes, and valid files with
a few fields mutated to random JSON/YAML values (wrong types, NaN, huge,
negative, missing keys, extra keys), either load into objects that satisfy
the invariants the rest of tensorhand relies on, or raise ``InputError`` —
never another exception. Derandomized, no example database: CI reruns the
same examples.
"""

from __future__ import annotations

import copy
import io
import json
import math
import zipfile

import numpy as np
import pytest
import torch
import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tensorhand.board import load_board
from tensorhand.errors import InputError
from tensorhand.io import Detections, load_detections, load_rig, save_detections
from tensorhand.io.overrides import load_overrides
from tensorhand.layout import DOFS, LAYOUT_DIR, load_layout
from tensorhand.screen import screen_corners
from tensorhand.rig_tensors import rig_tensors
from tensorhand.video.intrinsics import load_intrinsics
from tensorhand.video.session import load_session

DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=120,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.filter_too_much])


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


def _load_or_input_error(loader, path, *args):
    """The loader's result, or None where it raised InputError; any other exception fails the test."""
    try:
        out = loader(path, *args)
    except InputError as e:
        assert str(e), "an InputError needs a message"
        event("InputError")
        return None
    event("loaded")
    return out


# ---------------------------------------------------------------- values and mutations

LEAF = st.one_of(
    st.none(), st.booleans(),
    st.integers(min_value=-2 ** 70, max_value=2 ** 70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.sampled_from([0, -1, 1, 2, 1.5, 1e30, -1e30, 1e-30, "", "30", "cam0", "cam1", "MC3", "flex_ext",
                     "right", "DICT_4X4_50"]),
)
VALUE = st.recursive(LEAF, lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=6), ch, max_size=3),
                     max_leaves=8)


def _paths(doc, prefix=()):
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, prefix + (i,))


def _mutate(data, doc, n_max=3):
    """Apply 1..n_max random edits: replace a value, delete a key/element, add a key/element."""
    doc = copy.deepcopy(doc)
    for _ in range(data.draw(st.integers(1, n_max), label="n_edits")):
        paths = list(_paths(doc))
        path = data.draw(st.sampled_from(paths), label="path")
        action = data.draw(st.sampled_from(["replace", "replace", "delete", "add", "perturb", "perturb"]),
                           label="action")
        if not path:
            if action == "replace":
                doc = data.draw(VALUE, label="new top level")
                if not isinstance(doc, (dict, list)):
                    return doc
            continue
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        if action == "perturb":  # a nearby value of the same type: often still valid, so the invariants are tested
            x = parent[key]
            if isinstance(x, bool):
                parent[key] = not x
            elif isinstance(x, int):
                parent[key] = x + data.draw(st.integers(-3, 3), label="delta")
            elif isinstance(x, float):
                parent[key] = x * data.draw(st.floats(0.5, 2.0), label="factor") + data.draw(
                    st.floats(-1.0, 1.0), label="shift")
            elif isinstance(x, str):
                parent[key] = data.draw(st.sampled_from([x, x + "x", x[:-1], x.upper()]), label="text")
        elif action == "replace":
            parent[key] = data.draw(VALUE, label="value")
        elif action == "delete":
            del parent[key]
        else:
            target = parent[key]
            if isinstance(target, dict):
                target[data.draw(st.text(max_size=10), label="new key")] = data.draw(VALUE, label="new value")
            elif isinstance(target, list):
                target.append(data.draw(VALUE, label="new element"))
            else:
                parent[key] = data.draw(VALUE, label="value")
    return doc


# ---------------------------------------------------------------- rig.json

def _rig_doc():
    K = [[1800.0, 0, 960.0], [0, 1800.0, 540.0], [0, 0, 1]]
    c, s = math.cos(0.3), math.sin(0.3)
    return {"reference_camera": "cam0", "marker_size_mm": 9.0, "cameras": {
        "cam0": {"K": copy.deepcopy(K), "dist": [-0.3, 0.1, 0, 0, 0], "width": 1920, "height": 1080},
        "cam1": {"K": copy.deepcopy(K), "dist": [-0.3, 0.1, 0, 0], "width": 1920, "height": 1080,
                 "R_to_ref": [[c, 0, s], [0, 1, 0], [-s, 0, c]], "T_to_ref": [100, 0, 5], "marker_size_mm": 9.1},
    }, "source": "test"}


def _check_rig(rig):
    names = list(rig.cameras)
    assert rig.reference_camera in names and math.isfinite(rig.marker_size_mm) and rig.marker_size_mm > 0
    for c in rig.cameras.values():
        assert isinstance(c.width, int) and isinstance(c.height, int) and c.width > 0 and c.height > 0
        assert c.K.shape == (3, 3) and np.isfinite(c.K).all() and c.K[0, 0] > 0 and c.K[1, 1] > 0
        assert np.isfinite(c.dist).all() and len(c.dist) in (4, 5, 8, 12, 14)
        if c.has_extrinsics:
            np.testing.assert_allclose(c.R_to_ref.T @ c.R_to_ref, np.eye(3), atol=1e-4)
            assert np.isfinite(c.T_to_ref).all()
    t = rig_tensors(rig, names)
    for x in (t.K, t.dist, t.R, t.T, t.size_factor):
        assert torch.isfinite(x).all()
    assert (t.size_factor > 0).all()


def test_valid_rig_seed_loads(workdir):
    p = workdir / "rig.json"
    p.write_text(json.dumps(_rig_doc()))
    _check_rig(load_rig(p))


@FUZZ
@given(st.data())
def test_rig_mutations(workdir, data):
    doc = _mutate(data, _rig_doc())
    p = workdir / "rig_m.json"
    p.write_text(json.dumps(doc))
    rig = _load_or_input_error(load_rig, p)
    if rig is not None:
        _check_rig(rig)


# ---------------------------------------------------------------- board JSON

@FUZZ
@given(st.data())
def test_board_mutations(workdir, data):
    doc = _mutate(data, {"squares_x": 8, "squares_y": 10, "square_mm": 12.0, "marker_mm": 9.0,
                         "dictionary": "DICT_4X4_50", "legacy": False, "spacing_mm": 24.0})
    p = workdir / "board_m.json"
    p.write_text(json.dumps(doc))
    b = _load_or_input_error(load_board, p)
    if b is not None:
        ids = b.marker_ids  # OpenCV builds it
        assert len(ids) == (b.squares_x * b.squares_y) // 2 and 0 < b.marker_mm < b.square_mm
        assert b.true_spacing_mm > 0 and math.isfinite(b.true_spacing_mm)


# ---------------------------------------------------------------- layout YAML

def _layout_doc():
    return yaml.safe_load((LAYOUT_DIR / "right_hand.yaml").read_text())


def _check_layout(L):
    ids = L.marker_ids
    assert len(set(ids)) == len(ids) and all(isinstance(m, int) and m >= 0 for m in ids)
    idx = L.indices(np.array(ids[::-1]))
    assert len(idx.seg_prox) == len(L.segments) and len(idx.joint_prox) == len(L.joints)
    for j in L.joints:
        assert j.proximal in L.segments and j.distal in L.segments and j.proximal != j.distal
        assert j.dofs and set(j.dofs) <= set(DOFS) and len(set(j.dofs)) == len(j.dofs)
        for lo, hi in j.limits_deg.values():
            assert math.isfinite(lo) and math.isfinite(hi) and lo < hi
    assert L.hand_x_segment in L.segments and L.hand_plane_segment in L.segments


@FUZZ
@given(st.data())
def test_layout_mutations(workdir, data):
    doc = _mutate(data, _layout_doc())
    p = workdir / "layout_m.yaml"
    p.write_text(yaml.dump(doc, Dumper=DUMPER))
    L = _load_or_input_error(load_layout, p)
    if L is not None:
        _check_layout(L)


# ---------------------------------------------------------------- session.yaml

def _session_doc():
    return {"fps": 30, "reference_camera": "cam1", "marker_size_mm": 9.0, "layout": "right_hand",
            "board": {"squares_x": 8, "squares_y": 10, "square_mm": 12.0, "legacy": False},
            "sync": {"offsets": {"hand": {"cam0": 3, "cam1": 0}, "board": {"cam0": 0}}},
            "sync_min_confidence": 8.0,
            "cameras": {"cam0": {"hand_video": "v/c0.mp4", "board_video": "v/b0.mp4", "intrinsics": "c0.yaml"},
                        "cam1": {"hand_video": "v/c1.mp4", "checkerboard_video": "v/k1.mp4"}},
            "checkerboard": {"inner": [12, 9], "square_mm": 20}}


def _check_session(s):
    assert math.isfinite(s.fps) and s.fps > 0 and math.isfinite(s.marker_size_mm) and s.marker_size_mm > 0
    assert s.reference_camera in s.cameras and isinstance(s.layout, str)
    s.board.cv_board()  # the board spec is one OpenCV can build
    assert s.sync in ("audio", "none", "offsets")
    if s.sync == "offsets":
        assert set(s.offsets["hand"]) == set(s.cameras)
        with_board = {n for n, c in s.cameras.items() if c.board_video is not None}
        assert with_board <= set(s.offsets["board"])
        assert all(isinstance(v, int) and not isinstance(v, bool) for m in s.offsets.values() for v in m.values())
    if s.sync_min_confidence is not None:
        assert math.isfinite(s.sync_min_confidence)
    for c in s.cameras.values():
        assert c.hand_video is not None and (c.intrinsics is None) != (c.checkerboard_video is None)


@FUZZ
@given(st.data())
def test_session_mutations(workdir, data):
    doc = _mutate(data, _session_doc())
    p = workdir / "session_m.yaml"
    p.write_text(yaml.dump(doc, Dumper=DUMPER))
    s = _load_or_input_error(load_session, p)
    if s is not None:
        _check_session(s)


# ---------------------------------------------------------------- detections.npz

def _det_arrays():
    rng = np.random.default_rng(1)
    c = rng.uniform(0, 100, (3, 2, 3, 4, 2)).astype(np.float32)
    c[1, 0, 2] = np.nan
    return {"corners": c, "marker_ids": np.array([5, 7, 9]), "camera_names": np.array(["a", "b"]),
            "fps": np.float64(30.0), "frame_offsets": np.array([0, 2])}


ARRAY = hnp.arrays(
    dtype=st.sampled_from([np.float32, np.float64, np.float16, np.int64, np.int8, np.uint64, np.bool_,
                           np.complex64, np.dtype("<U3"), np.dtype("S2")]),
    shape=hnp.array_shapes(min_dims=0, max_dims=5, min_side=0, max_side=3),
)


def _check_detections(d):
    F, C, M = d.shape
    assert min(F, C, M) >= 1 and d.corners.dtype == np.float32 and d.corners.shape == (F, C, M, 4, 2)
    assert d.marker_ids.shape == (M,) and d.marker_ids.dtype == np.int64 and len(set(d.marker_ids.tolist())) == M
    assert (d.marker_ids >= 0).all()
    assert len(d.camera_names) == C == len(set(d.camera_names)) and all(isinstance(n, str) for n in d.camera_names)
    assert math.isfinite(d.fps) and d.fps > 0
    fin = np.isfinite(d.corners).reshape(F, C, M, 8)
    assert (fin.all(-1) | ~fin.any(-1)).all()  # an entry is all finite or all not
    np.testing.assert_array_equal(d.visible, fin.all(-1))


def _write_npz(p, arrays):
    with p.open("wb") as fh:
        np.savez(fh, **arrays)


def test_valid_detections_seed_loads(workdir):
    p = workdir / "det.npz"
    _write_npz(p, _det_arrays())
    _check_detections(load_detections(p))


@FUZZ
@given(st.data())
def test_detections_array_mutations(workdir, data):
    arrays = _det_arrays()
    for _ in range(data.draw(st.integers(1, 2), label="n_edits")):
        key = data.draw(st.sampled_from(sorted(arrays) + ["extra_key"]), label="key")
        action = data.draw(st.sampled_from(["replace", "delete", "values"]), label="action")
        if action == "delete":
            arrays.pop(key, None)
        elif action == "values" and key == "corners":  # the valid shape, random values (NaN, inf, huge)
            arrays[key] = data.draw(hnp.arrays(np.float32, (3, 2, 3, 4, 2)), label="corners")
        else:
            arrays[key] = data.draw(ARRAY, label=key)
    p = workdir / "det_m.npz"
    _write_npz(p, arrays)
    d = _load_or_input_error(load_detections, p)
    if d is not None:
        _check_detections(d)


@FUZZ
@given(st.data())
def test_detections_corrupt_bytes(workdir, data):
    buf = io.BytesIO()
    np.savez_compressed(buf, **_det_arrays())
    raw = bytearray(buf.getvalue())
    how = data.draw(st.sampled_from(["truncate", "flip", "random"]), label="how")
    if how == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1), label="length")]
    elif how == "flip":
        for _ in range(data.draw(st.integers(1, 8), label="n_flips")):
            i = data.draw(st.integers(0, len(raw) - 1), label="at")
            raw[i] ^= data.draw(st.integers(1, 255), label="xor")
    else:
        raw = bytearray(data.draw(st.binary(max_size=300), label="bytes"))
    p = workdir / "det_b.npz"
    p.write_bytes(bytes(raw))
    d = _load_or_input_error(load_detections, p)
    if d is not None:
        _check_detections(d)


def test_an_object_array_is_refused_without_unpickling(workdir):
    p = workdir / "det_o.npz"
    arrays = _det_arrays()
    arrays["camera_names"] = np.array(["a", object()], dtype=object)
    with zipfile.ZipFile(p, "w") as z:  # what np.savez(allow_pickle=True) would write
        for k, v in arrays.items():
            b = io.BytesIO()
            np.save(b, v, allow_pickle=True)
            z.writestr(f"{k}.npy", b.getvalue())
    with pytest.raises(InputError, match="never loads"):
        load_detections(p)


# ---------------------------------------------------------------- overrides.csv

CELL = st.one_of(st.text(max_size=6), st.integers(-3, 12).map(str), st.sampled_from(["camA", "camB", " 1 ", "", "1e3"]))


@FUZZ
@given(st.data())
def test_overrides_random_csv(workdir, data):
    header = data.draw(st.sampled_from(["camera,marker,first_frame,last_frame,u",
                                        "\ufeffcamera,marker,first_frame,last_frame,u", "camera;marker", ""]),
                       label="header")
    rows = data.draw(st.lists(st.lists(CELL, min_size=0, max_size=6), max_size=5), label="rows")
    eol = data.draw(st.sampled_from(["\n", "\r\n", "\r"]), label="eol")
    text = eol.join([header] + [",".join(r) for r in rows]) + eol
    p = workdir / "o.csv"
    p.write_bytes(text.encode("utf-8", "surrogatepass"))
    check = data.draw(st.booleans(), label="with detections")
    args = (["camA", "camB"], [3, 7], 10) if check else ()
    ov = _load_or_input_error(load_overrides, p, *args)
    for o in ov or ():
        assert o.u in (0, 1) and 0 <= o.first_frame <= o.last_frame and o.camera
        if check:
            assert o.camera in ("camA", "camB") and o.marker in (3, 7) and o.first_frame < 10


# ---------------------------------------------------------------- intrinsics YAML

INTR = """%YAML:1.0
---
image_width: {w}
image_height: {h}
camera_matrix: !!opencv-matrix
   rows: {rows}
   cols: 3
   dt: d
   data: [ {fx}, 0., 320., 0., 500., 240., 0., 0., 1. ]
distortion_coefficients: {dist}
rms: {rms}
"""
TOKEN = st.one_of(st.sampled_from(["640", "640", "480", "1000", "0.5"]), st.sampled_from(["640", "0", "-1", '"abc"', "null", "", "1e400", ".nan", "[1, 2]", "{a: 1}",
                                   "3.5", "~", "'x'"]),
                  st.integers(-10 ** 6, 10 ** 6).map(str), st.floats().map(repr),
                  st.text(alphabet="0123456789.-e[]{},: abn\"'", max_size=8))
DIST_T = st.one_of(st.sampled_from([
    "!!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ 0.1, 0., 0., 0., 0. ]",
    "!!opencv-matrix\n   rows: 1\n   cols: 4\n   dt: d\n   data: [ 0.1, 0., 0., 0., 0. ]",
    "[0.1, 0, 0, 0, 0]", "[0.1, 0, 0]"]), TOKEN)


def _check_intrinsics(i):
    assert i.K.shape == (3, 3) and np.isfinite(i.K).all() and i.K[0, 0] > 0 and i.K[1, 1] > 0
    assert np.isfinite(i.dist).all() and i.dist.size in (4, 5, 8, 12, 14)
    assert isinstance(i.width, int) and isinstance(i.height, int) and i.width >= 0 and i.height >= 0


INTR_OK = {"w": "640", "h": "480", "rows": "3", "fx": "500.", "dist": "[0.1, 0, 0, 0, 0]", "rms": "0.3"}


@FUZZ
@given(st.data())
def test_intrinsics_token_mutations(workdir, data):
    fields = dict(INTR_OK)
    for _ in range(data.draw(st.integers(1, 2), label="n_edits")):
        k = data.draw(st.sampled_from(sorted(fields)), label="field")
        fields[k] = data.draw(DIST_T if k == "dist" else TOKEN, label=k)
    p = workdir / "intr.yaml"
    p.write_text(INTR.format(**fields))
    i = _load_or_input_error(load_intrinsics, p, "cam0")
    if i is not None:
        _check_intrinsics(i)


# ---------------------------------------------------------------- random bytes / text for every loader

LOADERS = [("board.json", load_board, ()), ("rig.json", load_rig, ()), ("layout.yaml", load_layout, ()), ("session.yaml", load_session, ()),
           ("det.npz", load_detections, ()), ("o.csv", load_overrides, ()), ("intr.yaml", load_intrinsics, ("c",))]


@pytest.mark.parametrize("name,loader,args", LOADERS, ids=[n for n, _, _ in LOADERS])
@settings(FUZZ, max_examples=60)
@given(content=st.one_of(st.binary(max_size=200), st.text(max_size=200).map(lambda t: t.encode("utf-8"))))
def test_random_content(workdir, name, loader, args, content):
    p = workdir / f"rand_{name}"
    p.write_bytes(content)
    _load_or_input_error(loader, p, *args)


# ---------------------------------------------------------------- screen_corners never raises on data

@settings(FUZZ, max_examples=60)
@given(c=hnp.arrays(np.float32, (2, 2, 2, 4, 2), elements=st.floats(width=32, allow_nan=True, allow_infinity=True)))
def test_screen_corners_on_any_values(c):
    t = torch.as_tensor(c)
    vis = torch.isfinite(t).reshape(2, 2, 2, 8).all(-1)
    s = screen_corners(t, vis, torch.tensor([640, 1920]), torch.tensor([480, 1080]))
    assert not (s.keep & ~vis).any() and int(s.counts.sum()) == int(vis.sum())
    kept = t[s.keep].double()
    assert torch.isfinite(kept).all()


def test_round_trip_of_what_tensorhand_writes(workdir):
    d = Detections(_det_arrays()["corners"], [5, 7, 9], ["a", "b"], 30.0, extra={"frame_offsets": np.array([0, 2])})
    save_detections(workdir / "rt.npz", d)
    _check_detections(load_detections(workdir / "rt.npz"))
