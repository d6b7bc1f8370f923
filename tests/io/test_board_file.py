"""Board specs from JSON/YAML: typed keys, a board the dictionary can hold."""

import json

import pytest

from tensorhand.board import BoardSpec, load_board
from tensorhand.errors import InputError


def test_load_board_reads_a_spec_and_defaults(tmp_path):
    p = tmp_path / "board.json"
    p.write_text(json.dumps({"squares_x": 6, "squares_y": 8, "square_mm": 15, "marker_mm": 11, "legacy": True}))
    b = load_board(p)
    assert (b.squares_x, b.squares_y, b.square_mm, b.marker_mm, b.legacy) == (6, 8, 15.0, 11.0, True)
    assert len(b.marker_ids) == 24  # OpenCV builds it
    assert load_board(None) == BoardSpec()


@pytest.mark.parametrize("d,words", [
    ({"squares_x": 30, "squares_y": 40}, ["600 markers", "DICT_4X4_50", "50"]),
    ({"squares_x": "8"}, ["'squares_x'", "integer", "string"]),
    ({"squares_x": 1}, ["'squares_x'", "[2, 1000]"]),
    ({"square_mm": True}, ["'square_mm'", "boolean"]),
    ({"marker_mm": float("nan")}, ["'marker_mm'", "finite"]),
    ({"marker_mm": 20}, ["marker_mm (20.0)", "square_mm=12.0"]),
    ({"legacy": "no"}, ["'legacy'", "true or false"]),
    ({"dictionary": "DICT_9X9_1"}, ["'dictionary'", "DICT_9X9_1"]),
    ({"spacing_mm": -1}, ["'spacing_mm'", "positive"]),
    ({"squres_x": 8}, ["'squres_x'", "did you mean 'squares_x'"]),
])
def test_bad_board_specs_name_file_and_key(tmp_path, d, words):
    p = tmp_path / "board.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputError) as e:
        load_board(p)
    assert str(e.value).startswith(str(p)), str(e.value)
    for w in words:
        assert w in str(e.value), str(e.value)


def test_not_a_board_file(tmp_path):
    p = tmp_path / "board.json"
    p.write_text("[8, 10]")
    with pytest.raises(InputError, match="a board must be a mapping"):
        load_board(p)
    with pytest.raises(InputError, match="board file not found"):
        load_board(tmp_path / "none.json")
