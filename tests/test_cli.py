import json

import pandas as pd
import pytest

from tensorhand.cli import main


@pytest.fixture
def session_dir(sim_cli):
    return sim_cli  # the shared simulated session (tests/conftest.py)


def test_intercalibrate_then_angles(session_dir, tmp_path, capsys):
    rig = tmp_path / "rig.json"
    assert main(["intercalibrate", str(session_dir / "board_detections.npz"), "--rig",
                 str(session_dir / "rig_intrinsics.json"), "--board", str(session_dir / "board.json"),
                 "--out", str(rig)]) == 0
    out = capsys.readouterr().out
    assert "size factor" in out and "cam0" in out
    r = json.loads(rig.read_text())
    assert all("R_to_ref" in c and "marker_size_mm" in c for c in r["cameras"].values())
    o = tmp_path / "out"
    assert main(["angles", str(session_dir / "detections.npz"), "--rig", str(rig), "--out", str(o),
                 "--variant", "pos=projected", "--zero", "absolute"]) == 0
    df = pd.read_parquet(o / "angles.parquet")
    assert list(df.columns) == ["frame", "time_s", "joint", "dof", "method", "variant", "angle_deg", "n_cameras"]
    assert set(df[df.method == "pos"].variant) == {"projected"}
    assert {"thumb_TMCJ", "index_PIPJ", "wrist"} <= set(df.joint)
    assert len(pd.read_csv(o / "angles.csv")) == len(df)
    rep = json.loads((o / "selection.json").read_text())
    assert rep["n_visible"] > 0 and set(rep["decided"]) == {"across_cameras", "along_time", "override", "predicted", "undecided"}


def test_overrides_cli(session_dir, tmp_path):
    ov = tmp_path / "o.csv"
    ov.write_text("camera,marker,first_frame,last_frame,u\ncam1,16,0,29,1\n")
    o = tmp_path / "out"
    assert main(["angles", str(session_dir / "detections.npz"), "--rig", str(session_dir / "rig.json"),
                 "--out", str(o), "--overrides", str(ov), "--methods", "orient_mat", "--no-csv"]) == 0
    rep = json.loads((o / "selection.json").read_text())
    assert rep["decided"]["override"] > 0 and not (o / "angles.csv").exists()


@pytest.mark.parametrize("args,msg", [
    (["--zero", "sometimes"], "--zero"),
    (["--variant", "orient_mat"], "METHOD=VARIANT"),
    (["--methods", "pos,magic"], "unknown method 'magic'"),
    (["--layout", "octopus"], "unknown layout"),
])
def test_bad_options_give_clear_errors(session_dir, tmp_path, capsys, args, msg):
    rc = main(["angles", str(session_dir / "detections.npz"), "--rig", str(session_dir / "rig.json"),
               "--out", str(tmp_path / "o")] + args)
    assert rc == 2 and msg in capsys.readouterr().err


def test_bad_files_name_the_file(tmp_path, session_dir, capsys):
    bad = tmp_path / "rig.json"
    bad.write_text('{"reference_camera": "cam0", "marker_size_mm": 9, "cameras": {"cam0": {"K": [1]}}}')
    assert main(["angles", str(session_dir / "detections.npz"), "--rig", str(bad), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "rig.json" in err and "cameras.cam0" in err


def _process_options(monkeypatch, argv):
    """The ProcessOptions that ``tensorhand process ARGV`` hands to process_session (which is not run)."""
    import tensorhand.pipeline.process as vp
    from tensorhand.cli import build_parser

    seen = {}

    def fake(session, out, opt):
        seen["opt"] = opt
        return {"n_frames": 0, "cameras": [], "offsets": {}, "problems": []}

    monkeypatch.setattr(vp, "process_session", fake)
    args = build_parser().parse_args(["process", "s.yaml", "--out", "o", "--quiet"] + argv)
    assert args.func(args) == 0
    return seen["opt"]


def test_process_defaults_are_the_accurate_path_and_paper_is_one_flag_away(monkeypatch):
    d = _process_options(monkeypatch, [])
    assert d.detector.corner_refinement == "edges" and d.refine and d.subframe
    assert "fused" in d.engine.methods and d.engine.zero == "rest" and d.engine.fused_selection
    p = _process_options(monkeypatch, ["--paper"])
    assert p.detector.corner_refinement == "subpix" and p.detector.relative_window == 0.3
    assert not p.refine and not p.subframe and not p.engine.fused_selection
    assert tuple(p.engine.methods) == ("pos", "orient_x", "orient_mat") and p.engine.zero == "first"
    assert p.engine.variant("pos") == "paper" and p.engine.variant("orient_mat") == "mean"
    # explicit options still win over --paper
    q = _process_options(monkeypatch, ["--paper", "--zero", "rest", "--methods", "orient_mat,fused",
                                       "--corner-refinement", "edges"])
    assert q.engine.zero == "rest" and tuple(q.engine.methods) == ("orient_mat", "fused")
    assert q.detector.corner_refinement == "edges"
