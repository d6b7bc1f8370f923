"""session.yaml: validation with clear errors, relative paths."""

import pytest
import yaml

from tensorhand.errors import InputError
from tensorhand.video.session import load_session, session_from_dict


def _base():
    return {"fps": 30, "reference_camera": "cam1", "marker_size_mm": 9.0,
            "cameras": {"cam0": {"hand_video": "v/c0.mp4", "board_video": "v/b0.mp4", "intrinsics": "c0.yaml"},
                        "cam1": {"hand_video": "v/c1.mp4", "checkerboard_video": "v/k1.mp4"}},
            "checkerboard": {"inner": [12, 9], "square_mm": 20}}


def test_valid_session_paths_relative_to_yaml(tmp_path):
    p = tmp_path / "sub" / "session.yaml"
    p.parent.mkdir()
    p.write_text(yaml.safe_dump(_base()))
    s = load_session(p)
    assert s.fps == 30 and s.reference_camera == "cam1" and s.sync == "audio"
    assert s.cameras["cam0"].hand_video == p.parent / "v/c0.mp4"
    assert s.cameras["cam1"].intrinsics is None and s.cameras["cam1"].checkerboard_video == p.parent / "v/k1.mp4"
    assert s.board.marker_mm == 9.0 and s.board.squares_x == 8 and s.dictionary == "DICT_4X4_50"
    assert s.checkerboard_inner == (12, 9)


def test_explicit_offsets():
    d = _base()
    d["sync"] = {"offsets": {"cam0": 3, "cam1": 0}}
    s = session_from_dict(d, "x.yaml")
    assert s.sync == "offsets" and s.offsets["hand"] == {"cam0": 3, "cam1": 0} == s.offsets["board"]
    # only cam0 has a board video: the board map needs only cam0
    d["sync"] = {"offsets": {"hand": {"cam0": 3, "cam1": 0}, "board": {"cam0": -2}}}
    s = session_from_dict(d, "x.yaml")
    assert s.offsets["hand"] == {"cam0": 3, "cam1": 0} and s.offsets["board"] == {"cam0": -2}


@pytest.mark.parametrize("sync, words", [
    ({"offsets": {"cam0": 3}}, ["sync.offsets", "cam1"]),  # used to give cam1 a silent 0
    ({"offsets": {"hand": {"cam0": 3}, "board": {"cam0": 0}}}, ["sync.offsets.hand", "cam1"]),
    ({"offsets": {"hand": {"cam0": 3, "cam1": 0}, "board": {"cam1": 0}}}, ["sync.offsets.board", "cam0"]),
    ({"offsets": {"hand": {"cam0": 3, "cam1": 0}}}, ["sync.offsets", "'board' missing"]),
    ({"offsets": {"board": {"cam0": 3}}}, ["sync.offsets", "'hand' missing"]),
    ({"offsets": {"cam0": "3", "cam1": 0}}, ["sync.offsets.cam0", "integer", "string"]),
    ({"offsets": {"cam0": True, "cam1": 0}}, ["sync.offsets.cam0", "boolean"]),
    ({"ofsets": {"cam0": 0, "cam1": 0}}, ["sync", "'ofsets'", "did you mean 'offsets'"]),
])
def test_incomplete_or_bad_offsets_are_errors(sync, words):
    d = _base()
    d["sync"] = sync
    with pytest.raises(InputError) as e:
        session_from_dict(d, "x.yaml")
    for w in words:
        assert w in str(e.value), str(e.value)


@pytest.mark.parametrize("change, words", [
    (lambda d: d.update(fps="30"), ["x.yaml", "'fps'", "number", "string"]),
    (lambda d: d.update(fps=True), ["'fps'", "boolean"]),
    (lambda d: d.update(fps=float("inf")), ["'fps'", "finite"]),
    (lambda d: d.update(fps=None), ["'fps'", "null"]),
    (lambda d: d.update(marker_size_mm="9"), ["'marker_size_mm'", "string"]),
    (lambda d: d.update(marker_size_mm=-9), ["'marker_size_mm'", "positive"]),
    (lambda d: d.update(sync_min_confidence="high"), ["'sync_min_confidence'", "string"]),
    (lambda d: d.update(dictionary=50), ["'dictionary'", "string"]),
    (lambda d: d.update(layout=None), ["'layout'"]),
    (lambda d: d["checkerboard"].update(square_mm="20"), ["checkerboard", "'square_mm'", "string"]),
    (lambda d: d["checkerboard"].update(inner=[12.5, 9]), ["checkerboard.inner"]),
    (lambda d: d["checkerboard"].update(inner=[True, 9]), ["checkerboard.inner"]),
    (lambda d: d["checkerboard"].update(squre_mm=20), ["checkerboard", "squre_mm", "did you mean 'square_mm'"]),
    (lambda d: d.update(board={"squares_x": "8"}), ["board", "'squares_x'", "integer"]),
    (lambda d: d.update(board={"square_mm": True}), ["board", "'square_mm'", "boolean"]),
    (lambda d: d.update(board={"legacy": "yes"}), ["board", "'legacy'", "true or false"]),
    (lambda d: d.update(board={"squares_x": 30, "squares_y": 40}), ["board", "600 markers", "DICT_4X4_50"]),
    (lambda d: d.update(fsp=30), ["unknown", "'fsp'", "did you mean 'fps'"]),
    (lambda d: d["cameras"]["cam0"].update(hand_video=5), ["cameras.cam0.hand_video", "file path"]),
])
def test_numbers_must_be_numbers(change, words):
    d = _base()
    change(d)
    with pytest.raises(InputError) as e:
        session_from_dict(d, "x.yaml")
    for w in words:
        assert w in str(e.value), str(e.value)


@pytest.mark.parametrize("change, words", [
    (lambda d: d.pop("fps"), ["x.yaml", "'fps'"]),
    (lambda d: d.update(fsp=30), ["unknown", "fsp"]),
    (lambda d: d.update(reference_camera="cam9"), ["cam9", "reference_camera"]),
    (lambda d: d["cameras"]["cam0"].pop("hand_video"), ["cameras.cam0", "hand_video"]),
    (lambda d: d["cameras"]["cam0"].pop("intrinsics"), ["cameras.cam0", "intrinsics"]),
    (lambda d: d["cameras"]["cam0"].update(hand_vidoe="a"), ["cameras.cam0", "hand_vidoe"]),
    (lambda d: d.update(sync="clap"), ["sync", "clap"]),
    (lambda d: d.update(sync={"offsets": {"cam7": 1}}), ["cam7"]),
    (lambda d: d.update(sync={"offsets": {"cam0": 1.5}}), ["cam0", "integer"]),
    (lambda d: d.update(dictionary="DICT_9X9"), ["dictionary", "DICT_9X9"]),
    (lambda d: d.pop("checkerboard"), ["checkerboard"]),
    (lambda d: d.update(board={"squares_x": 8, "colour": 1}), ["board", "colour"]),
])
def test_errors_name_the_key(change, words):
    d = _base()
    change(d)
    with pytest.raises(InputError) as e:
        session_from_dict(d, "x.yaml")
    for w in words:
        assert w in str(e.value)


def test_missing_and_bad_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_session(tmp_path / "nope.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("fps: [1,\n")
    with pytest.raises(InputError, match="bad.yaml"):
        load_session(p)
