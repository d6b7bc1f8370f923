"""overrides.csv: Excel's CSV is accepted; errors name the file and the line."""

import pytest

from tensorhand.errors import InputError
from tensorhand.io.overrides import Override, load_overrides

HEADER = "camera,marker,first_frame,last_frame,u"


def test_excel_csv_with_bom_crlf_blank_rows_and_spaces(tmp_path):
    p = tmp_path / "overrides.csv"
    text = f"{HEADER}\r\ncamB, 7, 2, 4, 1\r\n,,,,\r\n\r\ncamA,3,0,0,0\r\n"
    p.write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert load_overrides(p) == [Override("camB", 7, 2, 4, 1), Override("camA", 3, 0, 0, 0)]


@pytest.mark.parametrize("rows,line,words", [
    ("camB,7,2,4,1\ncamC,7,0,1,0\n", 3, ["camera 'camC'", "cameras: ['camA', 'camB']"]),
    ("camB,9,2,4,1\n", 2, ["marker 9"]),
    ("camB,7,50,60,1\n", 2, ["first_frame 50", "10 frames"]),
    ("camB,7,2,4,2\n", 2, ["u in {0, 1}"]),
    ("camB,7,4,2,1\n", 2, ["first_frame <= last_frame"]),
    ("camB,seven,2,4,1\n", 2, ["camera,int,int,int,int"]),
    ("camB,7,2,4\n", 2, ["expected 5 values"]),
    ("\r\n\r\ncamB,7,2,4,1,0\r\n", 4, ["expected 5 values"]),  # blank lines still count
    (",7,2,4,1\n", 2, ["empty camera name"]),
])
def test_errors_name_file_and_line(tmp_path, rows, line, words):
    p = tmp_path / "overrides.csv"
    p.write_bytes(f"{HEADER}\n{rows}".encode())
    with pytest.raises(InputError) as e:
        load_overrides(p, camera_names=["camA", "camB"], marker_ids=[3, 7], n_frames=10)
    msg = str(e.value)
    assert msg.startswith(f"{p}:{line}:"), msg
    for w in words:
        assert w in msg, msg


def test_without_the_detections_names_are_not_checked(tmp_path):
    p = tmp_path / "o.csv"
    p.write_text(f"{HEADER}\ncamZ,99,100,200,0\n")
    assert load_overrides(p) == [Override("camZ", 99, 100, 200, 0)]


@pytest.mark.parametrize("content,words", [
    (b"", ["empty override file"]),
    (b"camera;marker;first_frame;last_frame;u\n", [":1:", "header", "';'"]),
    (b"cam,marker\n", [":1:", "header must be camera,marker,first_frame,last_frame,u"]),
    (b"\xff\xfe" + "camera".encode("utf-16-le"), ["not UTF-8"]),
    (f'{HEADER}\n"camB,7,2,4,1\n'.encode(), ["expected 5 values"]),  # an unclosed quote swallows the rest
])
def test_unusable_files(tmp_path, content, words):
    p = tmp_path / "o.csv"
    p.write_bytes(content)
    with pytest.raises(InputError) as e:
        load_overrides(p)
    for w in words:
        assert w in str(e.value), str(e.value)
    with pytest.raises(InputError, match="override file not found"):
        load_overrides(tmp_path / "none.csv")
