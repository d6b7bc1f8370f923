"""The bad-input matrix of issue 10, at the command line.

Every case is a command a user could type with one thing wrong. Each must end
in one of two ways: exit code 2 with a message naming what is wrong (file,
key, camera, option), and no traceback; or a correct result (checked against
a run without the fault). A failed run must leave a previous good output set
as it was.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tensorhand.cli import main
from _cli_helpers import npz_with


@pytest.fixture
def sim(sim_cli) -> Path:
    return sim_cli


_npz = npz_with


def _rig(src: Path, dst: Path, edit) -> Path:
    r = json.loads(src.read_text())
    edit(r)
    dst.write_text(json.dumps(r))
    return dst


def _run(capsys, argv: list[str]) -> tuple[int, str]:
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    err = cap.err + cap.out
    assert "Traceback" not in err, err
    return rc, err


def _angles(sim: Path, out: Path, det: Path | None = None, rig: Path | None = None, *extra) -> list:
    return ["angles", det or sim / "detections.npz", "--rig", rig or sim / "rig.json", "--out", out,
            *extra]


# --------------------------------------------------------------------------- detections that measure nothing

def _wrong_ids(z):
    return {"marker_ids": z["marker_ids"] + 1000}


def _all_nan(z):
    return {"corners": np.full_like(z["corners"], np.nan)}


def _all_huge(z):
    c = z["corners"].copy()
    c[np.isfinite(c)] = 1e30
    return {"corners": c}


@pytest.mark.parametrize("make,fragment", [
    (_wrong_ids, "layout"),        # marker IDs not in the layout (e.g. the wrong hand dictionary's IDs)
    (_all_nan, "no marker"),       # nothing detected at all
    (_all_huge, "corner"),         # every corner absurd
])
def test_detections_that_measure_nothing_fail_and_keep_the_previous_outputs(sim, tmp_path, capsys, make, fragment):
    out = tmp_path / "out"
    rc, _ = _run(capsys, _angles(sim, out))
    assert rc == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    z = dict(np.load(sim / "detections.npz"))
    bad = _npz(sim / "detections.npz", tmp_path / "bad.npz", **make(z))
    rc, err = _run(capsys, _angles(sim, out, bad))
    assert rc == 2, err
    assert fragment in err.lower()
    after = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert after == before, "a failed run changed the previous good outputs"


def test_allow_partial_writes_what_there_is(sim, tmp_path, capsys):
    z = dict(np.load(sim / "detections.npz"))
    bad = _npz(sim / "detections.npz", tmp_path / "bad.npz", **_all_nan(z))
    rc, err = _run(capsys, _angles(sim, tmp_path / "o", bad, None, "--allow-partial"))
    assert rc == 0, err
    assert pd.read_parquet(tmp_path / "o" / "angles.parquet")["angle_deg"].isna().all()


def test_empty_session_is_an_input_error(sim, tmp_path, capsys):
    z = dict(np.load(sim / "detections.npz"))
    bad = _npz(sim / "detections.npz", tmp_path / "empty.npz", corners=z["corners"][:0])
    rc, err = _run(capsys, _angles(sim, tmp_path / "o", bad))
    assert rc == 2 and "frame" in err.lower(), err


# --------------------------------------------------------------------------- one corrupt entry

@pytest.mark.parametrize("kind", ["huge", "far_outside", "degenerate"])
def test_one_corrupt_entry_is_dropped_counted_and_changes_nothing_else(sim, tmp_path, capsys, kind):
    """A corrupt entry must act exactly as a missed detection, and be counted for its camera."""
    z = dict(np.load(sim / "detections.npz"))
    c = z["corners"].copy()
    f, j = 0, 1
    m = int(np.flatnonzero(np.isfinite(c[f, j]).all((1, 2)))[0])   # an entry detected in frame 0
    missed = c.copy()
    missed[f, j, m] = np.nan
    if kind == "huge":
        c[f, j, m] = 1e30
    elif kind == "far_outside":
        c[f, j, m] = c[f, j, m] - 5000.0
    else:
        c[f, j, m] = c[f, j, m, :1]                                   # all four corners on one point
    bad = _npz(sim / "detections.npz", tmp_path / "bad.npz", corners=c)
    ref = _npz(sim / "detections.npz", tmp_path / "missed.npz", corners=missed)
    args = ("--methods", "orient_mat,pos", "--zero", "first")
    rc, err = _run(capsys, _angles(sim, tmp_path / "bad", bad, None, *args))
    assert rc == 0, err
    rc2, _ = _run(capsys, _angles(sim, tmp_path / "ref", ref, None, *args))
    assert rc2 == 0
    a = pd.read_parquet(tmp_path / "bad" / "angles.parquet")
    b = pd.read_parquet(tmp_path / "ref" / "angles.parquet")
    pd.testing.assert_frame_equal(a, b)
    rep = json.loads((tmp_path / "bad" / "selection.json").read_text())
    dropped = rep["screened"]["dropped_per_camera"]
    cam = str(z["camera_names"][j])
    assert dropped[cam] == 1 and sum(dropped.values()) == 1, dropped
    assert "1" in err and cam in err          # told, not silent


# --------------------------------------------------------------------------- rig.json values

@pytest.mark.parametrize("edit,fragment", [
    (lambda r: r["cameras"]["cam0"]["K"][0].__setitem__(0, 1e30), "cam0"),
    (lambda r: r["cameras"]["cam0"].__setitem__("T_to_ref", [1e30, 0.0, 0.0]), "T_to_ref"),
    (lambda r: r.__setitem__("marker_size_mm", True), "marker_size_mm"),
    (lambda r: r["cameras"]["cam0"].__setitem__("width", "wide"), "width"),
])
def test_implausible_rig_values_are_input_errors(sim, tmp_path, capsys, edit, fragment):
    rig = _rig(sim / "rig.json", tmp_path / "rig.json", edit)
    rc, err = _run(capsys, _angles(sim, tmp_path / "o", None, rig))
    assert rc == 2 and fragment in err and "rig.json" in err, err


# --------------------------------------------------------------------------- files of the wrong kind

def test_text_file_as_detections(sim, tmp_path, capsys):
    p = tmp_path / "notes.npz"
    p.write_text("frame,marker\n1,2\n")
    rc, err = _run(capsys, _angles(sim, tmp_path / "o", p))
    assert rc == 2 and "notes.npz" in err and "allow_pickle" not in err, err


def test_layout_typo_is_an_error_naming_the_key(sim, tmp_path, capsys):
    from tensorhand.layout import load_layout
    import yaml
    from importlib import resources

    src = resources.files("tensorhand") / "_configs" / "layouts" / "right_hand.yaml"
    y = yaml.safe_load(src.read_text())
    j = y["joints"][0]
    j["dof"] = j.pop("dofs")
    p = tmp_path / "typo.yaml"
    p.write_text(yaml.safe_dump(y))
    rc, err = _run(capsys, _angles(sim, tmp_path / "o", None, None, "--layout", p))
    assert rc == 2 and "dof" in err and "typo.yaml" in err, err
    del load_layout


def test_overrides_from_excel_bom_crlf(sim, tmp_path, capsys):
    ov = tmp_path / "o.csv"
    ov.write_bytes("\ufeffcamera,marker,first_frame,last_frame,u\r\ncam1,16,0,29,1\r\n".encode("utf-8"))
    rc, err = _run(capsys, _angles(sim, tmp_path / "o", None, None, "--overrides", ov, "--methods", "orient_mat"))
    assert rc == 0, err
    assert json.loads((tmp_path / "o" / "selection.json").read_text())["decided"]["override"] > 0


def test_overrides_unknown_camera_names_file_and_line(sim, tmp_path, capsys):
    ov = tmp_path / "o.csv"
    ov.write_text("camera,marker,first_frame,last_frame,u\ncam1,16,0,29,1\ncam9,16,0,29,1\n")
    rc, err = _run(capsys, _angles(sim, tmp_path / "o", None, None, "--overrides", ov))
    assert rc == 2 and "o.csv" in err and "cam9" in err and "3" in err, err


# --------------------------------------------------------------------------- option values

@pytest.mark.parametrize("args,fragment", [
    (["--zero", "10:5"], "--zero"),
    (["--zero", "100:120"], "--zero"),        # outside the 30-frame session
    (["--delta", "-1"], "--delta"),
    (["--methods", ""], "--methods"),
    (["--device", "tpu"], "--device"),
])
def test_bad_option_values(sim, tmp_path, capsys, args, fragment):
    rc, err = _run(capsys, _angles(sim, tmp_path / "o", None, None, *args))
    assert rc == 2 and fragment in err, err


def test_read_only_out(sim, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if (ro / "x").exists() or _writable(ro):
            pytest.skip("running as a user who can write anywhere (root)")
        rc, err = _run(capsys, _angles(sim, ro / "out"))
        assert rc == 2 and "ro" in err, err
    finally:
        ro.chmod(0o700)


def test_out_inside_a_file(sim, tmp_path, capsys):
    f = tmp_path / "plain.txt"
    f.write_text("not a folder")
    rc, err = _run(capsys, _angles(sim, f / "out"))
    assert rc == 2 and "plain.txt" in err, err


def _writable(d: Path) -> bool:
    try:
        (d / ".probe").write_text("")
        (d / ".probe").unlink()
        return True
    except OSError:
        return False


# --------------------------------------------------------------------------- other commands

def test_intercalibrate_fed_hand_detections(sim, tmp_path, capsys):
    rc, err = _run(capsys, ["intercalibrate", sim / "detections.npz", "--rig", sim / "rig_intrinsics.json",
                            "--board", sim / "board.json", "--out", tmp_path / "rig.json"])
    assert rc == 2 and "detections.npz" in err, err
    assert not (tmp_path / "rig.json").exists()


def test_print_board_too_many_squares(tmp_path, capsys):
    rc, err = _run(capsys, ["print-board", "--squares", "30x40", "--out", tmp_path / "b.pdf"])
    assert rc == 2 and "--squares" in err, err
