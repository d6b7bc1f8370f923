"""``tensorhand export`` and ``tensorhand angles --filter`` on the command line: files written, bad options exit 2
naming the option, raw angles kept beside the filtered ones."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from tensorhand.cli import main
from tensorhand.filtering import filter_angles_table, parse_filter


def test_export_all_into_out(sim_result, tmp_path, capsys):
    sim, res = sim_result
    assert main(["export", str(res), "--format", "all", "--out", str(tmp_path)]) == 0
    names = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("."))
    assert names == ["fused.c3d", "fused.mot", "markers.trc"]
    assert "wrote" in capsys.readouterr().out


def test_export_bad_options_exit_2(sim_result, tmp_path, capsys):
    sim, res = sim_result
    for argv, option in ((["--format", "fbx"], "--format"), (["--method", "nope"], "--method"),
                         (["--filter", "butterworth:20"], "--filter"), (["--filter", "gauss:3"], "--filter")):
        assert main(["export", str(res), "--out", str(tmp_path), *argv]) == 2
        err = capsys.readouterr().err
        assert option in err and "Traceback" not in err
    assert not [p for p in tmp_path.iterdir() if not p.name.startswith(".")]


def test_angles_filter_adds_a_filtered_column(sim_result, tmp_path, capsys):
    sim, res = sim_result
    out = tmp_path / "res"
    argv = ["angles", str(sim / "detections.npz"), "--rig", str(sim / "rig.json"), "--out", str(out), "--no-csv",
            "--methods", "orient_mat", "--threads", "1"]
    assert main(argv + ["--filter", "butterworth:16"]) == 2  # 30 fps: Nyquist 15 Hz
    assert "--filter" in capsys.readouterr().err and not (out / "angles.parquet").exists()
    assert main(argv + ["--filter", "butterworth:6", "--fill-gaps", "2"]) == 0
    df = pd.read_parquet(out / "angles.parquet")
    assert {"angle_deg", "angle_filtered_deg"} <= set(df.columns)
    raw = df.drop(columns="angle_filtered_deg")
    fps = float(np.load(sim / "detections.npz")["fps"])
    want, _ = filter_angles_table(raw, fps, parse_filter("butterworth:6"), 2)
    np.testing.assert_allclose(df["angle_filtered_deg"], want["angle_filtered_deg"], equal_nan=True)
    rep = json.loads((out / "selection.json").read_text())["filter"]
    assert rep["filter"]["cutoff_hz"] == 6.0 and rep["fill_gaps"]["max_frames"] == 2


def test_export_defaults_into_the_result_folder(sim_result, tmp_path):
    """No --out: the files land in RESULT_DIR beside the result, which stays as it was; a later export of another
    format leaves the first one's files."""
    import shutil

    sim, res = sim_result
    mine = tmp_path / "res"
    shutil.copytree(res, mine)
    before = (mine / "angles.parquet").read_bytes()
    assert main(["export", str(mine), "--format", "mot"]) == 0
    assert main(["export", str(mine), "--format", "trc", "--filter", "butterworth:5:2"]) == 0
    names = sorted(p.name for p in mine.iterdir() if not p.name.startswith("."))
    assert {"fused.mot", "markers_butter5hz_o2.trc"} <= set(names)
    assert (mine / "angles.parquet").read_bytes() == before
