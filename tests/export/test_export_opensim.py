"""OpenSim .mot / .trc export: read back by the tests' own parser (itself checked on files written by OpenSim and
Pose2Sim), header fields, column names and units per the published formats, values equal to angles.parquet and
marker centres at the file's precision."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from _export_parsers import read_mot, read_trc
from tensorhand.errors import InputError
from tensorhand.export import export_result
from tensorhand.filtering import filter_series, parse_filter

DATA = Path(__file__).parents[1] / "data" / "pose2sim"
DOFS = ("flex_ext", "rad_uln", "self_rot")


def test_parser_reads_files_written_by_opensim_and_pose2sim():
    meta, names, frames, times, P = read_trc(DATA / "S00_P00_T00_StaticTrial_0-12.trc")
    assert meta["DataRate"] == "60" and meta["Units"] == "m" and len(names) == 21 and names[0] == "RHip"
    assert P.shape == (12, 21, 3) and np.isfinite(P).all() and list(frames) == list(range(1, 13))
    np.testing.assert_allclose(np.diff(times), 1 / 60, rtol=1e-9)
    header, first, cols, data = read_mot(DATA / "S00_P00_T01_BalancingTrial_0-100_body25b_first5rows.mot")
    assert first == "Coordinates" and header["version"] == "1" and header["indegrees"] == "yes"
    assert cols[0] == "time" and data.shape == (5, 63)


@pytest.fixture(scope="module")
def exported(sim_result, tmp_path_factory):
    sim, res = sim_result
    out = tmp_path_factory.mktemp("osim_out")
    paths = export_result(res, "mot,trc", method="fused", out=out)
    return sim, res, out, paths


def test_mot_header_columns_and_values(exported):
    sim, res, out, paths = exported
    assert sorted(p.name for p in paths) == ["fused.mot", "markers.trc"]
    header, first, cols, data = read_mot(out / "fused.mot")
    assert header["version"] == "1" and header["indegrees"] == "yes"
    assert "fused" in first and "right" in first
    df = pd.read_parquet(res / "angles.parquet")
    d = df[df.method == "fused"]
    F = int(df.frame.max()) + 1
    fps = float(np.load(res / "detections.npz")["fps"])
    assert int(header["nrows"]) == F and cols[0] == "time"
    np.testing.assert_allclose(data[:, 0], np.arange(F) / fps, atol=1e-8)
    # one column per (joint, dof) the method reports, named joint_dof
    want = {f"{j}_{k}" for j, k in zip(d.joint.astype(str), d.dof.astype(str))}
    assert set(cols[1:]) == want and len(cols) == len(want) + 1
    for c, col in enumerate(cols[1:], start=1):
        j, dof = next((j, k) for k in DOFS for j in [col[: -len(k) - 1]] if col.endswith("_" + k))
        s = d[(d.joint == j) & (d.dof == dof)].sort_values("frame")
        np.testing.assert_allclose(data[s.frame.to_numpy(), c], s.angle_deg.to_numpy(), atol=1e-7, equal_nan=True)
    assert np.isnan(data[:, 1:]).any()  # gaps written as NaN


def test_trc_header_units_and_markers(exported):
    sim, res, out, paths = exported
    meta, names, frames, times, P = read_trc(out / "markers.trc")
    det = np.load(res / "detections.npz")
    F, M = det["corners"].shape[0], len(det["marker_ids"])
    fps = float(det["fps"])
    assert meta["Units"] == "mm" and float(meta["DataRate"]) == fps == float(meta["CameraRate"])
    assert int(meta["NumFrames"]) == F == int(meta["OrigNumFrames"]) and int(meta["NumMarkers"]) == M
    assert names == [f"R_M{int(m):02d}" for m in det["marker_ids"]]
    assert list(frames) == list(range(1, F + 1))
    np.testing.assert_allclose(times, np.arange(F) / fps, atol=1e-6)
    seen = np.isfinite(det["corners"]).all((-1, -2)).any(1)
    np.testing.assert_array_equal(np.isfinite(P).all(-1), seen)  # gaps: empty fields
    truth = np.load(sim / "truth.npz")
    P_true = truth["t_marker_cam"][:, int(truth["reference"])]
    err = np.linalg.norm(P - P_true, axis=-1)[seen]
    assert np.median(err) < 0.01 and err.max() < 0.5
    # the header lines match the published layout (a file written by Pose2Sim) field for field
    ours = (out / "markers.trc").read_text().splitlines()
    ref = (DATA / "S00_P00_T00_StaticTrial_0-12.trc").read_text().splitlines()
    assert ours[0].split("\t")[:3] == ref[0].split("\t")[:3] and ours[0].endswith("markers.trc")
    assert ours[1] == ref[1]


def test_filtered_export_is_the_filter_of_the_raw_angles(sim_result, tmp_path):
    sim, res = sim_result
    paths = export_result(res, "mot", method="fused", filter_spec="butterworth:6", fill_gaps=2, out=tmp_path)
    assert [p.name for p in paths] == ["fused_butter6hz_fill2.mot"]
    raw_h, _, cols, raw = read_mot(export_result(res, "mot", out=tmp_path / "raw")[0])
    _, first, cols_f, filt = read_mot(paths[0])
    assert cols_f == cols and "butterworth 6 Hz" in first
    fps = float(np.load(res / "detections.npz")["fps"])
    want, rep = filter_series(raw[:, 1:], fps, parse_filter("butterworth:6"), 2)
    np.testing.assert_allclose(filt[:, 1:], want, atol=1e-6, equal_nan=True)
    assert np.isnan(filt[:, 1:]).sum() <= np.isnan(raw[:, 1:]).sum()


@pytest.mark.parametrize("kw, option", [({"formats": "fbx"}, "--format"), ({"method": "nope"}, "--method"),
                                        ({"filter_spec": "butterworth:abc"}, "--filter"),
                                        ({"filter_spec": "butterworth:15"}, "--filter")])
def test_bad_options_name_the_option(sim_result, tmp_path, kw, option):
    sim, res = sim_result
    with pytest.raises(InputError, match=option):
        export_result(res, **{"formats": "mot", "out": tmp_path, **kw})
    assert not list(tmp_path.glob("*.mot"))


def test_markers_need_detections(sim_result, tmp_path):
    sim, res = sim_result
    import shutil
    only = tmp_path / "res"
    only.mkdir()
    shutil.copy(res / "angles.parquet", only / "angles.parquet")
    with pytest.raises(InputError, match="--detections"):
        export_result(only, "trc")
    assert [p.name for p in export_result(only, "mot")] == ["fused.mot"]  # angles alone need no detections
    with pytest.raises(InputError, match="RESULT_DIR"):
        export_result(tmp_path / "missing", "mot")


def test_from_the_engine_in_memory_equals_the_result_folder(sim_result, tmp_path):
    """export_data_from_engine (process's path: the engine's final choices) against load_export_data (the result
    folder, Algorithms 1-2 choices recomputed): same angles; marker centres equal up to the solution choice."""
    from tensorhand.engine import EngineOptions, run_engine
    from tensorhand.export import export_data_from_engine, load_export_data, write_export_files
    from tensorhand.io import load_detections, load_rig
    from tensorhand.layout import load_layout

    sim, res = sim_result
    det, rig = load_detections(res / "detections.npz"), load_rig(res / "rig.json")
    eng = run_engine(det, rig, load_layout("right_hand"), EngineOptions(progress=False))
    a = export_data_from_engine(eng, rig.reference_camera, "fused", "butterworth:6")
    b = load_export_data(res, "fused", filter_spec="butterworth:6")
    np.testing.assert_allclose(a.angles, b.angles, atol=1e-9, equal_nan=True)
    np.testing.assert_array_equal(np.isnan(a.markers), np.isnan(b.markers))
    assert np.nanmax(np.abs(a.markers - b.markers)) < 0.5  # the two IPPE solutions' translations differ < 0.5 mm
    assert a.camera_names == b.camera_names and a.reference_camera == b.reference_camera
    paths = write_export_files(a, tmp_path, ["mot", "trc"])
    assert [p.name for p in paths] == ["fused_butter6hz.mot", "markers_butter6hz.trc"]
