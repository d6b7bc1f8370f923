"""Exit codes and messages of ``process`` and ``angles``: 2 for bad input (no traceback), 1 for an
internal error (one line, the traceback in a file), outcome checks, warnings printed once."""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from tensorhand.cli import main
from tensorhand.problems import Problems
from _cli_helpers import npz_with


@pytest.fixture
def sim(sim_cli) -> Path:
    return sim_cli


def _run(capsys, argv) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err + cap.out
    return rc, cap.out, cap.err


def _angles(sim: Path, out: Path, *extra, det: Path | None = None, rig: Path | None = None) -> list:
    return ["angles", det or sim / "detections.npz", "--rig", rig or sim / "rig.json", "--out", out, "--threads", "1",
            *extra]


def _digest(out: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.iterdir()) if p.is_file()}


BAD_ARGS = [
    (["--zero", "10:5"], "--zero", "F0 ≤ F1"),
    (["--zero", "a:b"], "--zero", "F0:F1"),
    (["--delta", "-1"], "--delta", "≥ 1"),
    (["--methods", ""], "--methods", "at least one"),
    (["--methods", ",,"], "--methods", "at least one"),
    (["--methods", "pos,magic"], "--methods", "unknown method 'magic'"),
    (["--variant", "pos=magic"], "--variant", "unknown variant 'magic'"),
    (["--variant", "magic=paper"], "--variant", "unknown method 'magic'"),
    (["--device", "tpu"], "--device", "tpu"),
    (["--device", "cuda:x"], "--device", "cuda:x"),
    (["--threads", "-1"], "--threads", "≥ 0"),
]
PROCESS_ONLY = [
    (["--jobs", "0"], "--jobs", "≥ 1"),
    (["--chunk-frames", "0"], "--chunk-frames", "≥ 1"),
    (["--detect-downscale", "0"], "--detect-downscale", "[1, 64]"),
    (["--detect-downscale", "nan"], "--detect-downscale", "[1, 64]"),
    (["--subpix-window", "0"], "--subpix-window", "(0, 1]"),
    (["--subpix-window", "1.5"], "--subpix-window", "(0, 1]"),
]
ANGLES_ONLY = [(["--chunk-frames", "0"], "--chunk-frames", "≥ 1")]


@pytest.mark.parametrize("args,option,fragment", BAD_ARGS + PROCESS_ONLY)
def test_process_arguments_are_checked_by_the_parser(tmp_path, capsys, args, option, fragment):
    rc, out, err = _run(capsys, ["process", tmp_path / "missing.yaml", "--out", tmp_path / "o", *args])
    assert rc == 2 and f"argument {option}" in err and fragment in err, err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args,option,fragment", BAD_ARGS + ANGLES_ONLY)
def test_angles_arguments_are_checked_by_the_parser(sim, tmp_path, capsys, args, option, fragment):
    rc, out, err = _run(capsys, _angles(sim, tmp_path / "o", *args))
    assert rc == 2 and f"argument {option}" in err and fragment in err, err


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_cuda_when_not_available(sim, tmp_path, capsys):
    rc, _, err = _run(capsys, _angles(sim, tmp_path / "o", "--device", "cuda"))
    assert rc == 2 and "CUDA is not available" in err


def test_zero_window_outside_the_session(sim, tmp_path, capsys):
    rc, _, err = _run(capsys, _angles(sim, tmp_path / "o", "--zero", "25:40"))
    assert rc == 2 and "--zero 25:40" in err and "0..29" in err and "detections.npz" in err


_npz = npz_with


def test_detections_that_measure_nothing_fail_and_keep_the_previous_outputs(sim, tmp_path, capsys):
    out = tmp_path / "o"
    assert _run(capsys, _angles(sim, out))[0] == 0
    before = _digest(out)
    z = np.load(sim / "detections.npz")
    cases = {
        "wrong_ids": (dict(marker_ids=z["marker_ids"] + 100), "none of its marker IDs"),
        "all_nan": (dict(corners=np.full_like(z["corners"], np.nan)), "no marker of the layout was detected"),
    }
    for name, (change, msg) in cases.items():
        det = _npz(sim / "detections.npz", tmp_path / f"{name}.npz", **change)
        rc, _, err = _run(capsys, _angles(sim, out, det=det))
        assert rc == 2 and msg in err and f"{name}.npz" in err, (name, err)
        assert ("--allow-partial writes" in err) == (name == "all_nan")  # IDs of another layout: nothing to write
        assert _digest(out) == before, name
    rc, _, err = _run(capsys, _angles(sim, out, "--allow-partial", det=tmp_path / "wrong_ids.npz"))
    assert rc == 2 and _digest(out) == before


def test_unregistered_rig_fails_unless_allow_partial_and_warnings_print_once(sim, tmp_path, capsys):
    out = tmp_path / "o"
    rig = sim / "rig_intrinsics.json"  # intrinsics only: no camera beyond the reference registered
    rc, stdout, err = _run(capsys, _angles(sim, out, rig=rig))
    assert rc == 2 and "no camera beyond the reference" in err and "rig_intrinsics.json" in err
    assert "--allow-partial" in err and not out.joinpath("angles.parquet").exists()
    rc, stdout, err = _run(capsys, _angles(sim, out, "--allow-partial", rig=rig))
    assert rc == 0 and (out / "angles.parquet").exists()
    text = stdout + err
    assert text.count("'cam2' has no extrinsics in the rig") == 1, text  # once, not again as a UserWarning
    assert "UserWarning" not in text and "warnings.warn" not in text


def test_unusable_out(sim, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    rc, _, err = _run(capsys, _angles(sim, f))
    assert rc == 2 and "--out" in err and "not a folder" in err
    ro = Path("/sys")  # a folder this process cannot write into (when it can, e.g. odd sandboxes: skipped)
    if not ro.is_dir() or _writable(ro):
        pytest.skip("no unwritable folder to try")
    rc, _, err = _run(capsys, _angles(sim, ro / "tensorhand_out"))
    assert rc == 2 and "--out" in err and "cannot create the output folder" in err


def _writable(d: Path) -> bool:
    try:
        (d / ".tensorhand_probe").mkdir()
    except OSError:
        return False
    (d / ".tensorhand_probe").rmdir()
    return True


def test_internal_error_is_one_line_and_the_traceback_goes_to_a_file(sim, tmp_path, capsys, monkeypatch):
    import tensorhand.cli.angles as cli_angles

    def broken(*a, **k):
        raise RuntimeError("an engine bug\nsecond line")

    monkeypatch.setattr(cli_angles, "run_engine", broken)
    rc, out, err = _run(capsys, _angles(sim, tmp_path / "o"))
    assert rc == 1 and err.count("\n") == 1, err
    assert "internal error: RuntimeError: an engine bug" in err and "second line" not in err
    log = Path(err.split("traceback is in ")[1].split(" (run with")[0])
    text = log.read_text()
    assert "Traceback" in text and "an engine bug" in text and "broken" in text
    log.unlink()
    monkeypatch.setenv("TENSORHAND_DEBUG", "1")
    with pytest.raises(RuntimeError, match="an engine bug"):
        main([str(a) for a in _angles(sim, tmp_path / "o")])


def test_library_warnings_are_counted_not_shown():
    """torch's C++ std() warning and numpy's RuntimeWarnings never become messages; tensorhand's own do."""
    pr = Problems()
    with pr.capture("engine", ["cam0"]):
        torch.zeros(1, dtype=torch.float64).std()  # "std(): degrees of freedom is <= 0 …"
        with np.errstate(all="ignore"):
            np.nanmean(np.array([np.nan]))  # "Mean of empty slice"
        warnings.warn_explicit("camera 'cam0' detected no marker in any frame", UserWarning,
                               filename=str(Path(__import__("tensorhand").__file__).parent / "engine.py"),
                               lineno=1)
    msgs = [p.message for p in pr.items]
    assert msgs == ["camera 'cam0' detected no marker in any frame"] and pr.items[0].camera == "cam0"
    assert pr.suppressed == {"engine": 2}


def test_warnings_from_installed_libraries_are_dropped():
    import sysconfig

    lib = Path(sysconfig.get_paths()["purelib"]) / "somelib" / "core.py"
    pr = Problems()
    with pr.capture("board"):
        warnings.warn_explicit("a library's internal note", UserWarning, filename=str(lib), lineno=3)
        warnings.warn_explicit("camera 'x': a tensorhand note pointing at the caller's script", UserWarning,
                               filename="/home/user/analysis.py", lineno=3)
    assert [p.message for p in pr.items] == ["camera 'x': a tensorhand note pointing at the caller's script"]
    assert pr.suppressed == {"board": 1}
