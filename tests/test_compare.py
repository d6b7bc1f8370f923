"""tensorhand.compare and ``tensorhand compare``: Bland–Altman statistics, method agreement, errors against a truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tensorhand.cli import main
from tensorhand.compare import LOA_Z, agreement, compare_methods, load_angles, load_truth
from tensorhand.errors import InputError


def test_agreement_recovers_known_bias_and_sd():
    rng = np.random.default_rng(0)
    N, K = 20000, 3
    truth = rng.uniform(-40, 60, (N, K))
    bias = np.array([1.5, -0.7, 0.0])
    sd = np.array([0.5, 2.0, 1.0])
    a = truth + rng.normal(0, 1, (N, K)) * sd / np.sqrt(2) + bias
    b = truth + rng.normal(0, 1, (N, K)) * sd / np.sqrt(2)
    st = agreement(a, b)
    se = sd / np.sqrt(N)
    assert np.all(np.abs(st["bias"] - bias) < 5 * se)
    assert np.all(np.abs(st["sd"] - sd) < 5 * sd / np.sqrt(2 * N))
    np.testing.assert_allclose(st["loa_high"] - st["loa_low"], 2 * LOA_Z * st["sd"])
    assert np.all(np.abs(st["rms"] - np.sqrt(bias ** 2 + sd ** 2)) < 0.05)
    assert np.all(st["r"] > 0.99) and np.all(st["n"] == N)


def test_agreement_masks_missing_pairs_like_a_direct_computation():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(50, 4)), rng.normal(size=(50, 4))
    a[rng.random((50, 4)) < 0.2] = np.nan
    b[rng.random((50, 4)) < 0.2] = np.nan
    a[:, 3] = np.nan  # a column without pairs
    st = agreement(a, b)
    for k in range(3):
        ok = np.isfinite(a[:, k]) & np.isfinite(b[:, k])
        d = a[ok, k] - b[ok, k]
        assert st["n"][k] == ok.sum()
        assert st["bias"][k] == pytest.approx(d.mean())
        assert st["sd"][k] == pytest.approx(d.std(ddof=1))
        assert st["rms"][k] == pytest.approx(np.sqrt((d ** 2).mean()))
        assert st["r"][k] == pytest.approx(np.corrcoef(a[ok, k], b[ok, k])[0, 1])
    assert st["n"][3] == 0 and np.isnan(st["bias"][3]) and np.isnan(st["r"][3])
    one = agreement(a[:, 0], b[:, 0])  # 1-D: scalars
    assert one["bias"] == pytest.approx(st["bias"][0])


def _long(frames, joint, dof, method, variant, values):
    return pd.DataFrame({"frame": frames, "joint": joint, "dof": dof, "method": method, "variant": variant,
                         "angle_deg": values})


def test_compare_methods_pairs_and_pooled_rows():
    f = np.arange(10)
    x = np.linspace(0, 30, 10)
    df = pd.concat([_long(f, "index_PIPJ", "flex_ext", "pos", "paper", x + 2.0),
                    _long(f, "index_PIPJ", "flex_ext", "orient_mat", "mean", x),
                    _long(f, "index_DIPJ", "flex_ext", "pos", "paper", x - 1.0),
                    _long(f, "index_DIPJ", "flex_ext", "orient_mat", "mean", x)])
    t = compare_methods(df)
    row = t[(t.joint == "index_PIPJ")].iloc[0]
    assert (row.a, row.b) == ("pos/paper", "orient_mat/mean")
    assert row.bias_deg == pytest.approx(2.0) and row.sd_deg == pytest.approx(0.0, abs=1e-12) and row.n == 10
    pooled = t[(t.joint == "all")].iloc[0]
    assert pooled.n == 20 and pooled.bias_deg == pytest.approx(0.5)
    assert pooled.rms_deg == pytest.approx(np.sqrt((4 + 1) / 2))


@pytest.fixture(scope="module")
def angles_dir(sim_cli, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cmp_angles")
    assert main(["angles", str(sim_cli / "detections.npz"), "--rig", str(sim_cli / "rig.json"), "--out",
                 str(out), "--no-csv"]) == 0
    return out


def test_compare_truth_equals_an_independent_computation(sim_cli, angles_dir, tmp_path):
    out = tmp_path / "cmp"
    assert main(["compare", str(angles_dir), "--truth", str(sim_cli / "truth_angles.parquet"), "--out", str(out),
                 "--quiet", "--no-plots"]) == 0
    got = pd.read_csv(out / "compare_truth.csv")
    assert (out / "compare.csv").is_file() and (out / "compare.md").is_file()
    # independently: the engine's angles against the simulator's truth, relative to its frame 0
    est = pd.read_parquet(angles_dir / "angles.parquet")
    tr = pd.read_parquet(sim_cli / "truth_angles.parquet")
    checked = 0
    for (method, variant), truth_key in {("orient_mat", "weighted"): ("orient_mat", "mean"),
                                         ("pos", "paper"): ("pos", "paper"),
                                         ("orient_x", "paper"): ("orient_x", "paper")}.items():
        for b, tk in (("truth:marker", truth_key), ("truth:bone", ("kinematic", "true"))):
            e = est[(est.method == method) & (est.variant == variant)]
            t = tr[(tr.method == tk[0]) & (tr.variant == tk[1])]
            t0 = t[t.frame == 0][["joint", "dof", "angle_deg"]].rename(columns={"angle_deg": "t0"})
            t = t.merge(t0, on=["joint", "dof"])
            m = e.merge(t, on=["frame", "joint", "dof"], suffixes=("", "_t"))
            m["err"] = m["angle_deg"] - (m["angle_deg_t"] - m["t0"])
            m = m[np.isfinite(m["err"])]
            for (joint, dof), g in m.groupby(["joint", "dof"], observed=True):
                r = got[(got.joint == joint) & (got.dof == dof) & (got.a == f"{method}/{variant}") & (got.b == b)]
                assert len(r) == 1, (joint, dof, method, b)
                r = r.iloc[0]
                assert r.n == len(g)
                assert r.bias_deg == pytest.approx(g["err"].mean(), abs=1e-6)
                assert r.rms_deg == pytest.approx(np.sqrt((g["err"] ** 2).mean()), abs=1e-6)
                if len(g) > 1:
                    assert r.sd_deg == pytest.approx(g["err"].std(ddof=1), abs=1e-6)
                checked += 1
    assert checked > 40


def test_compare_bad_inputs_name_the_file(tmp_path, angles_dir, capsys):
    with pytest.raises(InputError, match="no angles.parquet"):
        from tensorhand.cli.compare import _angles_path
        _angles_path(tmp_path)
    assert main(["compare", str(tmp_path / "missing")]) == 2
    assert "missing" in capsys.readouterr().err
    bad = tmp_path / "angles.parquet"
    pd.DataFrame({"frame": [0], "joint": ["x"]}).to_parquet(bad)
    with pytest.raises(InputError, match=r"angles.parquet: missing column"):
        load_angles(bad)
    junk = tmp_path / "truth.npz"
    junk.write_bytes(b"not an npz")
    with pytest.raises(InputError, match="truth.npz"):
        load_truth(junk)
    assert main(["compare", str(angles_dir), "--truth", str(junk), "--out", str(tmp_path / "o")]) == 2
    assert "truth.npz" in capsys.readouterr().err


def test_bland_altman_plot_is_written(angles_dir, tmp_path):
    from tensorhand.compare import pair_points, plot_bland_altman

    df = load_angles(angles_dir / "angles.parquet")
    pts = pair_points(df, "orient_x/paper", "orient_mat/weighted")
    assert set(pts) == {"flex_ext", "rad_uln"} and all(len(m) == len(d) > 0 for m, d in pts.values())
    p = plot_bland_altman(pts, tmp_path / "ba.png", "orient_x − orient_mat")
    assert p.stat().st_size > 1000
